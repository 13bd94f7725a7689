"""Where the insertion goes, read from the frozen VT-WAM's own visual tokens: an input for the residual policy.

The insertion bases fail before touch matters: the plug descends where the socket usually is, not where this
episode's socket is (results/paper/README.md). Their visual tokenizer keeps the socket (a linear probe of the
anchor latents predicts the expert's first moves, R² > 0.8); the policy does not read it, and a residual that
sees only proprio, touch and the base action cannot localise the socket at all.

:class:`VisualTargetProbe` is that reader, made an observation: a ridge regression from the base's visual tokens
of the current wrist frame (``model.encode_visual``, (1024,) for the tiny preset) to the **seat offset**, the
lateral move [mm] from the TCP now to where the expert's TCP ends the demonstration
(:func:`seat_offsets_mm`). Its labels come from the demonstrations' own proprio (no simulator state): the final
TCP of a successful insertion is the seated position, and the grasp offset between TCP and tool tip cancels in
the difference. At deployment it reads only the camera.

:class:`VisualTargetObservation` adds it to a residual environment's observation as ``visual_target`` (2,)
float32 [mm], world x and y; the residual actor then reads it beside proprio, touch and the base action
(``ResidualConfig.visual_target``).

The probe is fitted once per residual run from the base's training demonstrations (:func:`fit_probe`) and
saved in the run folder (``visual_target_probe.npz`` plus the cross-validated report in ``.json``), written
atomically and validated on load.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from vtwam_policy.model import VTWAM, _atomic_write

#: tasks whose demonstrations end where the task is done (the seat), so the final TCP is a target
SEAT_TASKS: tuple[str, ...] = ("InsertPlug", "InsertTube")
OBS_KEY = "visual_target"
PROBE_FILE = "visual_target_probe.npz"
REPORT_FILE = "visual_target_probe.json"
DEFAULT_RIDGE = 1e-3  # relative to the features' mean variance; the best of 1e-3, 1e-2, 1e-1 on InsertPlug
DEFAULT_FRAME_STRIDE = 2  # every second frame of every demonstration (~9 000 frames on InsertPlug)


def seat_offsets_mm(proprio: np.ndarray) -> np.ndarray:
    """The seat offset of every row of one demonstration's ``proprio`` (T, 17) (TCP position [m] first):
    ``(tcp_xy[-1] - tcp_xy[t]) · 1000``, (T, 2) float64 [mm]."""
    proprio = np.asarray(proprio, np.float64)
    if proprio.ndim != 2 or proprio.shape[1] < 2:
        raise ValueError(f"proprio must be (T, >=2), got {proprio.shape}")
    return (proprio[-1, :2] - proprio[:, :2]) * 1000.0


def visual_features(model: VTWAM, frames: np.ndarray | torch.Tensor) -> np.ndarray:
    """The base's visual tokens of uint8 wrist frames (N, H, W, 3), flattened: (N, D) float64."""
    frames = torch.as_tensor(np.asarray(frames))
    if frames.ndim != 4 or frames.dtype != torch.uint8:
        raise ValueError(f"frames must be uint8 (N, H, W, 3), got {tuple(frames.shape)} {frames.dtype}")
    with torch.no_grad():
        return model.encode_visual(frames[:, None]).flatten(1).double().numpy()


