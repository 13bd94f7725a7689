"""save / load: exact round trip, refusal of other configs and of damaged files."""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from vtwam_policy import VTWAM, VTWAMConfig, compute_normalization
from vtwam_policy.model import CONFIG_FILE, WEIGHTS_FILE, make_synthetic_batch


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny()).eval()
    model.set_normalization(compute_normalization(make_synthetic_batch(model.config, 4)))
    model.save(tmp_path / "checkpoint")
    return model, tmp_path / "checkpoint"


def test_round_trip_is_exact(saved):
    model, directory = saved
    loaded = VTWAM.load(directory, expected_config=model.config).eval()
    original_state, loaded_state = model.state_dict(), loaded.state_dict()
    assert original_state.keys() == loaded_state.keys()
    for key, value in original_state.items():
        assert torch.equal(value, loaded_state[key]), key
    for key, entry in model.get_normalization().items():
        for part, value in entry.items():
            assert torch.equal(value, loaded.get_normalization()[key][part])
    obs = model.dummy_observation(2)
    first = model.predict_action_chunk(obs, num_steps=3, generator=torch.Generator().manual_seed(1))
    second = loaded.predict_action_chunk(obs, num_steps=3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(first["action"], second["action"])
    assert not list(directory.glob(".*"))  # no temporary files left behind
    assert json.loads((directory / CONFIG_FILE).read_text())["normalization"]["action"]["mean"]


def test_mismatched_config_refused(saved):
    _, directory = saved
    other = VTWAMConfig.tiny("asym_tseq")
    with pytest.raises(ValueError, match="another config.*variant"):
        VTWAM.load(directory, expected_config=other)
    with pytest.raises(ValueError, match="another config"):
        VTWAM(other).load_weights(directory)


def test_truncated_weights_refused_naming_the_file(saved):
    _, directory = saved
    weights = directory / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match=WEIGHTS_FILE):
        VTWAM.load(directory)


def test_missing_files_and_bad_json_refused(saved, tmp_path):
    _, directory = saved
    with pytest.raises(ValueError, match=CONFIG_FILE):
        VTWAM.load(tmp_path / "nowhere")
    (directory / CONFIG_FILE).write_text("{not json")
    with pytest.raises(ValueError, match=CONFIG_FILE):
        VTWAM.load(directory)


def test_missing_weights_refused(saved):
    _, directory = saved
    (directory / WEIGHTS_FILE).unlink()
    with pytest.raises(ValueError, match="missing"):
        VTWAM.load(directory)


def test_shape_mismatch_refused(saved):
    _, directory = saved
    weights = directory / WEIGHTS_FILE
    state = load_file(str(weights))
    state["action_mean"] = torch.zeros(8)
    save_file(state, str(weights))
    with pytest.raises(ValueError, match="action_mean"):
        VTWAM.load(directory)
