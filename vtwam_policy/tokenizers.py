"""Tokenizers: language, tactile VAE, visual VAE (small, or Wan2.2 through diffusers), patchify.

The VT-WAM backbone never sees raw pixels or millimetres: each modality is encoded by a frozen,
pretrained VAE into latent means, scaled to roughly unit variance per channel, and cut into
patches that become tokens. This module holds those pieces and their pretraining routines.
"""

from __future__ import annotations

import math
import re
import zlib
from collections.abc import Iterable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

# ----------------------------------------------------------------------------------- language

_WORD = re.compile(r"[a-z0-9]+")


def tokenize_instruction(text: str, length: int, vocab_size: int = 4096) -> torch.Tensor:
    """Hashed-word tokenizer: lower-cased alphanumeric words -> ids in [1, vocab_size), 0 = pad.

    Deterministic across processes and machines (CRC32, not Python's salted ``hash``), needs no
    vocabulary file, and is enough to tell a handful of task instructions apart.
    Returns a LongTensor of shape (length,), truncated or zero-padded.
    """
    if length <= 0 or vocab_size <= 1:
        raise ValueError(f"length and vocab_size must be positive (got {length}, {vocab_size})")
    words = _WORD.findall(text.lower())[:length]
    ids = [zlib.crc32(word.encode()) % (vocab_size - 1) + 1 for word in words]
    return torch.tensor(ids + [0] * (length - len(ids)), dtype=torch.long)


# ----------------------------------------------------------------------------------- patchify


def patchify(latents: torch.Tensor, patch: tuple[int, int]) -> torch.Tensor:
    """(B, T, C, H, W) latents -> (B, T * n_h * n_w, C * ph * pw) tokens, frame-major.

    H and W are zero-padded up to multiples of the patch (the tactile latent grid is 9 x 5)."""
    batch, frames, channels, height, width = latents.shape
    patch_h, patch_w = patch
    pad_h, pad_w = (-height) % patch_h, (-width) % patch_w
    if pad_h or pad_w:
        latents = F.pad(latents, (0, pad_w, 0, pad_h))
    n_h, n_w = (height + pad_h) // patch_h, (width + pad_w) // patch_w
    tokens = latents.reshape(batch, frames, channels, n_h, patch_h, n_w, patch_w)
    tokens = tokens.permute(0, 1, 3, 5, 2, 4, 6)
    return tokens.reshape(batch, frames * n_h * n_w, channels * patch_h * patch_w)