@dataclass
class VisualTargetProbe:
    """``features (N, D) -> seat offset (N, 2) [mm]``: ``(features - mean) @ weights + offset``."""

    mean: np.ndarray  # (D,)
    weights: np.ndarray  # (D, 2)
    offset: np.ndarray  # (2,)

    def __post_init__(self) -> None:
        self.mean, self.weights, self.offset = (np.asarray(a, np.float64) for a in (self.mean, self.weights,
                                                                                     self.offset))
        dim = self.mean.shape[0] if self.mean.ndim == 1 else -1
        if dim <= 0 or self.weights.shape != (dim, 2) or self.offset.shape != (2,):
            raise ValueError(f"probe arrays must be mean (D,), weights (D, 2), offset (2,); got "
                             f"{self.mean.shape}, {self.weights.shape}, {self.offset.shape}")
        if not all(np.isfinite(a).all() for a in (self.mean, self.weights, self.offset)):
            raise ValueError("probe arrays must be finite")

    @property
    def feature_dim(self) -> int:
        return int(self.mean.shape[0])

    def predict(self, features: np.ndarray) -> np.ndarray:
        features = np.asarray(features, np.float64)
        if features.ndim != 2 or features.shape[1] != self.feature_dim:
            raise ValueError(f"features must be (N, {self.feature_dim}), got {features.shape}")
        return (features - self.mean) @ self.weights + self.offset

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)

        def write(temporary: Path) -> None:
            with open(temporary, "wb") as file:
                np.savez(file, mean=self.mean, weights=self.weights, offset=self.offset)

        _atomic_write(path, write)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, feature_dim: int | None = None) -> VisualTargetProbe:
        """The probe saved at ``path``; ValueError naming the file if it is damaged or, with ``feature_dim``,
        fitted to another model's tokens."""
        try:
            with np.load(path) as arrays:
                probe = cls(arrays["mean"], arrays["weights"], arrays["offset"])
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise ValueError(f"cannot read the visual-target probe {path}: {error}") from error
        if feature_dim is not None and probe.feature_dim != feature_dim:
            raise ValueError(f"the visual-target probe {path} reads {probe.feature_dim} features, the base's visual "
                             f"tokens have {feature_dim}: it was fitted to another model")
        return probe


def ridge_fit(features: np.ndarray, targets: np.ndarray, ridge: float) -> VisualTargetProbe:
    """Ridge regression on centred features, the penalty ``ridge · N · mean feature variance``."""
    mean, offset = features.mean(0), targets.mean(0)
    centred = features - mean
    penalty = ridge * len(centred) * centred.var(0).mean()
    gram = centred.T @ centred + penalty * np.eye(centred.shape[1])
    return VisualTargetProbe(mean, np.linalg.solve(gram, centred.T @ (targets - offset)), offset)


def held_out_predictions(features: np.ndarray, targets: np.ndarray, groups: np.ndarray, ridge: float) -> np.ndarray:
    """Cross-validated :func:`ridge_fit` predictions: each group's rows predicted by a fit on all other groups
    (``groups`` (N,), e.g. whole episodes, so that no episode is on both sides of a fold); (N, 2)."""
    predicted = np.zeros_like(targets, dtype=np.float64)
    for group in np.unique(groups):
        held_out = groups == group
        predicted[held_out] = ridge_fit(features[~held_out], targets[~held_out], ridge).predict(features[held_out])
    return predicted


def demonstration_features(model: VTWAM, dataset, frame_stride: int = DEFAULT_FRAME_STRIDE):
    """``(features (N, D), seat offsets (N, 2) [mm], episode index (N,))`` over every ``frame_stride``-th frame
    of every demonstration of ``dataset`` (a :class:`~vtwam_policy.data.DemoDataset`)."""
    features, targets, episodes = [], [], []
    for index in range(dataset.num_episodes):
        episode = dataset.episode(index)
        proprio = episode["proprio"].numpy()
        rows = np.arange(0, proprio.shape[0], frame_stride)
        features.append(visual_features(model, episode["wrist_rgb"][rows]))
        targets.append(seat_offsets_mm(proprio)[rows])
        episodes.append(np.full(len(rows), index))
    return np.concatenate(features), np.concatenate(targets), np.concatenate(episodes)


def fit_probe(model: VTWAM, dataset, ridge: float = DEFAULT_RIDGE, folds: int = 5,
              frame_stride: int = DEFAULT_FRAME_STRIDE) -> tuple[VisualTargetProbe, dict[str, Any]]:
    """Fit the probe on all of ``dataset``'s demonstrations, and report how well it does on demonstrations it
    did not see: ``folds``-fold cross-validation over whole episodes (episode ``i`` in fold ``i % folds``).

    The report: frames, episodes, per axis the held-out R² and mean absolute error [mm], and the median error
    [mm] of the 2-D offset by how far the seat is (``error_by_distance_mm``)."""
    features, targets, episodes = demonstration_features(model, dataset, frame_stride)
    folds = min(folds, dataset.num_episodes)
    if folds < 2:
        raise ValueError(f"the visual-target probe needs at least 2 demonstrations, got {dataset.num_episodes}")
    predicted = held_out_predictions(features, targets, episodes % folds, ridge)
    return ridge_fit(features, targets, ridge), probe_report(predicted, targets, dataset.num_episodes, folds, ridge)


