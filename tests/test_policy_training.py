"""Losses per variant, padding, normalisation, and the tiny model overfitting a small set."""


import pytest
import torch

from vtwam_policy import VARIANTS, VTWAM, VTWAMConfig, compute_normalization
from vtwam_policy.model import make_synthetic_batch

LOSS_KEYS = {"loss", "loss_v", "loss_t", "loss_a", "loss_avtag"}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_loss_keys_and_variant_terms(variant):
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny(variant))
    losses = model.loss(make_synthetic_batch(model.config, 3))
    assert set(losses.keys()) == LOSS_KEYS
    assert all(torch.isfinite(v) for v in losses.values())
    if variant == "fastwam":
        assert losses["loss_t"] == 0 and losses["loss_avtag"] == 0
        assert model.tactile_vae is None and "tactile" not in model.backbone.modalities
    if variant == "dp_tactile":
        assert losses["loss_v"] == 0 and losses["loss_t"] == 0
        assert model.layout.n_visual == model.layout.n_first_visual
    losses["loss"].backward()


def test_fully_padded_targets_contribute_nothing():
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny())
    batch = make_synthetic_batch(model.config, 2)
    batch["action_is_pad"] = torch.ones_like(batch["action_is_pad"])
    batch["tactile_is_pad"][:, 1:] = True
    batch["wrist_rgb_is_pad"][:, 1:] = True
    losses = model.loss(batch)
    assert losses["loss_a"] == 0 and losses["loss_t"] == 0 and losses["loss_v"] == 0
    assert losses["loss_avtag"] == 0  # contact on padded steps is not contact


def test_normalization_stats():
    config = VTWAMConfig.tiny()
    batch = make_synthetic_batch(config, 6)
    stats = compute_normalization(batch)
    valid_actions = batch["action"][~batch["action_is_pad"]]
    torch.testing.assert_close(stats["action"]["mean"], valid_actions.mean(0))
    assert stats["proprio"]["std"].shape == (17,) and stats["tactile"]["mean"].shape == (6,)
    streamed = compute_normalization([batch[:3], batch[3:]])
    assert torch.allclose(streamed["proprio"]["mean"], stats["proprio"]["mean"])
    model = VTWAM(config)
    model.set_normalization(stats)
    torch.testing.assert_close(model.tactile_vae.frame_std, stats["tactile"]["std"])
    with pytest.raises(ValueError, match="proprio"):
        model.set_normalization({"proprio": {"mean": torch.zeros(3), "std": torch.ones(3)}})


def test_tiny_model_overfits_small_set():
    """Fixed noise and flow times (same generator seed each step) turn the objective into
    regression on a fixed set; the tiny model must cut it by 10x within 300 steps (about 6 s on an idle
    core — a speed figure, so it is not asserted here: timing belongs to benchmarks/policy_latency.py)."""
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny())
    batch = make_synthetic_batch(model.config, 4, seed=3)
    model.set_normalization(compute_normalization(batch))
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=2e-3, weight_decay=0.0)
    history = []
    for _ in range(300):
        losses = model.loss(batch, generator=torch.Generator().manual_seed(0))
        optimizer.zero_grad()
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        history.append(losses["loss"].item())
        if history[-1] < history[0] / 20:
            break
    assert min(history[-5:]) <= history[0] / 10, (history[0], history[-5:])
