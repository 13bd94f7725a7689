"""VTWAMConfig: presets, validation, JSON round trip."""

import pytest
import torch

from vtwam_policy import VARIANTS, VTWAM, VariantFlags, VTWAMConfig, build_attention_mask
from vtwam_policy.evaluation import default_mode
from vtwam_policy.model import make_synthetic_batch
from vtwam_policy.train import TrainConfig


def test_tiny_preset_windows():
    config = VTWAMConfig.tiny()
    assert config.action_horizon == 16
    assert config.visual_offsets == (8, 16)
    assert config.tactile_offsets == (4, 8, 12, 16)
    assert config.num_visual_frames == 3 and config.num_tactile_frames == 5


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_json_round_trip(variant):
    for config in (VTWAMConfig.tiny(variant), VTWAMConfig.paper(variant)):
        assert VTWAMConfig.from_json(config.to_json()) == config
        assert VTWAMConfig.from_dict(config.to_dict()) == config


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("variant", "vt-wam"),
        ("visual_offsets", ()),
        ("tactile_offsets", (8, 4)),
        ("action_horizon", 0),
        ("visual_patch", 3),
        ("visual_tokenizer", "vqgan"),
        ("lambda_avtag", -1.0),
        ("depth", 2.5),
    ],
)
def test_bad_field_is_named(field, value):
    with pytest.raises(ValueError, match=field):
        VTWAMConfig.tiny(**{field: value})


def test_unknown_field_refused():
    values = VTWAMConfig.tiny().to_dict() | {"wings": 2}
    with pytest.raises(ValueError, match="wings"):
        VTWAMConfig.from_dict(values)


def test_variant_properties():
    assert not VTWAMConfig.tiny("fastwam").has_tactile
    assert not VTWAMConfig.tiny("dp_tactile").predicts_future
    assert VTWAMConfig.tiny("vtwam").uses_avtag
    assert not VTWAMConfig.tiny("asym_tseq").uses_avtag
    assert not VTWAMConfig.tiny("vtwam", lambda_avtag=0.0).uses_avtag
    assert VTWAMConfig.tiny("asym_t0").flags.action_sees_tactile == "first_frame"
    assert default_mode("sym") == "joint" and default_mode("vtwam") == "visual_cache"


@pytest.mark.parametrize("name", ["vt-wam", "VTWAM", "", "M4"])
def test_unknown_variant_is_refused_everywhere(name):
    message = f"unknown variant {name!r}; known variants: " + ", ".join(VARIANTS)
    for call in (
        lambda: VTWAMConfig.tiny(name),
        lambda: VTWAMConfig.paper(name),
        lambda: build_attention_mask(4, 12, 9, 5, name, n_first_tactile=3),
        lambda: default_mode(name),
        lambda: TrainConfig(variant=name).validate(),
    ):
        with pytest.raises(ValueError) as error:
            call()
        assert str(error.value) == message


def test_inconsistent_flags_refused():
    with pytest.raises(ValueError, match="action_sees_tactile"):
        VariantFlags("M9", "x", action_sees_tactile="last_frame")
    with pytest.raises(ValueError, match="tactile expert"):
        VariantFlags("M9", "x", has_tactile_expert=False, uses_avtag=True)
    with pytest.raises(ValueError, match="symmetric"):
        VariantFlags("M9", "x", symmetric_attention=True, action_sees_tactile="first_frame")


def test_a_new_variant_is_one_table_entry(monkeypatch):
    """Adding a variant touches only the table: config, mask, model, loss and default mode follow its flags."""
    flags = VariantFlags("M2+", "M2 with AVTAG", action_sees_tactile="first_frame", uses_avtag=True)
    monkeypatch.setitem(VARIANTS, "asym_t0_avtag", flags)
    config = VTWAMConfig.tiny("asym_t0_avtag")
    assert VTWAMConfig.from_json(config.to_json()) == config and config.uses_avtag
    torch.manual_seed(0)
    model = VTWAM(config)
    reference = VTWAM(VTWAMConfig.tiny("asym_t0"))
    assert torch.equal(model.attention_mask, reference.attention_mask)
    losses = model.loss(make_synthetic_batch(config, 2))
    assert losses["loss_avtag"].requires_grad  # in the total loss, not a detached diagnostic
    assert default_mode("asym_t0_avtag") == "visual_cache"


def test_training_presets_and_overrides_reach_the_model_or_are_refused_by_name():
    paper_backbone = TrainConfig(preset="paper", model_overrides={"visual_tokenizer": "small"})
    paper_backbone.validate()
    model = paper_backbone.model_config("wipe the vase")
    assert model.depth == 30 and model.visual_expert.width == 3072 and model.default_instruction == "wipe the vase"
    assert TrainConfig(model_overrides={"depth": 5}).model_config().depth == 5
    refusals = {
        "unknown model preset 'huge'": TrainConfig(preset="huge"),
        "unknown VTWAMConfig fields": TrainConfig(model_overrides={"no_such_field": 1}),
        "visual_patch": TrainConfig(model_overrides={"visual_patch": 3}),  # does not divide the latent side
        "cannot set \\['variant'\\]": TrainConfig(model_overrides={"variant": "fastwam"}),
        "Wan2.2 VAE": TrainConfig(preset="paper"),  # needs weights on disk, which train() cannot take yet
    }
    for message, config in refusals.items():
        with pytest.raises(ValueError, match=message):
            config.validate()