def probe_report(predicted: np.ndarray, targets: np.ndarray, episodes: int, folds: int, ridge: float) -> dict:
    """Held-out quality of seat-offset predictions (N, 2) [mm] against their targets (N, 2)."""
    from vtwam_policy.stats import r_squared

    report: dict[str, Any] = {"frames": int(len(targets)), "episodes": int(episodes), "folds": folds, "ridge": ridge}
    for axis, name in enumerate("xy"):
        report[name] = {"target_std_mm": float(targets[:, axis].std()),
                        "r2": r_squared(predicted[:, axis], targets[:, axis]),
                        "mae_mm": float(np.abs(predicted[:, axis] - targets[:, axis]).mean())}
    distance, error = np.linalg.norm(targets, axis=1), np.linalg.norm(predicted - targets, axis=1)
    report["error_by_distance_mm"] = [
        {"distance_mm": [low, high], "frames": int(inside.sum()), "median_error_mm": float(np.median(error[inside]))}
        for low, high in ((0, 3), (3, 10), (10, 20), (20, 1000))
        if (inside := (distance >= low) & (distance < high)).any()
    ]
    return report


def base_training_data(base: str | os.PathLike) -> Path:
    """The demonstration folder a base VT-WAM was trained on (its run's ``config.json``; ``base`` a run folder
    or one of its checkpoints)."""
    from vtwam_policy.train import CHECKPOINTS_DIR, read_run_config

    base = Path(base)
    run_dir = base if (base / CHECKPOINTS_DIR).is_dir() else base.parent.parent  # <run>/checkpoints/step_N
    train_config, _, _ = read_run_config(run_dir)
    data = Path(train_config.data)
    if not data.is_dir():
        raise ValueError(f"the base {run_dir} was trained on {data}, which is not here: the visual-target probe "
                         "is fitted on the base's own demonstrations")
    return data


def prepare_probe(model: VTWAM, base: str | os.PathLike, run_dir: str | os.PathLike) -> VisualTargetProbe:
    """The run's probe: read from ``run_dir`` if it is there, else fitted on the base's training demonstrations
    and saved there with its report."""
    from vtwam_policy.data import DemoDataset

    path = Path(run_dir) / PROBE_FILE
    feature_dim = probe_feature_dim(model)
    if path.is_file():
        return VisualTargetProbe.load(path, feature_dim)
    probe, report = fit_probe(model, DemoDataset(base_training_data(base), model.config))
    probe.save(path)
    report_path = Path(run_dir) / REPORT_FILE
    _atomic_write(report_path, lambda p: p.write_text(json.dumps(report, indent=2)))
    return probe


def probe_feature_dim(model: VTWAM) -> int:
    """Size of the flattened visual tokens of one frame of ``model``."""
    side = model.config.image_size
    return visual_features(model, np.zeros((1, side, side, 3), np.uint8)).shape[1]


class VisualTargetObservation(gym.ObservationWrapper):
    """Adds ``visual_target`` (2,) float32 [mm], the probe's seat offset of the current wrist frame, to a Dict
    observation holding ``wrist_rgb``. ``model`` is the frozen base whose visual tokenizer the probe reads."""

    def __init__(self, env: gym.Env, model: VTWAM, probe: VisualTargetProbe) -> None:
        super().__init__(env)
        inner = env.observation_space
        if not isinstance(inner, spaces.Dict) or "wrist_rgb" not in inner.spaces:
            raise ValueError("VisualTargetObservation needs a Dict observation with 'wrist_rgb' (camera on)")
        tokens = probe_feature_dim(model)
        if probe.feature_dim != tokens:
            raise ValueError(f"the probe reads {probe.feature_dim} features, the model's tokens have {tokens}")
        self.model, self.probe = model, probe
        self.observation_space = spaces.Dict(
            {**inner.spaces, OBS_KEY: spaces.Box(-np.inf, np.inf, (2,), np.float32)})

    def observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        features = visual_features(self.model, np.asarray(observation["wrist_rgb"])[None])
        return {**observation, OBS_KEY: self.probe.predict(features)[0].astype(np.float32)}
