"""Control steps per second of each task, with and without the wrist camera, against the floor.

The floor is what no implementation of the same scene can avoid, measured in the same run on the same model
and state, in two versions:

* ``floor``: the model's physics substeps (``mj_step`` × ``n_substeps``) with MuJoCo's sensors off, plus one
  128×128 render of the wrist camera: the issue's floor ("the model's physics substeps plus one render").
  ``camera_over_floor`` ≤ 1.3 is the target: everything the environment does besides physics and the render
  counts as its own, the whole tactile sensor included (MuJoCo's pad contact sensors, the taxel indentation of
  ``vtwam_gym.sensors.indentation`` and the Xense model).
* ``floor_with_native_sensors``: the same with the model's MuJoCo sensors evaluated once, in the last substep,
  as the environment runs them.  Earlier rounds' target: the model then carried MuJoCo's native tactile
  sensors (35–120 µs per control step in ``benchmarks/indentation_cost.py``, 85–165 µs as the previous round's
  floors differed), which this floor counted as the floor's.  Since the indentation is
  computed without them (the same depths in a sixth to a third of the time), the model's sensors are only the
  pads' contact sensors and the two floors differ by microseconds; the ratio to this one is kept for comparison.

The ratios are robust to the machine being shared and noisy because both sides are timed in one process,
alternating step by step, and compared by their medians.

Usage::

    MUJOCO_GL=egl python benchmarks/env_throughput.py [--tasks WipeVase ...] [--steps 300] [--out FILE] [--breakdown]

Runs on one core (``taskset`` is not needed: MuJoCo and numpy are single-threaded here, and ``vtwam_gym`` sets
``LP_NUM_THREADS=0`` so Mesa's llvmpipe rasterises in the calling thread unless you set it yourself).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402
from vtwam_gym.numerics import native_kernels  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import add_task_arguments, cpu_time_counters, emit_report, steal_fraction  # noqa: E402


def _interleaved(env: gym.Env, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Per-step seconds of ``env.step`` and of the floor, measured alternately step by step.

    The floor is one control step's unavoidable work on the same model and state: ``n_substeps`` × ``mj_step``
    from the state the environment stepped from, with the controls it applied and the sensors switched off (the
    tactile sensors' evaluation is counted as the environment's work, not the floor's), plus one wrist render
    by the env's own renderer (one GL context per process, as in the env).  Alternating the two at every
    step puts them under the same machine load, so their ratio holds on a shared, noisy machine.

    Also returned: ``floor_native_sensors``, the same floor with the model's MuJoCo sensors (the pads' contact
    sensors; the native tactile sensors where the model has them) evaluated in the last substep, as the env runs
    them.
    """
    u = env.unwrapped
    model = u.model
    env.reset(seed=0)
    renderer = u._renderer  # the env's own wrist renderer (its first frame was the reset's observation)
    floor_data, last_substep = mujoco.MjData(model), mujoco.MjData(model)
    sensors_off = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    times: dict[str, list[float]] = {"env": [], "floor": [], "floor_native_sensors": []}
    for action in actions:
        mujoco.mj_copyData(floor_data, model, u.data)  # the state this step starts from (not timed)
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        times["env"].append(time.perf_counter() - start)
        floor_data.ctrl[:] = u.data.ctrl  # the joint targets the env's controller computed this step
        floor_data.mocap_pos[:] = u.data.mocap_pos  # and any disturbance of the scene
        floor_data.xfrc_applied[:] = u.data.xfrc_applied
        model.opt.disableflags |= sensors_off
        start = time.perf_counter()
        mujoco.mj_step(model, floor_data, u.n_substeps - 1)
        physics = time.perf_counter() - start
        mujoco.mj_copyData(last_substep, model, floor_data)  # (not timed)
        start = time.perf_counter()
        mujoco.mj_step(model, floor_data)
        last_off = time.perf_counter() - start
        model.opt.disableflags &= ~sensors_off
        start = time.perf_counter()
        mujoco.mj_step(model, last_substep)  # the last substep again, sensors on
        last_on = time.perf_counter() - start
        start = time.perf_counter()
        renderer.render(u.data)  # the environment's own render of its current state: the same view and fill cost
        render = time.perf_counter() - start
        times["floor"].append(physics + last_off + render)
        times["floor_native_sensors"].append(physics + last_on + render)
        if terminated or truncated:
            env.reset()
    return {name: np.array(values) for name, values in times.items()}


