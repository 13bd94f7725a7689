"""Residual RL fine-tuning of a frozen VT-WAM under contact disturbances.

The frozen VT-WAM runs its receding-horizon chunks (a :class:`~vtwam_policy.rollout.ChunkExecutor`: 16-action
chunks, 8 played, then replan) inside :class:`vtwam_gym.wrappers.ResidualActionWrapper`; the agent's action
is the residual, applied as ``clip(base + scale · residual, -1, 1)`` (scale 0.1 by default). The inputs of
the residual policy and of the critic are documented in :mod:`vtwam_policy.actor`. Training uses the task's
dense reward with the standard contact disturbances on (``make(..., disturbance=True)``).

Two backends:

* ``torchrl`` (default): PPO — ``MultiSyncCollector`` over ``workers`` processes (each loads its own copy of
  the frozen base and steps its own environment; a single ``Collector`` when ``workers == 1``), ``GAE``,
  ``ClipPPOLoss`` with an asymmetric critic that sees the privileged simulator state.
* ``sb3``: stable-baselines3 PPO or SAC on the same wrapper (observation filtered to the residual policy's
  inputs; SB3 shares those inputs between actor and critic, so there is no privileged critic). The last layer
  of the SB3 actor is zeroed too, so both backends start exactly at the base policy.

Evaluation (:func:`evaluate_residual`): the paper's protocol of :mod:`vtwam_policy.evaluation` with the
disturbances on — base noise seeded by the trial's seed, deterministic residual. The base is frozen and
deterministic per seed, so it is evaluated once per run on each seed set and that result is reused.

Model selection: PPO on a sparse, noisy score can get worse between evaluations, so the periodic evaluations
run on *validation* seeds ``200000 + i`` and the run keeps the residual that scored best there
(:class:`BestOnValidation`; the zero residual — the base itself — is the first candidate, so a run that finds
nothing better reports the base). The reported result is that residual on the *test* seeds ``100000 + i``,
the seeds every other evaluation in this project reports, which selection never sees.

Run folder::

    config.json                   the ResidualConfig of the run
    metrics.jsonl                 one line per training batch (frames, wall_s, episode return / score, losses)
    curve.jsonl                   one line per validation evaluation (frames, wall_s, validation scores)
    eval_base.json                the base on the test seeds (DESIGN's eval form)
    eval_base_validation.json     the base on the validation seeds
    eval.json                     {"base", "residual", "frames", "wall_s", "selected_frames", "curve"}: base
                                  and the selected residual on the test seeds
    learning_curve.png            training score and validation score against frames, base as a line
    tensorboard/                  the metrics for TensorBoard
    checkpoint/                   LATEST state, swapped in atomically (torchrl: state.pt; sb3: model.zip,
                                  SAC's replay_buffer.pkl, state.json)
    best/                         the selected residual (torchrl: actor.pt; sb3: model.zip) + state.json
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from vtwam_policy.config import reject_unknown_fields
from vtwam_policy.evaluation import (
    EVAL_KEYS,
    EVAL_SEED_BASE,
    VALIDATION_SEED_BASE,
    evaluation_seeds,
    read_eval,
    run_trial,
    write_eval,
)
from vtwam_policy.model import VTWAM, _atomic_write, save_figure
from vtwam_policy.rollout import DEFAULT_EXECUTE_STEPS, ChunkExecutor

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "curve.jsonl"
BASE_EVAL_FILE = "eval_base.json"
BASE_VALIDATION_FILE = "eval_base_validation.json"
BEST_DIR = "best"
EVAL_FILE = "eval.json"
PLOT_FILE = "learning_curve.png"
CHECKPOINT_DIR = "checkpoint"
BACKENDS = ("torchrl", "sb3")
ALGOS = ("ppo", "sac")


@dataclass
class ResidualConfig:
    """Everything that decides what a residual-RL run computes.

    Frames are environment steps (summed over workers). PPO: every ``frames_per_batch`` frames, ``ppo_epochs``
    passes of minibatches of ``minibatch_size`` over the batch. ``eval_every``: frames between evaluations
    (one more at the end). ``max_episode_steps``: shorter episodes (smoke runs only; ``None`` = the task's).
    """

    task: str = "WipeVase"
    base: str = "runs/bc/WipeVase-vtwam"
    backend: str = "torchrl"
    algo: str = "ppo"
    scale: float = 0.1
    gripper_scale: float = 0.0
    total_frames: int = 60_000
    frames_per_batch: int = 2_000
    workers: int = 2
    ppo_epochs: int = 5
    minibatch_size: int = 250
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 1e-3
    critic_coeff: float = 0.5
    max_grad_norm: float = 0.5
    initial_std: float = 0.5
    eval_every: int = 20_000
    eval_trials: int = 20
    test_trials: int = 100
    max_episode_steps: int | None = None
    execute_steps: int = DEFAULT_EXECUTE_STEPS
    seed: int = 0
    #: multiplier of the task's reward that the learner sees (SB3 only; None = the algorithm's default: SAC ×20,
    #: see vtwam_policy.sb3_training.SAC_REWARD_SCALE; PPO ×1, its advantages are normalised per batch)
    reward_scale: float | None = None
    #: SAC only: the actor's initial pre-tanh standard deviation (its log-std layer zeroed, bias log(value)), like
    #: PPO's ``initial_std``; None = SB3's own initialisation (a standard deviation near 1)
    sac_initial_std: float | None = None
    #: insertion tasks: the residual also reads where the insertion seats, from the base's visual tokens
    #: (:mod:`vtwam_policy.visual_target`; the probe is fitted on the base's demonstrations into the run folder)
    visual_target: bool = False
    #: torchrl, with visual_target: the residual's mean starts at a servo toward the visual target, this share of
    #: the offset a step (:class:`~vtwam_policy.actor.SeatServo`; the learnt mean adds to it); None = no servo
    seat_servo_gain: float | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.reward_scale is None:  # stored as a number so that config.json says what the run trained on
            from vtwam_policy.sb3_training import default_reward_scale

            self.reward_scale = default_reward_scale(self.algo)

    def validate(self) -> None:
        import vtwam_gym

        vtwam_gym.task_id(self.task)
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.algo not in ALGOS or (self.backend == "torchrl" and self.algo != "ppo"):
            raise ValueError(f"algo must be one of {ALGOS} (torchrl: ppo only), got {self.algo!r}")
        check_positive_ints(self, ("total_frames", "frames_per_batch", "workers", "ppo_epochs", "minibatch_size",
                                   "eval_every"))
        if self.frames_per_batch % self.workers:
            raise ValueError(f"frames_per_batch ({self.frames_per_batch}) must be a multiple of workers")
        if self.minibatch_size > self.frames_per_batch:
            raise ValueError("minibatch_size must not exceed frames_per_batch")
        for name in ("eval_trials", "test_trials"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
        if self.eval_trials and not self.test_trials:
            raise ValueError("test_trials must be positive when eval_trials is (the selected residual is tested)")
        if not (isinstance(self.gripper_scale, (int, float)) and 0 <= self.gripper_scale <= 2):
            raise ValueError(f"gripper_scale must be a number in [0, 2], got {self.gripper_scale!r}")
        if self.max_episode_steps is not None and self.max_episode_steps <= 0:
            raise ValueError(f"max_episode_steps must be positive or None, got {self.max_episode_steps!r}")
        check_positive_numbers(self, ("scale", "lr", "clip_epsilon", "max_grad_norm", "initial_std", "reward_scale"))
        if not (0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1):
            raise ValueError(f"gamma must be in (0, 1] and gae_lambda in [0, 1], got {self.gamma}, {self.gae_lambda}")
        if self.sac_initial_std is not None:
            if self.algo != "sac":
                raise ValueError(f"sac_initial_std is for SAC only, got {self.sac_initial_std!r} with {self.algo}")
            check_positive_numbers(self, ("sac_initial_std",))
        if not isinstance(self.visual_target, bool):
            raise ValueError(f"visual_target must be true or false, got {self.visual_target!r}")
        if self.visual_target:
            from vtwam_policy.visual_target import SEAT_TASKS

            if vtwam_gym.task_name(vtwam_gym.task_id(self.task)) not in SEAT_TASKS:
                raise ValueError(f"visual_target is for the tasks that end at a seat {SEAT_TASKS}, not {self.task}: "
                                 "its label is where the demonstration ends")
        if self.seat_servo_gain is not None:
            if not (self.visual_target and self.backend == "torchrl"):
                raise ValueError("seat_servo_gain steers toward the visual target in torchrl's actor: it needs "
                                 "visual_target and the torchrl backend")
            check_positive_numbers(self, ("seat_servo_gain",))
        if self.backend == "torchrl" and self.reward_scale != 1.0:
            raise ValueError(f"reward_scale {self.reward_scale} is for the sb3 backend; torchrl's PPO trains on the "
                             "task's reward (its advantages are normalised per batch)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ResidualConfig:
        reject_unknown_fields(cls, values, "residual config fields")
        # Runs saved before these fields existed scaled the gripper like the arm, tested on the validation trial
        # count and trained on the unscaled reward: read them as what they ran, so that --resume does not change
        # them (and a SAC run of before is not resumed on another reward scale).
        values = {"gripper_scale": values.get("scale", cls.scale), "test_trials": values.get("eval_trials",
                  cls.eval_trials), "reward_scale": 1.0} | values
        config = cls(**values)
        config.validate()
        return config


# ----------------------------------------------------------------------------- environments


def load_base(checkpoint: str | os.PathLike, device: str = "cpu") -> VTWAM:
    """The frozen base VT-WAM from a run folder (its newest checkpoint) or a checkpoint folder."""
    from vtwam_policy.train import resolve_checkpoint

    model = VTWAM.load(resolve_checkpoint(checkpoint), map_location=device).to(device)
    return model.eval().requires_grad_(False)


def make_residual_gym_env(
    task: str,
    base: str | os.PathLike | VTWAM,
    scale: float = 0.1,
    privileged: bool = False,
    disturbance: bool = True,
    max_episode_steps: int | None = None,
    execute_steps: int = DEFAULT_EXECUTE_STEPS,
    gripper_scale: float | None = None,
    visual_probe=None,
):
    """``ResidualActionWrapper(gym.make(task, disturbance=...), ChunkExecutor(base), scale)``: the residual
    environment (``base`` a loaded model or a checkpoint / run folder, loaded here). With ``visual_probe`` (a
    :class:`~vtwam_policy.visual_target.VisualTargetProbe`), the task env is first wrapped in
    :class:`~vtwam_policy.visual_target.VisualTargetObservation`, so the observation also holds
    ``visual_target``."""
    import gymnasium as gym

    import vtwam_gym
    from vtwam_gym.wrappers import ResidualActionWrapper

    model = base if isinstance(base, VTWAM) else load_base(base)
    kwargs = {"max_episode_steps": max_episode_steps} if max_episode_steps is not None else {}
    env = gym.make(vtwam_gym.task_id(task), disturbance=disturbance, **kwargs)
    if visual_probe is not None:
        from vtwam_policy.visual_target import VisualTargetObservation

        env = VisualTargetObservation(env, model, visual_probe)  # checks the probe against the model's tokens
    executor = ChunkExecutor(model, execute_steps=execute_steps, instruction=env.unwrapped.instruction)
    return ResidualActionWrapper(env, executor, scale=scale, privileged=privileged, gripper_scale=gripper_scale)


def config_env(config: ResidualConfig, base: str | os.PathLike | VTWAM, privileged: bool = False,
               run_dir: str | os.PathLike | None = None):
    """The residual gym env of a run: :func:`make_residual_gym_env` with the config's task, scales, episode
    length and chunk execution; with ``config.visual_target``, the visual-target probe saved in ``run_dir``
    (:func:`~vtwam_policy.visual_target.prepare_probe` writes it)."""
    model = base if isinstance(base, VTWAM) else load_base(base)
    probe = None
    if config.visual_target:
        from vtwam_policy import visual_target

        if run_dir is None:
            raise ValueError("a visual_target run's env needs its run folder (the probe is saved there)")
        probe = visual_target.VisualTargetProbe.load(Path(run_dir) / visual_target.PROBE_FILE)
    return make_residual_gym_env(config.task, model, config.scale, privileged=privileged,
                                 max_episode_steps=config.max_episode_steps, execute_steps=config.execute_steps,
                                 gripper_scale=config.gripper_scale, visual_probe=probe)


def make_torchrl_env(config: ResidualConfig, run_dir: str | os.PathLike | None = None):
    """One training environment for a collector worker: the residual gym env (privileged state on) in
    torchrl's ``GymWrapper``, reading ``info["score"]``, without the image and raw tactile field (the residual
    and critic do not read them; leaving them out keeps inter-process batches small), with episode returns."""
    from torchrl.envs import Compose, ExcludeTransform, GymWrapper, RewardSum, TransformedEnv

    torch.set_num_threads(1)  # one core per worker; the machine's cores are the workers
    gym_env = config_env(config, config.base, privileged=True, run_dir=run_dir)
    env = GymWrapper(gym_env, device="cpu")
    env.set_info_dict_reader(_score_reader())
    return TransformedEnv(env, Compose(ExcludeTransform("wrist_rgb", "tactile"), RewardSum()))


def _score_reader():
    """torchrl info reader that copies ``info["score"]`` (a Python float) into the TensorDict as ``score`` (1,)."""
    from torchrl.data import Composite, Unbounded
    from torchrl.envs.gym_like import BaseInfoDictReader

    class ScoreReader(BaseInfoDictReader):
        def __call__(self, info_dict, tensordict):
            tensordict.set("score", torch.tensor([float(info_dict.get("score", 0.0))]))
            return tensordict

        @property
        def info_spec(self):
            return Composite(score=Unbounded((1,), dtype=torch.float32), shape=[])

    return ScoreReader()


def observation_dims(env) -> dict[str, int]:
    """Feature size of each vector observation key of a residual gym env."""
    return {key: int(np.prod(space.shape)) for key, space in env.observation_space.spaces.items()
            if key not in ("wrist_rgb", "tactile")}


# ----------------------------------------------------------------------------- evaluation


class _ResidualExecutor:
    """Adapter for :func:`~vtwam_policy.evaluation.run_trial`: ``obs -> residual`` (zero for the base alone),
    with the base executor's replan count."""

    def __init__(self, env, residual_fn=None):
        self.env, self.residual_fn = env, residual_fn

    def reset(self, seed: int) -> None:  # the wrapper resets the base on env.reset(seed)
        pass

    @property
    def replans(self) -> int:
        return self.env.base_policy.replans

    def __call__(self, observation) -> np.ndarray:
        if self.residual_fn is None:
            return np.zeros(7, np.float32)
        return np.asarray(self.residual_fn(observation), np.float32)


