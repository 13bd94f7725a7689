"""Imitation training of VT-WAM and its baselines on a demonstration dataset.

One entry point, :func:`train`: pretrain and freeze the tokenizers on the dataset's frames, then
encode every stored frame once with them (:mod:`vtwam_policy.latents`), then train the model's
joint flow-matching loss on the cached tokens with the paper's optimiser (AdamW, lr 1e-4, weight
decay 1e-2, linear warmup over the first 5 % of the steps then cosine decay to zero, gradient
clipping at norm 1.0; bf16 mixed precision, as the paper trains: ``TrainConfig.precision``).

Run folder (``out``)::

    config.json               the run: training config, model config, dataset summary, world size
    tokenizers.json           tokenizer pretraining metrics (losses, reconstruction RMSE / PSNR)
    metrics.jsonl             one JSON line per optimiser step (losses averaged over ranks, lr, grad norm)
    loss_curve.png            the loss curves (matplotlib, Agg)
    tensorboard/              the same scalars for TensorBoard
    checkpoints/LATEST        name of the newest complete checkpoint (replaced atomically)
    checkpoints/step_000500/  config.json + model.safetensors (VTWAM.save) + train_state.pt

A checkpoint folder is written under a temporary name and renamed into place, then ``LATEST`` is
replaced; a process killed at any moment leaves the previous checkpoint intact. ``train_state.pt``
holds the step, optimiser and scheduler state, the window sampler's position and every rank's
noise-generator state, so a resumed run takes exactly the steps the uninterrupted run would take
(on CPU with one intra-op thread: bitwise the same losses and weights; several threads may reorder
some reductions and differ in the last bits).

Data parallelism: started by ``torchrun``, every rank reads the rank/world-size environment
variables, joins a process group (gloo on CPU, NCCL on CUDA) and trains a
``DistributedDataParallel`` copy on its own share of each epoch's windows
(:meth:`DemoDataset.epoch_indices`); rank 0 pretrains the tokenizers (DDP broadcasts rank 0's
weights explicitly, buffers included) and writes every file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from vtwam_policy.config import VTWAMConfig, reject_unknown_fields, variant_flags
from vtwam_policy.data import check_start_oversampling
from vtwam_policy.latents import encode_dataset_frames
from vtwam_policy.model import VTWAM, _atomic_write, save_figure
from vtwam_policy.tokenizers import pretrain_tactile_vae, pretrain_visual_vae

RUN_FORMAT_VERSION = 1
RUN_CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
TOKENIZER_METRICS_FILE = "tokenizers.json"
LOSS_PLOT_FILE = "loss_curve.png"
CHECKPOINTS_DIR = "checkpoints"
LATEST_FILE = "LATEST"
TRAIN_STATE_FILE = "train_state.pt"
EMA_DIR = "ema"  # <checkpoint>/ema/: the averaged weights as a model of their own (VTWAM.load reads it)
LOSS_KEYS = ("loss", "loss_v", "loss_t", "loss_a", "loss_avtag")
#: training fields that may change on resume (they do not change what the run computes)
RESUMABLE_CHANGES = ("device", "checkpoint_every", "keep_checkpoints", "progress")
PRECISIONS = ("bf16", "fp32")


@dataclass
class TrainConfig:
    """Everything that decides what a training run computes (plus where it writes).

    Steps count optimiser steps; ``batch_size`` is per rank (the global batch is
    ``batch_size · world_size``). Tokenizer steps are Adam steps of the VAE pretraining
    (batch 64 tactile frames / 32 wrist frames).
    """

    task: str = "WipeVase"
    variant: str = "vtwam"
    preset: str = "tiny"  # model size, VTWAMConfig.preset (tiny, paper)
    model_overrides: dict[str, Any] = dataclasses.field(default_factory=dict)  # VTWAMConfig fields
    data: str = "data/WipeVase"
    demos: int | None = None  # train on the first ``demos`` episodes of ``data``; None: all of them
    steps: int = 3000
    batch_size: int = 16
    lr: float = 1e-4
    weight_decay: float = 1e-2
    warmup_fraction: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0
    tactile_vae_steps: int = 400
    visual_vae_steps: int = 400
    tokenizer_windows: int = 600  # windows whose frames the tokenizers are pretrained on
    # oversample the windows of each episode's first ``start_steps`` steps to ``start_share`` of every epoch
    # (DemoDataset.epoch_indices); 0: every window equally often
    start_steps: int = 16
    start_share: float = 0.0
    checkpoint_every: int = 250
    keep_checkpoints: int = 2
    device: str = "cpu"
    # "bf16": autocast the linear layers to bfloat16 (the paper's mixed precision; weights and optimiser state stay
    # fp32, and so does attention on CPU: mot.attention); "fp32": no autocast. On a CPU with native bf16 dot
    # products (AVX512-BF16 / AMX) bf16 makes a tiny-preset step ~25 % shorter (benchmarks/train_throughput.py);
    # elsewhere it is slower, use fp32
    precision: str = "bf16"
    # exponential moving average of the trained weights (0: none). Kept beside the raw weights: every checkpoint
    # also holds them as a loadable model in <checkpoint>/ema/; bc.py evaluates those when the average is on
    ema_decay: float = 0.0
    progress: bool = True

    def validate(self) -> None:
        variant_flags(self.variant)
        if not isinstance(self.model_overrides, dict):
            raise ValueError(f"model_overrides must be a dict of VTWAMConfig fields, got {self.model_overrides!r}")
        reserved = sorted({"variant", "default_instruction"} & set(self.model_overrides))
        if reserved:
            raise ValueError(
                f"model_overrides cannot set {reserved}: the variant is TrainConfig.variant (--variant) and the "
                "instruction is the dataset's"
            )
        if self.model_config().visual_tokenizer != "small":  # also a ValueError naming a bad preset or field
            raise ValueError(
                "training with the Wan2.2 VAE is not wired up yet (it needs a local weights path); "
                "train the paper-sized backbone on the small VAE: --preset paper --model visual_tokenizer=small"
            )
        positive = ("steps", "batch_size", "checkpoint_every", "keep_checkpoints", "tokenizer_windows")
        for name in positive + (("demos",) if self.demos is not None else ()):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        check_start_oversampling(self.start_steps, self.start_share)
        for name in ("tactile_vae_steps", "visual_vae_steps", "seed"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be positive and finite, got {self.lr!r}")
        if not self.weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")
        if not 0 <= self.warmup_fraction < 1:
            raise ValueError(f"warmup_fraction must be in [0, 1), got {self.warmup_fraction!r}")
        if not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be positive, got {self.grad_clip!r}")
        torch.device(self.device)  # raises RuntimeError naming a malformed device string
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")

    def model_config(self, instruction: str | None = None) -> VTWAMConfig:
        """The model this run trains: ``preset`` of ``variant`` with ``model_overrides`` (and the task's
        ``instruction`` as the default instruction, where given)."""
        extra = {"default_instruction": instruction} if instruction is not None else {}
        return VTWAMConfig.preset(self.preset, self.variant, **(self.model_overrides | extra))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        reject_unknown_fields(cls, values, "training config fields")
        # A run from before the field: bf16 autocast ran on CUDA only. (Its saved device decides, so such a run
        # resumed on another device keeps the precision it started with.)
        if "precision" not in values:
            values = values | {"precision": "bf16" if str(values.get("device", "cpu")).startswith("cuda") else "fp32"}
        config = cls(**values)
        config.validate()
        return config

    def differences(self, other: TrainConfig, ignore: tuple[str, ...] = ()) -> dict[str, tuple[Any, Any]]:
        """Fields (``self`` value, ``other`` value) that differ, except those in ``ignore``."""
        mine, theirs = self.to_dict(), other.to_dict()
        return {k: (mine[k], theirs[k]) for k in mine if k not in ignore and mine[k] != theirs[k]}


# ------------------------------------------------------------------------- optimiser


def make_optimizer(model: nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW over the trainable parameters (the frozen tokenizers are left out)."""
    # fused: one kernel for the whole update of every tensor (CPU and CUDA), ~4 % of a tiny CPU step shorter than
    # foreach's one kernel per op (benchmarks/train_throughput.py); PyTorch's default is neither on CPU.
    parameters = [p for p in model.parameters() if p.requires_grad]
    return torch.optim.AdamW(parameters, lr=lr, weight_decay=weight_decay, fused=True)


