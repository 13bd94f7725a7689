"""What a small numpy call costs right after a wrist render, after a pause, and back to back.

Each round runs a fixed sequence of small numpy calls, the kinds a control step makes (elementwise ufuncs,
reductions, fancy indexing, small matrix products, ``np.linalg.inv``), once after each *preceding* condition:

* ``after_render``: right after ``env.render_wrist()`` (with ``vtwam_gym``'s default ``LP_NUM_THREADS=0``,
  Mesa's llvmpipe rasterises in the calling thread);
* ``after_physics``: right after the control step's 17 ``mj_step`` substeps;
* ``after_sleep``: right after ``time.sleep(0.4 ms)``, when nothing of this process ran;
* ``back_to_back``: right after the same sequence (caches warm).

and reports the per-call medians in µs and their sum (``sequence_us``).  On a machine whose cores and caches
are shared, the first call of each kind after a render or a pause costs several times its warm cost: this is
why the environment's Python side costs more inside a step than the same code timed in a loop
(``env_throughput.py --breakdown``).

Usage::

    MUJOCO_GL=egl python benchmarks/cold_numpy_calls.py [--rounds 300] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402, F401  (registers the tasks)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import emit_report, report_header  # noqa: E402


def _calls() -> list[tuple[str, Callable[[], object]]]:
    """The sequence of small calls, in the order they run (each kind once per round)."""
    vec, jac, depth = np.ones(7), np.ones((6, 7)), np.ones((2, 35, 20))
    basis, index, damped, single = np.eye(35), np.arange(7), 2.0 * np.eye(6), np.ones(7, np.float32)
    return [
        ("maximum", lambda: np.maximum(vec, -1.0)),
        ("minimum", lambda: np.minimum(vec, 1.0)),
        ("multiply", lambda: vec * 2.0),
        ("greater", lambda: vec > 0.0),
        ("sum", lambda: vec.sum()),
        ("any", lambda: vec.any()),
        ("sum_over_axes", lambda: depth.sum(axis=(1, 2))),
        ("take", lambda: vec[index]),
        ("dot_1d", lambda: vec @ vec),
        ("matmul_6x7", lambda: jac @ jac.T),
        ("matmul_batched", lambda: basis @ depth),
        ("concatenate", lambda: np.concatenate([vec, vec])),
        ("linalg_inv_6x6", lambda: np.linalg.inv(damped)),
        ("astype", lambda: single.astype(np.float64)),
        ("maximum_again", lambda: np.maximum(vec, -1.0)),
    ]


def _time_sequence(calls) -> np.ndarray:
    stamps = [time.perf_counter()]
    for _, call in calls:
        call()
        stamps.append(time.perf_counter())
    return np.diff(stamps)


def measure(rounds: int) -> dict:
    env = gym.make("VTWAM/WipeVase-v0", camera=True)
    u = env.unwrapped
    env.reset(seed=0)
    calls = _calls()
    preceding = {
        "after_render": u.render_wrist,
        "after_physics": lambda: mujoco.mj_step(u.model, u.data, u.n_substeps),
        "after_sleep": lambda: time.sleep(0.0004),
        "back_to_back": lambda: _time_sequence(calls),
    }
    samples = {name: [] for name in preceding}
    for _ in range(rounds):
        for name, before in preceding.items():  # interleaved: every condition sees the same machine load
            before()
            samples[name].append(_time_sequence(calls))
    env.close()
    result = {}
    for name, rows in samples.items():
        medians = 1e6 * np.median(np.array(rows), axis=0)
        per_call = {call: float(us) for (call, _), us in zip(calls, medians, strict=True)}
        result[name] = {"per_call_us_median": per_call, "sequence_us": float(medians.sum())}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=300)
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()
    report = {
        **report_header("cold_numpy_calls"),
        "numpy": np.__version__,
        "results": measure(args.rounds),
    }
    emit_report(report, args.out)


if __name__ == "__main__":
    main()
