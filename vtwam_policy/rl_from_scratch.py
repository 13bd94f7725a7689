"""From-scratch RL baselines: stable-baselines3 SAC and PPO on the state + touch observation with the tool held.

What a user of the environments with an RL library gets without demonstrations: an MLP policy on
:class:`vtwam_gym.wrappers.StateTouchObservation` (proprio, the 14 tactile features and the task's object
state; camera off), acting in the ``hold_tool=True`` space ``Box(-1, 1, (6,))`` (the gripper stays closed on the
tool, so exploration cannot end an episode by dropping it), trained on the task's dense reward. The object state
tells the agent where the socket or the board is, which VT-WAM must read from the wrist camera, so these runs
answer "is the dense reward learnable?", not "is there a deployable visuo-tactile policy?".

Protocol (the same as residual RL, :mod:`vtwam_policy.residual`): every ``eval_every`` frames the deterministic
policy runs ``eval_trials`` episodes on the *validation* seeds ``200000 + i``; the run keeps the policy that
scored best there (:class:`~vtwam_policy.residual.BestOnValidation`), and its result is that policy on
``test_trials`` *test* seeds ``100000 + i``, which neither training nor selection sees. Nominal episodes (no
disturbance) unless ``disturbance`` is set, as in Table I.

Run folder::

    config.json          the ScratchConfig of the run
    metrics.jsonl        one line per ``eval_every`` chunk (frames, wall_s, mean return / score / length of the
                         last 100 training episodes)
    curve.jsonl          one line per validation evaluation (frames, wall_s, validation_score, selected)
    checkpoint/          LATEST model.zip (+ replay_buffer.pkl for SAC) + state.json, swapped in atomically
    best/                the selected policy (model.zip + state.json)
    eval.json            the selected policy on the test seeds (DESIGN's eval form) + frames, wall_s, selection,
                         the validation curve
    learning_curve.png   training and validation score against frames
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vtwam_policy import sb3_training
from vtwam_policy.config import reject_unknown_fields
from vtwam_policy.evaluation import EVAL_KEYS, EVAL_SEED_BASE, VALIDATION_SEED_BASE, evaluation_seeds, run_trial
from vtwam_policy.model import _atomic_write, save_figure
from vtwam_policy.residual import (
    CHECKPOINT_DIR,
    CURVE_FILE,
    EVAL_FILE,
    METRICS_FILE,
    PLOT_FILE,
    BestOnValidation,
    RunLog,
    check_positive_ints,
    check_positive_numbers,
    prepare_run,
    read_jsonl,
    save_state,
)

ALGOS = ("sac", "ppo")
MODE = "state+touch"
#: below any score (scores lie in [0, 1]): the untrained policy is the selection's first candidate, and the
#: first validation evaluation always replaces it
NO_SCORE = -1.0


@dataclass
class ScratchConfig:
    """Everything that decides what a from-scratch run computes.

    Frames are environment steps summed over ``envs`` parallel environments (``SubprocVecEnv`` processes when
    ``envs > 1``). SAC: one replay buffer of ``total_frames``, ``gradient_steps`` updates of ``batch_size`` per
    vector step after ``learning_starts`` frames (updates per frame = ``gradient_steps / envs``). PPO: rollouts
    of ``n_steps`` per environment, ``ppo_epochs`` passes of minibatches of ``batch_size``; SB3 collects whole
    rollouts, so PPO's frames round up to a multiple of ``n_steps · envs`` (per evaluation chunk too).
    """

    task: str = "WipeBoard"
    algo: str = "sac"
    total_frames: int = 500_000
    envs: int = 2
    eval_every: int = 50_000
    eval_trials: int = 20
    test_trials: int = 100
    lr: float = 3e-4
    gamma: float = 0.99
    batch_size: int = 256
    learning_starts: int = 5_000
    gradient_steps: int = 1
    n_steps: int = 1_024
    ppo_epochs: int = 10
    hidden: tuple[int, ...] = (256, 256)
    disturbance: bool = False
    max_episode_steps: int | None = None
    seed: int = 0
    reward_scale: float | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.reward_scale is None:  # the algorithm's default, stored as a number so that config.json says it
            self.reward_scale = sb3_training.default_reward_scale(self.algo)

    def validate(self) -> None:
        import vtwam_gym

        vtwam_gym.task_id(self.task)
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        check_positive_ints(self, ("total_frames", "envs", "eval_every", "eval_trials", "test_trials", "batch_size",
                                   "gradient_steps", "n_steps", "ppo_epochs"))
        if not isinstance(self.learning_starts, int) or self.learning_starts < 0:
            raise ValueError(f"learning_starts must be an int >= 0, got {self.learning_starts!r}")
        for name in ("lr", "gamma"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value <= 1.0):
                raise ValueError(f"{name} must be a number in (0, 1], got {value!r}")
        check_positive_numbers(self, ("reward_scale",))
        if not self.hidden or any(not isinstance(width, int) or width <= 0 for width in self.hidden):
            raise ValueError(f"hidden must be positive layer widths, got {self.hidden!r}")
        if self.max_episode_steps is not None and (not isinstance(self.max_episode_steps, int)
                                                   or self.max_episode_steps <= 0):
            raise ValueError(f"max_episode_steps must be a positive int or None, got {self.max_episode_steps!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ScratchConfig:
        reject_unknown_fields(cls, values, "from-scratch settings")
        values = dict(values)
        # A run saved before the field existed trained on the raw reward: read it as that, so that resuming it
        # with today's default (SAC ×20) is refused instead of mixing two scales in one replay buffer.
        values.setdefault("reward_scale", 1.0)
        if "hidden" in values:
            values["hidden"] = tuple(values["hidden"])
        config = cls(**values)
        config.validate()
        return config


def _make_vec_env(config: ScratchConfig):
    """``envs`` training environments (subprocesses when more than one), each seeded ``seed + rank``, with a
    VecMonitor that keeps every episode's final ``score`` beside its return."""
    import functools

    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    from vtwam_gym.wrappers import make_state_touch_env

    factory = functools.partial(make_state_touch_env, config.task, config.disturbance, config.max_episode_steps)
    vector = (SubprocVecEnv([factory] * config.envs, start_method="spawn") if config.envs > 1
              else DummyVecEnv([factory]))
    vector.seed(config.seed)
    monitored = VecMonitor(vector, info_keywords=("score",))
    return sb3_training.with_reward_scale(monitored, config.reward_scale)


