"""Gather one imitation experiment's results into a committed JSON (results/paper/experiments/<name>.json).

    python scripts/experiment_record.py --run runs/exp/InsertPlug-bump20-readout-start25 --name InsertPlug-bump20 \
        --experiment "what was changed" --command "the bc.py / collect.py calls that made the run"

Reads the run folder: ``config.json`` (the training settings), ``metrics.jsonl`` (final losses: the mean of the
last 5 % of the logged steps), ``eval_validation.json`` (from ``finetune/evaluate.py --validation``: mean score,
per-trial scores, and for insertion tasks the closest lateral approach) and ``diagnose.json`` if present (from
``finetune/diagnose.py --out <run>/diagnose.json``: first-chunk localisation, phase losses, approach trace).
Weights stay in the run folder; only these numbers are committed.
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
from vtwam_policy.train import read_metrics  # noqa: E402

DIAGNOSE_KEYS = ("first_chunk_localisation", "action_loss_by_phase", "approach_trace", "anchor_linear_probe")


def final_losses(run: Path) -> dict[str, float]:
    """The mean of every ``loss*`` field over the last 5 % of the logged steps (rows lacking a field skipped)."""
    rows = read_metrics(run)
    if not rows:
        raise ValueError(f"{run}/metrics.jsonl has no training steps")
    tail = rows[-max(1, len(rows) // 20):]
    keys = [key for key in rows[-1] if key.startswith("loss")]
    return {"steps": rows[-1]["step"],
            **{key: float(np.mean([row[key] for row in tail if key in row])) for key in keys}}


def validation_summary(path: Path) -> dict:
    result = read_eval(path)
    summary = {"trials": result["trials"], "seeds": [result["seeds"][0], result["seeds"][-1]],
               "mean_score": result["mean_score"], "scores": result["scores"]}
    lateral = [t["closest_lateral_error"] for t in result.get("per_trial", []) if "closest_lateral_error" in t]
    if lateral:
        millimetres = 1000.0 * np.asarray(lateral)
        summary["closest_lateral_error_median_mm"] = float(np.median(millimetres))
        summary["trials_within_3_mm"] = int((millimetres < 3.0).sum())
    summary["tool_dropped"] = int(sum(t.get("tool_dropped", False) for t in result.get("per_trial", [])))
    return summary


def record(run: Path, experiment: str, command: str) -> dict:
    config = json.loads((run / "config.json").read_text())
    if "train" not in config:
        raise ValueError(f"{run}/config.json has no 'train' settings: not a bc.py run folder")
    payload = {"experiment": experiment, "command": command, "run": str(run), "train": config["train"],
               "final_losses": final_losses(run)}
    if (run / "eval_validation.json").is_file():
        payload["validation"] = validation_summary(run / "eval_validation.json")
    if (run / "diagnose.json").is_file():
        diagnosis = json.loads((run / "diagnose.json").read_text())
        payload["diagnose"] = {key: diagnosis[key] for key in DIAGNOSE_KEYS if key in diagnosis}
    return payload


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="the bc.py run folder")
    parser.add_argument("--name", required=True, help="file name under --out-dir (without .json)")
    parser.add_argument("--experiment", required=True, help="one line: what this run changes")
    parser.add_argument("--command", required=True, help="the commands that made the run")
    parser.add_argument("--out-dir", default="results/paper/experiments")
    args = parser.parse_args(argv)
    try:
        payload = record(Path(args.run), args.experiment, args.command)
    except (OSError, ValueError, KeyError) as error:
        raise SystemExit(f"error: {args.run}: {error}") from error
    out = Path(args.out_dir) / f"{args.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(out, lambda temporary: temporary.write_text(json.dumps(payload, indent=2)))
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
