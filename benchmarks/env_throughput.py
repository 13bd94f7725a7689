"""Control steps per second of each task with the tactile expert's actions, camera on and off, against the floor.

The floor is what no implementation of the same scene can avoid, measured in the same run on the same model
and states: the environment's states replayed through its ``n_substeps`` physics substeps (MuJoCo's sensors in
the last one only, as the environment runs them: the pads' tactile and contact sensors are part of the model)
plus one 128×128 wrist frame from a stock ``mujoco.Renderer``.  Everything else the environment does (the
action → joint targets IK, the Xense model, progress, reward, info, its own wrist renderer) counts as its own;
``camera_over_floor`` ≤ 1.3 is the target, and ≥ 1,000 camera steps/s on one core.

The ratio is robust to the machine being shared and noisy because both sides are timed in one process,
alternating step by step, and compared by their medians.

Usage::

    MUJOCO_GL=egl python benchmarks/env_throughput.py [--tasks WipeVase ...] [--steps 300] [--out FILE] [--breakdown]

One core: MuJoCo and numpy's small products are single-threaded here, and ``vtwam_gym`` sets
``LP_NUM_THREADS=0`` so Mesa's llvmpipe rasterises in the calling thread unless you set it yourself.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402
from vtwam_gym.robot import IMAGE_SIZE  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import add_task_arguments, cpu_time_counters, emit_report, steal_fraction  # noqa: E402

SENSORS_OFF = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)


def _expert_steps(env: gym.Env, steps: int, on_step: Callable[[np.ndarray], None] | None = None,
                  before_step: Callable[[], None] | None = None) -> np.ndarray:
    """Per-step seconds of ``env.step`` driven by the task's tactile expert for ``steps`` control steps (the
    expert's own time is not counted); episodes restart at seeds 0, 1, ... when they end.  ``before_step`` runs
    untimed before each step, ``on_step`` untimed after it."""
    expert = vtwam_gym.make_expert(env, tactile_feedback=True)
    episode = 0
    obs, _ = env.reset(seed=episode)
    seconds = []
    for _ in range(steps):
        action = expert(obs)
        if before_step is not None:
            before_step()
        start = time.perf_counter()
        obs, _, terminated, truncated, _ = env.step(action)
        seconds.append(time.perf_counter() - start)
        if on_step is not None:
            on_step(action)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=episode)
    return np.array(seconds)


class Floor:
    """Replays an environment's control steps on a copy of its state: the physics substeps from the state the
    step started in, with the controls it set, then one stock ``mujoco.Renderer`` frame of the wrist camera."""

    def __init__(self, env: gym.Env) -> None:
        self.env = env.unwrapped
        model = self.env.model
        self.start_state = mujoco.MjData(model)
        self.replay = mujoco.MjData(model)
        self.renderer = mujoco.Renderer(model, IMAGE_SIZE, IMAGE_SIZE)
        self.seconds: list[float] = []

    def remember_start(self) -> None:
        """Copy the state the next control step starts from (not timed)."""
        mujoco.mj_copyData(self.start_state, self.env.model, self.env.data)

    def run(self, _action=None) -> None:
        """Time one control step's floor from the remembered state."""
        u, model, replay = self.env, self.env.model, self.replay
        mujoco.mj_copyData(replay, model, self.start_state)
        replay.ctrl[:] = u.data.ctrl  # the joint targets the env's controller computed this step
        replay.mocap_pos[:] = u.data.mocap_pos  # and any disturbance of the scene
        replay.xfrc_applied[:] = u.data.xfrc_applied
        start = time.perf_counter()
        model.opt.disableflags |= SENSORS_OFF
        mujoco.mj_step(model, replay, u.n_substeps - 1)
        model.opt.disableflags &= ~SENSORS_OFF
        mujoco.mj_step(model, replay)
        self.renderer.update_scene(replay, camera="wrist")
        self.renderer.render()
        self.seconds.append(time.perf_counter() - start)

    def close(self) -> None:
        self.renderer.close()


