"""Plot control steps per second per task from a benchmarks/env_throughput.py report: the floor (physics substeps
and one stock 128×128 render), the environment with the camera (its ratio to the floor on the bar) and without.

    python scripts/plot_speed.py benchmarks/results/env_throughput.json --out docs/img/speed.png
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


def plot(report_path: Path, out: Path) -> Path:
    """Grouped bars per task: floor, camera and no-camera steps/s, with camera ÷ floor on the camera bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    report = json.loads(Path(report_path).read_text())
    if report.get("benchmark") != "env_throughput":
        raise ValueError(f"{report_path} is not a benchmarks/env_throughput.py report")
    results = report["results"]
    tasks = [r["task"] for r in results]
    series = [("floor (physics + stock render)", [r["floor_steps_per_s"] for r in results], None),
              ("env, camera + touch", [r["camera_steps_per_s"] for r in results],
               [r["camera_over_floor"] for r in results]),
              ("env, touch only (camera=False)", [r["no_camera_steps_per_s"] for r in results], None)]
    figure, axis = plt.subplots(figsize=(8.0, 3.6))
    x = np.arange(len(tasks))
    width = 0.8 / len(series)
    colours = ["#95a5a6", "#c0392b", "#2c3e50"]
    for i, (label, values, ratios) in enumerate(series):
        offsets = x + (i - (len(series) - 1) / 2) * width
        axis.bar(offsets, values, width, label=label, color=colours[i])
        for offset, value, ratio in zip(offsets, values, ratios or [None] * len(values), strict=True):
            if ratio is not None:
                axis.text(offset, value + 5, f"{ratio:.2f}×", ha="center", va="bottom", fontsize=6.5)
    axis.axhline(1000, color="k", lw=0.8, ls="--", label="target 1,000 camera steps/s")
    axis.set_xticks(x, [vtwam_gym.task_name(t) for t in tasks], fontsize=8)
    axis.set_ylabel("control steps / s")
    axis.set_title("one env on one core, tactile expert's actions (× = camera step ÷ floor, target ≤ 1.3)",
                   fontsize=9)
    axis.legend(fontsize=7, loc="upper right", ncol=2)
    axis.set_ylim(0, max(max(v) for _, v, _ in series) * 1.35)
    return save_figure(figure, out, dpi=130)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("report", type=Path, help="an env_throughput JSON report")
    parser.add_argument("--out", type=Path, default=Path("docs/img/speed.png"))
    args = parser.parse_args()
    print(plot(args.report, args.out))


if __name__ == "__main__":
    main()
