"""Residual RL on every task: one resumable sweep over the Table I VT-WAM bases, and its summary.

For each task the base is the task's Table I VT-WAM cell (training seed 0, read from
``results/paper/table1.json``), the residual scale is the task's entry of :data:`TASK_SCALES` (unless one is
given), and the run is an ordinary :func:`~vtwam_policy.residual.train_residual` run folder under
``runs/residual_rl/<task>-<backend>[-<algo>]``: a finished run (its ``eval.json`` exists) is read, a started one
resumed, a missing one started. Each finished run's result files (not its weights) are copied to
``results/residual_rl/<task>/``, and the sweep writes ``results/residual_rl/summary.{json,md,png}``: per task the
base and base + residual on the same disturbed test seeds with 95 % intervals, their paired difference, frames,
wall time and the validation learning curve.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from vtwam_policy.residual import (
    BASE_EVAL_FILE,
    BASE_VALIDATION_FILE,
    CONFIG_FILE,
    CURVE_FILE,
    EVAL_FILE,
    METRICS_FILE,
    PLOT_FILE,
    ResidualConfig,
    changed_settings,
    read_jsonl,
    read_run_config,
    train_residual,
)
from vtwam_policy.visual_target import REPORT_FILE as PROBE_REPORT_FILE

#: residual scale of the arm axes per task (action units; 1 = the command's full step). The surface tasks fail
#: by pressing too hard (results/paper/README.md), and a force correction must outweigh the base's push there.
#: The expert's force rule as a residual (``scripts/residual_capacity.py``, 20 disturbed validation seeds,
#: results/residual_rl/capacity/) lifts the PeelCucumber base from 0.350 to 0.700 at scale 0.1, 0.775 at 0.25
#: and 0.750 at 0.5. On WipeBoard it moves the base only from 0.150 to 0.200 / 0.200 / 0.250: no trial under the
#: rule wipes the whole board (scores 0 or 0.5), which force alone does not fix. On SwipeCard it does not help
#: (0.100 -> 0.050 at every scale), so its 0.25 is a choice, not a measurement: room for a learnt press to
#: outweigh the base. The tasks that fail elsewhere (the insertions' approach) or start high (WipeVase) keep
#: the 0.1 of the first runs.
TASK_SCALES: dict[str, float] = {
    "WipeBoard": 0.25,
    "WipeVase": 0.1,
    "PeelCucumber": 0.25,
    "InsertPlug": 0.25,
    "SwipeCard": 0.25,
    "InsertTube": 0.25,
}
#: the insertion tasks' residual also reads where the insertion seats (the visual-target probe of the base's own
#: tokens, vtwam_policy/visual_target.py) and, with torchrl, starts as a servo toward it. Their bases descend
#: beside the socket (closest approach median 29 mm on InsertPlug's validation seeds), where the reward's lateral
#: term (saturated beyond 5 mm) gives PPO nothing to follow. The servo alone (scripts/residual_capacity.py --rule
#: seat, results/residual_rl/capacity/InsertPlug-seat.json, 20 disturbed validation seeds) brings every trial
#: within 1 mm of the hole axis (median 0.2 mm) and lifts InsertPlug from 0.000 to 0.150 at scale 0.25 and at 0.5;
#: what is left is the last millimetre under the plug, which hides the hole from the camera, and the push.
#: Scale 0.25: 1.25 mm a step, enough to cross ~30 mm before the base reaches the face.
TASK_SEAT_SERVO_GAIN: dict[str, float] = {"InsertPlug": 0.5, "InsertTube": 0.5}
#: files of a run folder that are results (copied to results/residual_rl/<task>/); weights stay in runs/
RESULT_FILES = (CONFIG_FILE, METRICS_FILE, CURVE_FILE, BASE_EVAL_FILE, BASE_VALIDATION_FILE, EVAL_FILE, PLOT_FILE,
                PROBE_REPORT_FILE)
SUMMARY_NAME = "summary"
LEARNERS_NAME = "learners"  # the comparison of learners (PPO, SAC) on the tasks both ran
LOCK_POLL_S = 60.0  # how often a sweep looks again at the runs another sweep holds
#: the sweep's settings beside ResidualConfig's defaults: within the issue's 200 k frames and 1 h per task
SWEEP_DEFAULTS: dict[str, Any] = {"total_frames": 120_000}
#: settings that change how a run ran, not what it computed: a finished run is read whatever they are
FREE_SETTINGS = ("progress", "workers", "eval_every")


def table1_base(task: str, table1_file: Path, seed: int = 0, require_weights: bool = True) -> str:
    """The run folder of ``task``'s Table I VT-WAM cell of training ``seed`` (the base the table reports);
    ``require_weights``: refuse a folder that is not here (not needed to summarise finished runs)."""
    if not table1_file.is_file():
        raise ValueError(f"{table1_file} does not exist: run `python finetune/reproduce.py table1 --variants vtwam` "
                         "first (the residual's bases are its cells)")
    for cell in json.loads(table1_file.read_text())["cells"]:
        if cell["task"] == task and cell["variant"] == "vtwam" and cell["seed"] == seed:
            run_dir = Path(cell["checkpoint"]).parent.parent  # <run>/checkpoints/step_N
            if require_weights and not run_dir.is_dir():
                raise ValueError(
                    f"the Table I VT-WAM cell of {task} lists {cell['checkpoint']}, which is not here (weights are "
                    f"not committed): rebuild it with `python finetune/reproduce.py table1 --tasks {task} "
                    f"--variants vtwam --seeds {seed} --rebuild-weights`"
                )
            return str(run_dir)
    raise ValueError(f"{table1_file} has no finished VT-WAM cell of {task} with training seed {seed}: run "
                     f"`python finetune/reproduce.py table1 --tasks {task} --variants vtwam --seeds {seed}`")


def run_name(config: ResidualConfig) -> str:
    """``<task>-torchrl`` or ``<task>-sb3-<algo>``: the run folder's name."""
    return f"{config.task}{algorithm_suffix(config) or '-torchrl'}"