def evaluate_residual(env, residual_fn, trials: int, label: str, checkpoint: str | None,
                      progress: bool = False, seed_base: int = EVAL_SEED_BASE) -> dict[str, Any]:
    """Evaluate base (``residual_fn=None``) or base + residual on ``trials`` disturbed seeds from ``seed_base``
    (the test seeds by default; :data:`VALIDATION_SEED_BASE` for model selection).

    ``env``: a :class:`~vtwam_gym.wrappers.ResidualActionWrapper` around a ChunkExecutor base. Returns DESIGN's
    eval form plus ``per_trial`` and ``wall_s``.
    """
    from tqdm import tqdm

    import vtwam_gym

    seeds = evaluation_seeds(trials, seed_base)
    executor = _ResidualExecutor(env, residual_fn)
    started = time.perf_counter()
    records = [run_trial(env, executor, seed)[0] for seed in tqdm(seeds, desc=f"eval {label}", disable=not progress,
                                                                   leave=False)]
    scores = [r["score"] for r in records]
    model = env.base_policy.model
    return {
        "task": env.unwrapped.task_name or vtwam_gym.task_name(env.spec.id),
        "variant": model.config.variant + ("" if residual_fn is None else "+residual"),
        "mode": env.base_policy.mode,
        "trials": trials,
        "seeds": seeds,
        "scores": scores,
        "mean_score": float(np.mean(scores)),
        "disturbance": bool(env.unwrapped.disturbance),
        "checkpoint": checkpoint,
        "residual_scale": env.scale,
        "residual_gripper_scale": env.gripper_scale,
        "execute_steps": env.base_policy.execute_steps,
        "success_rate": float(np.mean([s >= 1.0 for s in scores])),
        "per_trial": records,
        "wall_s": time.perf_counter() - started,
    }


