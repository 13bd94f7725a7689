"""Control steps per second of each task, with and without the wrist camera, against the floor.

The floor is what no implementation of the same scene can avoid: the model's physics substeps
(``mj_step`` × ``n_substeps``) plus one 128×128 render of the wrist camera, measured in the same run on the
same model and state.  The ratio ``step_time_camera / floor`` is what the target (≤ 1.3) is about; it is
robust to the machine being shared and noisy because both sides are timed in one process, interleaved.

Usage::

    MUJOCO_GL=egl python benchmarks/env_throughput.py [--tasks WipeVase ...] [--steps 300] [--out FILE]

Runs on one core (``taskset`` is not needed: MuJoCo and numpy are single-threaded here).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402


def _time_env_steps(env: gym.Env, actions: np.ndarray) -> float:
    """Seconds per control step for ``env.step`` over the given actions (resets on episode end)."""
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return (time.perf_counter() - start) / len(actions)


def _time_floor(env: gym.Env, repeats: int) -> float:
    """Seconds for the unavoidable work of one control step: n_substeps × mj_step + one wrist render."""
    u = env.unwrapped
    u.render_wrist()  # the env's own renderer (one GL context per process, as in the env)
    renderer = u._renderer
    data = mujoco.MjData(u.model)
    data.qpos[:] = u.data.qpos
    data.ctrl[:] = u.data.ctrl
    mujoco.mj_forward(u.model, data)
    start = time.perf_counter()
    for _ in range(repeats):
        mujoco.mj_step(u.model, data, u.n_substeps)
        renderer.update_scene(data, camera="wrist")
        renderer.render()
    return (time.perf_counter() - start) / repeats


def _random_actions(env: gym.Env, steps: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.3, 0.3, (steps, env.action_space.shape[0])).astype(np.float32)
    actions[:, 6] = 1.0  # keep the tool gripped
    return actions


def measure_task(env_id: str, steps: int, rounds: int = 3) -> dict:
    """Interleave rounds of (camera on, camera off, floor) and keep the best of each (least disturbed)."""
    cam_env = gym.make(env_id, camera=True)
    nocam_env = gym.make(env_id, camera=False)
    actions = _random_actions(cam_env, steps)
    cam, nocam, floor = [], [], []
    for _ in range(rounds):
        cam.append(_time_env_steps(cam_env, actions))
        nocam.append(_time_env_steps(nocam_env, actions))
        floor.append(_time_floor(cam_env, steps))
    result = {
        "task": env_id,
        "steps_per_round": steps,
        "camera_steps_per_s": 1.0 / min(cam),
        "no_camera_steps_per_s": 1.0 / min(nocam),
        "floor_steps_per_s": 1.0 / min(floor),
        "camera_over_floor": min(cam) / min(floor),
        "step_ms_camera": 1e3 * min(cam),
        "step_ms_no_camera": 1e3 * min(nocam),
        "floor_ms": 1e3 * min(floor),
        "n_substeps": cam_env.unwrapped.n_substeps,
    }
    cam_env.close()
    nocam_env.close()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="*", default=[t.split("/")[1][:-3] for t in vtwam_gym.TASKS])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()
    results = [measure_task(vtwam_gym.task_id(t), args.steps, args.rounds) for t in args.tasks]
    report = {
        "benchmark": "env_throughput",
        "command": " ".join(["python"] + sys.argv),
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cores": os.cpu_count(),
        "mujoco": mujoco.__version__,
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "targets": {"camera_steps_per_s": ">= 500", "camera_over_floor": "<= 1.3"},
        "results": results,
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
