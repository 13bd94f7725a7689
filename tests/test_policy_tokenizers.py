"""Tokenizers: language hashing, patchify, VAE pretraining and metrics, optional Wan2.2 VAE."""

import pytest
import torch

from vtwam_policy import (
    TactileVAE,
    VisualVAE,
    WanVisualVAE,
    pretrain_tactile_vae,
    pretrain_visual_vae,
    tokenize_instruction,
)
from vtwam_policy.config import VTWAMConfig
from vtwam_policy.model import make_synthetic_batch
from vtwam_policy.tokenizers import images_to_unit, patchify, unit_to_images, unpatchify


def test_instruction_tokens_are_deterministic_and_padded():
    tokens = tokenize_instruction("Wipe the vase, please!", 8, vocab_size=100)
    assert tokens.dtype == torch.long and tokens.shape == (8,)
    assert torch.equal(tokens, tokenize_instruction("wipe THE vase please", 8, vocab_size=100))
    assert bool((tokens[:4] > 0).all()) and bool((tokens[4:] == 0).all())
    assert bool((tokens < 100).all())
    assert tokenize_instruction("a b c d e", 3).shape == (3,)


@pytest.mark.parametrize(("hw", "patch"), [((9, 5), (3, 3)), ((16, 16), (4, 4)), ((9, 5), (1, 1))])
def test_patchify_round_trip(hw, patch):
    latents = torch.randn(2, 3, 4, *hw)
    tokens = patchify(latents, patch)
    assert tokens.shape[-1] == 4 * patch[0] * patch[1]
    assert torch.equal(unpatchify(tokens, 3, 4, hw, patch), latents)


def test_image_conversion_round_trip():
    images = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)
    assert torch.equal(unit_to_images(images_to_unit(images)), images)


def test_tactile_vae_pretraining_learns_and_freezes():
    frames = make_synthetic_batch(VTWAMConfig.tiny(), 32, seed=1)["tactile"]
    torch.manual_seed(0)
    vae = TactileVAE()
    metrics = pretrain_tactile_vae(
        vae, frames, steps=60, batch_size=32, generator=torch.Generator().manual_seed(0)
    )
    assert metrics["final_loss"] < 0.5 * metrics["initial_loss"]
    assert metrics["relative_rmse"] < 0.8 and metrics["rmse_mm"] > 0
    assert not any(p.requires_grad for p in vae.parameters())
    latents = vae.encode(frames[:4, 0])
    assert latents.shape == (4, 4, 9, 5)
    assert vae.decode(latents).shape == (4, 6, 35, 20)


def test_visual_vae_pretraining_improves_psnr():
    frames = make_synthetic_batch(VTWAMConfig.tiny(), 8, seed=2)["wrist_rgb"]
    torch.manual_seed(0)
    vae = VisualVAE()
    metrics = pretrain_visual_vae(
        vae, frames, steps=40, batch_size=8, generator=torch.Generator().manual_seed(0)
    )
    assert metrics["final_loss"] < metrics["initial_loss"]
    assert metrics["psnr_db"] > 12
    assert vae.encode(images_to_unit(frames[0])).shape == (3, 4, 16, 16)


def test_wan_vae_through_diffusers():
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(0)
    autoencoder = diffusers.AutoencoderKLWan(
        base_dim=8,
        z_dim=4,
        dim_mult=[1, 1, 1, 1],
        num_res_blocks=1,
        temperal_downsample=[False, False, False],
        latents_mean=[0.0] * 4,
        latents_std=[1.0] * 4,
    )
    vae = WanVisualVAE(autoencoder)
    assert vae.downsample == 8 and vae.latent_channels == 4
    images = torch.rand(2, 3, 32, 32) * 2 - 1
    latents = vae.encode(images)
    assert latents.shape == (2, 4, 4, 4)
    assert vae.decode(latents).shape == (2, 3, 32, 32)