def measure_task(env_id: str, steps: int) -> dict:
    """Median per-step times: camera on (interleaved with the floor), camera off."""
    cam_env = gym.make(env_id, camera=True)
    floor = Floor(cam_env)
    cam = _expert_steps(cam_env, steps, on_step=floor.run, before_step=floor.remember_start)
    nocam_env = gym.make(env_id, camera=False)
    nocam = _expert_steps(nocam_env, steps)
    cam_ms, floor_ms, nocam_ms = (1e3 * float(np.median(x)) for x in (cam, floor.seconds, nocam))
    floor.close()
    cam_env.close()
    nocam_env.close()
    return {
        "task": env_id,
        "steps": steps,
        "camera_steps_per_s": 1e3 / cam_ms,
        "no_camera_steps_per_s": 1e3 / nocam_ms,
        "floor_steps_per_s": 1e3 / floor_ms,
        "camera_over_floor": cam_ms / floor_ms,
        "step_ms_camera_median": cam_ms,
        "step_ms_no_camera_median": nocam_ms,
        "floor_ms_median": floor_ms,
        "n_substeps": cam_env.unwrapped.n_substeps,
    }


# The parts of VTWAMEnv.step that --breakdown times, in the order step() runs them.
STEP_PARTS = ("_command", "_simulate", "_read_tactile", "update_progress", "_info", "reward", "render_wrist")


def breakdown_task(env_id: str, steps: int) -> dict:
    """Median milliseconds of each part of a camera ``env.step`` (timers around the methods in STEP_PARTS; the
    timers add a little to each part, so this runs as a separate pass and its total is reported next to the
    timed step).  ``_command`` is the action's validation, the controller's pose update and IK and the
    actuator targets; ``_simulate`` the physics substeps with MuJoCo's sensors in the last."""
    env = gym.make(env_id, camera=True)
    u = env.unwrapped
    parts: dict[str, list[float]] = {name: [] for name in STEP_PARTS}

    def timed(name):
        method = getattr(u, name)

        def call(*args, **kwargs):
            start = time.perf_counter()
            out = method(*args, **kwargs)
            parts[name].append(time.perf_counter() - start)
            return out

        return call

    for name in STEP_PARTS:
        setattr(u, name, timed(name))
    step_seconds = _expert_steps(env, steps)
    medians = {name: 1e3 * float(np.median(values[-steps:])) for name, values in parts.items()}
    for name in STEP_PARTS:
        delattr(u, name)
    # The sensor model and the IK back to back on the last state, caches warm: what they cost outside the step.
    controller = u.controller
    warm_tactile = _repeat(u._read_tactile, steps)
    warm_ik = _repeat(lambda: controller.solve_ik(controller.target_pos, controller.target_mat,
                                                  controller.q_target), steps)
    env.close()
    step_ms = 1e3 * float(np.median(step_seconds))
    return {
        "task": env_id,
        "part_ms_median": medians,
        "step_ms_median": step_ms,
        "rest_ms": step_ms - sum(medians.values()),
        "read_tactile_warm_ms_median": warm_tactile,
        "solve_ik_warm_ms_median": warm_ik,
    }


def _repeat(call, times: int) -> float:
    """Median milliseconds of ``call()`` run ``times`` times back to back."""
    seconds = []
    for _ in range(times):
        start = time.perf_counter()
        call()
        seconds.append(time.perf_counter() - start)
    return 1e3 * float(np.median(seconds))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_task_arguments(parser, default_steps=300)
    parser.add_argument("--breakdown", action="store_true",
                        help="also time each part of a camera step (a separate pass, after the main one)")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]  # the machine may be shared: the ratio is what the target is about
    counters_before = cpu_time_counters()
    results = [measure_task(vtwam_gym.task_id(t), args.steps) for t in args.tasks]
    counters_after = cpu_time_counters()
    report = {
        "benchmark": "env_throughput",
        "command": " ".join(["python"] + sys.argv),
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cores": os.cpu_count(),
        "load_average_1min_before_after": [load_before, os.getloadavg()[0]],
        # Share of the machine's CPU time the hypervisor gave to other guests during the main pass.
        "cpu_steal_fraction": steal_fraction(counters_before, counters_after),
        "mujoco": mujoco.__version__,
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "actions": "the task's tactile expert, episodes from seeds 0, 1, ...",
        "targets": {"camera_steps_per_s": ">= 1000", "camera_over_floor": "<= 1.3"},
        "floor": "the env's states replayed through its n_substeps x mj_step (MuJoCo's sensors in the last, as the "
                 "env runs them) + one stock mujoco.Renderer 128x128 wrist frame",
        "results": results,
    }
    if args.breakdown:
        report["breakdown"] = [breakdown_task(vtwam_gym.task_id(t), args.steps) for t in args.tasks]
    emit_report(report, args.out)


if __name__ == "__main__":
    main()