def make_model(config: ScratchConfig, env, tensorboard_dir: Path):
    """SB3 SAC or PPO with the config's sizes (MLP actor and critic of ``hidden`` widths)."""
    from stable_baselines3 import PPO, SAC

    common = dict(learning_rate=config.lr, gamma=config.gamma, seed=config.seed, device="cpu", verbose=0,
                  tensorboard_log=str(tensorboard_dir), policy_kwargs=dict(net_arch=list(config.hidden)))
    if config.algo == "sac":
        return SAC("MlpPolicy", env, buffer_size=config.total_frames, batch_size=config.batch_size,
                   learning_starts=config.learning_starts, train_freq=1, gradient_steps=config.gradient_steps,
                   **common)
    return PPO("MlpPolicy", env, n_steps=config.n_steps, batch_size=config.batch_size, n_epochs=config.ppo_epochs,
               **common)


class _DeterministicPolicy:
    """Adapter for :func:`~vtwam_policy.evaluation.run_trial`: SB3's deterministic action per observation."""

    replans = 0

    def __init__(self, model) -> None:
        self.model = model

    def reset(self, seed: int) -> None:
        pass

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(observation, deterministic=True)
        return action


def evaluate_scratch(env, model, config: ScratchConfig, trials: int, seed_base: int,
                     checkpoint: str | None) -> dict[str, Any]:
    """``trials`` episodes of the deterministic policy from the seeds ``seed_base + i``: DESIGN's eval form plus
    ``per_trial``, ``success_rate`` and ``wall_s``."""
    from tqdm import tqdm

    seeds = evaluation_seeds(trials, seed_base)
    policy = _DeterministicPolicy(model)
    started = time.perf_counter()
    label = "validation" if seed_base == VALIDATION_SEED_BASE else "test"
    records = [run_trial(env, policy, seed)[0]
               for seed in tqdm(seeds, desc=f"eval {config.algo} ({label})", disable=not config.progress,
                                leave=False)]
    scores = [record["score"] for record in records]
    return {
        "task": config.task,
        "variant": f"{config.algo}-scratch",
        "seed": config.seed,
        "mode": MODE,
        "trials": trials,
        "seeds": seeds,
        "scores": scores,
        "mean_score": float(np.mean(scores)),
        "disturbance": bool(config.disturbance),
        "checkpoint": checkpoint,
        "success_rate": float(np.mean([score >= 1.0 for score in scores])),
        "per_trial": records,
        "wall_s": time.perf_counter() - started,
    }


