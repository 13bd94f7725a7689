"""build_attention_mask against the paper's block rules, variant by variant."""

import pytest
import torch

from vtwam_policy import VARIANTS, build_attention_mask

F_V, N_V, F_T, N_T, S_A = 4, 12, 3, 9, 5
V, FV, XV = slice(0, N_V), slice(0, F_V), slice(F_V, N_V)  # all, first-frame, future visual
T = slice(N_V, N_V + N_T)
FT, XT = slice(N_V, N_V + F_T), slice(N_V + F_T, N_V + N_T)
A = slice(N_V + N_T, N_V + N_T + S_A)


def block(mask, rows, columns):
    return mask[rows, columns]


def all_true(x):
    return bool(x.all())


def all_false(x):
    return not bool(x.any())


@pytest.mark.parametrize("variant", ["vtwam", "asym_tseq", "dp_tactile"])
def test_asymmetric_rules(variant):
    mask = build_attention_mask(F_V, N_V, N_T, S_A, variant, n_first_tactile=F_T)
    assert mask.shape == (N_V + N_T + S_A,) * 2 and mask.dtype == torch.bool
    # visual expert: M_{v->t}, M_{v->a} = -inf; first frame sees only itself, future sees all vision
    assert all_false(block(mask, V, T)) and all_false(block(mask, V, A))
    assert all_true(block(mask, FV, FV)) and all_false(block(mask, FV, XV))
    assert all_true(block(mask, XV, V))
    # tactile expert: M_{t->v} = [0 | -inf], M_{t->a} = -inf; current frame sees only itself
    assert all_true(block(mask, T, FV)) and all_false(block(mask, T, XV))
    assert all_false(block(mask, T, A))
    assert all_true(block(mask, FT, FT)) and all_false(block(mask, FT, XT))
    assert all_true(block(mask, XT, T))
    # action expert: M_{a->v} = [0 | -inf], M_{a->t} = 0, actions see each other
    assert all_true(block(mask, A, FV)) and all_false(block(mask, A, XV))
    assert all_true(block(mask, A, T)) and all_true(block(mask, A, A))


def test_asym_t0_action_sees_first_tactile_frame_only():
    mask = build_attention_mask(F_V, N_V, N_T, S_A, "asym_t0", n_first_tactile=F_T)
    reference = build_attention_mask(F_V, N_V, N_T, S_A, "asym_tseq", n_first_tactile=F_T)
    assert all_true(block(mask, A, FT)) and all_false(block(mask, A, XT))
    # every other block is the asymmetric rule
    assert torch.equal(mask[: N_V + N_T], reference[: N_V + N_T])
    assert torch.equal(block(mask, A, V), block(reference, A, V))
    assert torch.equal(block(mask, A, A), block(reference, A, A))
    with pytest.raises(ValueError, match="n_first_tactile"):
        build_attention_mask(F_V, N_V, N_T, S_A, "asym_t0")


def test_sym_is_full_and_symmetric():
    mask = build_attention_mask(F_V, N_V, N_T, S_A, "sym", n_first_tactile=F_T)
    assert all_true(mask) and torch.equal(mask, mask.T)


def test_fastwam_has_no_tactile_block():
    mask = build_attention_mask(F_V, N_V, 0, S_A, "fastwam")
    assert mask.shape == (N_V + S_A,) * 2
    action = slice(N_V, N_V + S_A)
    assert all_false(block(mask, V, action))
    assert all_true(block(mask, action, FV)) and all_false(block(mask, action, XV))
    assert all_true(block(mask, action, action))
    with pytest.raises(ValueError, match="n_tactile"):
        build_attention_mask(F_V, N_V, N_T, S_A, "fastwam")


def test_full_tactile_attention_without_first_frame_count():
    mask = build_attention_mask(F_V, N_V, N_T, S_A, "vtwam")
    assert all_true(block(mask, T, T))


def test_bad_counts_rejected():
    with pytest.raises(ValueError, match="n_first_visual"):
        build_attention_mask(N_V + 1, N_V, N_T, S_A)
    with pytest.raises(ValueError, match="variant"):
        build_attention_mask(F_V, N_V, N_T, S_A, "nope")


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_table_flags_give_the_documented_mask(variant):
    """Each entry of the variants table, through its flags alone: the mask the docstring describes."""
    flags = VARIANTS[variant]
    n_tactile, n_first_tactile = (N_T, F_T) if flags.has_tactile_expert else (0, None)
    mask = build_attention_mask(F_V, N_V, n_tactile, S_A, variant, n_first_tactile=n_first_tactile)
    total = N_V + n_tactile + S_A
    assert mask.shape == (total, total)
    if flags.symmetric_attention:
        assert all_true(mask)
        return
    tactile, action = slice(N_V, N_V + n_tactile), slice(N_V + n_tactile, total)
    first_tactile, future_tactile = slice(N_V, N_V + F_T), slice(N_V + F_T, N_V + n_tactile)
    assert all_false(block(mask, V, tactile)) and all_false(block(mask, slice(0, N_V + n_tactile), action))
    assert all_false(block(mask, slice(N_V, total), XV))  # visual-cache inference is exact
    assert all_true(block(mask, action, FV)) and all_true(block(mask, action, action))
    assert flags.visual_cache_exact and flags.default_mode == "visual_cache"
    if flags.has_tactile_expert and flags.action_sees_tactile == "first_frame":
        assert all_true(block(mask, action, first_tactile)) and all_false(block(mask, action, future_tactile))
    elif flags.has_tactile_expert:
        assert all_true(block(mask, action, tactile))


def test_tactile_tokens_refused_without_tactile_expert():
    for variant, flags in VARIANTS.items():
        if not flags.has_tactile_expert:
            with pytest.raises(ValueError, match="no tactile tokens"):
                build_attention_mask(F_V, N_V, N_T, S_A, variant, n_first_tactile=F_T)