# ----------------------------------------------------------------------------- run folder


class RunLog:
    """metrics.jsonl / curve.jsonl / TensorBoard of a run; on resume, rows past the checkpoint are dropped."""

    def __init__(self, run_dir: Path, frames: int, progress_total: int, progress: bool, desc: str = "residual RL"):
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        self.run_dir = run_dir
        for name in (METRICS_FILE, CURVE_FILE):
            rows = [r for r in read_jsonl(run_dir / name) if r["frames"] <= frames]
            text = "".join(json.dumps(r) + "\n" for r in rows)
            _atomic_write(run_dir / name, lambda p, text=text: p.write_text(text))
        self.writer = SummaryWriter(str(run_dir / "tensorboard"), purge_step=frames + 1)
        self.bar = tqdm(total=progress_total, initial=frames, unit="frame", desc=desc, disable=not progress)

    def metrics(self, row: dict[str, Any]) -> None:
        self._append(METRICS_FILE, row, "train")
        self.bar.n = row["frames"]
        shown = ("episode_score", "episode_return")
        self.bar.set_postfix({k: f"{row[k]:.3g}" for k in shown if row.get(k) is not None})

    def curve(self, row: dict[str, Any]) -> None:
        self._append(CURVE_FILE, row, "eval")

    def _append(self, name: str, row: dict[str, Any], prefix: str) -> None:
        with open(self.run_dir / name, "a") as file:
            file.write(json.dumps(row) + "\n")
        for key, value in row.items():
            if key != "frames" and isinstance(value, (int, float)) and value is not None:
                self.writer.add_scalar(f"{prefix}/{key}", value, row["frames"])
        self.writer.flush()

    def close(self) -> None:
        self.bar.close()
        self.writer.close()


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as error:
                raise ValueError(f"{path} line {number} is not JSON: {error}") from error
    return rows


