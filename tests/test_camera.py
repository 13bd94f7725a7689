"""The wrist camera's renderer: the same pixels as mujoco.Renderer with the same settings, with several GL
contexts in one process; the robot parts it skips are never in its view, and its depth buffer without a
stencil changes no pixel; nearest texture sampling."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import vtwam_gym  # noqa: F401  (registers the tasks)
from vtwam_gym.camera import FixedCameraRenderer, sample_textures_nearest, wrist_camera_renderer
from vtwam_gym.robot import BEHIND_WRIST_CAMERA_GROUP, IMAGE_SIZE, WRIST_CAMERA


def _reference_renderer(model: mujoco.MjModel) -> tuple[mujoco.Renderer, mujoco.MjvOption]:
    """mujoco.Renderer with the wrist camera's settings: nearest texture sampling, the robot's rear parts hidden."""
    renderer = mujoco.Renderer(model, IMAGE_SIZE, IMAGE_SIZE)
    with renderer._gl_context.as_current():  # (mujoco.Renderer has no public handle on its textures)
        sample_textures_nearest(renderer._mjr_context)
    option = mujoco.MjvOption()
    option.geomgroup[BEHIND_WRIST_CAMERA_GROUP] = 0
    return renderer, option


def _reference_image(renderer: mujoco.Renderer, data: mujoco.MjData, option: mujoco.MjvOption) -> np.ndarray:
    renderer.update_scene(data, camera=WRIST_CAMERA, scene_option=option)
    return renderer.render()


def test_wrist_images_equal_mujoco_renderer_bit_for_bit_while_contexts_alternate():
    env = gym.make("VTWAM/InsertPlug-v0", camera=True)
    u = env.unwrapped
    obs, _ = env.reset(seed=1)
    reference, option = _reference_renderer(u.model)  # a second GL context, made current in turn
    rng = np.random.default_rng(0)
    changed = 0
    for _ in range(12):
        action = rng.uniform(-0.5, 0.5, 7)
        action[6] = 1.0
        previous = obs["wrist_rgb"]
        obs, *_ = env.step(action)
        expected = _reference_image(reference, u.data, option)
        assert obs["wrist_rgb"].dtype == np.uint8 and obs["wrist_rgb"].shape == (IMAGE_SIZE, IMAGE_SIZE, 3)
        np.testing.assert_array_equal(obs["wrist_rgb"], expected)
        changed += int(not np.array_equal(previous, obs["wrist_rgb"]))
    assert changed >= 10  # the camera moves with the arm: the comparison is over different frames
    reference.close()
    env.close()


def test_the_wrist_renderer_takes_its_context_back_from_another_renderer():
    """It skips making its GL context current when it already is; after another renderer's frame it is not."""
    env = gym.make("VTWAM/WipeVase-v0", camera=True)
    u = env.unwrapped
    env.reset(seed=0)
    first = u.render_wrist()
    assert u._renderer._is_current is not None  # (MUJOCO_GL=egl: the check is in use, not make_current always)
    other = mujoco.Renderer(u.model, 64, 64)  # another GL context, with a smaller offscreen buffer
    other.update_scene(u.data)
    other.render()  # (its context is now the current one)
    np.testing.assert_array_equal(u.render_wrist(), first)  # the same state drawn into its own buffer again
    other.close()
    env.close()


def test_each_frame_is_a_new_array():
    env = gym.make("VTWAM/WipeVase-v0", camera=True)
    env.reset(seed=0)
    first = env.unwrapped.render_wrist()
    kept = first.copy()
    env.step(np.array([0.5, 0, 0, 0, 0, 0, 1.0]))
    env.unwrapped.render_wrist()
    np.testing.assert_array_equal(first, kept)  # the next frame did not overwrite the one handed out
    env.close()


def test_bad_camera_or_size_is_refused():
    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    model = env.unwrapped.model
    with pytest.raises(ValueError, match="no camera 'nope'"):
        FixedCameraRenderer(model, "nope", IMAGE_SIZE, IMAGE_SIZE)
    with pytest.raises(ValueError, match="offscreen buffer"):
        FixedCameraRenderer(model, WRIST_CAMERA, 4 * IMAGE_SIZE, IMAGE_SIZE)
    renderer = FixedCameraRenderer(model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE)
    renderer.close()
    renderer.close()  # twice is fine
    with pytest.raises(RuntimeError, match="after close"):
        renderer.render(env.unwrapped.data)
    env.close()


def test_wrist_camera_draws_objects_not_the_robot_frame_sites():
    env = gym.make("VTWAM/InsertTube-v0", camera=True)
    u = env.unwrapped
    env.reset(seed=0)
    model = u.model
    assert model.nsite > 0 and set(model.site_group.tolist()) == {4}  # tcp and pad frames: hidden group
    scene = u._renderer.scene
    drawn = {int(scene.geoms[i].objtype) for i in range(scene.ngeom)}
    assert int(mujoco.mjtObj.mjOBJ_GEOM) in drawn and int(mujoco.mjtObj.mjOBJ_SITE) not in drawn
    # Shown on request, the red TCP marker between the fingers is in view: hiding it changes the image.
    u._renderer.option.sitegroup[4] = 1
    with_sites = u.render_wrist()
    drawn = {int(scene.geoms[i].objtype) for i in range(scene.ngeom)}
    assert int(mujoco.mjtObj.mjOBJ_SITE) in drawn
    u._renderer.option.sitegroup[4] = 0
    assert not np.array_equal(with_sites, u.render_wrist())
    env.close()


