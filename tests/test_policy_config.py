"""VTWAMConfig: presets, validation, JSON round trip."""

import pytest

from vtwam_policy import VARIANTS, VTWAMConfig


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
