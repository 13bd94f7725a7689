"""AVTAG: stop-gradient keys, contact gating, and its weight in the total loss."""

import pytest
import torch

from vtwam_policy import VTWAM, VTWAMConfig, avtag_loss, relative_attention
from vtwam_policy.model import make_synthetic_batch


def test_relative_attention_gradient_reaches_queries_only():
    generator = torch.Generator().manual_seed(0)
    queries = torch.randn(2, 4, 5, 8, generator=generator, requires_grad=True)
    visual_keys = torch.randn(2, 4, 12, 8, generator=generator, requires_grad=True)
    tactile_keys = torch.randn(2, 4, 3, 8, generator=generator, requires_grad=True)
    p_visual, p_tactile = relative_attention(queries, visual_keys, tactile_keys)
    torch.testing.assert_close(p_visual + p_tactile, torch.ones_like(p_visual))
    loss = avtag_loss(p_visual.mean(1), p_tactile.mean(1), torch.ones(2, 5, dtype=torch.bool))
    assert loss > 0  # 12 visual vs 3 tactile keys: visual-dominant
    loss.backward()
    assert queries.grad is not None and queries.grad.abs().sum() > 0
    assert visual_keys.grad is None and tactile_keys.grad is None


def test_hinge_is_zero_once_touch_dominates_and_without_contact():
    p_visual = torch.tensor([[0.8, 0.3, 0.6]])
    contact = torch.tensor([[True, True, False]])
    # contact tokens: hinge 0.6 and 0 -> mean 0.3; the non-contact token is ignored
    torch.testing.assert_close(avtag_loss(p_visual, 1 - p_visual, contact), torch.tensor(0.3))
    assert avtag_loss(p_visual, 1 - p_visual, torch.zeros_like(contact)) == 0


def visual_dominant_model() -> VTWAM:
    """2x2 visual patches: 64 anchor tokens against 30 tactile, so the hinge is active at init."""
    torch.manual_seed(0)
    return VTWAM(VTWAMConfig.tiny("vtwam", visual_patch=2))


def test_model_avtag_gradient_reaches_action_queries_not_visual_tactile_keys():
    model = visual_dominant_model()
    batch = make_synthetic_batch(model.config, 2)
    batch["contact"] = torch.ones_like(batch["contact"])
    losses = model.loss(batch, generator=torch.Generator().manual_seed(0))
    assert losses["loss_avtag"] > 0
    last_layer = model.backbone.layers[-1]
    names = ["action", "visual", "tactile"]
    parameters = [last_layer[name].qkv.weight for name in names]
    gradients = torch.autograd.grad(losses["loss_avtag"], parameters, allow_unused=True)
    action_grad, visual_grad, tactile_grad = gradients
    # the auxiliary term moves the action queries ...
    assert action_grad is not None and action_grad.abs().sum() > 0
    # ... and never the (stop-gradient) visual / tactile keys of the layer it reads them from
    for gradient in (visual_grad, tactile_grad):
        assert gradient is None or gradient.abs().max() == 0


def test_model_avtag_zero_without_contact_tokens():
    model = visual_dominant_model()
    batch = make_synthetic_batch(model.config, 2)
    batch["contact"] = torch.zeros_like(batch["contact"])
    losses = model.loss(batch, generator=torch.Generator().manual_seed(0))
    assert losses["loss_avtag"] == 0
    # contact on padded action steps only does not count either
    batch["contact"] = batch["action_is_pad"].clone()
    assert model.loss(batch, generator=torch.Generator().manual_seed(0))["loss_avtag"] == 0


@pytest.mark.parametrize(("variant", "weighted"), [("vtwam", True), ("asym_tseq", False)])
def test_total_loss_weights(variant, weighted):
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny(variant, visual_patch=2))
    batch = make_synthetic_batch(model.config, 2)
    batch["contact"] = torch.ones_like(batch["contact"])
    losses = model.loss(batch, generator=torch.Generator().manual_seed(0))
    flow = losses["loss_v"] + losses["loss_t"] + losses["loss_a"]
    expected = flow + 0.05 * losses["loss_avtag"] if weighted else flow
    torch.testing.assert_close(losses["loss"], expected)
    assert losses["loss_avtag"] > 0
    assert losses["loss_avtag"].requires_grad == weighted