def _wrist_frames_with_rear_parts_and_stencil(env_id: str, seed: int, steps: int, noise: float):
    """Yield (wrist image, the same view with the rear robot parts drawn, the same view in MuJoCo's depth-stencil
    buffer, the geoms in the first two scenes) along an expert rollout whose actions get Gaussian noise of std
    ``noise`` (the arm strays from the expert's poses)."""
    env = gym.make(env_id, camera=True, disturbance=True)
    u = env.unwrapped
    obs, _ = env.reset(seed=seed)
    expert = u.make_expert()
    drawn = wrist_camera_renderer(u.model)
    drawn.option.geomgroup[BEHIND_WRIST_CAMERA_GROUP] = 1
    with_stencil = FixedCameraRenderer(u.model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE, nearest_textures=True)
    with_stencil.option.geomgroup[BEHIND_WRIST_CAMERA_GROUP] = 0
    assert not u._renderer.stencil and with_stencil.stencil  # the two buffers under comparison
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        action = np.clip(expert(obs) + rng.normal(0.0, noise, 7), -1, 1).astype(np.float32)
        obs, _, terminated, truncated, _ = env.step(action)
        with_rear_parts = drawn.render(u.data)
        # Both scenes as just drawn: the rear parts are really skipped, not drawn out of view.
        yield obs["wrist_rgb"], with_rear_parts, with_stencil.render(u.data), u._renderer.scene.ngeom, \
            drawn.scene.ngeom
        if terminated or truncated:
            break
    drawn.close()
    with_stencil.close()
    env.close()


@pytest.mark.parametrize("env_id", vtwam_gym.TASKS)
def test_robot_parts_the_wrist_camera_skips_are_never_in_its_view_nor_does_its_stencil_show(env_id):
    model = gym.make(env_id).unwrapped.model
    skipped = np.flatnonzero(model.geom_group == BEHIND_WRIST_CAMERA_GROUP)
    bodies = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in model.geom_bodyid[skipped]}
    assert bodies == {"base", *(f"link{i}" for i in range(1, 8)), "gripper"}  # the arm, the flange, the housing
    frames = 0
    for seed, noise in ((0, 0.0), (1, 0.6)):
        for image, with_rear_parts, with_stencil, ngeom, ngeom_drawn in _wrist_frames_with_rear_parts_and_stencil(
                env_id, seed, 60, noise):
            np.testing.assert_array_equal(image, with_rear_parts)
            np.testing.assert_array_equal(image, with_stencil)
            assert ngeom + len(skipped) == ngeom_drawn
            frames += 1
    assert frames >= 60


def test_nearest_texture_sampling_changes_only_the_table_and_by_less_than_its_checker_contrast():
    env = gym.make("VTWAM/InsertPlug-v0", camera=True)  # (no transparent geoms: the front geom is what shows)
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    mipmapped = FixedCameraRenderer(u.model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE)  # MuJoCo's trilinear sampling
    mipmapped.option.geomgroup[BEHIND_WRIST_CAMERA_GROUP] = 0
    segmentation = mujoco.Renderer(u.model, IMAGE_SIZE, IMAGE_SIZE)
    segmentation.enable_segmentation_rendering()
    table = u.model.geom("table").id
    texture_rgb = u.model.tex_data.reshape(-1, 3).astype(int)  # the checker's two colours
    contrast = int(np.abs(texture_rgb.max(axis=0) - texture_rgb.min(axis=0)).max())
    changed = 0
    for _ in range(10):
        obs, *_ = env.step(np.array([0.3, 0.2, 0.0, 0.0, 0.0, 0.1, 1.0], np.float32))
        difference = np.abs(obs["wrist_rgb"].astype(int) - mipmapped.render(u.data)).max(axis=-1)
        segmentation.update_scene(u.data, camera=WRIST_CAMERA)
        ids = segmentation.render()
        on_table = (ids[..., 0] == table) & (ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
        assert not difference[~on_table].any()
        assert difference.max() <= contrast
        changed += int(np.count_nonzero(difference))
    assert changed > 0  # the setting takes effect
    for renderer in (mipmapped, segmentation):
        renderer.close()
    env.close()


def test_a_model_with_a_reflective_material_keeps_the_stencil():
    """MuJoCo draws reflections through the stencil: the depth-only buffer is for models without them."""
    env = gym.make("VTWAM/WipeVase-v0", camera=True)
    model = env.unwrapped.model
    model.mat_reflectance[model.material("table").id] = 0.3
    renderer = wrist_camera_renderer(model)
    assert renderer.stencil
    renderer.close()
    env.close()
