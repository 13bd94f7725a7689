"""Reproduce the paper's tables in simulation: one resumable sweep per table.

    MUJOCO_GL=egl python finetune/reproduce.py table1|table2 [--tasks WipeVase InsertPlug ...]
        [--variants vtwam fastwam dp_tactile] [--seeds 0 1] [--trials 100] [--steps 3000]
        [--preset tiny] [--model KEY=VALUE ...] [--action-noise STD] [--runs runs/paper] [--results results/paper]
        [--summarise] [--workers 2]

``table2``: the paper's ablation (Table II), M0-M4 (``fastwam``, ``sym``, ``asym_t0``, ``asym_tseq``,
``vtwam``) on WipeVase and InsertTube with training seeds 0 and 1: cells of the same sweep (a cell both tables
have, such as VT-WAM on WipeVase, runs once), written to ``results/paper/table2.{json,md,png}``.

``table1``: the paper's Table I, VT-WAM against Fast-WAM and DP + Tactile on the six tasks. Each cell
(task, variant, training seed) collects the task's 100 expert demonstrations into ``data/<task>`` if they
are absent, trains the variant with ``finetune/bc.py``'s defaults (resuming a killed run from its last
checkpoint), and evaluates it on ``--trials`` test trials (seeds 100000, 100001, ...; the paper's protocol
is their first 20). A finished cell is skipped; a killed sweep, rerun with the same command, goes on
where it stopped. By default every cell has training seed 0, and WipeVase and InsertPlug also seed 1.

Written after every cell (Markdown, JSON and plot of whatever cells are finished):

    results/paper/table1/cells/<task>-<variant>-s<seed>.json   one cell: per-trial scores, mean, interval, ...
    results/paper/table1.json                                  every cell + the table's means and intervals
    results/paper/table1.md                                    laid out like the paper's Table I
    results/paper/table1.png                                   the table as a bar plot beside the paper's

Weights stay in ``runs/paper/table1/<cell>-<settings hash>/`` (not meant to be committed). Cells are
kept per name: a sweep with other settings (``--steps``, ``--model``, ...) reruns and replaces them, so
point a trial run's ``--results`` elsewhere.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import vtwam_gym  # noqa: E402
from vtwam_policy.config import PRESETS, VARIANTS, config_override_argument  # noqa: E402
from vtwam_policy.data import (  # noqa: E402
    DEFAULT_DEMONSTRATIONS,
    METADATA_FILE,
    ActionNoise,
    DemoDataset,
    LockedError,
    collect_demonstrations,
    ensure_demonstrations,
    process_lock,
)
from vtwam_policy.evaluation import EVAL_SEED_BASE, evaluate_policy, write_eval  # noqa: E402
from vtwam_policy.model import VTWAM, _atomic_write, save_figure  # noqa: E402
from vtwam_policy.stats import (  # noqa: E402
    bootstrap_mean_interval,
    interval_bar_heights,
    paired_task_draws,
    percentile_interval,
    wilson_interval,
)
from vtwam_policy.tactile_eval import predicts_touch, tactile_prediction_quality  # noqa: E402
from vtwam_policy.train import (  # noqa: E402
    CHECKPOINTS_DIR,
    LATEST_FILE,
    PRECISIONS,
    RESUMABLE_CHANGES,
    TOKENIZER_METRICS_FILE,
    TrainConfig,
    latest_checkpoint,
    load_train_state,
    read_metrics,
    train,
)

PAPER_TRIALS = 20  # the paper's protocol: 20 trials per cell
DEMONSTRATIONS = DEFAULT_DEMONSTRATIONS  # per task, the paper's protocol (the tests use fewer)
LOCK_POLL_S = 30.0  # how often a worker looks again at cells another worker holds
CELL_FORMAT_VERSION = 1
#: the paper's Table I success rates (%), per method and task
PAPER_TABLE1 = {
    "dp_tactile": {
        "WipeBoard": 30,
        "WipeVase": 20,
        "PeelCucumber": 25,
        "InsertPlug": 5,
        "SwipeCard": 35,
        "InsertTube": 15,
    },
    "fastwam": {
        "WipeBoard": 70,
        "WipeVase": 55,
        "PeelCucumber": 45,
        "InsertPlug": 20,
        "SwipeCard": 55,
        "InsertTube": 25,
    },
    "vtwam": {"WipeBoard": 90, "WipeVase": 85, "PeelCucumber": 70, "InsertPlug": 60, "SwipeCard": 70, "InsertTube": 55},
}
METHOD_NAMES = {"dp_tactile": "DP + Tactile", "fastwam": "Fast-WAM", "vtwam": "VT-WAM"}
#: the paper's column groups and order
SURFACE_TASKS = ("WipeBoard", "WipeVase", "PeelCucumber")
INSERTION_TASKS = ("InsertPlug", "SwipeCard", "InsertTube")
TABLE1_VARIANTS = ("vtwam", "fastwam", "dp_tactile")
SECOND_SEED_TASKS = ("WipeVase", "InsertPlug")  # training variance is measured on these
#: Table II: the paper's ablation, M0-M4 on two tasks with two training seeds each (its cells are Table I's cells)
TABLE2_TASKS = ("WipeVase", "InsertTube")
TABLE2_VARIANTS = ("fastwam", "sym", "asym_t0", "asym_tseq", "vtwam")
TABLE2_SEEDS = (0, 1)
PAPER_TABLE2 = {
    "fastwam": {"WipeVase": 55, "InsertTube": 25},
    "sym": {"WipeVase": 65, "InsertTube": 40},
    "asym_t0": {"WipeVase": 40, "InsertTube": 30},
    "asym_tseq": {"WipeVase": 70, "InsertTube": 50},
    "vtwam": {"WipeVase": 85, "InsertTube": 55},
}
#: the paper's claims in Table II, as (better, worse) pairs: M4 > M3 > M1 > M0 and M2 < M3
TABLE2_ORDER = (("vtwam", "asym_tseq"), ("asym_tseq", "sym"), ("sym", "fastwam"), ("asym_tseq", "asym_t0"))


@dataclasses.dataclass(frozen=True)
class Cell:
    task: str
    variant: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.task}-{self.variant}-s{self.seed}"


def table1_cells(tasks: list[str], variants: list[str], seeds: list[int] | None) -> list[Cell]:
    """The cells to run, in the order they run: seed by seed, variant by variant, task by task (so that the
    first finished cells already give VT-WAM on every task). ``seeds`` None: seed 0 everywhere and seed 1
    on :data:`SECOND_SEED_TASKS`."""
    cells = []
    for seed in sorted(set(seeds if seeds is not None else (0, 1))):
        for variant in variants:
            for task in tasks:
                if seeds is None and seed > 0 and task not in SECOND_SEED_TASKS:
                    continue
                cells.append(Cell(task, variant, seed))
    return cells


# ----------------------------------------------------------------------------------- one cell


def action_noise(args: argparse.Namespace) -> ActionNoise:
    """The demonstrations' DART-style execution noise (none by default)."""
    return ActionNoise(args.action_noise, args.noise_correlation)


