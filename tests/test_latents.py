"""The latent table: a dataset's frames encoded once give the same tokens, and the same training loss, as
encoding each window's frames at every step; padded frames and variants without touch line up; a table of
another dataset is refused. And the index_select gathers give the gradients of plain indexing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vtwam_policy import VTWAM, VTWAMConfig
from vtwam_policy.data import DemoDataset, collect_demonstrations
from vtwam_policy.latents import FrameLatents, encode_dataset_frames
from vtwam_policy.mot import TimeEmbedding

TASK = "WipeVase"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> DemoDataset:
    out = tmp_path_factory.mktemp("demos") / TASK
    collect_demonstrations(TASK, 2, out, disturbed_fraction=0.0, workers=1, seed=0, keep_failed=True)
    return DemoDataset(out)


def _model(variant: str, dataset: DemoDataset) -> VTWAM:
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny(variant))
    model.set_normalization(dataset.stats)
    return model


def _edge_windows(dataset: DemoDataset) -> torch.Tensor:
    """Windows at the start, middle and end of both episodes (the last ones have padded frames)."""
    first_length = int(dataset.episode_lengths[0])
    return torch.tensor([0, first_length // 2, first_length - 1, first_length, dataset.num_windows - 1])


@pytest.mark.parametrize("variant", ["vtwam", "fastwam", "dp_tactile"])
def test_cached_tokens_equal_per_window_encoding(dataset, variant):
    model = _model(variant, dataset)
    latents = encode_dataset_frames(model, dataset)
    assert latents.num_frames == dataset.num_frames
    assert (latents.tactile is None) == (not model.config.has_tactile)
    ids = _edge_windows(dataset)
    frames, cached = dataset.windows(ids), dataset.windows(ids, latents)
    assert "wrist_rgb" not in cached.keys() and "tactile" not in cached.keys()
    torch.testing.assert_close(cached["visual_tokens"], model.encode_visual(frames["wrist_rgb"]), rtol=1e-5, atol=1e-5)
    if model.config.has_tactile:
        torch.testing.assert_close(
            cached["tactile_tokens"], model.encode_tactile(frames["tactile"]), rtol=1e-5, atol=1e-5
        )
    for key in ("action", "proprio", "action_is_pad", "wrist_rgb_is_pad", "tactile_is_pad", "contact"):
        assert torch.equal(cached[key], frames[key]), key
    # The same loss and the same gradients, for the same noise.
    losses = []
    for batch in (frames, cached):
        model.zero_grad()
        loss = model.loss(batch, generator=torch.Generator().manual_seed(4))
        loss["loss"].backward()
        gradient = model.input_projections["action"].weight.grad.clone()
        losses.append((loss["loss"].detach(), gradient))
    torch.testing.assert_close(losses[0][0], losses[1][0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(losses[0][1], losses[1][1], rtol=1e-4, atol=1e-6)


def test_a_table_of_another_dataset_is_refused(dataset):
    model = _model("vtwam", dataset)
    latents = encode_dataset_frames(model, dataset)
    with pytest.raises(ValueError, match="another dataset"):
        dataset.windows(torch.tensor([0]), FrameLatents(latents.visual, latents.tactile, "0" * 64))
    # One episode fewer: another fingerprint (and fewer frames), refused too.
    first_only = DemoDataset(dataset.path, max_episodes=1)
    assert first_only.fingerprint() != dataset.fingerprint()
    with pytest.raises(ValueError, match="another dataset"):
        first_only.windows(torch.tensor([0]), latents)
    assert DemoDataset(dataset.path).fingerprint() == dataset.fingerprint()  # the same folder, reopened


def test_tokens_of_the_wrong_width_are_refused(dataset):
    model = _model("vtwam", dataset)
    batch = dataset.windows(torch.tensor([0, 1]), encode_dataset_frames(model, dataset))
    batch["visual_tokens"] = batch["visual_tokens"][..., :-1]
    with pytest.raises(ValueError, match="visual_tokens"):
        model.loss(batch)


def test_time_embedding_gather_has_the_gradient_of_plain_indexing():
    torch.manual_seed(0)
    table = torch.randn(3, 8, requires_grad=True)
    index = torch.randint(3, (4, 11))
    module = torch.nn.Linear(8, 5)
    gathered = TimeEmbedding(table, index).apply(module)
    reference = module(table)[index]
    torch.testing.assert_close(gathered, reference, rtol=0, atol=0)
    weights = torch.randn_like(reference)
    (gathered_grad,) = torch.autograd.grad((gathered * weights).sum(), table)
    (reference_grad,) = torch.autograd.grad((reference * weights).sum(), table)
    torch.testing.assert_close(gathered_grad, reference_grad, rtol=1e-6, atol=1e-6)


def test_tokenizer_reconstruction_sheet_stacks_frames_over_their_reconstructions(dataset):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "tokenizer_reconstructions.py"
    spec = importlib.util.spec_from_file_location("tokenizer_reconstructions", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    model = _model("vtwam", dataset)
    sheet = module.reconstruction_sheet(model, dataset, episodes=2, steps=[0, 10_000])  # 10 000: the last frame
    assert sheet.shape == (256, 4 * 128, 3) and sheet.dtype == np.uint8
    assert np.array_equal(sheet[:128, 128:256], dataset.episode(0)["wrist_rgb"][-1].numpy())
