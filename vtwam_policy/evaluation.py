"""The paper's evaluation protocol, in simulation.

- Trials: ``trials`` (paper: 20) episodes per setting, from fixed seeds. Trial ``i`` resets the
  environment with seed ``EVAL_SEED_BASE + i`` and seeds the policy's sampling noise with the same
  number, so an evaluation is exactly repeatable. The base (100 000) keeps the evaluation scenes
  apart from the demonstration scenes, which are collected from seeds 0, 1, 2, … (a policy is not
  scored on the initial conditions it was trained on).
- Execution: receding horizon (:class:`~vtwam_policy.rollout.ChunkExecutor`: 16-action chunks,
  8 executed, then replan), until the environment ends the episode (success, a dropped tool, or
  the task's step limit).
- Score: the task's ``info["score"]`` at the end of the trial (the paper's metric: {0, 0.5, 1}
  by coverage for surface tasks, {0, 1} for insertion tasks); ``mean_score`` is their mean.
- ``disturbance=True`` turns the environment's standard contact-disturbance set on.

Every evaluation writes ``eval.json`` (DESIGN: ``task, variant, mode, trials, seeds, scores,
mean_score, disturbance, checkpoint``, plus per-trial details) and can write an mp4 video of
one trial rendered with both tactile panels.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from vtwam_policy.config import variant_flags
from vtwam_policy.model import VTWAM, _atomic_write
from vtwam_policy.rollout import DEFAULT_EXECUTE_STEPS, ChunkExecutor
from vtwam_policy.video import write_video

EVAL_SEED_BASE = 100_000
VALIDATION_SEED_BASE = 200_000  # model selection (residual RL) uses these, never the reported test seeds
EVAL_FILE = "eval.json"
EVAL_KEYS = ("task", "variant", "mode", "trials", "seeds", "scores", "mean_score", "disturbance", "checkpoint")
#: task measures whose best value over a trial its record keeps (how close a failed trial came):
#: info key -> (record key, min or max)
TRIAL_EXTREMES = {
    "lateral_error": ("closest_lateral_error", min),  # insertion: pin / tube axis from the hole axis [m]
    "insertion_depth": ("deepest_insertion", max),  # insertion: tip below the socket face [m]
    "swipe_progress": ("best_swipe_progress", max),  # SwipeCard: fraction of the slot read
    "depth_mm": ("deepest_peel_mm", max),  # PeelCucumber: blade depth [mm]
}
VIDEO_FRAME_STRIDE = 1  # render every control step: a 30 fps video of the 30 Hz episode


def default_mode(variant: str) -> str:
    """Inference mode of an evaluation unless one is asked for: ``visual_cache``, except for variants
    whose tactile and action tokens attend to future vision (``sym``), which run ``joint``
    (:attr:`VariantFlags.default_mode <vtwam_policy.config.VariantFlags.default_mode>`)."""
    return variant_flags(variant).default_mode


def evaluation_seeds(trials: int, seed_base: int = EVAL_SEED_BASE) -> list[int]:
    """The fixed seeds of an evaluation of ``trials`` trials (``seed_base``: the test seeds by default)."""
    if not isinstance(trials, int) or isinstance(trials, bool) or trials <= 0:
        raise ValueError(f"trials must be a positive int, got {trials!r}")
    return [seed_base + i for i in range(trials)]


def run_trial(env, executor: ChunkExecutor, seed: int, record_video: bool = False) -> tuple[dict, list]:
    """One episode of the policy from ``seed``; returns its record and (if asked) rendered frames."""
    observation, info = env.reset(seed=seed)
    executor.reset(seed)
    frames = [env.render()] if record_video else []
    steps, terminated, truncated = 0, False, False
    extremes: dict[str, float] = {}
    while not (terminated or truncated):
        observation, _, terminated, truncated, info = env.step(executor(observation))
        steps += 1
        _track_extremes(extremes, info)
        if record_video and steps % VIDEO_FRAME_STRIDE == 0:
            frames.append(env.render())
    record = {
        "seed": int(seed),
        "score": float(info["score"]),
        "coverage": float(info["coverage"]) if info.get("coverage") is not None else None,
        "steps": steps,
        "replans": executor.replans,
        "tool_dropped": bool(info.get("tool_dropped", False)),
        "physics_unstable": bool(info.get("physics_unstable", False)),
        **extremes,
    }
    return record, frames


def _track_extremes(extremes: dict[str, float], info: dict) -> None:
    """Fold one step's task measures into the trial's best values (:data:`TRIAL_EXTREMES`)."""
    for key, (name, better) in TRIAL_EXTREMES.items():
        value = info.get(key)
        if value is not None:
            value = float(value)
            extremes[name] = value if name not in extremes else better(extremes[name], value)


def evaluate_policy(
    model: VTWAM,
    task: str,
    trials: int = 20,
    mode: str | None = None,
    disturbance: bool = False,
    execute_steps: int = DEFAULT_EXECUTE_STEPS,
    checkpoint: str | None = None,
    video_path: str | os.PathLike | None = None,
    max_episode_steps: int | None = None,
    progress: bool = True,
    seed_base: int = EVAL_SEED_BASE,
) -> dict[str, Any]:
    """Evaluate ``model`` on ``task`` by the protocol above; returns the ``eval.json`` payload.

    ``mode``: default :func:`default_mode`. ``video_path``: write trial 0 there as a video (mp4, or GIF by
    the suffix; :func:`write_video`).
    ``max_episode_steps`` shortens the episodes (for smoke tests only; results with it are not the
    paper's protocol). ``seed_base``: the first trial's seed, the test seeds by default;
    :data:`VALIDATION_SEED_BASE` for model selection.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    mode = mode or default_mode(model.config.variant)
    import gymnasium as gym
    from tqdm import tqdm

    import vtwam_gym

    env_id = vtwam_gym.task_id(task)
    seeds = evaluation_seeds(trials, seed_base)
    kwargs = {"max_episode_steps": max_episode_steps} if max_episode_steps is not None else {}
    env = gym.make(env_id, render_mode="rgb_array", disturbance=disturbance, **kwargs)
    executor = ChunkExecutor(model, mode=mode, execute_steps=execute_steps, instruction=env.unwrapped.instruction)
    records, started = [], time.perf_counter()
    try:
        for index, seed in enumerate(tqdm(seeds, desc=f"eval {model.config.variant}", disable=not progress)):
            record, frames = run_trial(env, executor, seed, record_video=index == 0 and video_path is not None)
            records.append(record)
            if frames:
                write_video(frames, video_path, fps=env.metadata["render_fps"] / VIDEO_FRAME_STRIDE)
    finally:
        env.close()
    scores = [r["score"] for r in records]
    return {
        "task": vtwam_gym.task_name(env_id),
        "variant": model.config.variant,
        "mode": mode,
        "trials": trials,
        "seeds": seeds,
        "scores": scores,
        "mean_score": float(np.mean(scores)),
        "disturbance": bool(disturbance),
        "checkpoint": checkpoint,
        "env_id": env_id,
        "execute_steps": execute_steps,
        "max_episode_steps": max_episode_steps,
        "success_rate": float(np.mean([s >= 1.0 for s in scores])),
        "per_trial": records,
        "video": str(video_path) if video_path is not None else None,
        "wall_s": time.perf_counter() - started,
    }


def write_eval(path: str | os.PathLike, result: dict[str, Any]) -> Path:
    """Write an evaluation result as JSON, atomically, after checking it has DESIGN's keys."""
    missing = [key for key in EVAL_KEYS if key not in result]
    if missing:
        raise ValueError(f"evaluation result lacks {missing}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, lambda temporary: temporary.write_text(json.dumps(result, indent=2)))
    return path


def read_eval(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate an ``eval.json`` (ValueError naming the file and what is wrong)."""
    path = Path(path)
    try:
        result = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read evaluation file {path}: {error}") from error
    missing = [key for key in EVAL_KEYS if key not in result]
    if missing:
        raise ValueError(f"evaluation file {path} lacks {missing}")
    if len(result["scores"]) != result["trials"] or len(result["seeds"]) != result["trials"]:
        raise ValueError(f"evaluation file {path}: scores/seeds do not match trials={result['trials']}")
    return result
