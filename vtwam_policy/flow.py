"""Rectified-flow (flow matching) utilities shared by training and sampling.

Convention (documented once, used everywhere): ``t = 0`` is data and ``t = 1`` is noise,

    x_t = (1 - t) * x0 + t * noise,        velocity target  v* = noise - x0,

so ``dx_t/dt = v*`` and sampling integrates from ``t = 1`` down to ``t = 0`` with Euler steps
``x <- x + (t_next - t) * v``. Clean conditioning tokens (the visual anchor and the current
tactile frame) are fed at ``t = 0``.
"""

from __future__ import annotations

import math

import torch


def sample_flow_time(
    batch_size: int, generator: torch.Generator | None = None, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Training times, (B,) in (0, 1): logit-normal(0, 1), which weights mid-range noise levels
    more than the ends (as in SD3 / pi0); one time per sample shared by all modalities."""
    normal = torch.randn(batch_size, generator=generator, device=device)
    return torch.sigmoid(normal).clamp(1e-4, 1 - 1e-4)


def interpolate(x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``x_t = (1 - t) x0 + t noise``; ``t`` is (B,) and broadcast over the remaining dims."""
    t = t.reshape(-1, *([1] * (x0.dim() - 1)))
    return (1 - t) * x0 + t * noise


def velocity_target(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """The flow-matching target ``noise - x0`` (same shape as ``x0``)."""
    return noise - x0


def euler_times(num_steps: int) -> list[float]:
    """``num_steps + 1`` times from 1 (noise) to 0 (data), evenly spaced."""
    if num_steps <= 0:
        raise ValueError(f"num_steps must be positive, got {num_steps}")
    return [1.0 - i / num_steps for i in range(num_steps + 1)]


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding of flow times in [0, 1]: (...,) -> (..., dim).

    Times are scaled by 1000 so that the frequencies span the usual diffusion range."""
    half = dim // 2
    frequencies = torch.exp(
        -math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half
    )
    angles = (t.float() * 1000.0).unsqueeze(-1) * frequencies
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


def masked_mse(prediction: torch.Tensor, target: torch.Tensor, token_is_valid: torch.Tensor) -> torch.Tensor:
    """Mean squared error over valid tokens only.

    prediction, target: (B, N, D); token_is_valid: (B, N) bool. Returns a scalar; zero (still in
    the graph) when no token is valid, so a batch of pure padding contributes nothing. Computed in fp32 whatever
    the prediction's dtype: under bf16 autocast a bf16 sum would round the token count (3240 -> 3232)."""
    weights = token_is_valid.to(torch.float32).unsqueeze(-1)
    squared = (prediction.float() - target.float()).pow(2) * weights
    denominator = weights.sum() * prediction.shape[-1]
    return squared.sum() / denominator.clamp_min(1.0)