def prepare_run(config, run_dir: Path, resume: bool) -> None:
    """Write (fresh run) or check (resume) the run's config.json; refuse to overwrite a run by accident.

    ``config``: a dataclass config with ``to_dict()`` / ``from_dict()`` (the saved one is read as its type)."""
    path = run_dir / CONFIG_FILE
    if resume:
        saved = read_run_config(run_dir, type(config))
        # Settings that do not change what is learnt may differ on resume.
        changed = changed_settings(saved, config, free=("progress", "eval_every", "eval_trials", "test_trials",
                                                        "workers"))
        if changed:
            raise ValueError(f"--resume of {run_dir} with changed settings (saved, given): {changed}")
        return
    if path.exists():
        raise ValueError(f"{run_dir} already holds a run; continue it with --resume or choose another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, lambda p: p.write_text(json.dumps(config.to_dict(), indent=2)))


def changed_settings(saved, given, free: tuple[str, ...]) -> dict[str, tuple[Any, Any]]:
    """``{field: (saved value, given value)}`` for every field of two configs (``to_dict()``) that differs,
    the fields in ``free`` left out."""
    given_values = given.to_dict()
    return {k: (v, given_values[k]) for k, v in saved.to_dict().items() if k not in free and given_values[k] != v}


def read_run_config(run_dir: str | os.PathLike, config_class=None):
    """The ``config.json`` of an RL run folder as ``config_class`` (:class:`ResidualConfig` by default; the
    from-scratch runs pass theirs), validated; ValueError naming the file when it cannot be read."""
    config_class = config_class or ResidualConfig
    path = Path(run_dir) / CONFIG_FILE
    try:
        values = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read {config_class.__name__} run config {path}: {error}") from error
    return config_class.from_dict(values)


def check_positive_numbers(config, names: tuple[str, ...]) -> None:
    """ValueError naming the first of ``config``'s fields ``names`` that is not a positive finite number."""
    for name in names:
        value = getattr(config, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def check_positive_ints(config, names: tuple[str, ...]) -> None:
    """ValueError naming the first of ``config``'s fields ``names`` that is not a positive int (bools refused)."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{name} must be a positive int, got {value!r}")


def base_evaluation(env, config: ResidualConfig, run_dir: Path, validation: bool = False) -> dict[str, Any]:
    """The base's evaluation on the test (or validation) seeds, computed once per run and reused."""
    path = run_dir / (BASE_VALIDATION_FILE if validation else BASE_EVAL_FILE)
    trials = config.eval_trials if validation else config.test_trials
    if path.is_file():
        result = read_eval(path)
        if result["trials"] == trials:
            return result
    result = evaluate_residual(env, None, trials, "base (validation)" if validation else "base",
                               config.base, progress=config.progress,
                               seed_base=VALIDATION_SEED_BASE if validation else EVAL_SEED_BASE)
    write_eval(path, result)
    return result


class BestOnValidation:
    """The residual with the best validation score so far, kept in ``run_dir/best/`` (survives ``--resume``).

    The residual at frames 0 is the first candidate: the zero residual (the base itself) with the base's
    validation score, or a non-zero starting residual (a seat servo) with its own (:class:`Validator`); a later
    residual replaces it only by scoring strictly higher.
    """

    def __init__(self, run_dir: Path, base_validation_score: float, write_initial) -> None:
        self.folder = run_dir / BEST_DIR
        state = self.folder / "state.json"
        if state.is_file():
            saved = json.loads(state.read_text())
            self.score, self.frames = float(saved["validation_score"]), int(saved["frames"])
        else:
            self.score, self.frames = float(base_validation_score), 0
            self._save(write_initial)

    def offer(self, frames: int, validation_score: float, write) -> bool:
        """Keep the residual that ``write(folder)`` saves if it beats the best; returns whether it did."""
        if validation_score <= self.score:
            return False
        self.score, self.frames = float(validation_score), int(frames)
        self._save(write)
        return True

    def _save(self, write) -> None:
        def write_all(folder: Path) -> None:
            write(folder)
            (folder / "state.json").write_text(json.dumps({"frames": self.frames, "validation_score": self.score}))

        save_state(self.folder.parent, write_all, name=BEST_DIR)


def finish_run(run_dir: Path, base_eval: dict, residual_eval: dict, frames: int, wall_s: float,
               selection: BestOnValidation, config: ResidualConfig) -> dict[str, Any]:
    """Write eval.json (base and the selected residual on the test seeds, and what the residual read:
    ``residual_settings``) and the learning-curve plot; returns the eval.json payload."""
    missing = [k for k in EVAL_KEYS for e in (base_eval, residual_eval) if k not in e]
    if missing:
        raise ValueError(f"evaluation results lack {sorted(set(missing))}")
    payload = {
        "base": base_eval,
        "residual": residual_eval,
        "frames": int(frames),
        "wall_s": float(wall_s),
        "improvement": residual_eval["mean_score"] - base_eval["mean_score"],
        "selected_frames": selection.frames,
        "selected_validation_score": selection.score,
        "curve": read_jsonl(run_dir / CURVE_FILE),
        "residual_settings": {"visual_target": config.visual_target, "seat_servo_gain": config.seat_servo_gain},
    }
    _atomic_write(run_dir / EVAL_FILE, lambda p: p.write_text(json.dumps(payload, indent=2)))
    plot_learning_curve(run_dir, payload)
    return payload


def plot_learning_curve(run_dir: Path, payload: dict[str, Any]) -> Path:
    """Training-episode score (and return) and validation score against frames, the base's validation score as a
    line, and the test scores of the base and the selected residual as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics, curve = read_jsonl(run_dir / METRICS_FILE), read_jsonl(run_dir / CURVE_FILE)
    figure, (ax_score, ax_return) = plt.subplots(1, 2, figsize=(11, 4))
    train_rows = [r for r in metrics if r.get("episode_score") is not None]
    if train_rows:
        ax_score.plot([r["frames"] for r in train_rows], [r["episode_score"] for r in train_rows], alpha=0.5,
                      label="training episodes (stochastic)")
        ax_return.plot([r["frames"] for r in train_rows], [r["episode_return"] for r in train_rows])
    if curve:
        ax_score.plot([r["frames"] for r in curve], [r["validation_score"] for r in curve], "o-",
                      label="validation: base + residual")
        ax_score.axhline(curve[0]["base_validation_score"], color="k", linestyle="--", label="validation: base")
    ax_score.plot([0], [payload["base"]["mean_score"]], "ks", label="test: base")
    ax_score.plot([payload["selected_frames"]], [payload["residual"]["mean_score"]], "r*", markersize=12,
                  label="test: selected residual")
    ax_score.set(xlabel="frames", ylabel="score", title="score (disturbed)", ylim=(-0.05, 1.05))
    ax_score.legend(fontsize=8)
    ax_return.set(xlabel="frames", ylabel="return", title="training episode return")
    return save_figure(figure, run_dir / PLOT_FILE)


def save_state(run_dir: Path, write, name: str = CHECKPOINT_DIR) -> Path:
    """Write the folder ``run_dir/name`` under a temporary name via ``write(folder)``, then swap it in."""
    final = run_dir / name
    temporary = run_dir / f".tmp-{name}-{os.getpid()}"
    old = run_dir / f".old-{name}-{os.getpid()}"
    shutil.rmtree(temporary, ignore_errors=True)
    temporary.mkdir(parents=True)
    write(temporary)
    if final.exists():
        os.replace(final, old)
    os.replace(temporary, final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def _episode_stats(batch) -> dict[str, float | None]:
    """Mean return and final score of the episodes that ended in ``batch``."""
    done = batch.get(("next", "done")).squeeze(-1)
    if not bool(done.any()):
        return {"episode_return": None, "episode_score": None, "episodes": 0}
    returns = batch.get(("next", "episode_reward")).squeeze(-1)[done]
    scores = batch.get(("next", "score")).reshape(done.shape)[done]
    return {"episode_return": float(returns.mean()), "episode_score": float(scores.float().mean()),
            "episodes": int(done.sum())}


# ----------------------------------------------------------------------------- torchrl PPO


def train_torchrl(config: ResidualConfig, run_dir: Path, resume: bool = False) -> dict[str, Any]:
    """PPO of the residual (torchrl); returns the eval.json payload."""
    from torchrl.collectors import Collector, MultiSyncCollector
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from vtwam_policy.actor import deterministic_residual, make_critic, make_residual_actor

    torch.manual_seed(config.seed)
    eval_env = config_env(config, config.base, privileged=True, run_dir=run_dir)
    dims = observation_dims(eval_env)
    actor = make_residual_actor(dims, initial_std=config.initial_std, seat_servo=seat_servo(config))
    critic = make_critic(dims)
    loss_module = ClipPPOLoss(actor, critic, clip_epsilon=config.clip_epsilon, entropy_coeff=config.entropy_coeff,
                              critic_coeff=config.critic_coeff, normalize_advantage=True)
    advantage = GAE(gamma=config.gamma, lmbda=config.gae_lambda, value_network=critic, average_gae=False)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=config.lr)
    frames, wall_before, next_eval = 0, 0.0, config.eval_every
    state_path = run_dir / CHECKPOINT_DIR / "state.pt"
    if resume and state_path.is_file():
        state = torch.load(state_path, weights_only=False)
        actor.load_state_dict(state["actor"])
        critic.load_state_dict(state["critic"])
        optimizer.load_state_dict(state["optimizer"])
        frames, wall_before, next_eval = state["frames"], state["wall_s"], state["next_eval"]
        torch.set_rng_state(state["torch_rng"])
    started = time.perf_counter()

    def wall() -> float:
        return wall_before + time.perf_counter() - started

    log = RunLog(run_dir, frames, config.total_frames, config.progress)

    def residual_fn(observation):
        return deterministic_residual(actor, observation)

    def write_actor(folder: Path) -> None:
        torch.save(actor.state_dict(), folder / "actor.pt")

    # A servo prior means training does not start at the base: the starting residual is then measured as the
    # selection's first candidate instead of being credited with the base's score.
    start = residual_fn if config.seat_servo_gain is not None else None
    validator = Validator(eval_env, config, run_dir, log, write_actor, start) if config.eval_trials else None

    def evaluate_now() -> dict | None:
        if validator is None:
            return None
        return validator.evaluate(residual_fn, frames, wall(), str(run_dir / CHECKPOINT_DIR))

    def checkpoint() -> None:
        def write(folder: Path) -> None:
            state = {"actor": actor.state_dict(), "critic": critic.state_dict(), "optimizer": optimizer.state_dict(),
                     "frames": frames, "wall_s": wall(), "next_eval": next_eval, "torch_rng": torch.get_rng_state(),
                     "config": config.to_dict()}
            torch.save(state, folder / "state.pt")
        save_state(run_dir, write)

    remaining = config.total_frames - frames
    if remaining > 0:
        env_fn = functools.partial(make_torchrl_env, config, run_dir)
        per_worker = config.frames_per_batch
        if config.workers == 1:
            collector = Collector(env_fn, actor, frames_per_batch=per_worker, total_frames=remaining)
        else:
            collector = MultiSyncCollector([env_fn] * config.workers, actor, frames_per_batch=per_worker,
                                           total_frames=remaining)
        collector.set_seed(config.seed + frames)
        try:
            for batch in collector:
                frames += batch.numel()
                stats = _episode_stats(batch)
                losses = ppo_update(batch, advantage, loss_module, optimizer, config)
                collector.update_policy_weights_()
                log.metrics({"frames": frames, "wall_s": wall(), **stats, **losses,
                             "residual_std": float(actor.module[0].module.log_std.detach().exp().mean())})
                if frames >= next_eval or frames >= config.total_frames:
                    evaluate_now()
                    next_eval = frames + config.eval_every
                checkpoint()
        finally:
            collector.shutdown()
    log.close()
    try:
        if validator is None:
            return {"frames": frames, "wall_s": wall()}
        actor.load_state_dict(torch.load(validator.selection.folder / "actor.pt"))
        return validator.finish(residual_fn, frames, wall())
    finally:
        eval_env.close()


def seat_servo(config: ResidualConfig) -> tuple[float, float] | None:
    """``(gain, step_mm)`` of the run's :class:`~vtwam_policy.actor.SeatServo` (None without one): ``step_mm`` is
    the residual's largest correction a step, the controller's 5 mm times the run's scale."""
    if config.seat_servo_gain is None:
        return None
    from vtwam_gym.control import ControllerLimits

    return config.seat_servo_gain, 1000.0 * ControllerLimits().max_delta_pos * config.scale


class Validator:
    """Periodic validation-seed evaluations of a run with :class:`BestOnValidation` selection, and the final
    test-seed evaluation of the selected residual (shared by both backends).

    ``write_residual(folder)`` saves the current residual into ``folder`` (what the selection keeps).
    ``starting_residual_fn``: where the residual at its initial weights is not zero (a
    :class:`~vtwam_policy.actor.SeatServo` prior), that residual; it is evaluated at frames 0 (a curve row) and is
    the selection's first candidate with its own score. Otherwise the first candidate is the base's score.
    """

    def __init__(self, eval_env, config: ResidualConfig, run_dir: Path, log: RunLog, write_residual,
                 starting_residual_fn=None) -> None:
        self.env, self.config, self.run_dir, self.log = eval_env, config, run_dir, log
        self.base_validation = base_evaluation(eval_env, config, run_dir, validation=True)
        first_score = self.base_validation["mean_score"]
        if starting_residual_fn is not None and not (run_dir / BEST_DIR / "state.json").is_file():
            first_score = self._evaluate(starting_residual_fn, "starting residual (validation)")["mean_score"]
            self.log.curve({"frames": 0, "wall_s": 0.0, "validation_score": first_score,
                            "base_validation_score": self.base_validation["mean_score"], "selected": True})
        self.selection = BestOnValidation(run_dir, first_score, write_residual)
        self.write_residual = write_residual

    def _evaluate(self, residual_fn, label: str) -> dict[str, Any]:
        return evaluate_residual(self.env, residual_fn, self.config.eval_trials, label, None,
                                 progress=self.config.progress, seed_base=VALIDATION_SEED_BASE)

    def evaluate(self, residual_fn, frames: int, wall_s: float, checkpoint: str) -> dict[str, Any]:
        """Evaluate the current residual on the validation seeds, log it, offer it to the selection."""
        result = self._evaluate(residual_fn, "base+residual (validation)") | {"checkpoint": checkpoint}
        selected = self.selection.offer(frames, result["mean_score"], self.write_residual)
        self.log.curve({"frames": frames, "wall_s": wall_s, "validation_score": result["mean_score"],
                        "base_validation_score": self.base_validation["mean_score"], "selected": selected})
        return result

    def finish(self, selected_residual_fn, frames: int, wall_s: float) -> dict[str, Any]:
        """The base and the selected residual (``selected_residual_fn``) on the test seeds -> eval.json."""
        base = base_evaluation(self.env, self.config, self.run_dir)
        test = evaluate_residual(self.env, selected_residual_fn, self.config.test_trials, "selected residual",
                                 str(self.selection.folder), progress=self.config.progress)
        return finish_run(self.run_dir, base, test, frames, wall_s, self.selection, self.config)


def ppo_update(batch, advantage, loss_module, optimizer, config: ResidualConfig) -> dict[str, float]:
    """GAE on the batch (time along its last batch dimension), then ``ppo_epochs`` passes of minibatches."""
    with torch.no_grad():
        advantage(batch)
    data = batch.reshape(-1)
    sums: dict[str, float] = {}
    count = 0
    for _ in range(config.ppo_epochs):
        order = torch.randperm(data.numel())
        for start in range(0, data.numel() - config.minibatch_size + 1, config.minibatch_size):
            minibatch = data[order[start : start + config.minibatch_size]]
            losses = loss_module(minibatch)
            total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
            optimizer.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(loss_module.parameters(), config.max_grad_norm)
            optimizer.step()
            for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "clip_fraction", "kl_approx"):
                if key in losses.keys():
                    sums[key] = sums.get(key, 0.0) + float(losses[key].detach().mean())
            count += 1
    return {key: value / max(1, count) for key, value in sums.items()}


# ----------------------------------------------------------------------------- stable-baselines3


def make_sb3_env(config: ResidualConfig, base: VTWAM, run_dir: str | os.PathLike | None = None):
    """The residual env with its observation filtered to the residual policy's inputs, in SB3's Monitor, as the
    one-env VecEnv SB3 trains on (its reward scaled by ``config.reward_scale``; the Monitor's returns are not).
    Returns ``(scores, monitor, venv)``: the score recorder, the Monitor and the VecEnv."""
    from gymnasium.wrappers import FilterObservation
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from vtwam_policy.actor import residual_input_keys
    from vtwam_policy.sb3_training import with_reward_scale

    scores = EpisodeScores(config_env(config, base, run_dir=run_dir))
    monitor = Monitor(FilterObservation(scores, list(residual_input_keys(observation_dims(scores)))))
    return scores, monitor, with_reward_scale(DummyVecEnv([lambda: monitor]), config.reward_scale)


class EpisodeScores(gym.Wrapper):
    """Records ``info["score"]`` at the end of every episode of the env it wraps (``.scores``)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.scores: list[float] = []

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            self.scores.append(float(info["score"]))
        return observation, reward, terminated, truncated, info


def make_sb3_model(config: ResidualConfig, env, tensorboard_dir: Path):
    """SB3 PPO or SAC with the same network sizes and a zeroed last actor layer (starts at the base)."""
    from stable_baselines3 import PPO, SAC

    from vtwam_policy.actor import DEFAULT_HIDDEN

    common = dict(gamma=config.gamma, learning_rate=config.lr, seed=config.seed, device="cpu", verbose=0,
                  tensorboard_log=str(tensorboard_dir))
    if config.algo == "ppo":
        model = PPO("MultiInputPolicy", env, n_steps=config.frames_per_batch, batch_size=config.minibatch_size,
                    n_epochs=config.ppo_epochs, gae_lambda=config.gae_lambda, clip_range=config.clip_epsilon,
                    ent_coef=config.entropy_coeff, vf_coef=config.critic_coeff, max_grad_norm=config.max_grad_norm,
                    policy_kwargs=dict(net_arch=list(DEFAULT_HIDDEN), log_std_init=math.log(config.initial_std * 0.2)),
                    **common)
        head = model.policy.action_net
    else:
        model = SAC("MultiInputPolicy", env, batch_size=256, learning_starts=min(1000, config.total_frames // 4),
                    buffer_size=max(10_000, config.total_frames), policy_kwargs=dict(net_arch=list(DEFAULT_HIDDEN)),
                    **common)
        head = model.actor.mu
        if config.sac_initial_std is not None:
            with torch.no_grad():
                model.actor.log_std.weight.zero_()
                model.actor.log_std.bias.fill_(math.log(config.sac_initial_std))
    with torch.no_grad():
        head.weight.zero_()
        head.bias.zero_()
    return model


def sb3_residual_fn(model):
    """``obs -> residual`` for evaluation: SB3's deterministic action on the policy's observation keys."""
    keys = list(model.observation_space.spaces)

    def residual(observation):
        action, _ = model.predict({k: observation[k] for k in keys}, deterministic=True)
        return action

    return residual


def train_sb3(config: ResidualConfig, run_dir: Path, resume: bool = False) -> dict[str, Any]:
    """SB3 PPO/SAC of the same residual, learning in chunks of ``eval_every`` frames; returns the eval.json
    payload. One environment (SB3's PPO and SAC step it in this process). A resumed run continues from its
    checkpoint with SAC's replay buffer, reseeded with ``seed + frames``."""
    from stable_baselines3 import PPO, SAC

    from vtwam_policy import sb3_training

    base = load_base(config.base)
    eval_env = config_env(config, base, run_dir=run_dir)
    recorder, monitor, train_env = make_sb3_env(config, base, run_dir)
    algo = {"ppo": PPO, "sac": SAC}[config.algo]
    folder = run_dir / CHECKPOINT_DIR
    frames, wall_before = 0, 0.0
    if resume and sb3_training.has_checkpoint(folder):
        model, frames, wall_before = sb3_training.load_checkpoint(algo, folder, train_env, config.seed)
    else:
        model = make_sb3_model(config, train_env, run_dir / "tensorboard")
    started = time.perf_counter()

    def wall() -> float:
        return wall_before + time.perf_counter() - started

    log = RunLog(run_dir, frames, config.total_frames, config.progress)

    def write_model(folder: Path) -> None:
        model.save(folder / sb3_training.MODEL_FILE)

    def write_checkpoint(target: Path) -> None:
        sb3_training.write_checkpoint(model, target, frames, wall(), config.to_dict())

    validator = Validator(eval_env, config, run_dir, log, write_model) if config.eval_trials else None
    while frames < config.total_frames:
        chunk = min(config.eval_every, config.total_frames - frames)
        model.learn(total_timesteps=chunk, reset_num_timesteps=False)
        frames = int(model.num_timesteps)
        recent_returns, recent_scores = monitor.get_episode_rewards()[-20:], recorder.scores[-20:]
        log.metrics({"frames": frames, "wall_s": wall(),
                     "episode_return": float(np.mean(recent_returns)) if recent_returns else None,
                     "episode_score": float(np.mean(recent_scores)) if recent_scores else None})
        if validator is not None:
            validator.evaluate(sb3_residual_fn(model), frames, wall(), str(folder / sb3_training.MODEL_FILE))
        save_state(run_dir, write_checkpoint)
    train_env.close()
    log.close()
    try:
        if validator is None:
            return {"frames": frames, "wall_s": wall()}
        selected = algo.load(validator.selection.folder / sb3_training.MODEL_FILE, device="cpu")
        return validator.finish(sb3_residual_fn(selected), frames, wall())
    finally:
        eval_env.close()


def train_residual(config: ResidualConfig, run_dir: str | os.PathLike, resume: bool = False) -> dict[str, Any]:
    """Run (or, with ``resume``, continue) residual fine-tuning into ``run_dir``; returns the eval.json payload.

    The run holds the lock file ``<run_dir>.lock`` beside its folder while it trains: a second process asking
    for the same run folder meanwhile gets :class:`~vtwam_policy.data.LockedError` instead of writing into it."""
    from vtwam_policy.data import process_lock

    config.validate()
    run_dir = Path(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with process_lock(run_dir.parent / f"{run_dir.name}.lock", f"the residual run {run_dir}"):
        prepare_run(config, run_dir, resume)
        if config.visual_target:
            from vtwam_policy.visual_target import prepare_probe

            prepare_probe(load_base(config.base), config.base, run_dir)
        trainer = train_torchrl if config.backend == "torchrl" else train_sb3
        return trainer(config, run_dir, resume)
