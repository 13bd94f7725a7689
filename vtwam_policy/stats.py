"""Uncertainty of evaluation results: intervals for one score list, and paired bootstrap draws for tables.

An evaluation gives each trial a score in [0, 1] ({0, 0.5, 1} for the surface tasks, {0, 1} for
insertion). A mean over trials is reported with a 95 % percentile-bootstrap interval (valid for any
score set); a success rate (score 1) with a Wilson interval.

Tables compare variants on the same trial seeds (trial ``i`` of every variant starts from the same
scene), so their bootstrap resamples trial indices once per task and applies them to every variant:
a difference between variants is then measured without the scene-to-scene variance they share. Tasks
are resampled independently. Runs of several training seeds of one cell are averaged within each
resample; their spread is reported beside the interval, which covers trial noise only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

RESAMPLES = 10_000
LEVEL = 0.95


def r_squared(predicted: np.ndarray, target: np.ndarray) -> float:
    """Coefficient of determination of ``predicted`` against ``target`` (1-D): 1 − SSE / total sum of squares."""
    return float(1.0 - ((predicted - target) ** 2).sum() / max(((target - target.mean()) ** 2).sum(), 1e-12))


def wilson_interval(successes: int, trials: int, level: float = LEVEL) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``successes / trials``."""
    if trials <= 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials > 0, got {successes}/{trials}")
    z = _normal_quantile(0.5 + level / 2)
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends where the float sum rounds
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def _normal_quantile(probability: float) -> float:
    """Standard normal quantile (inverse CDF) by bisection on ``math.erf``: no scipy needed."""
    low, high = -10.0, 10.0
    for _ in range(100):
        middle = (low + high) / 2
        if 0.5 * (1 + math.erf(middle / math.sqrt(2))) < probability:
            low = middle
        else:
            high = middle
    return (low + high) / 2


def _as_runs(scores: Sequence[float] | Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Scores as a (training runs, trials) float array; one run for a flat list."""
    array = np.asarray(scores, dtype=float)
    if array.ndim == 1:
        array = array[None]
    if array.ndim != 2 or array.shape[1] == 0:
        raise ValueError(f"scores must be (trials,) or (runs, trials) with at least one trial, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("scores hold NaN or inf")
    return array


def bootstrap_draws(runs: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Resampled means (R,) of ``runs`` (S, N) at trial indices (R, N): the mean over runs and drawn trials."""
    return runs[:, indices].mean(axis=(0, 2))


def percentile_interval(draws: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    low, high = np.quantile(draws, [(1 - level) / 2, (1 + level) / 2])
    return float(low), float(high)


def bootstrap_mean_interval(
    scores: Sequence[float] | Sequence[Sequence[float]] | np.ndarray,
    resamples: int = RESAMPLES,
    seed: int = 0,
    level: float = LEVEL,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean score (trials resampled; several runs averaged)."""
    runs = _as_runs(scores)
    indices = np.random.default_rng(seed).integers(runs.shape[1], size=(resamples, runs.shape[1]))
    return percentile_interval(bootstrap_draws(runs, indices), level)


def paired_task_draws(
    task_runs: Mapping[str, Mapping[str, np.ndarray]],
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> dict[str, dict[str, np.ndarray]]:
    """Bootstrap draws of every (task, variant) mean, paired within a task.

    ``task_runs[task][variant]``: scores (S, N) of that cell's training runs on the same N trial seeds.
    Returns draws (R,) per task and variant; within a task every variant uses the same resampled trial
    indices (variants with another trial count get their own draw)."""
    rng = np.random.default_rng(seed)
    draws: dict[str, dict[str, np.ndarray]] = {}
    for task, variants in task_runs.items():
        shared: dict[int, np.ndarray] = {}
        draws[task] = {}
        for variant, scores in variants.items():
            runs = _as_runs(scores)
            trials = runs.shape[1]
            if trials not in shared:
                shared[trials] = rng.integers(trials, size=(resamples, trials))
            draws[task][variant] = bootstrap_draws(runs, shared[trials])
    return draws


def interval_bar_heights(
    entries: Sequence[Mapping | None], scale: float = 1.0
) -> tuple[list[float], list[list[float]]]:
    """Bar heights and asymmetric error bars (the 95 % interval) of entries with ``mean`` and ``ci95``, times
    ``scale`` (100 for %): ``(heights, [below, above])`` for matplotlib's ``bar(..., yerr=)``. A missing entry
    (None) gets a NaN height, which draws no bar."""
    heights = [scale * entry["mean"] if entry else float("nan") for entry in entries]
    errors = [
        [scale * (entry["mean"] - entry["ci95"][0]) if entry else 0.0 for entry in entries],
        [scale * (entry["ci95"][1] - entry["mean"]) if entry else 0.0 for entry in entries],
    ]
    return heights, errors
