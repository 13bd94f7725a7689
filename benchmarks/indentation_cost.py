"""What the taxel indentation costs: MuJoCo's native tactile sensor against vtwam_gym.sensors.indentation.

Along each task's expert rollout, on a model that carries the native sensors
(``RobotConfig(native_tactile_sensors=True)``), every control step times, from the same state:

* ``native_sensor``: ``mj_forward`` with MuJoCo's sensors on minus ``mj_forward`` with them off, on two copies
  of the state the step ended in (the native tactile sensors of both pads; the pads' contact sensors are in it
  too, a few microseconds);
* ``kernel``: :class:`~vtwam_gym.sensors.indentation.TaxelIndentation` with the compiled kernel;
* ``numpy``: the same in numpy (what a machine without a C compiler would compute without the native sensors).

The kernel and numpy read the step's own contacts and poses (those of its last substep, where the env's
sensors ran), and each step checks that they give the native sensors' depths of that substep bit for bit
(``mismatched_steps``: 0).  Medians in
microseconds, per task.

Usage::

    MUJOCO_GL=egl python benchmarks/indentation_cost.py [--tasks WipeVase ...] [--steps 200] [--out FILE]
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
from vtwam_gym.numerics import native_kernels  # noqa: E402
from vtwam_gym.robot import RobotConfig  # noqa: E402
from vtwam_gym.sensors.indentation import TaxelIndentation  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import add_task_arguments, emit_report, report_header  # noqa: E402

SENSORS_OFF = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)


def _timed(call, *args):
    """(seconds, result) of ``call(*args)``."""
    start = time.perf_counter()
    result = call(*args)
    return time.perf_counter() - start, result


def measure_task(env_id: str, steps: int, seed: int = 0) -> dict:
    """Median microseconds of the three (see the module docstring) along ``steps`` expert steps."""
    env = gym.make(env_id, camera=False, robot_config=RobotConfig(native_tactile_sensors=True))
    u = env.unwrapped
    model, data = u.model, u.data
    plates = [model.geom(f"{side}_pad_surface").id for side in ("left", "right")]
    kernel = TaxelIndentation(model, plates, native=True)
    reference = TaxelIndentation(model, plates, native=False)
    with_sensors, without_sensors = mujoco.MjData(model), mujoco.MjData(model)
    obs, _ = env.reset(seed=seed)
    expert = vtwam_gym.make_expert(env)
    times: dict[str, list[float]] = {"native_sensor": [], "kernel": [], "numpy": []}
    mismatched = touched = 0
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert(obs))
        for copy in (with_sensors, without_sensors):
            mujoco.mj_copyData(copy, model, data)
        model.opt.disableflags |= SENSORS_OFF
        off, _ = _timed(mujoco.mj_forward, model, without_sensors)
        model.opt.disableflags &= ~SENSORS_OFF
        on, _ = _timed(mujoco.mj_forward, model, with_sensors)
        times["native_sensor"].append(on - off)
        seconds, depths = _timed(kernel.depths, data, np.empty(kernel.shape))
        times["kernel"].append(seconds)
        seconds, numpy_depths = _timed(reference.depths_numpy, data)
        times["numpy"].append(seconds)
        sensor = reference.depths(data)  # (from the native sensors the model carries)
        mismatched += int(not (np.array_equal(depths.view(np.int64), sensor.view(np.int64))
                               and np.array_equal(numpy_depths.view(np.int64), sensor.view(np.int64))))
        touched += int(np.count_nonzero(sensor) > 0)
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    medians = {name: 1e6 * float(np.median(values)) for name, values in times.items()}
    return {"task": env_id, "steps": steps, "steps_with_contact": touched, "mismatched_steps": mismatched,
            "us_median": medians,
            "native_over_kernel": medians["native_sensor"] / medians["kernel"],
            "numpy_over_native": medians["numpy"] / medians["native_sensor"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_task_arguments(parser, 200)
    args = parser.parse_args()
    if not native_kernels():
        parser.error("the compiled kernels are not built: nothing to compare")
    report = report_header("indentation_cost")
    report["results"] = [measure_task(vtwam_gym.task_id(t), args.steps) for t in args.tasks]
    emit_report(report, args.out)


if __name__ == "__main__":
    main()
