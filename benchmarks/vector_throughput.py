"""Steps per second of vector environments, summed over their envs, against one environment, in one run.

Per task, camera on and camera off, these configurations (all built first, then measured in rounds; each round
runs every configuration once, in an order rotated from round to round, so that the shared machine's load hits
them alike; the report gives each one's median over the rounds and the per-round ratios' medians):

* ``single``: one ``gym.make`` environment stepped in this process (the reference);
* ``sync1``: ``gym.make_vec(..., num_envs=1, vectorization_mode="sync")``;
* ``async2``, ``async4``: ``gym.make_vec(..., vectorization_mode="async")`` (gymnasium's ``AsyncVectorEnv``: one
  worker process per env);
* ``vector2``, ``vector4``: ``gym.make_vec(..., num_envs=N)``, the tasks' registered ``vector_entry_point``
  (:class:`vtwam_gym.vector.VTWAMVectorEnv`: one group of envs per core, the first stepped in this process);
* ``independent2``: two single environments in two processes that never wait for each other, started together:
  what the machine gives two processes at that moment, the ceiling of any two-process vector env.

Actions: uniform in [-0.3, 0.3] with the gripper at +1 (closed on the tool), as ``env_throughput.py`` draws them;
episodes reset at their end (the vector envs' autoreset; ``single`` resets itself, inside the timed loop).

Usage::

    MUJOCO_GL=egl python benchmarks/vector_throughput.py [--tasks WipeBoard ...] [--steps 200] [--rounds 5] [--out FILE]

``--steps``: vector steps per configuration per round (a vector step of N envs is N env steps).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import add_task_arguments, cpu_time_counters, emit_report, report_header, steal_fraction  # noqa: E402

VECTOR_CONFIGS = {  # name: (num_envs, vectorization_mode)
    "sync1": (1, "sync"),
    "async2": (2, "async"),
    "async4": (4, "async"),
    "vector2": (2, "vector_entry_point"),
    "vector4": (4, "vector_entry_point"),
}
TARGET = ">= 1.7 (camera on, 2 cores)"


def random_actions(steps: int, num_envs: int, seed: int = 0) -> np.ndarray:
    """(steps, num_envs, 7) float32 actions in [-0.3, 0.3], gripper +1 (as env_throughput's ``_random_actions``)."""
    actions = np.random.default_rng(seed).uniform(-0.3, 0.3, (steps, num_envs, 7)).astype(np.float32)
    actions[..., 6] = 1.0
    return actions


class Single:
    """One environment stepped here; resets at an episode's end (timed, as a vector env's autoreset is)."""

    num_envs = 1

    def __init__(self, env_id: str, camera: bool) -> None:
        self.env = gym.make(env_id, camera=camera)
        self.env.reset(seed=0)

    def run(self, actions: np.ndarray) -> float:
        env = self.env
        start = time.perf_counter()
        for action in actions[:, 0]:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return len(actions) / (time.perf_counter() - start)

    def close(self) -> None:
        self.env.close()


class Vector:
    """A ``gym.make_vec`` vector env."""

    def __init__(self, env_id: str, camera: bool, num_envs: int, mode: str) -> None:
        self.num_envs = num_envs
        self.env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, camera=camera)
        self.env.reset(seed=0)

    def run(self, actions: np.ndarray) -> float:
        env = self.env
        start = time.perf_counter()
        for action in actions[:, : self.num_envs]:
            env.step(action)
        return self.num_envs * len(actions) / (time.perf_counter() - start)

    def close(self) -> None:
        self.env.close()


def _free_running(env_id: str, camera: bool, pipe) -> None:
    """A process of ``Independent``: on each ("run", actions) it steps its own env through them, answering its
    steps/s."""
    single = Single(env_id, camera)
    pipe.send("ready")
    while (message := pipe.recv()) is not None:
        pipe.send(single.run(message))
    single.close()


