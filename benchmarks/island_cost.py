"""What MuJoCo's constraint-island discovery would cost the physics, and whether it would change any number.

The model disables it (``<flag island="disable"/>`` in ``vtwam_gym/robot.py``).  Along each task's expert
rollout, one control step's physics (``n_substeps`` × ``mj_step``, sensors off) is run from the same state with
islands off and on, alternately, and the medians compared; the two end states are compared bit for bit.

Usage::

    MUJOCO_GL=egl python benchmarks/island_cost.py [--tasks WipeVase ...] [--steps 200] [--out FILE]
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import add_task_arguments, emit_report, report_header  # noqa: E402

SENSORS_OFF = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
ISLANDS_OFF = int(mujoco.mjtDisableBit.mjDSBL_ISLAND)


def measure_task(env_id: str, steps: int, seed: int = 0) -> dict:
    """Median physics milliseconds per control step with islands off and on, and whether any state differed."""
    env = gym.make(env_id, camera=False)
    u = env.unwrapped
    model = u.model
    flags = model.opt.disableflags
    obs, _ = env.reset(seed=seed)
    expert = u.make_expert()
    scratch = {"off": mujoco.MjData(model), "on": mujoco.MjData(model)}
    times: dict[str, list[float]] = {"off": [], "on": []}
    identical = True
    for step in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert(obs))
        order = ("off", "on") if step % 2 == 0 else ("on", "off")
        for name in order:
            data = scratch[name]
            mujoco.mj_copyData(data, model, u.data)
            model.opt.disableflags = SENSORS_OFF | (ISLANDS_OFF if name == "off" else 0)
            start = time.perf_counter()
            mujoco.mj_step(model, data, u.n_substeps)
            times[name].append(time.perf_counter() - start)
            model.opt.disableflags = flags
        identical &= all(np.array_equal(getattr(scratch["off"], field), getattr(scratch["on"], field))
                         for field in ("qpos", "qvel", "act", "qacc_warmstart"))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    off_ms, on_ms = (1e3 * float(np.median(times[k])) for k in ("off", "on"))
    return {"task": env_id, "steps": steps, "physics_ms_median_islands_off": off_ms,
            "physics_ms_median_islands_on": on_ms, "off_over_on": off_ms / on_ms,
            "end_states_bitwise_identical": bool(identical)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_task_arguments(parser, default_steps=200)
    args = parser.parse_args()
    report = {**report_header("island_cost"), "mujoco": mujoco.__version__,
              "results": [measure_task(vtwam_gym.task_id(t), args.steps) for t in args.tasks]}
    emit_report(report, args.out)


if __name__ == "__main__":
    main()
