"""What reaches what: the mask's promises checked on the model's outputs, and the two
inference modes agreeing."""

import pytest
import torch

from vtwam_policy import VTWAM, VTWAMConfig


def make_model(variant: str, readouts: bool = False) -> VTWAM:
    """The tiny model of ``variant``; ``readouts``: with the anchor readout (and the tactile one where it has
    touch), so that every promise below is also checked through the context tokens."""
    torch.manual_seed(0)
    has_touch = VTWAMConfig.tiny(variant).has_tactile
    config = VTWAMConfig.tiny(variant, anchor_readout=readouts, tactile_readout=readouts and has_touch)
    return VTWAM(config).eval()


def random_inputs(model: VTWAM, batch: int = 2, seed: int = 0):
    """Latent tokens of every stream plus per-token times (0 on the clean conditioning frames), and proprio."""
    generator = torch.Generator().manual_seed(seed)
    layout = model.layout
    dims = {"visual": model.visual_token_dim, "tactile": model.tactile_token_dim, "action": 7}
    counts = {"visual": layout.n_visual, "tactile": layout.n_tactile, "action": layout.n_action}
    clean = {"visual": layout.n_first_visual, "tactile": layout.n_first_tactile, "action": 0}
    tokens, times = {}, {}
    for name in model.backbone.modalities:
        tokens[name] = torch.randn(batch, counts[name], dims[name], generator=generator)
        times[name] = torch.full((batch, counts[name]), 0.6)
        times[name][:, : clean[name]] = 0.0
    return tokens, times, torch.randn(batch, 17, generator=generator)


def context_of(model: VTWAM, tokens: dict, proprio: torch.Tensor):
    """The context the model would build from these tokens' clean frames (the anchor, the current touch)."""
    touch = tokens["tactile"][:, : model.layout.n_first_tactile] if "tactile" in tokens else None
    return model.encode_context(
        proprio, anchor_tokens=tokens["visual"][:, : model.layout.n_first_visual], touch_tokens=touch
    )


def velocities_after(model, tokens, times, proprio, stream, start, stop=None):
    """Velocities before and after replacing ``tokens[stream][:, start:stop]`` with new noise (the context
    rebuilt from the changed tokens, so that what reaches an expert through a readout counts too)."""
    with torch.no_grad():
        before = model.predict_velocity(tokens, times, *context_of(model, tokens, proprio))
        changed = {k: v.clone() for k, v in tokens.items()}
        changed[stream][:, start:stop] = torch.randn_like(changed[stream][:, start:stop]) * 3
        after = model.predict_velocity(changed, times, *context_of(model, changed, proprio))
    return before, after


@pytest.mark.parametrize("readouts", [False, True])
@pytest.mark.parametrize("variant", ["vtwam", "asym_t0", "fastwam"])
def test_future_vision_does_not_reach_touch_or_action(variant, readouts):
    model = make_model(variant, readouts)
    tokens, times, proprio = random_inputs(model)
    before, after = velocities_after(model, tokens, times, proprio, "visual", model.layout.n_first_visual)
    assert torch.equal(before["action"], after["action"])
    if model.config.has_tactile:
        assert torch.equal(before["tactile"], after["tactile"])
    anchor = model.layout.n_first_visual
    assert torch.equal(before["visual"][:, :anchor], after["visual"][:, :anchor])
    assert not torch.allclose(before["visual"][:, anchor:], after["visual"][:, anchor:])


@pytest.mark.parametrize("readouts", [False, True])
def test_touch_reaches_action_and_not_vision(readouts):
    model = make_model("vtwam", readouts)
    tokens, times, proprio = random_inputs(model)
    before, after = velocities_after(model, tokens, times, proprio, "tactile", model.layout.n_first_tactile)
    assert (before["action"] - after["action"]).abs().max() > 1e-4
    assert torch.equal(before["visual"], after["visual"])


@pytest.mark.parametrize("readouts", [False, True])
@pytest.mark.parametrize("variant", ["vtwam", "asym_t0", "sym"])
def test_action_reaches_neither_vision_nor_touch(variant, readouts):
    model = make_model(variant, readouts)
    tokens, times, proprio = random_inputs(model)
    before, after = velocities_after(model, tokens, times, proprio, "action", 0)
    if variant == "sym":  # symmetric attention: actions do leak into the world model
        assert not torch.allclose(before["tactile"], after["tactile"])
        return
    assert torch.equal(before["visual"], after["visual"])
    assert torch.equal(before["tactile"], after["tactile"])


def test_asym_t0_later_tactile_frames_do_not_reach_action():
    model = make_model("asym_t0")
    tokens, times, proprio = random_inputs(model)
    first = model.layout.n_first_tactile
    before, after = velocities_after(model, tokens, times, proprio, "tactile", first)
    assert torch.equal(before["action"], after["action"])
    assert not torch.allclose(before["tactile"][:, first:], after["tactile"][:, first:])
    before, after = velocities_after(model, tokens, times, proprio, "tactile", 0, first)
    assert (before["action"] - after["action"]).abs().max() > 1e-4


def observation(model: VTWAM, batch: int = 2, seed: int = 1):
    generator = torch.Generator().manual_seed(seed)
    obs = model.dummy_observation(batch)
    obs["wrist_rgb"] = torch.randint(0, 256, obs["wrist_rgb"].shape, generator=generator, dtype=torch.uint8)
    obs["tactile"] = torch.rand(obs["tactile"].shape, generator=generator)
    obs["proprio"] = torch.randn(obs["proprio"].shape, generator=generator)
    return obs