def unpatchify(
    tokens: torch.Tensor, frames: int, channels: int, latent_hw: tuple[int, int], patch: tuple[int, int]
) -> torch.Tensor:
    """Inverse of :func:`patchify`: (B, T * n_h * n_w, C * ph * pw) -> (B, T, C, H, W)."""
    height, width = latent_hw
    patch_h, patch_w = patch
    n_h, n_w = -(-height // patch_h), -(-width // patch_w)
    batch = tokens.shape[0]
    grid = tokens.reshape(batch, frames, n_h, n_w, channels, patch_h, patch_w)
    grid = grid.permute(0, 1, 4, 2, 5, 3, 6).reshape(batch, frames, channels, n_h * patch_h, n_w * patch_w)
    return grid[..., :height, :width]


# ------------------------------------------------------------------------------- image helpers


def images_to_unit(images: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) HWC -> float (..., 3, H, W) in [-1, 1]."""
    return images.movedim(-1, -3).float() / 127.5 - 1.0


def unit_to_images(unit: torch.Tensor) -> torch.Tensor:
    """float (..., 3, H, W) in [-1, 1] -> uint8 (..., H, W, 3)."""
    return ((unit.clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8).movedim(-3, -1)


# ------------------------------------------------------------------------------------ VAE base


class _LatentScaling(nn.Module):
    """Per-channel latent mean / std buffers so that the flow model sees ~unit-variance latents.

    Calibrated from encoded data at the end of pretraining (identity until then)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.register_buffer("latent_mean", torch.zeros(channels))
        self.register_buffer("latent_std", torch.ones(channels))

    def scale(self, mean: torch.Tensor) -> torch.Tensor:
        return (mean - self.latent_mean[:, None, None]) / self.latent_std[:, None, None]

    def unscale(self, latents: torch.Tensor) -> torch.Tensor:
        return latents * self.latent_std[:, None, None] + self.latent_mean[:, None, None]

    @torch.no_grad()
    def calibrate(self, raw_means: torch.Tensor) -> None:
        """raw_means: (N, C, h, w) unscaled encoder means."""
        self.latent_mean.copy_(raw_means.mean(dim=(0, 2, 3)))
        self.latent_std.copy_(raw_means.std(dim=(0, 2, 3)).clamp_min(1e-3))


def _conv(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1)


class TactileVAE(nn.Module):
    """Convolutional VAE for one tactile frame (6, 35, 20) in mm -> latent (C, 9, 5).

    Inputs are normalised per channel with ``frame_mean`` / ``frame_std`` (mm), buffers set by
    the owning model's ``set_normalization`` (they are the model's tactile statistics).
    ``encode`` returns scaled latent means; ``decode`` returns frames in mm.
    """

    def __init__(
        self, latent_channels: int = 4, hidden: int = 32, frame_shape: tuple[int, int, int] = (6, 35, 20)
    ):
        super().__init__()
        channels, height, width = frame_shape
        self.frame_shape = tuple(frame_shape)
        self.latent_channels = latent_channels
        half_hw = ((height + 1) // 2, (width + 1) // 2)
        self.latent_hw = ((half_hw[0] + 1) // 2, (half_hw[1] + 1) // 2)
        self._upsample_sizes = (half_hw, (height, width))
        self.encoder = nn.Sequential(
            _conv(channels, hidden),
            nn.SiLU(),
            _conv(hidden, hidden, stride=2),
            nn.SiLU(),
            _conv(hidden, hidden, stride=2),
            nn.SiLU(),
            nn.Conv2d(hidden, 2 * latent_channels, 1),
        )
        self.decoder_in = nn.Sequential(_conv(latent_channels, hidden), nn.SiLU())
        self.decoder_up = nn.ModuleList([nn.Sequential(_conv(hidden, hidden), nn.SiLU()) for _ in range(2)])
        self.decoder_out = _conv(hidden, channels)
        self.scaling = _LatentScaling(latent_channels)
        self.register_buffer("frame_mean", torch.zeros(channels))
        self.register_buffer("frame_std", torch.ones(channels))

    def normalize(self, frames_mm: torch.Tensor) -> torch.Tensor:
        return (frames_mm - self.frame_mean[:, None, None]) / self.frame_std[:, None, None]

    def denormalize(self, frames: torch.Tensor) -> torch.Tensor:
        return frames * self.frame_std[:, None, None] + self.frame_mean[:, None, None]

    def encode_distribution(self, frames_mm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 6, 35, 20) mm -> unscaled latent (mean, logvar), each (N, C, 9, 5)."""
        mean, logvar = self.encoder(self.normalize(frames_mm)).chunk(2, dim=1)
        return mean, logvar.clamp(-20, 10)

    def decode_raw(self, raw_latents: torch.Tensor) -> torch.Tensor:
        """Unscaled latents (N, C, 9, 5) -> normalised frames (N, 6, 35, 20)."""
        hidden = self.decoder_in(raw_latents)
        for block, size in zip(self.decoder_up, self._upsample_sizes, strict=True):
            hidden = block(F.interpolate(hidden, size=size, mode="nearest"))
        return self.decoder_out(hidden)

    def encode(self, frames_mm: torch.Tensor) -> torch.Tensor:
        """(N, 6, 35, 20) mm -> scaled latent means (N, C, 9, 5)."""
        return self.scaling.scale(self.encode_distribution(frames_mm)[0])

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Scaled latents (N, C, 9, 5) -> frames in mm (N, 6, 35, 20)."""
        return self.denormalize(self.decode_raw(self.scaling.unscale(latents)))


class VisualVAE(nn.Module):
    """Small convolutional VAE for 128 x 128 RGB wrist frames -> latent (C, 16, 16).

    Channels taper towards full resolution so that decoding (done per predicted frame in joint
    inference) stays cheap on a CPU. ``encode`` takes [-1, 1] images (N, 3, H, W) and returns
    scaled latent means; ``decode`` returns [-1, 1] images.
    """

    def __init__(self, latent_channels: int = 4, hidden: int = 32, downsample: int = 8):
        super().__init__()
        stages = int(round(math.log2(downsample)))
        if 2**stages != downsample:
            raise ValueError(f"visual_downsample must be a power of two, got {downsample}")
        self.downsample = downsample
        self.latent_channels = latent_channels
        widths = [max(hidden >> (stages - 1 - i), 8) for i in range(stages)]  # e.g. 8, 16, 32
        encoder: list[nn.Module] = []
        in_channels = 3
        for width in widths:
            encoder += [_conv(in_channels, width, stride=2), nn.SiLU()]
            in_channels = width
        encoder += [
            _conv(in_channels, in_channels),
            nn.SiLU(),
            nn.Conv2d(in_channels, 2 * latent_channels, 1),
        ]
        self.encoder = nn.Sequential(*encoder)
        decoder: list[nn.Module] = [_conv(latent_channels, widths[-1]), nn.SiLU()]
        for width_in, width_out in zip(widths[::-1], widths[::-1][1:] + [widths[0]], strict=True):
            decoder += [nn.Upsample(scale_factor=2, mode="nearest"), _conv(width_in, width_out), nn.SiLU()]
        decoder += [_conv(widths[0], 3)]
        self.decoder = nn.Sequential(*decoder)
        self.scaling = _LatentScaling(latent_channels)

    def encode_distribution(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, logvar = self.encoder(images).chunk(2, dim=1)
        return mean, logvar.clamp(-20, 10)

    def decode_raw(self, raw_latents: torch.Tensor) -> torch.Tensor:
        return self.decoder(raw_latents)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) in [-1, 1] -> scaled latent means (N, C, H/d, W/d)."""
        return self.scaling.scale(self.encode_distribution(images)[0])

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Scaled latents (N, C, h, w) -> images (N, 3, H, W) in [-1, 1]."""
        return self.decode_raw(self.scaling.unscale(latents))


class WanVisualVAE(nn.Module):
    """The Wan2.2 video VAE (diffusers ``AutoencoderKLWan``) used frame by frame, frozen.

    Each frame is encoded as its own one-frame clip (Wan's causal VAE encodes the first frame of a
    clip alone, so a single frame maps to a single latent frame). Latents are scaled with the VAE
    config's ``latents_mean`` / ``latents_std`` when present. Needs the optional extra ``[wan]``.
    """

    def __init__(self, autoencoder: nn.Module):
        super().__init__()
        self.autoencoder = autoencoder.eval().requires_grad_(False)
        config = autoencoder.config
        self.latent_channels = int(config.z_dim)
        self.scaling = _LatentScaling(self.latent_channels)
        latent_mean = getattr(config, "latents_mean", None)
        latent_std = getattr(config, "latents_std", None)
        if latent_mean and latent_std and len(latent_mean) == self.latent_channels:
            self.scaling.latent_mean.copy_(torch.tensor(latent_mean, dtype=torch.float32))
            self.scaling.latent_std.copy_(torch.tensor(latent_std, dtype=torch.float32))
        with torch.no_grad():  # measure the spatial compression instead of trusting config fields
            probe = self.autoencoder.encode(torch.zeros(1, 3, 1, 64, 64)).latent_dist.mean
        self.downsample = 64 // probe.shape[-1]

    @classmethod
    def from_pretrained(cls, directory: str, **kwargs: Any) -> WanVisualVAE:
        """Load ``AutoencoderKLWan`` from a local directory (no network access)."""
        try:
            from diffusers import AutoencoderKLWan
        except ImportError as error:  # pragma: no cover - depends on the optional extra
            raise ImportError("the Wan2.2 VAE needs diffusers: pip install 'vtwam[wan]'") from error
        return cls(AutoencoderKLWan.from_pretrained(directory, local_files_only=True, **kwargs))

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) in [-1, 1] -> scaled latent means (N, z_dim, H/d, W/d)."""
        mean = self.autoencoder.encode(images.unsqueeze(2)).latent_dist.mean[:, :, 0]
        return self.scaling.scale(mean)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Scaled latents (N, z_dim, h, w) -> images (N, 3, H, W) in [-1, 1]."""
        raw = self.scaling.unscale(latents).unsqueeze(2)
        return self.autoencoder.decode(raw).sample[:, :, 0]


# --------------------------------------------------------------------------------- pretraining


def _frame_batches(
    frames: torch.Tensor | Iterable[torch.Tensor],
    batch_size: int,
    generator: torch.Generator | None,
    trailing_dims: int,
) -> Iterable[torch.Tensor]:
    """Endless stream of frame batches. A tensor is sampled with replacement; an iterable is
    cycled. Leading dims beyond the frame's own ``trailing_dims`` are flattened into the batch."""
    if isinstance(frames, torch.Tensor):
        flat = frames.reshape(-1, *frames.shape[-trailing_dims:])
        while True:
            yield flat[torch.randint(len(flat), (batch_size,), generator=generator)]
    cached = list(frames)
    if not cached:
        raise ValueError("no frames to pretrain on")
    while True:
        for chunk in cached:
            yield chunk.reshape(-1, *chunk.shape[-trailing_dims:])


def _kl_divergence(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    return 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).mean()


def _pretrain_vae(
    vae: nn.Module,
    batches: Iterable[torch.Tensor],
    prepare,
    steps: int,
    lr: float,
    kl_weight: float,
    generator: torch.Generator | None,
) -> dict[str, float]:
    """Shared VAE loop: reconstruction MSE (in the VAE's input space) + small KL, Adam."""
    vae.train().requires_grad_(True)
    optimizer = torch.optim.Adam([p for p in vae.parameters() if p.requires_grad], lr=lr)
    losses: list[float] = []
    seen: list[torch.Tensor] = []
    for _, batch in zip(range(steps), batches, strict=False):
        inputs, targets = prepare(batch)
        mean, logvar = vae.encode_distribution(inputs)
        sample = mean + torch.randn(mean.shape, generator=generator) * (0.5 * logvar).exp()
        loss = F.mse_loss(vae.decode_raw(sample), targets) + kl_weight * _kl_divergence(mean, logvar)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        if len(seen) < 16:
            seen.append(batch)
    vae.eval().requires_grad_(False)
    with torch.no_grad():
        inputs = torch.cat([prepare(b)[0] for b in seen])
        vae.scaling.calibrate(vae.encode_distribution(inputs)[0])
    head = losses[: max(1, len(losses) // 10)]
    tail = losses[-max(1, len(losses) // 10) :]
    return {
        "steps": float(len(losses)),
        "initial_loss": sum(head) / len(head),
        "final_loss": sum(tail) / len(tail),
    }


def tactile_reconstruction_metrics(vae: TactileVAE, frames_mm: torch.Tensor) -> dict[str, float]:
    """Reconstruction through the latent means: RMSE in mm, and the error relative to the data's
    RMS deformation (1.0 = no better than predicting zeros). frames_mm: (..., 6, 35, 20)."""
    flat = frames_mm.reshape(-1, *frames_mm.shape[-3:])
    with torch.no_grad():
        reconstruction = vae.decode(vae.encode(flat))
    rmse = (reconstruction - flat).pow(2).mean().sqrt().item()
    scale = flat.pow(2).mean().sqrt().item()
    return {"rmse_mm": rmse, "relative_rmse": rmse / max(scale, 1e-8)}


def visual_reconstruction_metrics(vae: nn.Module, images: torch.Tensor) -> dict[str, float]:
    """PSNR (dB, on [0, 255]) and RMSE (on [-1, 1]) of uint8 (..., H, W, 3) frames."""
    unit = images_to_unit(images.reshape(-1, *images.shape[-3:]))
    with torch.no_grad():
        reconstruction = vae.decode(vae.encode(unit)).clamp(-1, 1)
    mse = (reconstruction - unit).pow(2).mean().item()
    mse_255 = mse * 127.5**2
    return {"rmse": math.sqrt(mse), "psnr_db": 10 * math.log10(255.0**2 / max(mse_255, 1e-10))}


def pretrain_tactile_vae(
    vae: TactileVAE,
    frames: torch.Tensor | Iterable[torch.Tensor],
    steps: int,
    batch_size: int = 64,
    lr: float = 1e-3,
    kl_weight: float = 1e-4,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """Train the tactile VAE on frames in mm, then freeze it and calibrate its latent scaling.

    frames: a tensor (..., 6, 35, 20) sampled with replacement, or an iterable of such batches.
    The VAE normalises inputs with its ``frame_mean`` / ``frame_std`` (set those first, e.g. via
    ``VTWAM.set_normalization``). Returns loss and reconstruction metrics.
    """
    batches = _frame_batches(frames, batch_size, generator, trailing_dims=3)

    def prepare(batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = batch.float()
        return batch, vae.normalize(batch)

    metrics = _pretrain_vae(vae, batches, prepare, steps, lr, kl_weight, generator)
    sample = frames if isinstance(frames, torch.Tensor) else next(iter(frames))
    sample = sample.reshape(-1, *sample.shape[-3:])[:256].float()
    return metrics | tactile_reconstruction_metrics(vae, sample)


def pretrain_visual_vae(
    vae: VisualVAE,
    frames: torch.Tensor | Iterable[torch.Tensor],
    steps: int,
    batch_size: int = 32,
    lr: float = 1e-3,
    kl_weight: float = 1e-4,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """Train the small visual VAE on uint8 HWC frames (..., H, W, 3), then freeze it and calibrate
    its latent scaling. Returns loss and reconstruction metrics (PSNR)."""
    batches = _frame_batches(frames, batch_size, generator, trailing_dims=3)

    def prepare(batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        unit = images_to_unit(batch)
        return unit, unit

    metrics = _pretrain_vae(vae, batches, prepare, steps, lr, kl_weight, generator)
    sample = frames if isinstance(frames, torch.Tensor) else next(iter(frames))
    return metrics | visual_reconstruction_metrics(vae, sample.reshape(-1, *sample.shape[-3:])[:64])
