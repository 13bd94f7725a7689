"""Plot control steps per second per task from benchmarks/env_throughput.py JSON files: the floor (physics
substeps and one render), the environment with its compiled kernels and
without them (numpy), all with the camera.

    python scripts/plot_speed.py benchmarks/results/env_throughput.json \
        benchmarks/results/env_throughput_numpy.json --out docs/img/speed.png
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import vtwam_gym  # noqa: E402
from vtwam_policy.model import save_figure  # noqa: E402


def _label(report: dict) -> str:
    return "env, compiled kernels" if report.get("native_kernels") else "env, numpy"


def plot(reports: list[Path], out: Path) -> Path:
    """Grouped bars per task: the first report's floor (physics with MuJoCo's sensors off + render), then each
    report's camera steps/s (labelled by whether it ran with the compiled kernels), with its camera ÷ floor
    ratio on the bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loaded = [json.loads(Path(path).read_text()) for path in reports]
    for path, report in zip(reports, loaded, strict=True):
        if report.get("benchmark") != "env_throughput":
            raise ValueError(f"{path} is not a benchmarks/env_throughput.py report")
    tasks = [r["task"] for r in loaded[0]["results"]]
    series = [("floor (physics + render)",
               [1e3 / r["floor_ms_median"] for r in loaded[0]["results"]], None)]
    for report in loaded:
        by_task = {r["task"]: r for r in report["results"]}
        missing = [t for t in tasks if t not in by_task]
        if missing:
            raise ValueError(f"a report lacks the tasks {missing}")
        series.append((_label(report), [by_task[t]["camera_steps_per_s"] for t in tasks],
                       [by_task[t]["camera_over_floor"] for t in tasks]))
    figure, axis = plt.subplots(figsize=(8.0, 3.6))
    x = np.arange(len(tasks))
    width = 0.8 / len(series)
    colours = ["#95a5a6", "#c0392b", "#2c3e50", "#e67e22"]
    for i, (label, values, ratios) in enumerate(series):
        offsets = x + (i - (len(series) - 1) / 2) * width
        axis.bar(offsets, values, width, label=label, color=colours[i % len(colours)])
        for offset, value, ratio in zip(offsets, values, ratios or [None] * len(values), strict=True):
            if ratio is not None:
                axis.text(offset, value + 5, f"{ratio:.2f}×", ha="center", va="bottom", fontsize=6.5)
    axis.axhline(500, color="k", lw=0.8, ls="--", label="target 500 steps/s")
    axis.set_xticks(x, [vtwam_gym.task_name(t) for t in tasks], fontsize=8)
    axis.set_ylabel("camera control steps / s")
    axis.set_title("128×128 wrist camera + both sensors, one core (× = env ÷ floor, target ≤ 1.3)", fontsize=9)
    axis.legend(fontsize=7, loc="upper right", ncol=2)
    axis.set_ylim(0, max(max(v) for _, v, _ in series) * 1.35)
    return save_figure(figure, out, dpi=130)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("reports", nargs="+", type=Path, help="env_throughput JSON files (the first gives the floor)")
    parser.add_argument("--out", type=Path, default=Path("docs/img/speed.png"))
    args = parser.parse_args()
    print(plot(args.reports, args.out))


if __name__ == "__main__":
    main()
