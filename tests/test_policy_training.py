"""Losses per variant, padding, normalisation, and the tiny model overfitting a small set."""


import pytest
import torch

from vtwam_policy import VARIANTS, VTWAM, VTWAMConfig, compute_normalization
from vtwam_policy.model import make_synthetic_batch
from vtwam_policy.mot import attention
from vtwam_policy.train import training_autocast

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


def test_attention_runs_in_fp32_under_cpu_bf16_autocast():
    """The linear layers run in bf16 under training's autocast, the attention in fp32 (mot.attention): its
    output is fp32 and equals the fp32 attention of the same inputs, where bf16 attention would be off by ~1e-2."""
    generator = torch.Generator().manual_seed(0)
    query, key, value = (torch.randn(2, 4, 30, 16, generator=generator) for _ in range(3))
    mask = torch.rand(30, 30, generator=generator) > 0.3
    mask[:, 0] = True  # every row attends to something
    reference = attention(query, key, value, mask)
    with training_autocast(torch.device("cpu"), "bf16"):
        assert torch.nn.functional.linear(query, torch.eye(16)).dtype == torch.bfloat16  # autocast is on
        mixed = attention(query, key, value, mask)
    assert mixed.dtype == torch.float32
    torch.testing.assert_close(mixed, reference)
    with training_autocast(torch.device("cpu"), "fp32"):
        assert torch.nn.functional.linear(query, torch.eye(16)).dtype == torch.float32


def test_bf16_losses_are_fp32_and_close_to_the_fp32_losses():
    """Under bf16 autocast the linear layers compute in bf16, but every loss term (the masked MSEs, AVTAG's hinge on
    p_v, p_t) is reduced in fp32, so the terms match the fp32 forward's to bf16's rounding of the activations."""
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny())
    batch = make_synthetic_batch(model.config, 4, seed=3)
    model.set_normalization(compute_normalization(batch))
    reference = model.loss(batch, generator=torch.Generator().manual_seed(0))
    with training_autocast(torch.device("cpu"), "bf16"):
        mixed = model.loss(batch, generator=torch.Generator().manual_seed(0))
    for key in LOSS_KEYS:
        assert mixed[key].dtype == torch.float32, key
        assert mixed[key].item() == pytest.approx(reference[key].item(), rel=0.05, abs=1e-3), key


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_tiny_model_overfits_small_set(precision):
    """Fixed noise and flow times (same generator seed each step) turn the objective into
    regression on a fixed set; the tiny model must cut it by 10x within 300 steps, in both training precisions
    (about 6 s on an idle core — a speed figure, so it is not asserted here: timing belongs to benchmarks/)."""
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny())
    batch = make_synthetic_batch(model.config, 4, seed=3)
    model.set_normalization(compute_normalization(batch))
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=2e-3, weight_decay=0.0)
    history = []
    for _ in range(300):
        with training_autocast(torch.device("cpu"), precision):
            losses = model.loss(batch, generator=torch.Generator().manual_seed(0))
        optimizer.zero_grad()
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        history.append(losses["loss"].item())
        if history[-1] < history[0] / 20:
            break
    assert min(history[-5:]) <= history[0] / 10, (history[0], history[-5:])