def algorithm_suffix(config: ResidualConfig) -> str:
    """``""`` for the sweep's default learner (torchrl PPO), else ``-sb3-<algo>``: what tells the results of one
    learner from another's (``results/residual_rl/<task><suffix>/``, ``summary<suffix>.*``)."""
    return "" if config.backend == "torchrl" else f"-{config.backend}-{config.algo}"


def algorithm_label(config: ResidualConfig) -> str:
    """``torchrl PPO`` or ``SB3 SAC``: the learner in a table."""
    return f"{'SB3' if config.backend == 'sb3' else config.backend} {config.algo.upper()}"


def sweep_config(task: str, table1_file: Path, overrides: dict[str, Any],
                 require_weights: bool = True) -> ResidualConfig:
    """The task's run: its Table I base and scale, then ``overrides`` (explicit command-line settings)."""
    base = table1_base(task, table1_file, require_weights=require_weights)
    values = {"task": task, "base": base, "scale": TASK_SCALES[task]} | SWEEP_DEFAULTS
    if task in TASK_SEAT_SERVO_GAIN:
        values["visual_target"] = True
        if overrides.get("backend", ResidualConfig.backend) == "torchrl":  # the servo lives in torchrl's actor
            values["seat_servo_gain"] = TASK_SEAT_SERVO_GAIN[task]
    values |= overrides
    config = ResidualConfig(**values)
    config.validate()
    return config


def run_task(config: ResidualConfig, runs_root: Path) -> Path:
    """Finish ``config``'s run folder under ``runs_root`` (read a finished one, resume a started one); returns it."""
    run_dir = runs_root / run_name(config)
    if (run_dir / EVAL_FILE).is_file():
        check_finished_settings(run_dir, config)
        return run_dir
    train_residual(config, run_dir, resume=(run_dir / CONFIG_FILE).is_file())
    return run_dir


def check_finished_settings(folder: Path, config: ResidualConfig) -> None:
    """ValueError unless the finished run in ``folder`` (a run folder or its copy under results/) ran ``config``:
    its test evaluation is part of its result, so only how it ran (:data:`FREE_SETTINGS`) may differ."""
    changed = changed_settings(read_run_config(folder), config, free=FREE_SETTINGS)
    if changed:
        raise ValueError(f"{folder} finished with other settings (saved, given): {changed}; choose another "
                         "--runs folder or move it away")


def copy_results(run_dir: Path, results_root: Path, name: str) -> Path:
    """Copy the run's result files (not its weights) to ``results_root/<name>/``."""
    target = results_root / name
    target.mkdir(parents=True, exist_ok=True)
    for file_name in RESULT_FILES:
        if (run_dir / file_name).is_file():
            shutil.copy2(run_dir / file_name, target / file_name)
    return target


