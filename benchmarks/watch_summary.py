"""Summarise a folder of ``benchmarks/env_throughput.py`` reports taken one after another (a "watch").

This machine is shared and changes speed within minutes, so one run says little about the ≥ 500 steps/s
target; many runs, spaced out, say how often each target holds and at what floor.  Take them with::

    mkdir -p benchmarks/results/env_throughput_runs/watch
    for i in $(seq 40); do
        MUJOCO_GL=egl python benchmarks/env_throughput.py --steps 300 \
            --out benchmarks/results/env_throughput_runs/watch/run_$(date +%H%M%S).json; sleep 30
    done

and summarise them (JSON on stdout)::

    python benchmarks/watch_summary.py benchmarks/results/env_throughput_runs/watch

Reported: per target, the task measurements that meet it and the range of the measured value; the runs in
which all tasks reach 500 steps/s; how often 500 is reached per band of the floor's own speed (physics with
MuJoCo's sensors off plus one render: the target ratio's floor); and per run the CPU steal (the hypervisor's
share of the machine's time) next to the run's slowest floor.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

STEPS_TARGET = 500.0
RATIO_TARGET = 1.3
FLOOR_BAND = 100  # steps/s per band of the floor's speed


def load_runs(folder: Path) -> list[dict]:
    """The env_throughput reports in ``folder`` (``*.json``), in file-name order."""
    runs = []
    for path in sorted(Path(folder).glob("*.json")):
        report = json.loads(path.read_text())
        if report.get("benchmark") != "env_throughput":
            raise ValueError(f"{path} is not a benchmarks/env_throughput.py report")
        runs.append(report)
    if not runs:
        raise ValueError(f"no env_throughput reports (*.json) in {folder}")
    return runs


def _count_range(values: list[float], meets) -> dict:
    return {"met": sum(1 for v in values if meets(v)), "of": len(values), "min": min(values), "max": max(values)}


def summarise(runs: list[dict]) -> dict:
    """Counts and ranges over every task measurement of ``runs`` (see the module docstring)."""
    rows = [row for run in runs for row in run["results"]]
    camera = [row["camera_steps_per_s"] for row in rows]
    floor = [1e3 / row["floor_ms_median"] for row in rows]
    bands: dict[int, list[bool]] = {}
    for steps, floor_steps in zip(camera, floor, strict=True):
        bands.setdefault(int(floor_steps // FLOOR_BAND) * FLOOR_BAND, []).append(steps >= STEPS_TARGET)
    return {
        "runs": len(runs),
        "task_measurements": len(rows),
        "camera_steps_per_s_at_least_500": _count_range(camera, lambda v: v >= STEPS_TARGET),
        "runs_with_every_task_at_least_500": sum(
            all(row["camera_steps_per_s"] >= STEPS_TARGET for row in run["results"]) for run in runs),
        "camera_over_floor_at_most_1.3": _count_range(
            [row["camera_over_floor"] for row in rows], lambda v: v <= RATIO_TARGET),
        "camera_over_floor_with_native_sensors_at_most_1.3": _count_range(
            [row["camera_over_floor_with_native_sensors"] for row in rows], lambda v: v <= RATIO_TARGET),
        "floor_steps_per_s": {"min": min(floor), "max": max(floor)},
        "reaching_500_by_floor_band": {
            f"{low}-{low + FLOOR_BAND}": {"reach_500": sum(hits), "of": len(hits)}
            for low, hits in sorted(bands.items())
        },
        "slowest_task_per_run": [min(run["results"], key=lambda r: r["camera_steps_per_s"])["task"] for run in runs],
        # Per run: the hypervisor's share of the machine's CPU time (None in reports without it) and the slowest
        # floor, to see whether the slow phases are the machine's.
        "steal_fraction_and_slowest_floor_per_run": [
            [run.get("cpu_steal_fraction"),
             min(1e3 / row["floor_ms_median"] for row in run["results"])] for run in runs],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("folder", type=Path, help="folder of env_throughput JSON reports")
    args = parser.parse_args()
    print(json.dumps(summarise(load_runs(args.folder)), indent=1))


if __name__ == "__main__":
    main()