@pytest.mark.parametrize("readouts", [False, True])
@pytest.mark.parametrize("variant", ["vtwam", "asym_t0", "fastwam", "dp_tactile"])
def test_visual_cache_and_joint_modes_agree(variant, readouts):
    model = make_model(variant, readouts)
    obs = observation(model)
    cached = model.predict_action_chunk(obs, mode="visual_cache", generator=torch.Generator().manual_seed(7))
    joint = model.predict_action_chunk(obs, mode="joint", generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(cached["action"], joint["action"], atol=1e-5, rtol=0)
    torch.testing.assert_close(cached["p_t"], joint["p_t"], atol=1e-5, rtol=0)
    if model.config.has_tactile and model.config.predicts_future:
        torch.testing.assert_close(cached["tactile"], joint["tactile"], atol=1e-4, rtol=0)


def test_prediction_shapes_and_ranges():
    model = make_model("vtwam")
    config = model.config
    joint = model.predict_action_chunk(observation(model, batch=3), mode="joint", num_steps=2)
    assert joint["action"].shape == (3, config.action_horizon, 7)
    assert float(joint["action"].abs().max()) <= 1.0
    assert joint["tactile"].shape == (3, len(config.tactile_offsets), 6, 35, 20)
    assert joint["wrist_rgb"].shape == (3, len(config.visual_offsets), 128, 128, 3)
    assert joint["wrist_rgb"].dtype == torch.uint8
    torch.testing.assert_close(joint["p_v"] + joint["p_t"], torch.ones(3, config.action_horizon))
    cached = model.predict_action_chunk(model.dummy_observation(1), num_steps=2)
    assert "wrist_rgb" not in cached.keys()


def test_sym_refuses_visual_cache_mode():
    model = make_model("sym")
    with pytest.raises(ValueError, match="joint"):
        model.predict_action_chunk(model.dummy_observation(1), mode="visual_cache")
    with pytest.raises(ValueError, match="mode"):
        model.predict_action_chunk(model.dummy_observation(1), mode="fast")


def _action_change_when_the_socket_moves(spatial: bool, readout: bool = False) -> float:
    """The largest change of the action velocities when the one distinct ("socket") token of a uniform anchor
    frame moves from grid cell 5 to cell 40, with the learned position embeddings at zero."""
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny(spatial_positions=spatial, anchor_readout=readout)).eval()
    with torch.no_grad():
        for embedding in model.position_embeddings.values():
            embedding.zero_()
    tokens, times, proprio = random_inputs(model)
    anchor = model.layout.n_first_visual
    tokens["visual"][:, :anchor] = tokens["visual"][:, :1]
    socket = 3 * torch.randn(tokens["visual"].shape[0], tokens["visual"].shape[2])
    actions = []
    for cell in (5, 40):
        moved = {k: v.clone() for k, v in tokens.items()}
        moved["visual"][:, cell] = socket
        with torch.no_grad():
            actions.append(model.predict_velocity(moved, times, *context_of(model, moved, proprio))["action"])
    return float((actions[0] - actions[1]).abs().max())


def test_where_an_object_sits_in_the_image_reaches_the_action_only_through_grid_positions():
    """Attention is blind to the order of its keys: without position codes, moving the socket's token to
    another cell leaves the actions as they were (up to summation order); the fixed grid codes
    (``spatial_positions``) make the action expert see where it is."""
    blind, seeing = _action_change_when_the_socket_moves(False), _action_change_when_the_socket_moves(True)
    assert blind < 1e-5
    assert seeing > 1e-4 and seeing > 100 * blind


def test_grid_position_codes_tell_every_cell_apart():
    from vtwam_policy.model import grid_positions

    codes = grid_positions(8, 8, 128)
    assert codes.shape == (64, 128) and codes.abs().max() <= 1.0
    distances = torch.cdist(codes, codes) + torch.eye(64) * 1e3
    assert distances.min() > 0.5  # no two cells share a code
    with pytest.raises(ValueError, match="divisible by 4"):
        grid_positions(3, 3, 30)


def test_anchor_readout_sees_where_the_socket_is_without_any_position_code():
    """The anchor readout reads the flattened anchor frame, so it is position-aware by construction: with the
    learned position embeddings at zero and no grid codes, moving the socket's token changes the actions."""
    blind, reading = _action_change_when_the_socket_moves(False), _action_change_when_the_socket_moves(False, True)
    assert reading > 1e-4 and reading > 100 * blind


def test_anchor_readout_needs_the_anchor_tokens():
    model = VTWAM(VTWAMConfig.tiny(anchor_readout=True)).eval()
    with pytest.raises(ValueError, match="anchor_readout needs its frame's tokens"):
        model.encode_context(torch.zeros(2, 17))
    with pytest.raises(ValueError, match=r"\(2, 64, 16\)"):
        model.encode_context(torch.zeros(2, 17), anchor_tokens=torch.zeros(2, 63, 16))
    with pytest.raises(ValueError, match="tactile_readout needs a tactile expert"):
        VTWAMConfig.tiny("fastwam", tactile_readout=True)