class Independent:
    """Two single environments in two processes, run at the same time, never waiting for each other."""

    def __init__(self, env_id: str, camera: bool, processes: int = 2) -> None:
        self.num_envs = processes
        context = multiprocessing.get_context("spawn")  # (a fresh interpreter, nothing inherited)
        self.pipes, self.processes = [], []
        for _ in range(processes):
            parent, child = context.Pipe()
            process = context.Process(target=_free_running, args=(env_id, camera, child), daemon=True)
            process.start()
            self.pipes.append(parent)
            self.processes.append(process)
        for pipe in self.pipes:
            assert pipe.recv() == "ready"

    def run(self, actions: np.ndarray) -> float:
        for index, pipe in enumerate(self.pipes):
            pipe.send(actions[:, index : index + 1])
        return sum(pipe.recv() for pipe in self.pipes)

    def close(self) -> None:
        for pipe, process in zip(self.pipes, self.processes, strict=True):
            pipe.send(None)
            process.join(timeout=30)


def measure_task(env_id: str, steps: int, rounds: int) -> dict:
    """Median summed steps/s of every configuration, camera on and off, measured in rotated rounds."""
    configs: dict[str, object] = {}
    for camera in (True, False):
        suffix = "" if camera else "_no_camera"
        configs["single" + suffix] = Single(env_id, camera)
        for name, (num_envs, mode) in VECTOR_CONFIGS.items():
            configs[name + suffix] = Vector(env_id, camera, num_envs, mode)
        configs["independent2" + suffix] = Independent(env_id, camera)
    actions = random_actions(steps, 4)
    for runner in configs.values():  # warm-up: first frames (shader compilation), caches
        runner.run(actions[:20])
    names = list(configs)
    per_round: dict[str, list[float]] = {name: [] for name in names}
    for round_index in range(rounds):
        shift = round_index % len(names)
        for name in names[shift:] + names[:shift]:
            per_round[name].append(configs[name].run(actions))
    for runner in configs.values():
        runner.close()

    def ratio(name: str, reference: str) -> float:
        return float(np.median(np.array(per_round[name]) / np.array(per_round[reference])))

    ratios = {}
    for suffix in ("", "_no_camera"):
        single = "single" + suffix
        for name in ("sync1", "async2", "async4", "vector2", "vector4", "independent2"):
            ratios[f"{name}{suffix}_over_single"] = ratio(name + suffix, single)
        for name in ("async2", "vector2"):
            ratios[f"{name}{suffix}_over_independent2"] = ratio(name + suffix, "independent2" + suffix)
    return {
        "task": env_id,
        "steps_per_round": steps,
        "rounds": rounds,
        "steps_per_s_median": {name: float(np.median(values)) for name, values in per_round.items()},
        "ratios_median_of_rounds": ratios,
        "steps_per_s_by_round": per_round,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_task_arguments(parser, default_steps=200)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    report = report_header("vector_throughput")
    counters_before = cpu_time_counters()
    results = [measure_task(vtwam_gym.task_id(t), args.steps, args.rounds) for t in args.tasks]
    counters_after = cpu_time_counters()
    report.update(
        {
            "load_average_1min_after": os.getloadavg()[0],
            # Share of the machine's CPU time the hypervisor gave to other guests during the run.
            "cpu_steal_fraction": steal_fraction(counters_before, counters_after),
            # Share of the machine's CPU time that was idle during the run (low: other jobs shared the cores).
            "cpu_idle_fraction": _idle_fraction(counters_before, counters_after),
            "mujoco": mujoco.__version__,
            "mujoco_gl": os.environ.get("MUJOCO_GL"),
            "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
            "start_method": multiprocessing.get_start_method(),
            "target": {"async2_over_single (camera on)": TARGET},
            "results": results,
        }
    )
    emit_report(report, args.out)


def _idle_fraction(before: list[int] | None, after: list[int] | None) -> float | None:
    if before is None or after is None or len(before) < 8 or len(after) < 8:
        return None
    total = sum(after[:8]) - sum(before[:8])
    return (after[3] + after[4] - before[3] - before[4]) / total if total > 0 else None


if __name__ == "__main__":
    main()
