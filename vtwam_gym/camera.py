"""Offscreen rendering of one of the model's fixed cameras, with the least Python per frame.

:class:`mujoco.Renderer` is general (free cameras, depth and segmentation modes, any output array): every frame
it builds a camera object, copies and restores the render flags, allocates the image and flips it in place.
A control step of the environment renders the same camera at every step, so :class:`FixedCameraRenderer` sets
all of that up once and a frame is four MuJoCo calls and one copy.  The pixels are the same as
``mujoco.Renderer``'s (same scene, options and GL calls; ``tests/test_camera.py`` checks them bit for bit).

:func:`wrist_camera_renderer` is the environment's wrist camera: it skips the robot parts behind the camera
(:data:`vtwam_gym.robot.BEHIND_WRIST_CAMERA_GROUP`), samples textures at the nearest texel
(:func:`sample_textures_nearest`) and renders into a depth buffer without a stencil (:func:`drop_stencil`).
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

import mujoco
import numpy as np

from vtwam_gym.robot import BEHIND_WRIST_CAMERA_GROUP, IMAGE_SIZE, WRIST_CAMERA


class FixedCameraRenderer:
    """Renders the model camera ``camera`` into uint8 RGB images (height, width, 3), top row first.

    Args:
        model: compiled model; its offscreen buffer (``<visual><global offwidth/offheight>``) must be at least
            ``width`` × ``height`` (a larger buffer works but renders slower).
        camera: name of a camera in ``model``.
        height, width: image size [pixels].
        nearest_textures: sample the model's 2-D textures at the nearest texel (:func:`sample_textures_nearest`)
            instead of MuJoCo's trilinear mipmapping.
        stencil: keep MuJoCo's depth-stencil buffer; False renders into a depth buffer alone (:func:`drop_stencil`:
            the same pixels, cheaper on a software rasteriser), where the model has no reflective material.

    The OpenGL context is created here, in the calling process (create the renderer inside each worker
    process, not before forking).  Call :meth:`close` to free it.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, height: int, width: int,
                 nearest_textures: bool = False, stencil: bool = True) -> None:
        self._gl_context = self._mjr_context = None  # (close() is safe if the constructor fails below)
        camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if camera_id < 0:
            raise ValueError(f"the model has no camera {camera!r}")
        buffer = (model.vis.global_.offheight, model.vis.global_.offwidth)
        if height > buffer[0] or width > buffer[1]:
            raise ValueError(f"image {height}×{width} does not fit the model's offscreen buffer "
                             f"{buffer[0]}×{buffer[1]} (<visual><global offwidth=... offheight=.../>)")
        self.model = model
        self.height, self.width = height, width
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        self._option = mujoco.MjvOption()
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._pixels = np.empty((height, width, 3), np.uint8)  # OpenGL's rows, bottom row first
        context_class = getattr(mujoco, "GLContext", None)
        if context_class is None:
            raise RuntimeError("MuJoCo has no OpenGL backend: set MUJOCO_GL=egl (headless), osmesa or glfw "
                               "before mujoco is first imported")
        self._gl_context = _renderer_owned(context_class)(width, height)
        self._gl_context.make_current()
        self._is_current = _current_context_check(self._gl_context)
        self._mjr_context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr_context)
        if nearest_textures:
            sample_textures_nearest(self._mjr_context)
        self.stencil = stencil or not drop_stencil(self._mjr_context, model)

    @property
    def option(self) -> mujoco.MjvOption:
        """The visualisation options of every frame (MuJoCo's defaults: geom groups 0–2 and site groups 0–2
        drawn); change them to show or hide groups."""
        return self._option

    @property
    def scene(self) -> mujoco.MjvScene:
        """The scene of the last frame (geoms, lights, camera)."""
        return self._scene

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """A new (height, width, 3) uint8 image of ``data``'s current state."""
        if self._mjr_context is None:
            raise RuntimeError("FixedCameraRenderer.render called after close()")
        # Another renderer in this process (the env's scene view, a user's) may have made its context current.
        # (eglMakeCurrent through PyOpenGL costs ~10 µs even when nothing changes; the check, ~2 µs.)
        if self._is_current is None or not self._is_current():
            self._gl_context.make_current()
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._mjr_context)
        mujoco.mjr_readPixels(self._pixels, None, self._rect, self._mjr_context)
        return self._pixels[::-1].copy()

    def close(self) -> None:
        """Free the GL resources (safe to call twice)."""
        if self._gl_context is None:
            return
        if self._mjr_context is not None:
            with self._gl_context.as_current():
                self._mjr_context.free()
            self._mjr_context = None
        self._gl_context.free()
        self._gl_context = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001  (at interpreter exit the GL library may already be unloaded)
            pass


