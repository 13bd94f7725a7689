"""Compare two sets of evaluations on the same trial seeds: each side's mean and the paired difference, with 95 %
bootstrap intervals (trials resampled, the same draws on both sides; several files on a side = training seeds,
averaged). The intervals hold the training runs fixed: they say how much the trials could move these runs'
means, not how another training seed would score. With as many files on both sides, the i-th of each are also
compared alone (``seed_differences``), so the spread between training seeds can be read beside the interval.

    python scripts/compare_evals.py --a runs/bc/A/eval.json [more seeds' eval.json] \
        --b results/paper/table1/cells/WipeVase-vtwam-s0.json [...] [--names bf16 fp32] [--out compare.json]

A file is an ``eval.json`` (``finetune/evaluate.py``, ``bc.py``) or a Table I cell JSON (``reproduce.py``); all of
them must hold the same trial seeds, in the same order, and agree on the task, inference mode and disturbance
where they state them (a ValueError names the file that does not).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vtwam_policy.evaluation import read_eval  # noqa: E402
from vtwam_policy.model import _atomic_write  # noqa: E402
from vtwam_policy.stats import paired_task_draws, percentile_interval  # noqa: E402

#: what two compared evaluations must agree on, where both files state it
CONDITIONS = ("task", "mode", "disturbance")


def trial_scores(path: str | os.PathLike) -> tuple[list[int], list[float], dict]:
    """(trial seeds, scores, the stated :data:`CONDITIONS`) of an eval.json or a Table I cell JSON."""
    payload = json.loads(Path(path).read_text()) if Path(path).is_file() else None
    if payload is not None and "trial_seeds" in payload:  # a cell: its seeds are the range [first, last]
        first, last = payload["trial_seeds"]
        seeds = list(range(first, last + 1))
        if len(seeds) != len(payload["scores"]):
            raise ValueError(f"{path}: {len(payload['scores'])} scores for trial seeds {first}..{last}")
        result = payload | {"seeds": seeds}
    else:
        result = read_eval(path)
    conditions = {key: result[key] for key in CONDITIONS if key in result}
    return [int(seed) for seed in result["seeds"]], [float(score) for score in result["scores"]], conditions


def _difference(a: np.ndarray, b: np.ndarray, names: tuple[str, str]) -> dict:
    """Mean of a − b (runs averaged on each side) with its paired-bootstrap interval."""
    draws = paired_task_draws({"task": {names[0]: a, names[1]: b}})["task"]
    difference = draws[names[0]] - draws[names[1]]
    return {
        "of": f"{names[0]} - {names[1]}",
        "mean": float(a.mean() - b.mean()),
        "ci95": percentile_interval(difference),
        "share_of_draws_above_0": float((difference > 0).mean()),
    }


def compare(a_files: list[str], b_files: list[str], names: tuple[str, str] = ("a", "b")) -> dict:
    """Means of both sides and their paired difference (a − b), each with its 95 % interval."""
    sides = {names[0]: a_files, names[1]: b_files}
    reference_seeds, reference_conditions, runs = None, {}, {}
    first = sides[names[0]][0]
    for name, files in sides.items():
        scores = []
        for path in files:
            seeds, values, conditions = trial_scores(path)
            if reference_seeds is None:
                reference_seeds = seeds
            elif seeds != reference_seeds:
                raise ValueError(f"{path} holds other trial seeds than {first}: a paired comparison needs the same")
            for key, value in conditions.items():
                if reference_conditions.setdefault(key, value) != value:
                    raise ValueError(f"{path} has {key}={value!r}, {first} {reference_conditions[key]!r}")
            scores.append(values)
        runs[name] = np.asarray(scores)
    draws = paired_task_draws({"task": runs})["task"]
    summary = {
        name: {"files": sides[name], "seed_means": runs[name].mean(axis=1).round(4).tolist(),
               "mean": float(runs[name].mean()), "ci95": percentile_interval(draws[name])}
        for name in names
    }
    summary["difference"] = _difference(runs[names[0]], runs[names[1]], names)
    if len(a_files) == len(b_files) > 1:
        summary["seed_differences"] = [
            _difference(a[None], b[None], names) for a, b in zip(runs[names[0]], runs[names[1]], strict=True)
        ]
    summary["interval_covers"] = "trials resampled; the training runs held fixed"
    summary["conditions"] = reference_conditions
    summary["trials"] = len(reference_seeds)
    # share of trials where both sides' (seed-averaged) scores are equal
    summary["identical_trial_scores"] = float((runs[names[0]].mean(0) == runs[names[1]].mean(0)).mean())
    return summary


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--a", nargs="+", required=True, help="evaluations of the first side (one per training seed)")
    parser.add_argument("--b", nargs="+", required=True, help="evaluations of the second side")
    parser.add_argument("--names", nargs=2, default=("a", "b"), metavar=("A", "B"))
    parser.add_argument("--out", default=None, help="also write the summary as JSON here")
    args = parser.parse_args(argv)
    summary = compare(args.a, args.b, tuple(args.names))
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        _atomic_write(Path(args.out), lambda temporary: temporary.write_text(text + "\n"))
    return summary


if __name__ == "__main__":
    main()