def cell_data_dir(task: str, args: argparse.Namespace) -> Path:
    """``<data-root>/<task>``, or ``<data-root>/<task>-dart<std>-rho<correlation>`` for noisy demonstrations."""
    noise = action_noise(args)
    name = task if noise.std == 0 else f"{task}-dart{noise.std:g}-rho{noise.correlation:g}"
    return Path(args.data_root) / name


def cell_steps(task: str, args: argparse.Namespace) -> int:
    """Optimiser steps of a cell: ``--steps``, or with ``--epochs E`` enough batches for E passes over the task's
    training windows (one per stored step; long tasks then train longer). ValueError while the task's data is
    not collected yet."""
    if args.epochs is None:
        return args.steps
    metadata_path = cell_data_dir(task, args) / METADATA_FILE
    if not metadata_path.is_file():
        raise ValueError(f"--epochs needs the collected {metadata_path} to size the run")
    windows = json.loads(metadata_path.read_text())["num_steps"]
    return math.ceil(args.epochs * windows / TrainConfig.batch_size)


def cell_train_config(cell: Cell, args: argparse.Namespace) -> TrainConfig:
    config = TrainConfig(
        task=cell.task,
        variant=cell.variant,
        data=str(cell_data_dir(cell.task, args)),
        seed=cell.seed,
        steps=cell_steps(cell.task, args),
        start_share=args.start_share,
        preset=args.preset,
        model_overrides=dict(args.model or []),
        tactile_vae_steps=args.tokenizer_steps,
        visual_vae_steps=args.tokenizer_steps,
        precision=args.precision,
        progress=not args.no_progress,
    )
    config.validate()
    return config


#: training fields added after cells were run, with the value every earlier cell trained with: left out of a cell's
#: settings at that value, so the finished cells (and their run folders' hashes) stay what they were
FIELDS_ADDED_LATER = {"start_steps": 16, "start_share": 0.0, "precision": "fp32", "ema_decay": 0.0}


def cell_settings(config: TrainConfig, trials: int) -> dict:
    """What a finished cell must match to be kept: its training config (minus where it ran) and trials."""
    kept = {
        k: v
        for k, v in config.to_dict().items()
        if k not in RESUMABLE_CHANGES and not (k in FIELDS_ADDED_LATER and v == FIELDS_ADDED_LATER[k])
    }
    return {"train": kept, "trials": trials}


def cell_run_dir(cell: Cell, config: TrainConfig, args: argparse.Namespace) -> Path:
    """``<runs>/table1/<cell>-<hash of the settings>``: a run is only ever resumed with its own settings."""
    digest = hashlib.sha256(json.dumps(cell_settings(config, 0)["train"], sort_keys=True).encode()).hexdigest()
    return Path(args.runs) / "table1" / f"{cell.name}-{digest[:8]}"


def read_cell(path: Path) -> dict | None:
    """A finished cell's JSON, or None if absent or unreadable (then the cell is run again)."""
    try:
        cell = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if cell.get("format_version") != CELL_FORMAT_VERSION or len(cell.get("scores", ())) != cell.get("trials"):
        return None
    return cell


def trained_steps(run_dir: Path) -> int | None:
    """Optimiser steps of the newest checkpoint of ``run_dir`` (0: the tokenizers only); None if it holds none."""
    if not (run_dir / CHECKPOINTS_DIR / LATEST_FILE).is_file():
        return None
    return int(load_train_state(latest_checkpoint(run_dir))["step"])


def train_cell(cell: Cell, args: argparse.Namespace) -> tuple[TrainConfig, Path]:
    """Collect the task's demonstrations if needed, then train the cell's run to its last step (resuming a started
    one; nothing when it is trained). Returns its training config and run folder."""
    data = cell_data_dir(cell.task, args)
    ensure_demonstrations(cell.task, data, DEMONSTRATIONS, progress=not args.no_progress, noise=action_noise(args))
    config = cell_train_config(cell, args)
    run_dir = cell_run_dir(cell, config, args)
    held = json.loads((data / METADATA_FILE).read_text())["num_episodes"]
    if held != DEMONSTRATIONS:  # the protocol: exactly the paper's 100 demonstrations per task
        raise SystemExit(
            f"{config.data} holds {held} demonstrations, Table I trains on {DEMONSTRATIONS}: "
            "point --data-root at a folder with (or without) them"
        )
    done = trained_steps(run_dir)
    if done is None or done < config.steps:
        print(f"[{cell.name}] training from step {done or 0} to {config.steps} in {run_dir}", flush=True)
        train(config, run_dir, resume=done is not None)
    return config, run_dir