def _training_episodes(model) -> dict[str, float | None]:
    """Mean return, score and length of the last (up to 100) training episodes SB3 keeps."""
    episodes = list(model.ep_info_buffer)
    if not episodes:
        return {"episode_return": None, "episode_score": None, "episode_length": None}
    return {"episode_return": float(np.mean([e["r"] for e in episodes])),
            "episode_score": float(np.mean([e["score"] for e in episodes])),
            "episode_length": float(np.mean([e["l"] for e in episodes]))}


def train_scratch(config: ScratchConfig, run_dir: str | os.PathLike, resume: bool = False) -> dict[str, Any]:
    """Run (or, with ``resume``, continue from its checkpoint) one from-scratch run into ``run_dir``; returns the
    eval.json payload.

    Each chunk of ``eval_every`` frames ends with: checkpoint, then the validation evaluation, its curve row and
    the selection. A run killed between the two is resumed by evaluating the checkpoint first, so every
    checkpoint is offered to the selection exactly once and ``curve.jsonl`` has one row per checkpoint. A resumed
    run reseeds its environments and SB3's generators with ``seed + frames`` (SB3's ``load`` reseeds them with
    ``seed``, which would replay the first episodes and exploration noise)."""
    from stable_baselines3 import PPO, SAC

    from vtwam_gym.wrappers import make_state_touch_env

    config.validate()
    run_dir = Path(run_dir)
    prepare_run(config, run_dir, resume)
    torch.manual_seed(config.seed)
    algo = {"sac": SAC, "ppo": PPO}[config.algo]
    train_env = _make_vec_env(config)
    eval_env = make_state_touch_env(config.task, config.disturbance, config.max_episode_steps)
    folder = run_dir / CHECKPOINT_DIR
    frames, wall_before = 0, 0.0
    if resume and sb3_training.has_checkpoint(folder):
        model, frames, wall_before = sb3_training.load_checkpoint(algo, folder, train_env, config.seed)
    else:
        model = make_model(config, train_env, run_dir / "tensorboard")
    started = time.perf_counter()

    def wall() -> float:
        return wall_before + time.perf_counter() - started

    def write_model(target: Path) -> None:
        model.save(target / sb3_training.MODEL_FILE)

    def write_checkpoint(target: Path) -> None:
        sb3_training.write_checkpoint(model, target, frames, wall(), config.to_dict())

    log = RunLog(run_dir, frames, config.total_frames, config.progress, desc=f"{config.task} {config.algo}")
    selection = BestOnValidation(run_dir, NO_SCORE, write_model)

    def validate_checkpoint() -> None:
        validation = evaluate_scratch(eval_env, model, config, config.eval_trials, VALIDATION_SEED_BASE,
                                      str(folder / "model.zip"))
        selected = selection.offer(frames, validation["mean_score"], write_model)
        log.curve({"frames": frames, "wall_s": wall(), "validation_score": validation["mean_score"],
                   "selected": selected})

    try:
        if frames and frames not in [row["frames"] for row in read_jsonl(run_dir / CURVE_FILE)]:
            validate_checkpoint()  # killed after its last checkpoint, before that checkpoint's validation
        while frames < config.total_frames:
            chunk = min(config.eval_every, config.total_frames - frames)
            model.learn(total_timesteps=chunk, reset_num_timesteps=False)
            frames = int(model.num_timesteps)
            log.metrics({"frames": frames, "wall_s": wall(), **_training_episodes(model)})
            save_state(run_dir, write_checkpoint)
            validate_checkpoint()
        log.close()
        best = algo.load(selection.folder / "model.zip", device="cpu")
        test = evaluate_scratch(eval_env, best, config, config.test_trials, EVAL_SEED_BASE,
                                str(selection.folder / "model.zip"))
        return finish_scratch_run(run_dir, test, frames, wall(), selection)
    finally:
        train_env.close()
        eval_env.close()