def wrist_camera_renderer(model: mujoco.MjModel) -> FixedCameraRenderer:
    """The environment's 128×128 wrist camera: the robot parts behind it not drawn, textures sampled nearest, no
    stencil."""
    renderer = FixedCameraRenderer(model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE, nearest_textures=True,
                                   stencil=False)
    renderer.option.geomgroup[BEHIND_WRIST_CAMERA_GROUP] = 0
    return renderer


def sample_textures_nearest(context: mujoco.MjrContext) -> None:
    """Make ``context``'s 2-D textures sample the nearest texel, magnified and minified (no mipmaps).

    Call it with ``context``'s GL context current.  Why: on a software rasteriser (Mesa's llvmpipe) MuJoCo's
    trilinear mipmapped sampling of the table's checker costs about 0.15 ms of a 128×128 frame, as much as the
    rest of the table.  At the wrist camera's working distances a table texel (4.7 mm) is larger than a pixel's
    footprint (2–3 mm), so the table is mostly magnified: nearest sampling keeps the checks' edges sharp, like
    every geometry edge of an image rendered without multisampling, and changes a table pixel by at most the
    checker's own contrast.  Cube and skybox textures are left as MuJoCo made them.
    """
    from OpenGL import GL  # PyOpenGL: a dependency of mujoco, already loaded by its EGL and OSMesa backends

    for index in range(context.ntexture):
        if context.textureType[index] != mujoco.mjtTexture.mjTEXTURE_2D:
            continue
        GL.glBindTexture(GL.GL_TEXTURE_2D, int(context.texture[index]))
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_NEAREST)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_NEAREST)
    GL.glBindTexture(GL.GL_TEXTURE_2D, 0)


def drop_stencil(context: mujoco.MjrContext, model: mujoco.MjModel) -> bool:
    """Give ``context``'s offscreen framebuffer a 32-bit float depth buffer alone in place of MuJoCo's 32-bit
    float depth + 8-bit stencil buffer; whether it did.

    Call it with ``context``'s GL context current.  Why: Mesa's llvmpipe tests and writes depth faster in a
    depth-only buffer than in the combined format (about 0.05 ms of a 128×128 wrist frame, on every task), and
    the depth values, their precision and every depth test are the same, so the pixels are
    (``tests/test_camera.py`` compares every task's rollouts).  MuJoCo needs the stencil only to draw
    reflections, so a model with a reflective material keeps it (checked here, when the renderer is made: give a
    material reflectance afterwards and make a new renderer); so does a multisampled buffer, or one whose format
    is not the one described here (another MuJoCo version): nothing is changed then.
    """
    from OpenGL import GL

    if context.offSamples != 0 or bool(np.any(model.mat_reflectance > 0)):
        return False
    GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, context.offDepthStencil)
    internal_format = int(GL.glGetRenderbufferParameteriv(GL.GL_RENDERBUFFER, GL.GL_RENDERBUFFER_INTERNAL_FORMAT))
    if internal_format != GL.GL_DEPTH32F_STENCIL8:
        return False
    width = int(GL.glGetRenderbufferParameteriv(GL.GL_RENDERBUFFER, GL.GL_RENDERBUFFER_WIDTH))
    height = int(GL.glGetRenderbufferParameteriv(GL.GL_RENDERBUFFER, GL.GL_RENDERBUFFER_HEIGHT))
    GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, context.offFBO)
    GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_STENCIL_ATTACHMENT, GL.GL_RENDERBUFFER, 0)
    GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT32F, width, height)
    GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER,
                                 context.offDepthStencil)
    status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
    GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, 0)
    if status != GL.GL_FRAMEBUFFER_COMPLETE:
        raise RuntimeError(f"the wrist camera's framebuffer is incomplete without a stencil (status {status:#x})")
    return True


def _current_context_check(gl_context) -> Callable[[], bool] | None:
    """A function telling whether ``gl_context`` (a ``mujoco.GLContext``) is the calling thread's current context,
    where the backend has a cheap way to ask (EGL); None elsewhere (then the renderer makes it current at every
    frame)."""
    egl = sys.modules.get("mujoco.egl")  # (imported by mujoco where MUJOCO_GL=egl; never imported here)
    if egl is None or not isinstance(gl_context, egl.GLContext):
        return None
    own = gl_context._context.address

    def is_current() -> bool:
        current = egl.EGL.eglGetCurrentContext()
        return bool(current) and current.address == own

    return is_current


@functools.cache
def _renderer_owned(context_class: type) -> type:
    """The GL context class without its own ``__del__``: when a renderer and its context are collected together,
    the context must not free itself before the renderer has freed its ``MjrContext`` inside it, so the renderer
    frees both, in that order."""
    return type(f"_RendererOwned{context_class.__name__}", (context_class,), {"__del__": lambda self: None})