def _time_env_steps(env: gym.Env, actions: np.ndarray) -> np.ndarray:
    """Per-step seconds of ``env.step`` over the given actions (resets on episode end)."""
    env.reset(seed=0)
    times = []
    for action in actions:
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        times.append(time.perf_counter() - start)
        if terminated or truncated:
            env.reset()
    return np.array(times)


def _random_actions(env: gym.Env, steps: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.3, 0.3, (steps, env.action_space.shape[0])).astype(np.float32)
    actions[:, 6] = 1.0  # keep the tool gripped
    return actions


def measure_task(env_id: str, steps: int) -> dict:
    """Median per-step times: camera on (interleaved with the floor), and camera off."""
    cam_env = gym.make(env_id, camera=True)
    nocam_env = gym.make(env_id, camera=False)
    actions = _random_actions(cam_env, steps)
    timed = _interleaved(cam_env, actions)
    nocam = _time_env_steps(nocam_env, actions)
    cam_ms, floor_ms, native_ms, nocam_ms = (
        1e3 * float(np.median(x)) for x in (timed["env"], timed["floor"], timed["floor_native_sensors"], nocam)
    )
    result = {
        "task": env_id,
        "steps": steps,
        "camera_steps_per_s": 1e3 / cam_ms,
        "no_camera_steps_per_s": 1e3 / nocam_ms,
        "floor_steps_per_s": 1e3 / floor_ms,
        "camera_over_floor": cam_ms / floor_ms,
        "camera_over_floor_with_native_sensors": cam_ms / native_ms,
        "step_ms_camera_median": cam_ms,
        "step_ms_no_camera_median": nocam_ms,
        "floor_ms_median": floor_ms,
        "floor_with_native_sensors_ms_median": native_ms,
        "n_substeps": cam_env.unwrapped.n_substeps,
    }
    cam_env.close()
    nocam_env.close()
    return result


# The parts of VTWAMEnv.step that --breakdown times, in the order step() runs them.
STEP_PARTS = ("_command", "_simulate", "_read_tactile", "update_progress", "_info", "reward", "render_wrist")


def breakdown_task(env_id: str, steps: int) -> dict:
    """Median milliseconds of each part of a camera ``env.step`` (timers around the methods in STEP_PARTS,
    in the same interleaved loop as the main measurement; the timers add a little to each part, so this runs
    as a separate pass and its total is reported next to the untimed step).  ``_command`` is the action's
    validation, the controller's pose update and IK and the actuator targets (one compiled call where
    ``mujoco_calls_from_c``)."""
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
    timed_steps = _interleaved(env, _random_actions(env, steps))
    medians = {name: 1e3 * float(np.median(values[-steps:])) for name, values in parts.items()}
    # The sensor model and the IK back to back on the last state, caches warm: what they cost outside the step.
    for name in STEP_PARTS:
        delattr(u, name)
    controller = u.controller
    warm_tactile = _repeat(u._read_tactile, steps)
    warm_ik = _repeat(lambda: controller.solve_ik(controller.target_pos, controller.target_mat,
                                                  controller.q_target), steps)
    env.close()
    step_ms = 1e3 * float(np.median(timed_steps["env"]))
    return {
        "task": env_id,
        "part_ms_median": medians,
        "step_ms_median": step_ms,
        "rest_ms": step_ms - sum(medians.values()),
        "read_tactile_warm_ms_median": warm_tactile,
        "solve_ik_warm_ms_median": warm_ik,
        "mujoco_calls_from_c": u.mujoco_calls_from_c,
        "floor_ms_median": 1e3 * float(np.median(timed_steps["floor"])),
        "floor_with_native_sensors_ms_median": 1e3 * float(np.median(timed_steps["floor_native_sensors"])),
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
        "native_kernels": native_kernels(),  # compiled sensor model and IK (else numpy)
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "targets": {"camera_steps_per_s": ">= 500", "camera_over_floor": "<= 1.3"},
        "floors": {
            "floor": "n_substeps x mj_step with MuJoCo's sensors off + one wrist render (the target's floor: the "
                     "whole tactile sensor counted as the env's)",
            "floor_with_native_sensors": "the same with the model's MuJoCo sensors (the pads' contact sensors) "
                                         "evaluated in the last substep, as the env runs them",
        },
        "results": results,
    }
    if args.breakdown:
        report["breakdown"] = [breakdown_task(vtwam_gym.task_id(t), args.steps) for t in args.tasks]
    emit_report(report, args.out)


if __name__ == "__main__":
    main()
