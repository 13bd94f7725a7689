"""What each of the wrist camera's visual settings saves, frame by frame along expert rollouts.

Renderers of the same model and state, timed in turn (in a fresh random order at every frame, after one
untimed frame, so that none of them always meets the caches the physics left cold) along an expert rollout,
and compared by their medians:

* ``current``: the environment's wrist camera (:func:`vtwam_gym.camera.wrist_camera_renderer`);
* ``rear_parts_drawn``: the same, drawing the robot parts behind the camera (geom group 2: arm links, flange,
  camera housing), which are never in its view;
* ``mipmapped_textures``: the same, sampling textures with MuJoCo's trilinear mipmaps instead of the nearest
  texel;
* ``stencil_kept``: the same, rendering into MuJoCo's depth-stencil buffer instead of a depth buffer alone;
* ``round_scene_geoms``: the same, with WipeVase's dirt patches drawn as the flattened ellipsoids (9 × 9 × 1 mm)
  and the stand posts as the cylinders they were in earlier rounds (switched in the model around each of
  this variant's frames);
* ``before``: all the earlier settings together: the four above, boxes drawn as 4×4 quads a face
  (``numquads="4"`` instead of ``"1"``) and the robot's frame sites drawn.

Also reported, against ``current``: how many pixels of each frame differ, and by how much (0–255).

Usage::

    MUJOCO_GL=egl python benchmarks/render_cost.py [--tasks WipeVase ...] [--steps 120] [--out FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402
from vtwam_gym.camera import FixedCameraRenderer, wrist_camera_renderer  # noqa: E402
from vtwam_gym.robot import BEHIND_WRIST_CAMERA_GROUP, IMAGE_SIZE, WRIST_CAMERA  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import add_task_arguments, emit_report, report_header  # noqa: E402

FRAME_SITE_GROUP = 4  # robot.py puts the tcp and pad-frame sites here
VARIANTS = ("current", "rear_parts_drawn", "mipmapped_textures", "stencil_kept", "round_scene_geoms", "before")
ROUND_GEOM_VARIANTS = ("round_scene_geoms", "before")
STAND_POSTS = ("support_post", "fixture_post", "board_post")  # vtwam_gym.scene.add_stand_post's, by task


def round_scene_geoms(model: mujoco.MjModel) -> list[tuple[int, int, list[float]]]:
    """(geom id, type, size) of the scene geoms that were round in earlier rounds: dirt patches as ellipsoids,
    stand posts as cylinders."""
    rounded = []
    for geom in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or ""
        if name.startswith("dirt"):
            rounded.append((geom, int(mujoco.mjtGeom.mjGEOM_ELLIPSOID), [0.009, 0.009, 0.001]))
        elif name in STAND_POSTS:
            rounded.append((geom, int(mujoco.mjtGeom.mjGEOM_CYLINDER), [0.02, 0.5, 0.0]))
    return rounded


class _SwappedGeoms:
    """Within the ``with`` block, the given geoms have the given types and sizes (restored after)."""

    def __init__(self, model: mujoco.MjModel, swaps: list[tuple[int, int, list[float]]]) -> None:
        self.model, self.swaps = model, swaps
        self.saved = [(int(model.geom_type[g]), model.geom_size[g].copy()) for g, _, _ in swaps]

    def __enter__(self) -> None:
        for geom, geom_type, size in self.swaps:
            self.model.geom_type[geom], self.model.geom_size[geom] = geom_type, size

    def __exit__(self, *exc) -> None:
        for (geom, _, _), (geom_type, size) in zip(self.swaps, self.saved, strict=True):
            self.model.geom_type[geom], self.model.geom_size[geom] = geom_type, size


def variant_renderer(model: mujoco.MjModel, variant: str) -> FixedCameraRenderer:
    """A wrist renderer with the named settings (see the module docstring)."""
    if variant in ("current", "round_scene_geoms"):
        return wrist_camera_renderer(model)
    if variant == "rear_parts_drawn":
        renderer = wrist_camera_renderer(model)
        renderer.option.geomgroup[BEHIND_WRIST_CAMERA_GROUP] = 1
        return renderer
    if variant == "mipmapped_textures":
        renderer = FixedCameraRenderer(model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE, stencil=False)
        renderer.option.geomgroup[BEHIND_WRIST_CAMERA_GROUP] = 0
        return renderer
    if variant == "stencil_kept":
        renderer = FixedCameraRenderer(model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE, nearest_textures=True)
        renderer.option.geomgroup[BEHIND_WRIST_CAMERA_GROUP] = 0
        return renderer
    if variant == "before":
        numquads = model.vis.quality.numquads
        model.vis.quality.numquads = 4  # read when the renderer's context builds its meshes
        try:
            renderer = FixedCameraRenderer(model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE)
        finally:
            model.vis.quality.numquads = numquads
        renderer.option.sitegroup[FRAME_SITE_GROUP] = 1
        return renderer
    raise ValueError(f"unknown variant {variant!r}; expected one of {VARIANTS}")


def measure_task(env_id: str, steps: int, frames_per_step: int = 2, seed: int = 0) -> dict:
    """Median render milliseconds of each variant, and its pixel differences to ``current``, along an expert
    rollout of ``steps`` control steps (``frames_per_step`` timed frames of each variant per step)."""
    env = gym.make(env_id, camera=True)
    u = env.unwrapped
    obs, _ = env.reset(seed=seed)
    expert = u.make_expert()
    renderers = {name: variant_renderer(u.model, name) for name in VARIANTS}
    times: dict[str, list[float]] = {name: [] for name in VARIANTS}
    changed: dict[str, list[int]] = {name: [] for name in VARIANTS[1:]}
    largest = dict.fromkeys(VARIANTS[1:], 0)
    order = np.random.default_rng(seed)
    swapped = _SwappedGeoms(u.model, round_scene_geoms(u.model))
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert(obs))
        renderers["current"].render(u.data)  # untimed: the caches as the step left them
        images = {}
        for _ in range(frames_per_step):
            for name in order.permutation(VARIANTS):
                with swapped if name in ROUND_GEOM_VARIANTS else contextlib.nullcontext():
                    start = time.perf_counter()
                    images[name] = renderers[name].render(u.data)
                    times[name].append(time.perf_counter() - start)
        for name in VARIANTS[1:]:
            difference = np.abs(images[name].astype(np.int16) - images["current"]).max(axis=-1)
            changed[name].append(int(np.count_nonzero(difference)))
            largest[name] = max(largest[name], int(difference.max()))
        if terminated or truncated:
            obs, _ = env.reset()
    for renderer in renderers.values():
        renderer.close()
    env.close()
    medians = {name: 1e3 * float(np.median(times[name])) for name in VARIANTS}
    return {
        "task": env_id,
        "steps": steps,
        "render_ms_median": medians,
        "current_over": {name: medians["current"] / medians[name] for name in VARIANTS[1:]},
        "changed_pixels_per_frame_median": {name: float(np.median(changed[name])) for name in VARIANTS[1:]},
        "changed_pixels_per_frame_max": {name: int(max(changed[name])) for name in VARIANTS[1:]},
        "largest_pixel_change": largest,
        "pixels_per_frame": IMAGE_SIZE * IMAGE_SIZE,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_task_arguments(parser, default_steps=120)
    args = parser.parse_args()
    report = {
        **report_header("render_cost"),
        "mujoco": mujoco.__version__,
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "results": [measure_task(vtwam_gym.task_id(t), args.steps) for t in args.tasks],
    }
    emit_report(report, args.out)


if __name__ == "__main__":
    main()
