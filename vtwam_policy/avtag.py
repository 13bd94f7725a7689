"""Contact-gated Action-Visual-Tactile Attention Guidance (AVTAG).

Paper, Sec. "Contact-Gated AVTAG": an auxiliary softmax of the action queries over
stop-gradient visual and tactile keys, ``P_vt = softmax(Q_a sg(K_vt)^T / sqrt(d))``; per action
token the attention mass on visual keys ``alpha_v`` and on tactile keys ``alpha_t``; relative
weights ``p_v = alpha_v / (alpha_v + alpha_t)``, ``p_t = 1 - p_v``; and the hinge
``L = E_{r in C} max(0, p_v(r) - p_t(r))`` over contact-phase action tokens ``C``.

Choices the paper leaves open, made here:
- ``d`` is the per-head dimension (the scale the attention itself uses).
- ``K_vt`` holds the visual and tactile keys that the action rows of the attention mask may see
  (the visual anchor, and the tactile frames the variant exposes). Keys the action can never
  attend to (future vision) would make ``p_v, p_t`` describe attention that does not happen, and
  would make them differ between joint and visual-cache inference.
- ``p_v, p_t`` are computed per layer and head and then averaged over heads and layers; the hinge
  is applied to the averages (one relative weight per action token, as the paper writes it).
"""

from __future__ import annotations

import torch


def relative_attention(
    action_queries: torch.Tensor, visual_keys: torch.Tensor, tactile_keys: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Relative visual / tactile attention of action queries, for one layer.

    action_queries: (B, H, S_a, Dh); visual_keys: (B, H, N_v', Dh); tactile_keys: (B, H, N_t', Dh).
    Returns ``p_v, p_t``: (B, H, S_a) each, ``p_v + p_t = 1``. The keys are detached (the
    paper's stop-gradient), so gradients of anything computed from the result reach the queries
    only. Computed in fp32 on every device, autocast or not: the hinge compares p_t with p_v to finer than bf16's
    three significant digits, and CPU autocast would otherwise run this softmax in bf16.
    """
    with torch.autocast(action_queries.device.type, enabled=False):
        return _relative_attention_fp32(action_queries.float(), visual_keys.float(), tactile_keys.float())


def _relative_attention_fp32(
    action_queries: torch.Tensor, visual_keys: torch.Tensor, tactile_keys: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    keys = torch.cat([visual_keys, tactile_keys], dim=2).detach()
    scale = action_queries.shape[-1] ** -0.5
    probabilities = torch.softmax(action_queries @ keys.transpose(-1, -2) * scale, dim=-1)
    alpha_visual = probabilities[..., : visual_keys.shape[2]].sum(-1)
    alpha_tactile = probabilities[..., visual_keys.shape[2] :].sum(-1)
    total = alpha_visual + alpha_tactile
    return alpha_visual / total, alpha_tactile / total


def average_over_layers(
    per_layer: list[tuple[torch.Tensor, torch.Tensor]],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Average per-layer ``(p_v, p_t)`` of shape (B, H, S_a) over layers and heads -> (B, S_a)."""
    p_visual = torch.stack([p_v for p_v, _ in per_layer]).mean(dim=(0, 2))
    p_tactile = torch.stack([p_t for _, p_t in per_layer]).mean(dim=(0, 2))
    return p_visual, p_tactile


def avtag_loss(p_visual: torch.Tensor, p_tactile: torch.Tensor, contact: torch.Tensor) -> torch.Tensor:
    """Contact-gated hinge ``mean_{r in C} max(0, p_v(r) - p_t(r))``.

    p_visual, p_tactile: (B, S_a); contact: (B, S_a) bool, True for contact-phase, non-padded
    action tokens. Returns a scalar, exactly zero (still in the graph) when no token is in contact.
    """
    hinge = torch.relu(p_visual - p_tactile)
    weights = contact.to(hinge.dtype)
    return (hinge * weights).sum() / weights.sum().clamp_min(1.0)
