"""What the wrist image costs with the model's visual settings, against the settings it had before.

Two renderers of the same model and state, timed alternately frame by frame along an expert rollout (so both
see the same views under the same machine load), and compared by their medians:

* ``current``: the model as built (``numquads="1"``: a box face is two triangles; the robot's frame sites in
  site group 4, which the renderer hides);
* ``previous``: ``numquads="4"`` (each box face 4×4 quads) and the sites drawn.

Also reported: how many pixels of each frame differ between the two, and by how much (0–255).

Usage::

    MUJOCO_GL=egl python benchmarks/render_cost.py [--tasks WipeVase ...] [--steps 120] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402
from vtwam_gym.camera import FixedCameraRenderer  # noqa: E402
from vtwam_gym.robot import IMAGE_SIZE, WRIST_CAMERA  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import emit_report, report_header  # noqa: E402

FRAME_SITE_GROUP = 4  # robot.py puts the tcp and pad-frame sites here


def previous_settings_renderer(model: mujoco.MjModel) -> FixedCameraRenderer:
    """A wrist renderer with the earlier visual settings: boxes drawn as 4×4 quads a face, sites shown."""
    current = model.vis.quality.numquads
    model.vis.quality.numquads = 4  # read when the renderer's context builds its meshes
    try:
        renderer = FixedCameraRenderer(model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE)
    finally:
        model.vis.quality.numquads = current
    renderer.option.sitegroup[FRAME_SITE_GROUP] = 1
    return renderer


def measure_task(env_id: str, steps: int, frames_per_step: int = 3) -> dict:
    """Median render milliseconds of both settings, and the pixel differences, along an expert rollout."""
    env = gym.make(env_id, camera=True)
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    expert = u.make_expert()
    current = FixedCameraRenderer(u.model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE)
    previous = previous_settings_renderer(u.model)
    times: dict[str, list[float]] = {"current": [], "previous": []}
    changed, largest = [], 0
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert(obs))
        for _ in range(frames_per_step):
            start = time.perf_counter()
            new = current.render(u.data)
            times["current"].append(time.perf_counter() - start)
            start = time.perf_counter()
            old = previous.render(u.data)
            times["previous"].append(time.perf_counter() - start)
        difference = np.abs(new.astype(np.int16) - old).max(axis=-1)
        changed.append(int(np.count_nonzero(difference)))
        largest = max(largest, int(difference.max()))
        if terminated or truncated:
            obs, _ = env.reset()
    current.close()
    previous.close()
    env.close()
    current_ms, previous_ms = (1e3 * float(np.median(times[k])) for k in ("current", "previous"))
    return {
        "task": env_id,
        "steps": steps,
        "render_ms_median_current": current_ms,
        "render_ms_median_previous": previous_ms,
        "current_over_previous": current_ms / previous_ms,
        "changed_pixels_per_frame_median": float(np.median(changed)),
        "changed_pixels_per_frame_max": int(max(changed)),
        "pixels_per_frame": IMAGE_SIZE * IMAGE_SIZE,
        "largest_pixel_change": largest,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="*", default=[t.split("/")[1][:-3] for t in vtwam_gym.TASKS])
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--out", default=None, help="also write the JSON here")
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
