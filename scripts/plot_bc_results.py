"""Plot imitation results side by side from their eval.json files: mean score and mean coverage per variant,
with each trial's score as a dot.

    python scripts/plot_bc_results.py results/bc/vtwam results/bc/fastwam results/bc/dp_tactile \
        --out results/bc/WipeVase_variants.png
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vtwam_policy.evaluation import EVAL_FILE, read_eval  # noqa: E402
from vtwam_policy.model import save_figure  # noqa: E402


def plot(runs: list[Path], out: Path) -> Path:
    """One group of bars per run folder (mean score, mean coverage) plus the per-trial scores."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = [read_eval(run / EVAL_FILE) for run in runs]
    figure, axis = plt.subplots(figsize=(6.5, 3.6))
    x = np.arange(len(results))
    scores = [r["mean_score"] for r in results]
    coverage = [np.mean([t["coverage"] for t in r["per_trial"]]) if r["per_trial"][0].get("coverage") is not None
                else np.nan for r in results]
    axis.bar(x - 0.18, scores, 0.36, label="mean score (paper's metric)", color="#c0392b")
    axis.bar(x + 0.18, coverage, 0.36, label="mean coverage", color="#95a5a6")
    rng = np.random.default_rng(0)
    for i, r in enumerate(results):
        jitter = rng.uniform(-0.08, 0.08, len(r["scores"]))
        axis.plot(i - 0.18 + jitter, r["scores"], "k.", alpha=0.5, markersize=4)
    for i, score in enumerate(scores):
        axis.text(i - 0.18, score + 0.03, f"{score:.3f}", ha="center", fontsize=8)
    axis.set_xticks(x, [r["variant"] for r in results])
    first = results[0]
    axis.set(ylim=(0, 1.12), ylabel="score / coverage",
             title=f"{first['task']}: {first['trials']} {'disturbed' if first['disturbance'] else 'nominal'} trials")
    axis.legend(fontsize=8, loc="upper right")
    return save_figure(figure, out, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders holding eval.json")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    print(f"wrote {plot(args.runs, args.out)}")


if __name__ == "__main__":
    main()
