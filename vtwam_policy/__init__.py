"""VT-WAM model library: config, tokenizers, MoT backbone, flow matching, AVTAG, the model."""

from vtwam_policy.avtag import avtag_loss, relative_attention
from vtwam_policy.config import VARIANTS, ExpertConfig, VariantFlags, VTWAMConfig, variant_flags
from vtwam_policy.model import VTWAM, TokenLayout, compute_normalization, read_checkpoint_config
from vtwam_policy.mot import MoTBackbone, build_attention_mask
from vtwam_policy.tokenizers import (
    TactileVAE,
    VisualVAE,
    WanVisualVAE,
    pretrain_tactile_vae,
    pretrain_visual_vae,
    tactile_reconstruction_metrics,
    tokenize_instruction,
    visual_reconstruction_metrics,
)

__all__ = [
    "VARIANTS",
    "VTWAM",
    "VTWAMConfig",
    "VariantFlags",
    "ExpertConfig",
    "TokenLayout",
    "MoTBackbone",
    "TactileVAE",
    "VisualVAE",
    "WanVisualVAE",
    "avtag_loss",
    "build_attention_mask",
    "compute_normalization",
    "pretrain_tactile_vae",
    "pretrain_visual_vae",
    "read_checkpoint_config",
    "relative_attention",
    "tactile_reconstruction_metrics",
    "tokenize_instruction",
    "variant_flags",
    "visual_reconstruction_metrics",
]