def finish_scratch_run(run_dir: Path, test: dict[str, Any], frames: int, wall_s: float,
                       selection: BestOnValidation) -> dict[str, Any]:
    """Write eval.json (the selected policy on the test seeds + the run's facts) and the learning curve."""
    missing = [key for key in EVAL_KEYS if key not in test]
    if missing:
        raise ValueError(f"evaluation result lacks {missing}")
    payload = {**test, "frames": int(frames), "train_wall_s": float(wall_s), "selected_frames": selection.frames,
               "selected_validation_score": selection.score, "curve": read_jsonl(run_dir / CURVE_FILE)}
    _atomic_write(run_dir / EVAL_FILE, lambda p: p.write_text(json.dumps(payload, indent=2)))
    plot_scratch_curve(run_dir, payload)
    return payload


def read_scratch_result(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """A finished run's eval.json, or None when the run has not finished (ValueError when it is corrupt)."""
    return read_scratch_payload(Path(run_dir) / EVAL_FILE)


def read_scratch_payload(path: str | os.PathLike) -> dict[str, Any] | None:
    """A finished run's result file (its eval.json, or the copy published beside the summary), or None when there
    is none (ValueError when it is corrupt)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        payload = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"cannot read {path}: {error}") from error
    missing = [key for key in (*EVAL_KEYS, "frames", "train_wall_s", "curve") if key not in payload]
    if missing or len(payload["scores"]) != payload["trials"]:
        raise ValueError(f"{path} is not a finished from-scratch run (lacks {missing} or scores != trials)")
    return payload


def plot_scratch_curve(run_dir: Path, payload: dict[str, Any]) -> Path:
    """Training-episode score (stochastic policy) and validation score (deterministic) against frames, with the
    selected policy's test score as a star."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics, curve = read_jsonl(run_dir / METRICS_FILE), read_jsonl(run_dir / CURVE_FILE)
    figure, axis = plt.subplots(figsize=(6, 4))
    rows = [row for row in metrics if row.get("episode_score") is not None]
    axis.plot([r["frames"] for r in rows], [r["episode_score"] for r in rows], alpha=0.6,
              label="training episodes (last 100)")
    axis.plot([r["frames"] for r in curve], [r["validation_score"] for r in curve], "o-", label="validation")
    axis.plot([payload["selected_frames"]], [payload["mean_score"]], "r*", markersize=12,
              label=f"test ({payload['trials']} trials)")
    axis.set(xlabel="frames", ylabel="score", ylim=(-0.05, 1.05),
             title=f"{payload['task']}: {payload['variant']} ({MODE}, hold_tool)")
    axis.legend(fontsize=8)
    return save_figure(figure, run_dir / PLOT_FILE)



# ----------------------------------------------------------------------------- the summary table


def result_cell(result: dict[str, Any], source: str, frames: int | None = None) -> dict[str, Any]:
    """One cell of the summary: mean score with its 95 % bootstrap interval, trials, condition, where from."""
    from vtwam_policy.stats import bootstrap_mean_interval

    scores = [float(score) for score in result["scores"]]
    return {"mean": float(np.mean(scores)), "ci95": bootstrap_mean_interval(scores), "trials": len(scores),
            "scores": scores, "disturbance": bool(result.get("disturbance", False)), "frames": frames,
            "source": source}


def reference_cells(task: str, expert_file: Path, table1_file: Path, residual_root: Path) -> dict[str, dict]:
    """The expert, the Table I VT-WAM base (seed 0) and the residual (its eval.json) of ``task``, where their
    result files exist (missing ones are left out)."""
    import vtwam_gym

    cells: dict[str, dict] = {}
    if expert_file.is_file():
        for row in json.loads(expert_file.read_text())["results"]:
            if vtwam_gym.task_name(row["task"]) == task:
                cells["expert"] = result_cell(row["nominal"], str(expert_file))
    if table1_file.is_file():
        for cell in json.loads(table1_file.read_text())["cells"]:
            if cell["task"] == task and cell["variant"] == "vtwam" and cell["seed"] == 0:
                cells["imitation"] = result_cell(cell, str(table1_file))
    residual_file = residual_root / task / EVAL_FILE
    if residual_file.is_file():
        payload = json.loads(residual_file.read_text())
        cells["residual"] = result_cell(payload["residual"], str(residual_file), frames=payload["frames"])
    return cells


def summarise_scratch(results: list[dict[str, Any]], tasks: list[str], expert_file: Path, table1_file: Path,
                      residual_root: Path) -> dict[str, Any]:
    """Per task: the reference cells and every finished from-scratch run: cell ``<algo>`` for training seed 0
    (the Markdown table's columns), ``<algo>-s<seed>`` for other seeds. ValueError for two runs of one cell."""
    rows = []
    for task in tasks:
        cells = reference_cells(task, expert_file, table1_file, residual_root)
        for result in results:
            if result["task"] == task:
                algo, seed = result["variant"].removesuffix("-scratch"), int(result.get("seed", 0))
                key = algo if seed == 0 else f"{algo}-s{seed}"
                if key in cells:
                    raise ValueError(f"two finished {key} runs of {task}: {cells[key]['source']} and "
                                     f"{result['checkpoint']}")
                cell = result_cell(result, str(result["checkpoint"]), frames=result["frames"])
                cells[key] = cell | {"seed": seed, "train_wall_s": result["train_wall_s"],
                                     "selected_frames": result["selected_frames"]}
        rows.append({"task": task, "cells": cells})
    return {"mode": MODE, "hold_tool": True, "rows": rows}


SUMMARY_COLUMNS = (("expert", "expert"), ("imitation", "VT-WAM (Table I)"), ("residual", "+ residual RL"),
                   ("sac", "SAC from scratch"), ("ppo", "PPO from scratch"))


def summary_markdown(summary: dict[str, Any]) -> str:
    """The summary as a Markdown table: mean [95 % interval] (trials; frames for RL; † = disturbed)."""
    lines = ["| task | " + " | ".join(title for _, title in SUMMARY_COLUMNS) + " |",
             "|---|" + "---|" * len(SUMMARY_COLUMNS)]
    for row in summary["rows"]:
        entries = []
        for key, _ in SUMMARY_COLUMNS:
            cell = row["cells"].get(key)
            if cell is None:
                entries.append("–")
                continue
            low, high = cell["ci95"]
            frames = f", {cell['frames'] / 1000:.0f} k frames" if cell.get("frames") else ""
            dagger = " †" if cell["disturbance"] else ""
            entries.append(f"{cell['mean']:.3f} [{low:.2f}, {high:.2f}] ({cell['trials']}{frames}){dagger}")
        lines.append(f"| {row['task']} | " + " | ".join(entries) + " |")
    lines += ["", "Mean score [95 % bootstrap interval] (trials, environment frames for RL); † disturbed trials, the "
              "rest nominal. From scratch: SB3 with an MLP on the state + touch vector, `hold_tool=True`, the policy "
              "selected on 20 validation seeds (200000+), reported on the test seeds (100000+)."]
    return "\n".join(lines) + "\n"


def plot_summary(summary: dict[str, Any], path: Path) -> Path:
    """Grouped bars per task (the summary's columns) with their 95 % intervals; a missing cell is left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vtwam_policy.stats import interval_bar_heights

    rows = summary["rows"]
    width = 0.8 / len(SUMMARY_COLUMNS)
    figure, axis = plt.subplots(figsize=(11, 4))
    for column, (key, title) in enumerate(SUMMARY_COLUMNS):
        positions = np.arange(len(rows)) + (column - (len(SUMMARY_COLUMNS) - 1) / 2) * width
        heights, errors = interval_bar_heights([row["cells"].get(key) for row in rows])
        axis.bar(positions, heights, width, yerr=errors, capsize=2, label=title)
    axis.set_xticks(range(len(rows)), [row["task"] for row in rows])
    axis.set(ylabel="score", ylim=(0, 1.22), yticks=np.linspace(0, 1, 6),
             title="RL from scratch beside the expert, imitation and residual RL")
    axis.legend(fontsize=8, ncol=len(SUMMARY_COLUMNS), loc="upper center")
    return save_figure(figure, path)
