"""Typed configuration for VT-WAM and its ablation variants.

One dataclass, two presets (``tiny`` for CPU, ``paper`` for the paper's scale) and a JSON round
trip. Every window length (future visual frames, tactile frames, action chunk) lives here, so
the data pipeline and the model read the same numbers. So does the table of variants
(:data:`VARIANTS`: name -> :class:`VariantFlags`), the one place where the variants differ.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

ACTION_TACTILE_VIEWS = ("sequence", "first_frame")


@dataclass(frozen=True)
class VariantFlags:
    """Every switch that makes one model variant differ from another: the only place where a
    variant's behaviour is decided. The model, the attention mask, the losses and the evaluation
    read these flags (through :attr:`VTWAMConfig.flags`) and never compare variant names, so a new
    variant is one new entry in :data:`VARIANTS`.

    ``label``: the paper's name for it (M0-M4). ``description``: one line for listings.
    ``has_tactile_expert``: a tactile VAE, expert and tactile tokens (False: vision + action).
    ``predicts_future``: joint flow matching over future vision (and touch) besides the action
    chunk; False: action-only flow matching on the current frames.
    ``action_sees_tactile``: the action queries' tactile keys, ``"sequence"`` (every tactile
    token, the paper's M_{a->t} = 0) or ``"first_frame"`` (the current tactile frame only).
    ``symmetric_attention``: every token attends to every token, in place of the asymmetric
    MoT mask; touch and action then see future vision, so visual-cache inference is not exact.
    ``uses_avtag``: the AVTAG loss is part of the total loss (weighted by ``lambda_avtag``);
    the other tactile variants report it, detached, as a diagnostic.
    """

    label: str
    description: str
    has_tactile_expert: bool = True
    predicts_future: bool = True
    action_sees_tactile: Literal["sequence", "first_frame"] = "sequence"
    symmetric_attention: bool = False
    uses_avtag: bool = False

    def __post_init__(self) -> None:
        if self.action_sees_tactile not in ACTION_TACTILE_VIEWS:
            raise ValueError(
                f"action_sees_tactile must be one of {ACTION_TACTILE_VIEWS}, got {self.action_sees_tactile!r}"
            )
        if not self.has_tactile_expert and (self.uses_avtag or self.action_sees_tactile != "sequence"):
            raise ValueError("a variant without a tactile expert can neither use AVTAG nor restrict tactile keys")
        if self.symmetric_attention and self.action_sees_tactile != "sequence":
            raise ValueError("symmetric attention shows every tactile token to the action; it has no first_frame view")

    @property
    def visual_cache_exact(self) -> bool:
        """Visual-cache inference gives the joint mode's action chunk only when neither touch nor
        action attends to future vision, i.e. under the asymmetric mask."""
        return not self.symmetric_attention

    @property
    def default_mode(self) -> str:
        """Inference mode unless one is asked for: ``visual_cache`` where it is exact, else ``joint``."""
        return "visual_cache" if self.visual_cache_exact else "joint"


#: variant name -> its flags (the paper's ablations M0-M4 and the tactile diffusion-policy baseline)
VARIANTS: dict[str, VariantFlags] = {
    "vtwam": VariantFlags("M4", "asymmetric MoT attention over the full tactile sequence + AVTAG", uses_avtag=True),
    "asym_tseq": VariantFlags("M3", "asymmetric MoT attention over the full tactile sequence, no AVTAG"),
    "asym_t0": VariantFlags(
        "M2", "asymmetric MoT attention, action sees the first tactile frame only", action_sees_tactile="first_frame"
    ),
    "sym": VariantFlags("M1", "symmetric (full) attention between all modalities", symmetric_attention=True),
    "fastwam": VariantFlags("M0", "Fast-WAM, vision + action only, no tactile expert", has_tactile_expert=False),
    "dp_tactile": VariantFlags(
        "DP + tactile", "action-only flow matching conditioned on current vision and touch", predicts_future=False
    ),
}


def reject_unknown_fields(config_class: type, values: dict[str, Any], what: str) -> None:
    """ValueError listing the keys of ``values`` that are not fields of the dataclass ``config_class`` (a saved
    config written by another version, or a typo), worded ``unknown <what> [...]``."""
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(config_class)})
    if unknown:
        raise ValueError(f"unknown {what} {unknown}")


def parse_config_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> ``(key, value)``, VALUE read as JSON (numbers, lists, objects, true/false) or else
    kept as a string: one model-config override from a command line (``bc.py --model``). The key is
    checked against the config's fields where the config is built (:meth:`VTWAMConfig.preset`)."""
    key, separator, value = text.partition("=")
    if not separator or not key:
        raise ValueError(f"expected KEY=VALUE with KEY a VTWAMConfig field, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def config_override_argument(text: str) -> tuple[str, Any]:
    """The argparse ``type`` of a ``--model KEY=VALUE`` flag: :func:`parse_config_override`, its error
    reported by argparse as the flag's."""
    import argparse

    try:
        return parse_config_override(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from error


def variant_flags(variant: str) -> VariantFlags:
    """The flags of ``variant``; a ``ValueError`` naming the known variants for any other name."""
    flags = VARIANTS.get(variant) if isinstance(variant, str) else None
    if flags is None:
        raise ValueError(f"unknown variant {variant!r}; known variants: {', '.join(VARIANTS)}")
    return flags


VISUAL_TOKENIZERS = ("small", "wan")
#: the named model sizes (:meth:`VTWAMConfig.preset`)
PRESETS = ("tiny", "paper")


@dataclass
class ExpertConfig:
    """Width of one expert's residual stream and of its feed-forward layer."""

    width: int
    ffn_width: int

    def validate(self, name: str) -> None:
        for field_name in ("width", "ffn_width"):
            value = getattr(self, field_name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name}.{field_name} must be a positive int, got {value!r}")


@dataclass
class VTWAMConfig:
    """All hyper-parameters of a VT-WAM model.

    Windows: the visual input holds ``1 + len(visual_offsets)`` frames (anchor at t, then
    t + offset), the tactile input ``1 + len(tactile_offsets)`` frames (current at t, then future),
    the action chunk ``action_horizon`` steps. Offsets are in control steps (30 Hz).
    """

    variant: str = "vtwam"
    # windows
    visual_offsets: tuple[int, ...] = (8, 16)
    tactile_offsets: tuple[int, ...] = (4, 8, 12, 16)
    action_horizon: int = 16
    # raw observation / action shapes
    image_size: int = 128
    tactile_shape: tuple[int, int, int] = (6, 35, 20)
    proprio_dim: int = 17
    action_dim: int = 7
    # visual tokenizer: "small" (trained here) or "wan" (diffusers AutoencoderKLWan, extra [wan])
    visual_tokenizer: str = "small"
    visual_latent_channels: int = 4
    visual_vae_hidden: int = 32
    visual_downsample: int = 8  # image_size / latent side
    visual_patch: int = 2  # latent patch side -> one token (2: 64 tokens per 128 x 128 frame)
    # fixed 2-D sine-cosine codes of each visual / tactile token's place in its frame, added to the learned
    # position embeddings (model.grid_positions): without them the tiny model cannot tell where the socket is
    spatial_positions: bool = False
    # a context token read from the whole anchor frame (its latents flattened, through a 2-layer MLP), beside
    # instruction and proprio in every expert's cross-attention: a position-aware global readout of the
    # current image. The tiny model's attention pooling does not learn to localise the socket from 100
    # demonstrations, although a linear map of the same latents does (results/paper/README.md)
    anchor_readout: bool = False
    # the same for the current tactile frame: a context token the tactile and action experts see (vision does not:
    # the paper's vision never sees touch). The load a tool feels is linear in the tactile latents (R² 0.999 on
    # WipeBoard's demonstrations), a global quantity attention pooling has to learn to sum
    tactile_readout: bool = False
    # tactile tokenizer
    tactile_latent_channels: int = 4
    tactile_vae_hidden: int = 32
    tactile_patch: tuple[int, int] = (3, 3)  # patch over the (9, 5) latent grid, padded
    # backbone
    depth: int = 3
    num_heads: int = 4
    head_dim: int = 16
    visual_expert: ExpertConfig = field(default_factory=lambda: ExpertConfig(128, 512))
    # tiny: touch and action experts are slim (FFN 2x width) because they alone run at every
    # denoising step of visual-cache control; the visual expert is wider, as Wan2.2-5B is.
    tactile_expert: ExpertConfig = field(default_factory=lambda: ExpertConfig(64, 128))
    action_expert: ExpertConfig = field(default_factory=lambda: ExpertConfig(64, 128))
    context_width: int = 64
    time_embed_dim: int = 64
    # language
    instruction_length: int = 16
    instruction_vocab: int = 4096
    default_instruction: str = "perform the contact-rich task"
    # losses (paper: 1, 1, 1, 0.05)
    lambda_visual: float = 1.0
    lambda_tactile: float = 1.0
    lambda_action: float = 1.0
    lambda_avtag: float = 0.05
    # inference
    num_inference_steps: int = 10

    # ----------------------------------------------------------------- presets
    @classmethod
    def tiny(cls, variant: str = "vtwam", **overrides: Any) -> VTWAMConfig:
        """A model that trains on two CPU cores in minutes (~1.5 M backbone parameters)."""
        config = cls(variant=variant, **overrides)
        config.validate()
        return config

    @classmethod
    def paper(cls, variant: str = "vtwam", **overrides: Any) -> VTWAMConfig:
        """The paper's scale: a Wan2.2-TI2V-5B-shaped visual expert (width 3072, 30 layers,
        24 heads of 128) and ~1B-parameter tactile and action DiTs (width 1536), on Wan2.2 VAE
        latents (48 channels, 16x spatial compression, 2x2 patches)."""
        values: dict[str, Any] = dict(
            variant=variant,
            visual_tokenizer="wan",
            visual_latent_channels=48,
            visual_downsample=16,
            visual_patch=2,
            tactile_latent_channels=16,
            tactile_vae_hidden=128,
            tactile_patch=(1, 1),
            depth=30,
            num_heads=24,
            head_dim=128,
            visual_expert=ExpertConfig(3072, 14336),
            tactile_expert=ExpertConfig(1536, 6144),
            action_expert=ExpertConfig(1536, 6144),
            context_width=1024,
            time_embed_dim=256,
            instruction_length=32,
            instruction_vocab=32768,
        )
        values.update(overrides)
        config = cls(**values)
        config.validate()
        return config

    @classmethod
    def preset(cls, name: str, variant: str = "vtwam", **overrides: Any) -> VTWAMConfig:
        """The preset ``name`` (one of :data:`PRESETS`) of ``variant``, with ``overrides`` of any field;
        a ``ValueError`` naming an unknown preset or field."""
        if name not in PRESETS:
            raise ValueError(f"unknown model preset {name!r}; presets: {', '.join(PRESETS)}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown VTWAMConfig fields {unknown}")
        return getattr(cls, name)(variant, **overrides)

    # ------------------------------------------------------------ derived sizes
    @property
    def flags(self) -> VariantFlags:
        """The switches of ``variant`` (see :class:`VariantFlags`)."""
        return variant_flags(self.variant)

    @property
    def has_tactile(self) -> bool:
        return self.flags.has_tactile_expert

    @property
    def predicts_future(self) -> bool:
        """False for action-only variants (``dp_tactile``): only the action chunk is denoised."""
        return self.flags.predicts_future

    @property
    def uses_avtag(self) -> bool:
        """The AVTAG term is in the total loss: the variant's flag, and a positive weight."""
        return self.flags.uses_avtag and self.lambda_avtag > 0

    @property
    def attention_width(self) -> int:
        return self.num_heads * self.head_dim

    @property
    def num_visual_frames(self) -> int:
        return 1 + len(self.visual_offsets)

    @property
    def num_tactile_frames(self) -> int:
        return 1 + len(self.tactile_offsets)

    @property
    def visual_latent_side(self) -> int:
        return self.image_size // self.visual_downsample

    @property
    def visual_token_grid(self) -> tuple[int, int]:
        """(rows, columns) of one frame's visual tokens: the latent side over the patch, both ways."""
        side = self.visual_latent_side // self.visual_patch
        return side, side

    @property
    def visual_tokens_per_frame(self) -> int:
        rows, cols = self.visual_token_grid
        return rows * cols

    @property
    def tactile_latent_hw(self) -> tuple[int, int]:
        """Latent grid of the tactile VAE: two stride-2 convolutions of (35, 20) give (9, 5)."""
        height, width = self.tactile_shape[1:]
        for _ in range(2):
            height, width = (height + 1) // 2, (width + 1) // 2
        return height, width

    @property
    def tactile_token_grid(self) -> tuple[int, int]:
        """(rows, columns) of one frame's tactile tokens: the latent grid over the patch, padded up."""
        height, width = self.tactile_latent_hw
        patch_h, patch_w = self.tactile_patch
        return -(-height // patch_h), -(-width // patch_w)

    @property
    def tactile_tokens_per_frame(self) -> int:
        rows, cols = self.tactile_token_grid
        return rows * cols

    # --------------------------------------------------------------- validation
    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent field."""
        variant_flags(self.variant)
        if self.visual_tokenizer not in VISUAL_TOKENIZERS:
            raise ValueError(f"visual_tokenizer must be one of {VISUAL_TOKENIZERS}, got {self.visual_tokenizer!r}")
        for name in ("visual_offsets", "tactile_offsets"):
            offsets = tuple(getattr(self, name))
            if not offsets or any(not isinstance(o, int) or o <= 0 for o in offsets):
                raise ValueError(f"{name} must be a non-empty tuple of positive ints, got {offsets!r}")
            if list(offsets) != sorted(set(offsets)):
                raise ValueError(f"{name} must be strictly increasing, got {offsets!r}")
        positive_ints = (
            "action_horizon",
            "image_size",
            "proprio_dim",
            "action_dim",
            "visual_latent_channels",
            "visual_vae_hidden",
            "visual_downsample",
            "visual_patch",
            "tactile_latent_channels",
            "tactile_vae_hidden",
            "depth",
            "num_heads",
            "head_dim",
            "context_width",
            "time_embed_dim",
            "instruction_length",
            "instruction_vocab",
            "num_inference_steps",
        )
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.image_size % self.visual_downsample:
            raise ValueError(f"visual_downsample ({self.visual_downsample}) must divide image_size ({self.image_size})")
        if self.visual_latent_side % self.visual_patch:
            raise ValueError(
                f"visual_patch ({self.visual_patch}) must divide the latent side ({self.visual_latent_side})"
            )
        if len(self.tactile_shape) != 3 or any(s <= 0 for s in self.tactile_shape):
            raise ValueError(f"tactile_shape must be three positive ints, got {self.tactile_shape!r}")
        if len(self.tactile_patch) != 2 or any(p <= 0 for p in self.tactile_patch):
            raise ValueError(f"tactile_patch must be two positive ints, got {self.tactile_patch!r}")
        if self.time_embed_dim % 2:
            raise ValueError(f"time_embed_dim must be even, got {self.time_embed_dim}")
        for name in ("lambda_visual", "lambda_tactile", "lambda_action", "lambda_avtag"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or value < 0:
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        for name in ("visual_expert", "tactile_expert", "action_expert"):
            getattr(self, name).validate(name)
        if self.tactile_readout and not self.has_tactile:
            raise ValueError(f"tactile_readout needs a tactile expert; variant {self.variant!r} has none")
        if not isinstance(self.default_instruction, str):
            raise ValueError("default_instruction must be a string")

    def __post_init__(self) -> None:
        # JSON gives lists and dicts; normalise to the declared types before validating.
        self.visual_offsets = tuple(self.visual_offsets)
        self.tactile_offsets = tuple(self.tactile_offsets)
        self.tactile_shape = tuple(self.tactile_shape)
        self.tactile_patch = tuple(self.tactile_patch)
        for name in ("visual_expert", "tactile_expert", "action_expert"):
            value = getattr(self, name)
            if isinstance(value, dict):
                setattr(self, name, ExpertConfig(**value))
        self.validate()

    # ------------------------------------------------------------- serialisation
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> VTWAMConfig:
        reject_unknown_fields(cls, values, "VTWAMConfig fields:")
        return cls(**values)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> VTWAMConfig:
        return cls.from_dict(json.loads(text))

    def differences(self, other: VTWAMConfig) -> dict[str, tuple[Any, Any]]:
        """Fields whose values differ: ``{name: (self_value, other_value)}``."""
        mine, theirs = self.to_dict(), other.to_dict()
        return {k: (mine[k], theirs[k]) for k in mine if mine[k] != theirs[k]}