def run_cell(cell: Cell, args: argparse.Namespace, cell_path: Path) -> dict:
    """Collect (if needed), train (or resume), evaluate one cell; write and return its JSON."""
    config, run_dir = train_cell(cell, args)
    checkpoint = latest_checkpoint(run_dir)
    model = VTWAM.load(checkpoint)
    print(f"[{cell.name}] evaluating {args.trials} trials", flush=True)
    result = evaluate_policy(model, cell.task, trials=args.trials, checkpoint=str(checkpoint), progress=config.progress)
    write_eval(run_dir / "eval.json", result)
    record = cell_record(cell, config, run_dir, result, args.trials)
    _atomic_write(cell_path, lambda temporary: temporary.write_text(json.dumps(record, indent=2)))
    return record


def cell_record(cell: Cell, config: TrainConfig, run_dir: Path, result: dict, trials: int) -> dict:
    scores = result["scores"]
    rows = read_metrics(run_dir)
    tail = rows[-max(1, len(rows) // 20) :]
    tokenizers = json.loads((run_dir / TOKENIZER_METRICS_FILE).read_text())
    paper = scores[:PAPER_TRIALS]
    successes = sum(score >= 1.0 for score in scores)
    return {
        "format_version": CELL_FORMAT_VERSION,
        "task": cell.task,
        "variant": cell.variant,
        "seed": cell.seed,
        "trials": trials,
        "trial_seeds": [EVAL_SEED_BASE, EVAL_SEED_BASE + trials - 1],
        "scores": scores,
        "mean": float(np.mean(scores)),
        "ci95": bootstrap_mean_interval(scores),
        "success_rate": successes / trials,
        "success_ci95_wilson": wilson_interval(successes, trials),
        "paper_protocol": {"trials": len(paper), "mean": float(np.mean(paper))},
        "final_loss_a": float(np.mean([row["loss_a"] for row in tail])),
        "tokenizer_wall_s": tokenizers.get("wall_s"),
        # the logged steps' wall time (after resumes, steps redone past a checkpoint count once)
        "train_wall_s": float(sum(row["step_s"] for row in rows)),
        "eval_wall_s": result["wall_s"],
        "mode": result["mode"],
        "checkpoint": result["checkpoint"],
        "settings": cell_settings(config, trials),
        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


# ----------------------------------------------------------------------------------- the table


def cell_entries(cells: list[dict], paper: dict[str, dict[str, float]]) -> tuple[dict, dict, dict]:
    """The cells grouped by (task, variant), training seeds together: ``entries[variant][task]`` (mean over seeds
    and trials, its paired-bootstrap 95 % interval, the paper-protocol mean, seeds and their means, trials, and
    ``paper[variant][task]`` or None), plus the score matrices ``runs[task][variant]`` (seeds, trials) and the
    bootstrap ``draws[task][variant]`` they came from, paired within a task."""
    groups: dict[str, dict[str, list[dict]]] = {}
    for cell in cells:
        groups.setdefault(cell["task"], {}).setdefault(cell["variant"], []).append(cell)
    runs = {task: {v: _runs_matrix(group) for v, group in variants.items()} for task, variants in groups.items()}
    draws = paired_task_draws(runs)
    entries: dict[str, dict[str, dict]] = {}
    for task, variants in groups.items():
        for variant, group in variants.items():
            entries.setdefault(variant, {})[task] = {
                "mean": float(runs[task][variant].mean()),
                "ci95": percentile_interval(draws[task][variant]),
                "paper_protocol_mean": float(np.mean([c["paper_protocol"]["mean"] for c in group])),
                "seeds": [c["seed"] for c in group],
                "seed_means": [c["mean"] for c in group],
                "trials": int(runs[task][variant].shape[1]),
                "paper": paper.get(variant, {}).get(task, None),
            }
    return entries, runs, draws


def ordered_pairs(entries: dict) -> list[tuple[str, str]]:
    """The (better, worse) variant pairs whose difference the table reports: VT-WAM against every other variant
    that has cells, then the paper's second ordering, Fast-WAM against DP + Tactile."""
    pairs = [("vtwam", variant) for variant in entries if variant != "vtwam" and "vtwam" in entries]
    if "fastwam" in entries and "dp_tactile" in entries:
        pairs.append(("fastwam", "dp_tactile"))
    return pairs


def summarise_table1(cells: list[dict], results: Path) -> dict:
    """Means and paired-bootstrap intervals per (task, variant), per variant over tasks, and VT-WAM's
    differences from each baseline and Fast-WAM's from DP + Tactile (:func:`ordered_pairs`); then write
    table1.json, table1.md and table1.png."""
    entries, runs, draws = cell_entries(cells, PAPER_TABLE1)
    averages = {}
    for variant, tasks in entries.items():
        groups = (("surface", SURFACE_TASKS), ("insertion", INSERTION_TASKS), ("all", SURFACE_TASKS + INSERTION_TASKS))
        for label, group in groups:
            members = [t for t in group if t in tasks]
            if len(members) == len(group) and members:
                stacked = np.mean([draws[t][variant] for t in members], axis=0)
                averages.setdefault(variant, {})[label] = {
                    "mean": float(np.mean([tasks[t]["mean"] for t in members])),
                    "ci95": percentile_interval(stacked),
                    "tasks": members,
                }
    spread = training_seed_spread(cells)
    differences = {}
    for better, worse in ordered_pairs(entries):
        shared = [t for t in entries[better] if t in entries[worse]]
        if shared:
            delta = np.mean([draws[t][better] - draws[t][worse] for t in shared], axis=0)
            mean = float(np.mean([entries[better][t]["mean"] - entries[worse][t]["mean"] for t in shared]))
            differences[f"{better}-{worse}"] = {
                "tasks": shared,
                **_difference(mean, delta, spread["training_sd"], entries, better, worse, shared),
            }
    summary = {"entries": entries, "averages": averages, "differences": differences, "cells": cells,
               "training_seeds": spread}
    results.mkdir(parents=True, exist_ok=True)
    _atomic_write(results / "table1.json", lambda temporary: temporary.write_text(json.dumps(summary, indent=2)))
    _atomic_write(results / "table1.md", lambda temporary: temporary.write_text(table1_markdown(summary)))
    plot_table1(summary, results / "table1.png")
    return summary


def training_seed_spread(cells: list[dict]) -> dict:
    """How far training seeds move a cell, beside how far its trials do.

    For every (task, variant) with two or more seeds: each seed's mean, their range, the variance of the seed means
    and the trial-sampling variance of one seed's mean (the trials' variance / their number, averaged over seeds).
    ``training_sd`` pools the groups: the square root of the mean over groups of (seed-mean variance − trial
    variance), floored at 0, i.e. the spread that retraining adds on top of what 100 trials already carry."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for cell in cells:
        groups.setdefault((cell["task"], cell["variant"]), []).append(cell)
    rows, excess = [], []
    for (task, variant), group in sorted(groups.items()):
        if len(group) < 2:
            continue
        runs = _runs_matrix(group)
        seed_means = runs.mean(axis=1)
        seed_variance = float(seed_means.var(ddof=1))
        trial_variance = float(np.mean(runs.var(axis=1, ddof=1) / runs.shape[1]))
        excess.append(seed_variance - trial_variance)
        rows.append({
            "task": task, "variant": variant, "seeds": sorted(c["seed"] for c in group),
            "seed_means": seed_means.round(4).tolist(), "range": float(np.ptp(seed_means)),
            "seed_mean_sd": seed_variance**0.5, "trial_sd_of_one_mean": trial_variance**0.5,
        })
    training_sd = float(max(0.0, float(np.mean(excess))) ** 0.5) if excess else None
    return {"groups": rows, "training_sd": training_sd}


def _difference(
    mean: float, delta_draws: np.ndarray, training_sd: float | None, entries: dict, better: str, worse: str,
    tasks: list[str],
) -> dict:
    """One of the paper's orderings as a difference of ``better`` − ``worse`` over ``tasks``: its mean, the
    trials-only bootstrap interval and share of draws above 0, and the interval with the training spread."""
    return {
        "mean": mean,
        "ci95": percentile_interval(delta_draws),
        "share_of_draws_above_zero": float(np.mean(delta_draws > 0)),
        "ci95_with_training": _interval_with_training(mean, delta_draws, training_sd, entries, better, worse, tasks),
    }


def _interval_with_training(
    mean: float, delta_draws: np.ndarray, training_sd: float | None, entries: dict, better: str, worse: str,
    tasks: list[str],
) -> tuple[float, float] | None:
    """A normal-approximation 95 % interval of a mean-over-tasks difference that adds the pooled training variance
    (:func:`training_seed_spread`) to the trials' (the bootstrap draws' variance): each cell's mean carries
    training_sd² / its number of seeds. None until some cell has two seeds."""
    if training_sd is None:
        return None
    seeds = sum(1 / len(entries[better][t]["seeds"]) + 1 / len(entries[worse][t]["seeds"]) for t in tasks)
    sd = float(np.sqrt(np.var(delta_draws) + training_sd**2 * seeds / len(tasks) ** 2))
    return mean - 1.96 * sd, mean + 1.96 * sd


def _with_training_text(difference: dict) -> str:
    """The markdown tail of a difference's :func:`_interval_with_training` interval ("" when there is none)."""
    if not difference.get("ci95_with_training"):
        return ""
    low, high = difference["ci95_with_training"]
    return f"; with the training seeds' spread: [{100 * low:+.1f}, {100 * high:+.1f}]"


def training_seed_lines(spread: dict) -> list[str]:
    """Markdown lines of :func:`training_seed_spread` (none when no cell has two seeds)."""
    if not spread.get("groups"):
        return []
    lines = [
        "",
        "Training seeds (`reproduce.training_seed_spread`): how far retraining moves a cell, beside the standard "
        "error the trials give one seed's mean.",
        "",
        "| task | variant | seed means | range | SD of the seed means | trial SE of one mean |",
        "|---|---|---|---|---|---|",
    ]
    for group in spread["groups"]:
        lines.append(
            f"| {group['task']} | {group['variant']} | {', '.join(f'{m:.3f}' for m in group['seed_means'])} | "
            f"{group['range']:.3f} | {group['seed_mean_sd']:.3f} | {group['trial_sd_of_one_mean']:.3f} |"
        )
    return lines + ["", f"Pooled training SD beyond the trials' own noise: {spread['training_sd']:.3f} (score units)."]


def _runs_matrix(group: list[dict]) -> np.ndarray:
    """Scores (training runs, trials) of one (task, variant): runs with fewer trials are cut to the fewest."""
    trials = min(len(c["scores"]) for c in group)
    return np.array([c["scores"][:trials] for c in sorted(group, key=lambda c: c["seed"])], dtype=float)


def _format(entry: dict | None) -> str:
    if entry is None:
        return "–"
    low, high = entry["ci95"]
    return f"{100 * entry['mean']:.0f} [{100 * low:.0f}, {100 * high:.0f}]"


def table1_markdown(summary: dict) -> str:
    entries, averages = summary["entries"], summary["averages"]
    columns = ["Method", "Wipe Board", "Wipe Vase", "Peel Cucumber", "Avg.", "Insert Plug", "Swipe Card"]
    columns += ["Insert Tube", "Avg.", "Avg."]
    header = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
    lines = [
        "# Table I in simulation",
        "",
        "Mean score (%) over the test trials with its 95 % paired-bootstrap interval (trials resampled; "
        "cells with two training seeds average both). `finetune/reproduce.py table1` wrote this file; "
        "`table1.json` holds every trial.",
        "",
        header.rstrip("\n"),
    ]
    for variant in TABLE1_VARIANTS:
        if variant not in entries:
            continue
        tasks, means = entries[variant], averages.get(variant, {})
        row = [METHOD_NAMES[variant]]
        row += [_format(tasks.get(t)) for t in SURFACE_TASKS] + [_format(means.get("surface"))]
        row += [_format(tasks.get(t)) for t in INSERTION_TASKS] + [_format(means.get("insertion"))]
        row += [_format(means.get("all")) if len(tasks) == 6 else "–"]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "The paper's Table I (20 real trials per cell), for comparison:", "", header.rstrip("\n")]
    for variant in TABLE1_VARIANTS:
        paper = PAPER_TABLE1[variant]
        surface = [paper[t] for t in SURFACE_TASKS]
        insertion = [paper[t] for t in INSERTION_TASKS]
        row = [METHOD_NAMES[variant]] + [str(v) for v in surface] + [f"{np.mean(surface):.2f}"]
        row += [str(v) for v in insertion] + [f"{np.mean(insertion):.2f}", f"{np.mean(surface + insertion):.2f}"]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Paper protocol here (the first 20 of the test trials, mean score %):", "", header.rstrip("\n")]
    for variant in TABLE1_VARIANTS:
        if variant not in entries:
            continue
        tasks = entries[variant]
        cell = [
            f"{100 * tasks[t]['paper_protocol_mean']:.0f}" if t in tasks else "–"
            for t in SURFACE_TASKS + INSERTION_TASKS
        ]
        lines.append("| " + " | ".join([METHOD_NAMES[variant]] + cell[:3] + [""] + cell[3:] + ["", ""]) + " |")
    if summary["differences"]:
        lines += ["", "The paper's order as differences (first minus second), mean over the tasks both have (paired "
                  "bootstrap):", ""]
        for name, diff in summary["differences"].items():
            low, high = diff["ci95"]
            lines.append(
                f"- {name}: {100 * diff['mean']:+.1f} points [{100 * low:+.1f}, {100 * high:+.1f}] over "
                f"{len(diff['tasks'])} tasks; share of bootstrap draws above 0: {diff['share_of_draws_above_zero']:.3f}"
            )
            lines[-1] += _with_training_text(diff)
        if any(diff.get("ci95_with_training") for diff in summary["differences"].values()):
            lines += ["", "(The second interval adds the pooled training SD below to every cell, a normal "
                      "approximation; it is measured on the two-seed cells and likely too wide for cells that score "
                      "near 0.)"]
    lines += training_seed_lines(summary.get("training_seeds", {}))
    lines += [
        "",
        "Cells:",
        "",
        "| cell | trials | mean | 95 % interval | first 20 | final loss_a | train (min) | eval (min) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for cell in sorted(summary["cells"], key=lambda c: (c["task"], c["variant"], c["seed"])):
        low, high = cell["ci95"]
        lines.append(
            f"| {cell['task']}-{cell['variant']}-s{cell['seed']} | {cell['trials']} | {cell['mean']:.3f} | "
            f"[{low:.3f}, {high:.3f}] | {cell['paper_protocol']['mean']:.3f} | {cell['final_loss_a']:.4f} | "
            f"{cell['train_wall_s'] / 60:.1f} | {cell['eval_wall_s'] / 60:.1f} |"
        )
    return "\n".join(lines) + "\n"


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (the sweep runs headless)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_table1(summary: dict, path: Path) -> Path:
    plt = _pyplot()
    tasks = list(SURFACE_TASKS + INSERTION_TASKS)
    figure, axis = plt.subplots(figsize=(10, 4))
    width = 0.27
    colours = {"vtwam": "#2f6fdf", "fastwam": "#f0a030", "dp_tactile": "#8a8a8a"}
    for offset, variant in enumerate(TABLE1_VARIANTS):
        entries = summary["entries"].get(variant, {})
        positions = [i + (offset - 1) * width for i in range(len(tasks))]
        means, errors = interval_bar_heights([entries.get(t) for t in tasks], scale=100)
        axis.bar(
            positions,
            means,
            width,
            yerr=errors,
            capsize=3,
            color=colours[variant],
            label=f"{METHOD_NAMES[variant]} (sim)",
        )
        axis.scatter(
            positions,
            [PAPER_TABLE1[variant][t] for t in tasks],
            marker="_",
            s=200,
            color="black",
            zorder=3,
            label="paper (real)" if offset == 0 else None,
        )
    axis.set_xticks(range(len(tasks)), tasks)
    axis.set_ylabel("mean score / success (%)")
    axis.set_ylim(0, 105)
    axis.set_title(
        "Table I in simulation: bars 100 test trials with 95 % interval, black ticks the paper's 20 real trials"
    )
    axis.legend(loc="upper right", fontsize=8)
    return save_figure(figure, path)


def summarise_table2(cells: list[dict], results: Path) -> dict:
    """Table II from the finished cells of its tasks and variants: per (task, variant) the mean over training
    seeds with its paired-bootstrap interval, and per task each of the paper's orderings (:data:`TABLE2_ORDER`)
    as a difference with its interval. Writes table2.json, table2.md and table2.png."""
    chosen = [c for c in cells if c["task"] in TABLE2_TASKS and c["variant"] in TABLE2_VARIANTS]
    entries, runs, draws = cell_entries(chosen, PAPER_TABLE2)
    spread = training_seed_spread(cells)  # pooled over every two-seed cell, as Table I pools it
    orderings: dict[str, dict[str, dict]] = {}
    for task, variants in runs.items():
        for better, worse in TABLE2_ORDER:
            if better in variants and worse in variants and len(draws[task][better]) == len(draws[task][worse]):
                delta = draws[task][better] - draws[task][worse]
                mean = float(runs[task][better].mean() - runs[task][worse].mean())
                orderings.setdefault(task, {})[f"{better}>{worse}"] = {
                    **_difference(mean, delta, spread["training_sd"], entries, better, worse, [task]),
                    "paper": PAPER_TABLE2[better][task] - PAPER_TABLE2[worse][task],
                }
    summary = {"entries": entries, "orderings": orderings, "cells": chosen, "training_seeds": spread}
    results.mkdir(parents=True, exist_ok=True)
    _atomic_write(results / "table2.json", lambda temporary: temporary.write_text(json.dumps(summary, indent=2)))
    _atomic_write(results / "table2.md", lambda temporary: temporary.write_text(table2_markdown(summary)))
    plot_table2(summary, results / "table2.png")
    return summary


def table2_markdown(summary: dict) -> str:
    entries = summary["entries"]
    lines = [
        "# Table II in simulation: the ablation",
        "",
        "Mean score (%) over the test trials with its 95 % paired-bootstrap interval (both training seeds where "
        "run; the seeds' own means in brackets after it), beside the paper's 20 real trials. "
        "`finetune/reproduce.py table2` wrote this file.",
        "",
        "| | Method | " + " | ".join(f"{t} (sim) | {t} (paper)" for t in TABLE2_TASKS) + " |",
        "|---|---|" + "---|---|" * len(TABLE2_TASKS),
    ]
    for variant in TABLE2_VARIANTS:
        row = [VARIANTS[variant].label, variant]
        for task in TABLE2_TASKS:
            entry = entries.get(variant, {}).get(task)
            text = _format(entry)
            if entry is not None and len(entry["seed_means"]) > 1:
                text += " (" + ", ".join(f"{100 * m:.0f}" for m in entry["seed_means"]) + ")"
            row += [text, str(PAPER_TABLE2[variant][task])]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "The paper's orderings, as differences in points (paired bootstrap over the shared trial seeds):", ""]
    for task, pairs in summary["orderings"].items():
        for name, diff in pairs.items():
            low, high = diff["ci95"]
            better, worse = name.split(">")
            lines.append(
                f"- {task}: {VARIANTS[better].label} − {VARIANTS[worse].label} = {100 * diff['mean']:+.1f} "
                f"[{100 * low:+.1f}, {100 * high:+.1f}] (paper {diff['paper']:+d}); share of draws above 0: "
                f"{diff['share_of_draws_above_zero']:.3f}"
            )
            lines[-1] += _with_training_text(diff)
    lines += training_seed_lines(summary.get("training_seeds", {}))
    return "\n".join(lines) + "\n"


def plot_table2(summary: dict, path: Path) -> Path:
    plt = _pyplot()
    figure, axes = plt.subplots(1, len(TABLE2_TASKS), figsize=(10, 3.6), sharey=True)
    for axis, task in zip(axes, TABLE2_TASKS, strict=True):
        labels = [VARIANTS[v].label for v in TABLE2_VARIANTS]
        means, errors = interval_bar_heights([summary["entries"].get(v, {}).get(task) for v in TABLE2_VARIANTS], 100)
        axis.bar(labels, means, yerr=errors, capsize=3, color="#2f6fdf", label="sim (100 test trials)")
        axis.scatter(
            labels, [PAPER_TABLE2[v][task] for v in TABLE2_VARIANTS], marker="_", s=300, color="black", zorder=3
        )
        axis.set_title(f"{task} (black: the paper)")
        axis.set_ylim(0, 105)
    axes[0].set_ylabel("mean score / success (%)")
    return save_figure(figure, path)


# ----------------------------------------------------------------------------------- command line


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "table",
        choices=["table1", "table2", "table3"],
        help="table1 / table2: train and evaluate the cells (Table II's are cells of the same sweep); "
        "table3: tactile prediction quality of the finished cells",
    )
    parser.add_argument("--tasks", nargs="+", default=None, help="default: the table's (six; table2: two)")
    parser.add_argument("--variants", nargs="+", default=None, choices=list(VARIANTS), help="default: the table's")
    parser.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=None,
        help="training seeds of every cell (default: table1 0, and also 1 on WipeVase and InsertPlug; table2 0 1)",
    )
    parser.add_argument("--trials", type=int, default=100, help="test trials per cell (default 100)")
    parser.add_argument("--steps", type=int, default=TrainConfig.steps, help="optimiser steps per cell")
    parser.add_argument(
        "--epochs",
        type=float,
        default=None,
        help="instead of --steps: passes over each task's training windows (5.8 = the default's on WipeVase)",
    )
    parser.add_argument(
        "--start-share",
        type=float,
        default=TrainConfig.start_share,
        help="as in bc.py: share of every epoch drawn from the windows of each episode's first steps",
    )
    parser.add_argument("--preset", default="tiny", choices=list(PRESETS))
    parser.add_argument(
        "--model", type=config_override_argument, action="append", default=None, metavar="KEY=VALUE", help="as in bc.py"
    )
    parser.add_argument(
        "--tokenizer-steps", type=int, default=TrainConfig.tactile_vae_steps, help="steps of each tokenizer VAE"
    )
    parser.add_argument(
        "--precision",
        default="fp32",
        choices=list(PRECISIONS),
        help="training precision of every cell (default fp32, what the committed tables were trained with; "
        "bc.py's default is bf16). Cells of other settings replace the committed cells' JSON: give --results too",
    )
    parser.add_argument("--data-root", default="data", help="datasets live in <data-root>/<task>")
    parser.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="collect DART-style demonstrations (collect.py --action-noise) into <data-root>/<task>-dart<std>-rho<c>",
    )
    parser.add_argument("--noise-correlation", type=float, default=0.8, help="AR(1) coefficient of that noise")
    parser.add_argument("--runs", default="runs/paper", help="run folders (weights) go under here")
    parser.add_argument("--results", default="results/paper", help="tables and cell JSONs go under here")
    parser.add_argument("--summarise", action="store_true", help="only rebuild the table from finished cells")
    parser.add_argument(
        "--rebuild-weights",
        action="store_true",
        help="also retrain finished cells whose weights are not on disk (a fresh clone has none), keeping their "
        "committed scores: what residual_rl.py --tasks all and table3 need",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="cells trained side by side, each with cores/workers threads (2 on 2 cores: ~1.4x the cells per hour)",
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    table2 = args.table == "table2"
    if args.tasks is None:
        args.tasks = list(TABLE2_TASKS if table2 else SURFACE_TASKS + INSERTION_TASKS)
    if args.variants is None:
        args.variants = list(TABLE2_VARIANTS if table2 else TABLE1_VARIANTS)
    if args.seeds is None and table2:
        args.seeds = list(TABLE2_SEEDS)
    for task in args.tasks:
        try:
            vtwam_gym.task_id(task)
        except ValueError as error:
            parser.error(str(error))
    if args.epochs is not None and not args.epochs > 0:
        parser.error(f"--epochs must be positive, got {args.epochs}")
    try:
        action_noise(args)
    except ValueError as error:
        parser.error(str(error))
    if args.workers < 1:
        parser.error(f"--workers must be positive, got {args.workers}")
    if args.trials < PAPER_TRIALS:
        parser.error(f"--trials must be at least {PAPER_TRIALS} (the paper's protocol is the first 20)")
    return args


def run_plan(plan: list[Cell], args: argparse.Namespace, cells_dir: Path, results: Path) -> None:
    """Run every unfinished cell of ``plan``, in order. A cell another worker holds (its lock file under
    ``--runs``) is passed over and looked at again once the others are done, until every cell is finished."""
    waiting = list(plan)
    while waiting:
        passed_over = []
        for cell in waiting:
            path = cells_dir / f"{cell.name}.json"
            finished = _is_finished(path, cell, args)
            if finished and not args.rebuild_weights:
                print(f"[{cell.name}] done ({read_cell(path)['mean']:.3f}), skipped", flush=True)
                continue
            lock = Path(args.runs) / "table1" / f"{cell.name}.lock"
            lock.parent.mkdir(parents=True, exist_ok=True)
            started = time.perf_counter()
            try:
                with process_lock(lock, f"cell {cell.name}"):
                    if finished or _is_finished(path, cell, args):  # (or another worker finished it meanwhile)
                        if args.rebuild_weights:
                            # weights are never committed: retrain a missing run into the folder the JSON names,
                            # without evaluating, so the committed scores stay those of the original run
                            train_cell(cell, args)
                        continue
                    record = run_cell(cell, args, path)
            except LockedError as error:
                print(f"[{cell.name}] {error}; later", flush=True)
                passed_over.append(cell)
                continue
            print(
                f"[{cell.name}] {plan.index(cell) + 1}/{len(plan)}: mean {record['mean']:.3f} {record['ci95']} "
                f"in {(time.perf_counter() - started) / 60:.1f} min",
                flush=True,
            )
            finished = _finished_cells(cells_dir, args)
            summarise_table1(finished, results)
            if any(c["task"] in TABLE2_TASKS and c["variant"] in TABLE2_VARIANTS for c in finished):
                summarise_table2(finished, results)
        if passed_over:
            time.sleep(LOCK_POLL_S)
        waiting = passed_over


def _is_finished(path: Path, cell: Cell, args: argparse.Namespace) -> bool:
    existing = read_cell(path)
    if existing is None:
        return False
    try:
        return existing["settings"] == cell_settings(cell_train_config(cell, args), args.trials)
    except ValueError:  # (--epochs before the task's data exists)
        return False


def run_workers(argv: list[str], workers: int) -> None:
    """Run the same sweep in ``workers`` processes, each with an equal share of the cores' threads; the
    per-cell locks make them take different cells."""
    threads = max(1, (os.cpu_count() or 1) // workers)
    command = [sys.executable, os.path.abspath(__file__), *argv, "--workers", "1"]  # (the last --workers wins)
    environment = os.environ | {"OMP_NUM_THREADS": str(threads)}
    processes = []
    for index in range(workers):
        processes.append(subprocess.Popen(command, env=environment))
        time.sleep(5 if index + 1 < workers else 0)  # the first takes the first cell's lock
    failures = [process.wait() for process in processes]
    if any(failures):
        raise SystemExit(f"reproduce.py: a worker failed (exit codes {failures})")


# ----------------------------------------------------------------------------------- Table III

HELDOUT_EPISODES = 10  # held-out demonstrations per task for Table III
HELDOUT_SEED = 300_000  # their env seeds: never trained on, apart from the test (100000+) and validation (200000+)


def run_table3(args: argparse.Namespace, results: Path) -> dict:
    """Table III: the tactile prediction quality (``vtwam_policy.tactile_eval``) of every finished cell of a
    touch-predicting variant whose weights are still on disk, on ``HELDOUT_EPISODES`` held-out demonstrations per
    task (collected into ``<data-root>/heldout/<task>`` if absent). A cell already measured on the same checkpoint
    is skipped. Writes ``table3/cells/<cell>.json``, ``table3.json`` and ``table3.md``."""
    cells_dir = results / "table3" / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    for cell in _finished_cells(results / "table1" / "cells", args):
        if not predicts_touch(cell["variant"]) or cell["task"] not in args.tasks:
            continue
        name, checkpoint = f"{cell['task']}-{cell['variant']}-s{cell['seed']}", Path(cell["checkpoint"])
        path = cells_dir / f"{name}.json"
        previous = json.loads(path.read_text()) if path.is_file() else {}
        if previous.get("checkpoint") == str(checkpoint):
            continue
        if not checkpoint.is_dir():
            print(f"[{name}] weights {checkpoint} are gone; retrain the cell to measure it", flush=True)
            continue
        data = Path(args.data_root) / "heldout" / cell["task"]
        collect_demonstrations(cell["task"], HELDOUT_EPISODES, data, seed=HELDOUT_SEED, workers=1)
        model = VTWAM.load(checkpoint)
        report = tactile_prediction_quality(model, DemoDataset(data, model.config))
        record = {
            "task": cell["task"],
            "variant": cell["variant"],
            "seed": cell["seed"],
            "checkpoint": str(checkpoint),
            "heldout": {"folder": str(data), "episodes": HELDOUT_EPISODES, "first_seed": HELDOUT_SEED},
            **report,
        }
        _atomic_write(path, lambda temporary, record=record: temporary.write_text(json.dumps(record, indent=2)))
        print(
            f"[{name}] l2 {report['model']['l2']:.4f} (copy {report['copy_current']['l2']:.4f}), cosine "
            f"{report['model']['cosine']:.3f} (copy {report['copy_current']['cosine']:.3f})",
            flush=True,
        )
    records = [json.loads(p.read_text()) for p in sorted(cells_dir.glob("*.json"))]
    _atomic_write(results / "table3.json", lambda temporary: temporary.write_text(json.dumps(records, indent=2)))
    _atomic_write(results / "table3.md", lambda temporary: temporary.write_text(table3_markdown(records)))
    return {"cells": records}


def table3_markdown(records: list[dict]) -> str:
    def pair(entry: dict, metric: str) -> str:
        low, high = entry[f"{metric}_ci95"]
        return (
            f"{entry[metric]:.4f} [{low:.4f}, {high:.4f}]"
            if metric == "l2"
            else f"{entry[metric]:.3f} [{low:.3f}, {high:.3f}]"
        )

    lines = [
        "# Table III in simulation: tactile prediction quality",
        "",
        f"Joint inference mode, every 8th window of {HELDOUT_EPISODES} held-out demonstrations per task (seeds from "
        f"{HELDOUT_SEED}, never trained on); future frames t + 4, 8, 12, 16. Both metrics on the contact deformation "
        "(the field minus the episode's contact-free first frame): l2 = RMS error over every taxel and component "
        "[mm] (lower is better), cosine = mean cosine between predicted and true 3-D taxel vectors where the true "
        "deformation exceeds 0.01 mm (higher is better); 95 % bootstrap intervals over windows. Copy = "
        "copy-the-current-frame (the floor); tokenizer = the model's tactile VAE reconstructing the true future "
        "frames (the ceiling of a prediction in its latent space). `finetune/reproduce.py table3` wrote this file.",
        "",
        "| cell | windows | model l2 ↓ | copy l2 | tokenizer l2 | model cosine ↑ | copy cosine | tokenizer cosine |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        model, copy, tokenizer = r["model"], r["copy_current"], r["tokenizer_reconstruction"]
        lines.append(
            f"| {r['task']}-{r['variant']}-s{r['seed']} | {r['windows']} | {pair(model, 'l2')} | {pair(copy, 'l2')} | "
            f"{pair(tokenizer, 'l2')} | {pair(model, 'cosine')} | {pair(copy, 'cosine')} | "
            f"{pair(tokenizer, 'cosine')} |"
        )
    lines += ["", "Per future offset (model / copy), l2 [mm] and cosine:", ""]
    for r in records:
        per = [
            f"t+{k}: {r['model']['l2_per_offset'][str(k)]:.4f} / {r['copy_current']['l2_per_offset'][str(k)]:.4f}, "
            f"{r['model']['cosine_per_offset'][str(k)]:.3f} / {r['copy_current']['cosine_per_offset'][str(k)]:.3f}"
            for k in r["offsets"]
        ]
        lines.append(f"- {r['task']}-{r['variant']}-s{r['seed']}: " + "; ".join(per))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    results = Path(args.results)
    if args.table == "table3":
        summary = run_table3(args, results)
        print((results / "table3.md").read_text())
        return summary
    cells_dir = results / "table1" / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    if not args.summarise:
        if args.workers > 1:
            run_workers(argv, args.workers)
        else:
            run_plan(table1_cells(args.tasks, args.variants, args.seeds), args, cells_dir, results)
    finished = _finished_cells(cells_dir, args)
    summary = summarise_table1(finished, results)
    if args.table == "table2":
        summary = summarise_table2(finished, results)
        print((results / "table2.md").read_text())
        return summary
    print(table1_markdown(summary))
    return summary


def _finished_cells(cells_dir: Path, args: argparse.Namespace) -> list[dict]:
    """Every finished cell run with this command's settings (any task, variant and seed): a sweep over a
    part of the table rebuilds the whole table, and cells of other settings (a smoke run) are left out."""
    cells = []
    for path in sorted(cells_dir.glob("*.json")):
        cell = read_cell(path)
        if cell is None or cell["task"] not in PAPER_TABLE1["vtwam"] or cell["variant"] not in VARIANTS:
            continue
        if _is_finished(path, Cell(cell["task"], cell["variant"], cell["seed"]), args):
            cells.append(cell)
    return cells


if __name__ == "__main__":
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", torch.get_num_threads())))
    main()