def summarise(payloads: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The summary of finished runs (``task -> eval.json payload``): per task base and residual on the same test
    seeds with bootstrap intervals and the paired difference, and the means over the tasks."""
    from vtwam_policy.stats import paired_task_draws, percentile_interval

    for task, payload in payloads.items():
        if payload["base"]["seeds"] != payload["residual"]["seeds"]:
            raise ValueError(f"{task}: base and residual were evaluated on different seeds")
    task_runs = {task: {"base": np.asarray([p["base"]["scores"]], float),
                        "residual": np.asarray([p["residual"]["scores"]], float)} for task, p in payloads.items()}
    draws = paired_task_draws(task_runs)
    rows = []
    for task, payload in payloads.items():
        rows.append({
            "task": task,
            **result_row(payload, draws[task]["base"], draws[task]["residual"]),
            "selected_validation_score": payload["selected_validation_score"],
            "base_validation_score": (payload["curve"][0]["base_validation_score"] if payload["curve"] else None),
            "curve": [{"frames": r["frames"], "validation_score": r["validation_score"]} for r in payload["curve"]],
        })
    summary: dict[str, Any] = {"rows": rows}
    if rows:
        tasks = list(payloads)
        base_mean = np.mean([draws[t]["base"] for t in tasks], axis=0)
        residual_mean = np.mean([draws[t]["residual"] for t in tasks], axis=0)
        summary["mean"] = {
            "tasks": tasks,
            "base": float(np.mean([r["base"] for r in rows])),
            "residual": float(np.mean([r["residual"] for r in rows])),
            "improvement_ci95": percentile_interval(residual_mean - base_mean),
        }
    return summary


def result_row(payload: dict[str, Any], base_draws: np.ndarray, residual_draws: np.ndarray) -> dict[str, Any]:
    """One finished run (its eval.json ``payload``) on the test seeds: base and base + residual with 95 % intervals
    from their paired bootstrap draws (the same resampled trials on both), the difference, scale, frames, wall
    time and the selected frames."""
    from vtwam_policy.stats import percentile_interval

    return {
        "trials": payload["base"]["trials"],
        "base": payload["base"]["mean_score"],
        "base_ci95": percentile_interval(base_draws),
        "residual": payload["residual"]["mean_score"],
        "residual_ci95": percentile_interval(residual_draws),
        "improvement": payload["improvement"],
        "improvement_ci95": percentile_interval(residual_draws - base_draws),
        "scale": payload["residual"].get("residual_scale"),
        "inputs": inputs_label(payload),
        "frames": payload["frames"],
        "wall_min": payload["wall_s"] / 60,
        "selected_frames": payload["selected_frames"],
    }


def inputs_label(payload: dict[str, Any]) -> str:
    """What the residual read beyond proprio, touch and the base action: ``touch`` or ``touch + visual target``
    (``, servo 0.5`` where it started as a seat servo); runs from before these settings read ``touch``."""
    settings = payload.get("residual_settings", {})
    label = "touch + visual target" if settings.get("visual_target") else "touch"
    gain = settings.get("seat_servo_gain")
    return label + (f", servo {gain:g}" if gain is not None else "")


def interval_text(value: float, ci: list | tuple, signed: bool = False) -> str:
    """``0.690 [0.615, 0.765]`` (``signed``: ``+0.385 [+0.300, +0.465]``)."""
    form = "{:+.3f}" if signed else "{:.3f}"
    return f"{form.format(value)} [{form.format(ci[0])}, {form.format(ci[1])}]"


def summary_markdown(summary: dict[str, Any]) -> str:
    """The summary as Markdown: one row per task, then the mean over the tasks."""
    if not summary["rows"]:
        return "No residual run has finished yet.\n"
    lines = ["| task | scale | residual reads | base | base + residual | difference | frames | wall (min) | "
             "selected at (validation) |", "|---|---|---|---|---|---|---|---|---|"]
    for row in summary["rows"]:
        lines.append(
            f"| {row['task']} | {row['scale']} | {row.get('inputs', 'touch')} | "
            f"{interval_text(row['base'], row['base_ci95'])} | "
            f"{interval_text(row['residual'], row['residual_ci95'])} | "
            f"{interval_text(row['improvement'], row['improvement_ci95'], signed=True)} | {row['frames']} | "
            f"{row['wall_min']:.0f} | {row['selected_frames']} ({row['selected_validation_score']:.3f}, base "
            f"{row['base_validation_score']}) |")
    if "mean" in summary:
        mean = summary["mean"]
        difference = interval_text(mean["residual"] - mean["base"], mean["improvement_ci95"], signed=True)
        lines += ["", f"Mean over {len(mean['tasks'])} tasks: base {mean['base']:.3f}, base + residual "
                  f"{mean['residual']:.3f}, difference {difference}."]
    trials = sorted({row["trials"] for row in summary["rows"]})
    lines += ["", f"Disturbed test trials ({', '.join(map(str, trials))} per task, seeds 100000+), the same seeds for "
              "base and base + residual; 95 % paired-bootstrap intervals over trials (one training seed each). The "
              "residual is selected on 20 disturbed validation seeds (200000+) every evaluation; frames 0 = the base "
              "(with a seat servo: the servo alone, before any training)."]
    return "\n".join(lines) + "\n"


def plot_summary(summary: dict[str, Any], path: Path) -> Path:
    """Left: base and base + residual per task with their intervals. Right: each task's validation curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vtwam_policy.model import save_figure
    from vtwam_policy.stats import interval_bar_heights

    rows = summary["rows"]
    figure, (bars, curves) = plt.subplots(1, 2, figsize=(12, 4))
    for offset, key, label in ((-0.2, "base", "base (VT-WAM, Table I)"), (0.2, "residual", "base + residual")):
        heights, errors = interval_bar_heights([{"mean": row[key], "ci95": row[f"{key}_ci95"]} for row in rows])
        bars.bar(np.arange(len(rows)) + offset, heights, 0.4, yerr=errors, capsize=3, label=label)
    bars.set_xticks(range(len(rows)), [row["task"] for row in rows], fontsize=8)
    bars.set(ylabel="score (disturbed test trials)", ylim=(0, 1.1), title="residual RL on the Table I bases")
    bars.legend(fontsize=8)
    for row in rows:
        frames = [0] + [point["frames"] for point in row["curve"]]
        scores = [row["base_validation_score"]] + [point["validation_score"] for point in row["curve"]]
        curves.plot(frames, scores, "o-", label=row["task"])
    curves.set(xlabel="frames", ylabel="validation score", ylim=(-0.05, 1.05), title="validation (20 seeds)")
    curves.legend(fontsize=8)
    return save_figure(figure, path)


def write_summary(payloads: dict[str, dict[str, Any]], results_root: Path, suffix: str = "",
                  learner: str = "torchrl PPO") -> dict[str, Any]:
    """Write ``summary<suffix>.{json,md,png}`` under ``results_root`` (``suffix``: :func:`algorithm_suffix`,
    ``learner``: :func:`algorithm_label` of the runs); returns the summary."""
    from vtwam_policy.model import _atomic_write

    summary = summarise(payloads) | {"learner": learner}
    results_root.mkdir(parents=True, exist_ok=True)
    stem = f"{SUMMARY_NAME}{suffix}"
    _atomic_write(results_root / f"{stem}.json", lambda p: p.write_text(json.dumps(summary, indent=2)))
    markdown = f"# Residual RL on the Table I bases ({learner})\n\n" + summary_markdown(summary)
    _atomic_write(results_root / f"{stem}.md", lambda p: p.write_text(markdown))
    if summary["rows"]:
        plot_summary(summary, results_root / f"{stem}.png")
    return summary


def learner_results(results_root: Path) -> list[dict[str, Any]]:
    """Every run copied under ``results_root`` (a ``<name>/`` holding its config.json), finished or not, in folder
    order: ``{"config", "eval"}`` (the eval.json payload, None while the run is unfinished), ``"curve"`` (its
    validation rows) and ``"base_validation"`` (the base's validation score, None if not measured yet)."""
    found = []
    for folder in sorted(path for path in results_root.iterdir() if path.is_dir()):
        if not (folder / CONFIG_FILE).is_file():
            continue
        payload = json.loads((folder / EVAL_FILE).read_text()) if (folder / EVAL_FILE).is_file() else None
        curve = read_jsonl(folder / CURVE_FILE) if (folder / CURVE_FILE).is_file() else []
        base_file = folder / BASE_VALIDATION_FILE
        base = json.loads(base_file.read_text())["mean_score"] if base_file.is_file() else None
        found.append({"config": read_run_config(folder), "eval": payload, "curve": curve, "base_validation": base})
    return found


def _test_row(config: ResidualConfig, payload: dict[str, Any], reference: np.ndarray | None) -> dict[str, Any]:
    """One finished learner on the test seeds (:func:`result_row`), and its residual minus ``reference`` (the first
    learner's), paired trial by trial."""
    from vtwam_policy.stats import bootstrap_mean_interval, paired_task_draws

    runs = {side: np.asarray([payload[side]["scores"]], float) for side in ("base", "residual")}
    draws = paired_task_draws({config.task: runs})[config.task]
    row = {"learner": algorithm_label(config), **result_row(payload, draws["base"], draws["residual"])}
    if reference is not None:
        residual = runs["residual"][0]
        row["minus_first"] = float(residual.mean() - reference.mean())
        row["minus_first_ci95"] = bootstrap_mean_interval(residual - reference)
    return row


def compare_learners(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per task with runs of two or more learners (:func:`learner_results`):

    - ``test``: each finished learner's base and base + residual on the test seeds (95 % bootstrap intervals),
      frames, wall time, and its residual minus the first finished learner's, paired over the shared test seeds.
      A learner tested on other seeds than the first is left out of it (named in ``tested_on_other_seeds``):
      a comparison never stops the sweep that writes it.
      The bases of two runs may differ in their last bits (weights rebuilt by ``reproduce.py
      --rebuild-weights``), so each row keeps its own base.
    - ``validation``: every learner's validation curve (finished or not), so that unfinished runs are compared
      at equal frames too: the base's validation score and ``{frames, validation_score, wall_min}`` rows.
    """
    by_task: dict[str, list[dict[str, Any]]] = {}
    for result in results:
        by_task.setdefault(result["config"].task, []).append(result)
    tasks = []
    for task, runs in by_task.items():
        if len({algorithm_label(run["config"]) for run in runs}) < 2:
            continue
        finished = [run for run in runs if run["eval"] is not None]
        first_seeds = finished[0]["eval"]["residual"]["seeds"] if finished else None
        shared = [run for run in finished if run["eval"]["residual"]["seeds"] == first_seeds]
        test = []
        for run in shared:
            reference = np.asarray(shared[0]["eval"]["residual"]["scores"], float) if test else None
            test.append(_test_row(run["config"], run["eval"], reference))
        validation = [{"learner": algorithm_label(run["config"]), "finished": run["eval"] is not None,
                       "trials": run["config"].eval_trials, "base_validation": run["base_validation"],
                       "curve": [{"frames": row["frames"], "validation_score": row["validation_score"],
                                  "wall_min": row["wall_s"] / 60} for row in run["curve"]]} for run in runs]
        left_out = [algorithm_label(run["config"]) for run in finished if run not in shared]
        tasks.append({"task": task, "test": test, "validation": validation, "tested_on_other_seeds": left_out})
    return {"tasks": tasks}


def comparison_markdown(comparison: dict[str, Any]) -> str:
    """The learners side by side: the finished runs on the test seeds, then every run's validation curve."""
    if not comparison["tasks"]:
        return "No task has runs of two learners yet.\n"
    lines = ["## Test seeds (finished runs)", ""]
    if any(block["test"] for block in comparison["tasks"]):
        lines += ["| task | learner | scale | frames | base | base + residual | difference | vs the first learner | "
                  "wall (min) | selected at |", "|---|---|---|---|---|---|---|---|---|---|"]
        for block in comparison["tasks"]:
            for row in block["test"]:
                versus = (interval_text(row["minus_first"], row["minus_first_ci95"], signed=True)
                          if "minus_first" in row else "–")
                lines.append(f"| {block['task']} | {row['learner']} | {row['scale']} | {row['frames']} | "
                             f"{interval_text(row['base'], row['base_ci95'])} | "
                             f"{interval_text(row['residual'], row['residual_ci95'])} | "
                             f"{interval_text(row['improvement'], row['improvement_ci95'], signed=True)} | {versus} | "
                             f"{row['wall_min']:.0f} | {row['selected_frames']} |")
        for block in comparison["tasks"]:
            if block["tested_on_other_seeds"]:
                lines.append(f"\n{block['task']}: {', '.join(block['tested_on_other_seeds'])} left out, tested on "
                             "other seeds than the first learner.")
        lines += ["", "Disturbed test trials (seeds 100000+), the same seeds for every learner; 95 % bootstrap "
                  "intervals over trials, paired where two columns are compared (one training seed each). \"vs the "
                  "first learner\" is this learner's base + residual minus the first row's, trial by trial."]
    else:
        lines.append("None yet.")
    frames = sorted({point["frames"] for block in comparison["tasks"] for run in block["validation"]
                     for point in run["curve"]})
    lines += ["", "## Validation seeds, at equal frames", "",
              "| task | learner | base | " + " | ".join(f"{f // 1000} k" for f in frames) + " | wall (min) |",
              "|---|---|---|" + "---|" * len(frames) + "---|"]
    for block in comparison["tasks"]:
        for run in block["validation"]:
            scores = {point["frames"]: point["validation_score"] for point in run["curve"]}
            cells = [f"{scores[f]:.3f}" if f in scores else "–" for f in frames]
            wall = f"{run['curve'][-1]['wall_min']:.0f}" if run["curve"] else "–"
            base = "–" if run["base_validation"] is None else f"{run['base_validation']:.3f}"
            name = run["learner"] + ("" if run["finished"] else " (unfinished)")
            lines.append(f"| {block['task']} | {name} | {base} | " + " | ".join(cells) + f" | {wall} |")
    trials = sorted({run["trials"] for block in comparison["tasks"] for run in block["validation"]})
    lines += ["", f"Base + residual on the {' or '.join(map(str, trials))} disturbed validation seeds (200000+) at "
              "each evaluation; \"base\" is the run's base alone on the same seeds. Wall: minutes of the run at its "
              "last evaluation."]
    return "\n".join(lines) + "\n"


def write_comparison(results_root: Path) -> dict[str, Any]:
    """``learners.{json,md}`` under ``results_root``: :func:`compare_learners` of every run copied there."""
    from vtwam_policy.model import _atomic_write

    comparison = compare_learners(learner_results(results_root))
    _atomic_write(results_root / f"{LEARNERS_NAME}.json", lambda p: p.write_text(json.dumps(comparison, indent=2)))
    markdown = "# Residual RL: the learners compared at equal frames\n\n" + comparison_markdown(comparison)
    _atomic_write(results_root / f"{LEARNERS_NAME}.md", lambda p: p.write_text(markdown))
    return comparison


def run_sweep(tasks: list[str], overrides: dict[str, Any], table1_file: Path, runs_root: Path, results_root: Path,
              train: bool = True) -> dict[str, Any]:
    """Run (``train``) or only collect each task's residual run, copy its results, write the summary of the
    finished ones after each task (so a killed sweep leaves the summary of what it finished), and the
    comparison of learners. A task whose run is not finished is left out of the summary (``train=False``).
    The learner (``backend``, ``algo`` in ``overrides``) names the results: ``<task><suffix>/`` and
    ``summary<suffix>.*`` (:func:`algorithm_suffix`)."""
    from vtwam_policy.data import LockedError

    payloads: dict[str, dict[str, Any]] = {}
    learner_config = ResidualConfig(**{key: overrides[key] for key in ("backend", "algo") if key in overrides})
    suffix, learner = algorithm_suffix(learner_config), algorithm_label(learner_config)

    def finished_in_order() -> dict[str, dict[str, Any]]:
        return {task: payloads[task] for task in tasks if task in payloads}

    def write_all() -> dict[str, Any]:
        summary = write_summary(finished_in_order(), results_root, suffix, learner)
        write_comparison(results_root)
        return summary

    waiting = list(tasks)
    while waiting:
        passed_over = []
        for task in waiting:
            config = sweep_config(task, table1_file, overrides, require_weights=train)
            try:
                run_dir = run_task(config, runs_root) if train else runs_root / run_name(config)
            except LockedError as error:  # another sweep trains it: come back once the others are done
                print(f"[{task}] {error}; later", flush=True)
                passed_over.append(task)
                continue
            copied = results_root / f"{task}{suffix}"
            if (run_dir / EVAL_FILE).is_file():
                copy_results(run_dir, results_root, copied.name)
                payloads[task] = json.loads((run_dir / EVAL_FILE).read_text())
                write_all()
            elif not train and (copied / EVAL_FILE).is_file():  # a fresh clone: the committed copy of a run
                check_finished_settings(copied, config)
                payloads[task] = json.loads((copied / EVAL_FILE).read_text())
            elif not train and (run_dir / CONFIG_FILE).is_file():  # started, unfinished: its curve so far
                copy_results(run_dir, results_root, copied.name)
        if passed_over:
            time.sleep(LOCK_POLL_S)
        waiting = passed_over
    return write_all()