def training_autocast(device: torch.device, precision: str) -> torch.autocast:
    """The autocast context of a training step's forward pass (``precision`` of :data:`PRECISIONS`)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def cpu_has_native_bf16(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> bool | None:
    """Whether this CPU computes bf16 dot products natively (AVX512-BF16 or AMX-BF16); None where unknown."""
    try:
        flags = Path(cpuinfo).read_text().split()
    except OSError:
        return None
    return "avx512_bf16" in flags or "amx_bf16" in flags


def _warn_about_slow_bf16(config: TrainConfig, context: DistributedContext) -> None:
    if not context.is_main or config.precision != "bf16" or context.device.type != "cpu":
        return
    if cpu_has_native_bf16() is False:
        print(
            "warning: bf16 training on a CPU without native bf16 dot products (no avx512_bf16 / amx_bf16) is "
            "slower than fp32; pass --precision fp32",
            file=sys.stderr,
        )


def warmup_cosine(step: int, total_steps: int, warmup_fraction: float) -> float:
    """LR multiplier at optimiser step ``step`` (0-based): linear warmup to 1 over the first
    ``warmup_fraction`` of ``total_steps``, then cosine decay to 0 at ``total_steps``."""
    warmup = max(1, round(warmup_fraction * total_steps)) if warmup_fraction > 0 else 0
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total_steps - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def make_scheduler(optimizer: torch.optim.Optimizer, total_steps: int, warmup_fraction: float):
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: warmup_cosine(step, total_steps, warmup_fraction))


# ------------------------------------------------------------------------- data order


class WindowSampler:
    """Deterministic, resumable stream of window-id batches for one rank.

    Walks epoch after epoch of ``dataset.epoch_indices(epoch, seed, rank, world_size)``; a batch
    that runs past the end of an epoch continues into the next. Its state is ``(epoch, position)``.
    """

    def __init__(
        self,
        dataset,
        batch_size: int,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        start_steps: int = 0,
        start_share: float = 0.0,
    ):
        if dataset.num_windows < world_size:
            raise ValueError(f"the dataset has {dataset.num_windows} windows, fewer than {world_size} ranks")
        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.rank, self.world_size = rank, world_size
        self.start_steps, self.start_share = start_steps, start_share
        self.epoch, self.position = 0, 0
        self._order: torch.Tensor | None = None

    def _epoch_order(self) -> torch.Tensor:
        if self._order is None:
            self._order = self.dataset.epoch_indices(
                self.epoch, self.seed, self.rank, self.world_size, self.start_steps, self.start_share
            )
        return self._order

    def next_ids(self) -> torch.Tensor:
        """The next batch of window ids, LongTensor (batch_size,)."""
        parts, needed = [], self.batch_size
        while needed:
            order = self._epoch_order()
            take = order[self.position : self.position + needed]
            parts.append(take)
            needed -= len(take)
            self.position += len(take)
            if self.position >= len(order):
                self.epoch, self.position, self._order = self.epoch + 1, 0, None
        return torch.cat(parts)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self.position, self._order = int(state["epoch"]), int(state["position"]), None


# ------------------------------------------------------------------------- distributed


@dataclass
class DistributedContext:
    """This process's place in the run: rank, world size and its device."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str) -> DistributedContext:
    """Join the process group torchrun describes (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
    ``MASTER_ADDR``/``MASTER_PORT``), gloo on CPU, NCCL on CUDA; without those variables, a single
    process. On CUDA every rank uses the GPU ``cuda:LOCAL_RANK``."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    target = torch.device(device)
    if target.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        target = torch.device("cuda", local_rank if world_size > 1 else (target.index or 0))
        torch.cuda.set_device(target)
    if world_size > 1 and not dist.is_initialized():
        backend = "nccl" if target.type == "cuda" else "gloo"
        dist.init_process_group(backend, rank=rank, world_size=world_size, timeout=datetime.timedelta(hours=2))
    return DistributedContext(rank, world_size, target)


def _all_mean(values: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    if context.enabled:
        values = values.clone()
        dist.all_reduce(values)
        values /= context.world_size
    return values


class _LossForward(nn.Module):
    """``forward`` = the model's training loss, so that DistributedDataParallel sees a forward."""

    def __init__(self, model: VTWAM):
        super().__init__()
        self.model = model

    def forward(self, batch, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        return dict(self.model.loss(batch, generator=generator).items())


class WeightAverage:
    """Exponential moving average of parameters: after optimiser step ``k`` (1-based),
    ``average <- average + (1 - d_k) (weight - average)`` with ``d_k = min(decay, (1 + k) / (10 + k))``, the usual
    warm-up that keeps the first steps' random weights from dominating. The averaged tensors are fp32 copies."""

    def __init__(self, parameters: list[nn.Parameter], decay: float):
        self.parameters = parameters
        self.decay = decay
        self.average = [p.detach().clone() for p in parameters]

    @torch.no_grad()
    def update(self, step: int) -> None:
        weight = 1 - min(self.decay, (1 + step) / (10 + step))
        for average, parameter in zip(self.average, self.parameters, strict=True):
            average.lerp_(parameter, weight)

    @contextlib.contextmanager
    def swapped_in(self):
        """The averaged weights in the model's parameters for the duration (e.g. to save or evaluate them)."""
        for average, parameter in zip(self.average, self.parameters, strict=True):
            parameter.data, average.data = average.data, parameter.data
        try:
            yield
        finally:
            for average, parameter in zip(self.average, self.parameters, strict=True):
                parameter.data, average.data = average.data, parameter.data

    def state_dict(self) -> list[torch.Tensor]:
        return [average.clone() for average in self.average]

    def load_state_dict(self, state: list[torch.Tensor]) -> None:
        if len(state) != len(self.average):
            raise ValueError(f"weight average of {len(state)} tensors for {len(self.average)} parameters")
        for average, saved in zip(self.average, state, strict=True):
            average.copy_(saved)


# ------------------------------------------------------------------------- checkpoints


def latest_checkpoint(run_dir: str | os.PathLike) -> Path:
    """The newest complete checkpoint folder of a run (ValueError if there is none)."""
    run_dir = Path(run_dir)
    pointer = run_dir / CHECKPOINTS_DIR / LATEST_FILE
    if not pointer.is_file():
        raise ValueError(f"{run_dir} holds no checkpoint (no {pointer})")
    path = run_dir / CHECKPOINTS_DIR / pointer.read_text().strip()
    if not (path / TRAIN_STATE_FILE).is_file():
        raise ValueError(f"{pointer} names {path.name}, which is not a complete checkpoint")
    return path


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint folder given either itself or the run folder holding it."""
    path = Path(path)
    if (path / "model.safetensors").is_file():
        return path
    if not path.exists():
        raise ValueError(f"checkpoint or run folder {path} does not exist")
    return latest_checkpoint(path)


def save_checkpoint(
    run_dir: Path,
    model: VTWAM,
    train_state: dict[str, Any],
    step: int,
    keep: int,
    average: WeightAverage | None = None,
) -> Path:
    """Write ``checkpoints/step_<step>/`` (and its ``ema/`` model when ``average`` is given) under a temporary
    name, rename it, then point LATEST at it and delete all but the ``keep`` newest checkpoints."""
    root = run_dir / CHECKPOINTS_DIR
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:07d}"
    temporary = root / f".tmp-{final.name}-{os.getpid()}"
    shutil.rmtree(temporary, ignore_errors=True)
    model.save(temporary)
    if average is not None:
        with average.swapped_in():
            model.save(temporary / EMA_DIR)
    _atomic_write(temporary / TRAIN_STATE_FILE, lambda path: torch.save(train_state, path))
    if final.exists():  # a rerun of the same step after a crash between rename and LATEST
        shutil.rmtree(final)
    os.rename(temporary, final)
    _atomic_write(root / LATEST_FILE, lambda path: path.write_text(final.name))
    for old in sorted(p for p in root.glob("step_*") if p.is_dir())[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def load_train_state(checkpoint: Path) -> dict[str, Any]:
    path = checkpoint / TRAIN_STATE_FILE
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for a damaged pickle
        raise ValueError(f"cannot read training state {path}: {error}") from error
    for key in ("step", "optimizer", "scheduler", "sampler", "generators", "world_size"):
        if key not in state:
            raise ValueError(f"training state {path} is corrupted (no {key!r})")
    return state


# ------------------------------------------------------------------------- run files


def read_run_config(run_dir: str | os.PathLike) -> tuple[TrainConfig, VTWAMConfig, dict]:
    """Training config, model config and the whole payload of a run's ``config.json``."""
    path = Path(run_dir) / RUN_CONFIG_FILE
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a training run (no {path})")
    try:
        payload = json.loads(path.read_text())
        if payload.get("format_version") != RUN_FORMAT_VERSION:
            raise ValueError(f"unsupported format_version {payload.get('format_version')!r}")
        return TrainConfig.from_dict(payload["train"]), VTWAMConfig.from_dict(payload["model"]), payload
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise ValueError(f"invalid run config {path}: {error}") from error


def _write_json(path: Path, payload: Any) -> None:
    _atomic_write(path, lambda temporary: temporary.write_text(json.dumps(payload, indent=2)))


def read_metrics(run_dir: str | os.PathLike) -> list[dict[str, float]]:
    """The rows of a run's ``metrics.jsonl`` (an unfinished last line, from a kill, is skipped)."""
    path = Path(run_dir) / METRICS_FILE
    rows = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def _truncate_metrics(run_dir: Path, step: int) -> None:
    """Keep metric rows up to ``step`` (rows logged after the checkpoint will be logged again)."""
    rows = [row for row in read_metrics(run_dir) if row["step"] <= step]
    text = "".join(json.dumps(row) + "\n" for row in rows)
    _atomic_write(run_dir / METRICS_FILE, lambda path: path.write_text(text))


def plot_losses(run_dir: str | os.PathLike) -> Path:
    """Write ``loss_curve.png``: each loss term against the optimiser step (log scale), smoothed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(run_dir)
    figure, axis = plt.subplots(figsize=(7, 4))
    steps = [row["step"] for row in rows]
    window = max(1, len(rows) // 50)
    for key in LOSS_KEYS:
        values = [row.get(key, float("nan")) for row in rows]
        if not values or all(v == 0 or v != v for v in values):
            continue
        smoothed = [
            sum(values[max(0, i - window + 1) : i + 1]) / len(values[max(0, i - window + 1) : i + 1])
            for i in range(len(values))
        ]
        axis.plot(steps, smoothed, label=key)
    axis.set_yscale("log")
    axis.set_xlabel("optimiser step")
    axis.set_ylabel(f"loss (moving mean over {window} steps)")
    config_path = Path(run_dir) / RUN_CONFIG_FILE
    title = json.loads(config_path.read_text())["train"]["variant"] if config_path.is_file() else ""
    axis.set_title(f"{title} training loss")
    axis.legend()
    return save_figure(figure, Path(run_dir) / LOSS_PLOT_FILE)


# ------------------------------------------------------------------------- tokenizers


def pretrain_tokenizers(model: VTWAM, dataset, config: TrainConfig) -> dict[str, dict[str, float]]:
    """Pretrain (then freeze) the small visual VAE and the tactile VAE on the frames of
    ``config.tokenizer_windows`` random training windows (anchor and future frames)."""
    generator = torch.Generator().manual_seed(config.seed)
    count = min(config.tokenizer_windows, dataset.num_windows)
    ids = torch.randperm(dataset.num_windows, generator=generator)[:count]
    frames = dataset.windows(ids)
    metrics = {}
    if model.config.visual_tokenizer == "small" and config.visual_vae_steps:
        metrics["visual_vae"] = pretrain_visual_vae(
            model.visual_vae, frames["wrist_rgb"], config.visual_vae_steps, generator=generator
        )
    if model.tactile_vae is not None and config.tactile_vae_steps:
        metrics["tactile_vae"] = pretrain_tactile_vae(
            model.tactile_vae, frames["tactile"], config.tactile_vae_steps, generator=generator
        )
    return metrics


# ------------------------------------------------------------------------- training


def train(
    config: TrainConfig,
    out: str | os.PathLike,
    dataset=None,
    resume: bool = False,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Train one model; returns a summary: run folder, final checkpoint (rank 0; None on other
    ranks), steps, the step it resumed from, training wall time and the trained ``model``.

    ``dataset``: a :class:`~vtwam_policy.data.DemoDataset` (default: open ``config.data``).
    ``resume``: continue from the run's newest checkpoint (the run's saved config must match
    ``config`` except for :data:`RESUMABLE_CHANGES`). ``on_step(step, metrics)`` is called on
    every rank after every optimiser step (an exception raised there stops training, which is
    how the tests simulate a crash). Call inside ``torchrun`` for data parallelism.
    """
    config.validate()
    context = setup_distributed(config.device)
    run_dir = Path(out)
    if resume:
        _check_resumable(run_dir, config)  # before loading the data, which a changed config may not match
    if dataset is None:
        from vtwam_policy.data import DemoDataset

        dataset = DemoDataset(config.data, config.model_config(), max_episodes=config.demos)
    model_config = config.model_config(dataset.metadata["instruction"])
    checkpoint = _prepare_run_dir(run_dir, config, model_config, dataset, context, resume)

    torch.manual_seed(config.seed)  # the same initial weights on every rank
    model = VTWAM(model_config)
    model.set_normalization(dataset.stats)
    sampler = WindowSampler(
        dataset,
        config.batch_size,
        config.seed,
        context.rank,
        context.world_size,
        config.start_steps,
        config.start_share,
    )
    generator = torch.Generator(device=context.device).manual_seed(config.seed * 1000 + context.rank)
    start_step, state = 0, None
    if checkpoint is not None:
        model.load_weights(checkpoint)
        state = load_train_state(checkpoint)
        if state["world_size"] != context.world_size:
            raise ValueError(
                f"checkpoint {checkpoint} was written by {state['world_size']} ranks, this run has "
                f"{context.world_size}; resume with the same number of processes"
            )
        start_step = int(state["step"])
        sampler.load_state_dict(state["sampler"])
        generator.set_state(state["generators"][context.rank])
    elif context.is_main:
        started = time.perf_counter()
        metrics = pretrain_tokenizers(model, dataset, config)
        metrics["wall_s"] = time.perf_counter() - started
        _write_json(run_dir / TOKENIZER_METRICS_FILE, metrics)
    model.to(context.device)
    module: nn.Module = _LossForward(model)
    if context.enabled:
        # Rank 0's weights to every rank, frozen tokenizers and their buffers included (DDP's own
        # start-up broadcast does not cover every buffer, e.g. the VAE latent scaling).
        for tensor in model.state_dict().values():
            dist.broadcast(tensor, src=0)
        module = nn.parallel.DistributedDataParallel(module, find_unused_parameters=True)
    # The tokenizers are final from here on (pretrained, or loaded, and broadcast): encode every
    # stored frame once instead of a window's frames at every step.
    encode_started = time.perf_counter()
    latents = encode_dataset_frames(model, dataset, context.device)
    encode_wall = time.perf_counter() - encode_started
    optimizer = make_optimizer(model, config.lr, config.weight_decay)
    scheduler = make_scheduler(optimizer, config.steps, config.warmup_fraction)
    trainable = [p for p in model.parameters() if p.requires_grad]
    average = WeightAverage(trainable, config.ema_decay) if config.ema_decay > 0 else None
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        if average is not None:
            average.load_state_dict(state["ema"])

    def checkpoint_now(step: int) -> Path | None:
        generators = [generator.get_state()]
        if context.enabled:
            generators = [None] * context.world_size
            dist.all_gather_object(generators, generator.get_state())
        if not context.is_main:
            return None
        train_state = {
            "step": step,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "sampler": sampler.state_dict(),
            "generators": generators,
            "world_size": context.world_size,
        }
        if average is not None:
            train_state["ema"] = average.state_dict()
        return save_checkpoint(run_dir, model, train_state, step, config.keep_checkpoints, average)

    if checkpoint is None:
        checkpoint = checkpoint_now(0)  # the pretrained tokenizers: a resume never redoes them
    logger = _RunLogger(run_dir, context, start_step, config) if context.is_main else None
    _warn_about_slow_bf16(config, context)
    autocast = training_autocast(context.device, config.precision)
    started, last_path = time.perf_counter(), checkpoint
    module.train()
    try:
        for step in range(start_step + 1, config.steps + 1):
            step_started = time.perf_counter()
            batch = dataset.windows(sampler.next_ids(), latents).to(context.device)
            with autocast:
                losses = module(batch, generator)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            grad_norm = nn.utils.clip_grad_norm_(trainable, config.grad_clip, foreach=True)
            optimizer.step()
            if average is not None:
                average.update(step)
            lr = scheduler.get_last_lr()[0]
            scheduler.step()
            values = _all_mean(torch.stack([losses[k].detach().float() for k in LOSS_KEYS]), context).tolist()
            row = {"step": step, **dict(zip(LOSS_KEYS, values, strict=True))}
            row |= {"lr": lr, "grad_norm": float(grad_norm), "step_s": time.perf_counter() - step_started}
            if logger is not None:
                logger.log(row)
            if step % config.checkpoint_every == 0 or step == config.steps:
                last_path = checkpoint_now(step)
            if on_step is not None:
                on_step(step, row)
    finally:
        if logger is not None:
            logger.close()
    wall = time.perf_counter() - started
    summary = {
        "run_dir": str(run_dir),
        "checkpoint": str(last_path) if last_path else None,
        "checkpoint_ema": str(last_path / EMA_DIR) if last_path and average is not None else None,
        "steps": config.steps,
        "resumed_from_step": start_step,
        "train_wall_s": wall,
        "latent_encode_s": encode_wall,
        "model": model,
    }
    if context.is_main:
        plot_losses(run_dir)
    return summary


def _check_resumable(run_dir: Path, config: TrainConfig) -> None:
    """Refuse to resume ``run_dir`` with a training config that computes something else."""
    saved_train, _, _ = read_run_config(run_dir)
    changed = saved_train.differences(config, ignore=RESUMABLE_CHANGES)
    if changed:
        raise ValueError(f"cannot resume {run_dir}: it was started with another config {changed} (saved, given)")


def _prepare_run_dir(
    run_dir: Path,
    config: TrainConfig,
    model_config: VTWAMConfig,
    dataset,
    context: DistributedContext,
    resume: bool,
) -> Path | None:
    """Create or check the run folder; returns the checkpoint to resume from (None: a fresh run)."""
    if resume:  # (the training config was checked by train() before it loaded the data)
        _, saved_model, _ = read_run_config(run_dir)
        if saved_model != model_config:
            raise ValueError(
                f"cannot resume {run_dir}: its model config differs {saved_model.differences(model_config)}"
            )
        return latest_checkpoint(run_dir)
    if context.is_main:
        if (run_dir / CHECKPOINTS_DIR / LATEST_FILE).exists():
            raise ValueError(f"{run_dir} already holds a training run; pass resume (--resume) or another out")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / METRICS_FILE).unlink(missing_ok=True)
        _write_json(
            run_dir / RUN_CONFIG_FILE,
            {
                "format_version": RUN_FORMAT_VERSION,
                "train": config.to_dict(),
                "model": model_config.to_dict(),
                "dataset": {
                    "path": str(dataset.path),
                    "env_id": dataset.metadata["env_id"],
                    "num_episodes": dataset.num_episodes,
                    "num_windows": dataset.num_windows,
                },
                "world_size": context.world_size,
                "command": sys.argv,
            },
        )
    return None


class _RunLogger:
    """metrics.jsonl + TensorBoard + a progress bar, on rank 0."""

    def __init__(self, run_dir: Path, context: DistributedContext, start_step: int, config: TrainConfig):
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        _truncate_metrics(run_dir, start_step)
        self.metrics = open(run_dir / METRICS_FILE, "a")  # noqa: SIM115 (closed in close())
        self.writer = SummaryWriter(str(run_dir / "tensorboard"), purge_step=start_step + 1)
        self.bar = tqdm(
            total=config.steps,
            initial=start_step,
            desc=f"train {config.variant}",
            disable=not config.progress,
            mininterval=5.0,
            dynamic_ncols=True,
        )

    def log(self, row: dict[str, float]) -> None:
        self.metrics.write(json.dumps(row) + "\n")
        self.metrics.flush()
        for key, value in row.items():
            if key != "step":
                self.writer.add_scalar(f"train/{key}", value, row["step"])
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{row['loss']:.3f}", loss_a=f"{row['loss_a']:.3f}", refresh=False)

    def close(self) -> None:
        self.metrics.close()
        self.writer.close()
        self.bar.close()
