"""VT-WAM: joint visual-tactile-action flow matching on frozen VAE latents.

Token layout (per sample): ``[visual anchor | future visual | current tactile | future tactile |
action chunk]``; the clean conditioning tokens (visual anchor, current tactile frame) carry flow
time 0, the rest share one flow time per sample (see :mod:`vtwam_policy.flow` for the
convention). Variants change which blocks exist and the mask (:func:`build_attention_mask`).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from tensordict import TensorDict
from torch import nn

from vtwam_policy.avtag import avtag_loss
from vtwam_policy.config import VTWAMConfig
from vtwam_policy.flow import (
    euler_times,
    interpolate,
    masked_mse,
    sample_flow_time,
    timestep_embedding,
    velocity_target,
)
from vtwam_policy.mot import AttentionProbe, MoTBackbone, TimeEmbedding, build_attention_mask
from vtwam_policy.tokenizers import (
    TactileVAE,
    VisualVAE,
    images_to_unit,
    patchify,
    tokenize_instruction,
    unit_to_images,
    unpatchify,
)

CHECKPOINT_FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
NORMALIZATION_KEYS = ("proprio", "action", "tactile")
STD_FLOOR = 1e-2  # in each channel's own units: keeps near-constant channels from exploding


@dataclass
class PrefixCache:
    """Keys/values of cached clean tokens, per layer (B, H, N_prefix, Dh), and their positions
    in the full token order."""

    key_values: list[tuple[torch.Tensor, torch.Tensor]]
    columns: tuple[int, ...]


@dataclass(frozen=True)
class TokenLayout:
    """Token counts of one sample, in the order of the joint sequence."""

    n_first_visual: int
    n_visual: int
    n_first_tactile: int
    n_tactile: int
    n_action: int

    @property
    def total(self) -> int:
        return self.n_visual + self.n_tactile + self.n_action


class _OutputHead(nn.Module):
    """Final adaLN norm + linear projection from an expert's width to its token (velocity) size."""

    def __init__(self, width: int, out_dim: int, time_embed_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(time_embed_dim, 2 * width))
        self.project = nn.Linear(width, out_dim)

    def forward(self, x: torch.Tensor, time_embedding: TimeEmbedding) -> torch.Tensor:
        shift, scale = time_embedding.apply(self.modulation).chunk(2, dim=-1)
        return self.project(self.norm(x) * (1 + scale) + shift)


class VTWAM(nn.Module):
    """The VT-WAM policy / world action model and its ablation variants (``config.variant``).

    ``visual_vae``: for ``config.visual_tokenizer == "wan"`` pass a
    :class:`~vtwam_policy.tokenizers.WanVisualVAE`; it is not stored in checkpoints (it is the
    user's local copy of Wan2.2). The small visual VAE and the tactile VAE are submodules, frozen
    (pretrain them with the routines in :mod:`vtwam_policy.tokenizers`).
    """

    def __init__(self, config: VTWAMConfig, visual_vae: nn.Module | None = None):
        super().__init__()
        config.validate()
        self.config = config
        self.layout = self._make_layout(config)
        if config.visual_tokenizer == "small":
            self.visual_vae = VisualVAE(
                config.visual_latent_channels, config.visual_vae_hidden, config.visual_downsample
            )
        else:
            self.visual_vae = visual_vae
            if (
                visual_vae is not None
                and getattr(visual_vae, "downsample", config.visual_downsample) != config.visual_downsample
            ):
                raise ValueError(
                    f"the Wan VAE compresses by {visual_vae.downsample}, config.visual_downsample is "
                    f"{config.visual_downsample}"
                )
        self.tactile_vae = (
            TactileVAE(config.tactile_latent_channels, config.tactile_vae_hidden, config.tactile_shape)
            if config.has_tactile
            else None
        )
        for vae in (self.visual_vae, self.tactile_vae):
            if vae is not None:
                vae.eval().requires_grad_(False)

        patch = config.visual_patch
        self.visual_token_dim = config.visual_latent_channels * patch * patch
        self.tactile_token_dim = config.tactile_latent_channels * config.tactile_patch[0] * config.tactile_patch[1]
        widths = {"visual": config.visual_expert.width, "action": config.action_expert.width}
        experts = {
            "visual": (config.visual_expert.width, config.visual_expert.ffn_width),
            "action": (config.action_expert.width, config.action_expert.ffn_width),
        }
        if config.has_tactile:
            widths["tactile"] = config.tactile_expert.width
            experts["tactile"] = (config.tactile_expert.width, config.tactile_expert.ffn_width)
        token_dims = {
            "visual": self.visual_token_dim,
            "tactile": self.tactile_token_dim,
            "action": config.action_dim,
        }
        token_counts = {
            "visual": self.layout.n_visual,
            "tactile": self.layout.n_tactile,
            "action": self.layout.n_action,
        }
        self.input_projections = nn.ModuleDict({m: nn.Linear(token_dims[m], widths[m]) for m in experts})
        self.position_embeddings = nn.ParameterDict(
            {m: nn.Parameter(torch.randn(1, token_counts[m], widths[m]) * 0.02) for m in experts}
        )
        if config.spatial_positions:  # fixed codes of where a token sits in its frame (not saved: derived)
            grids = {
                "visual": (config.visual_token_grid, config.num_visual_frames),
                "tactile": (config.tactile_token_grid, config.num_tactile_frames),
            }
            for name, ((rows, cols), frames) in grids.items():
                if name in experts:
                    codes = grid_positions(rows, cols, widths[name]).repeat(frames, 1).unsqueeze(0)
                    self.register_buffer(f"grid_positions_{name}", codes, persistent=False)
        self.output_heads = nn.ModuleDict(
            {m: _OutputHead(widths[m], token_dims[m], config.time_embed_dim) for m in experts}
        )
        self.time_mlp = nn.Sequential(
            nn.Linear(config.time_embed_dim, config.time_embed_dim),
            nn.SiLU(),
            nn.Linear(config.time_embed_dim, config.time_embed_dim),
        )
        self.instruction_embedding = nn.Embedding(config.instruction_vocab, config.context_width, padding_idx=0)
        self.instruction_positions = nn.Parameter(
            torch.randn(1, config.instruction_length, config.context_width) * 0.02
        )
        self.proprio_projection = nn.Sequential(
            nn.Linear(config.proprio_dim, config.context_width),
            nn.SiLU(),
            nn.Linear(config.context_width, config.context_width),
        )
        flat_anchor = self.layout.n_first_visual * self.visual_token_dim
        flat_touch = self.layout.n_first_tactile * self.tactile_token_dim
        self.anchor_readout = self._readout(flat_anchor) if config.anchor_readout else None
        self.tactile_readout = self._readout(flat_touch) if config.tactile_readout else None
        self.backbone = MoTBackbone(
            experts,
            config.depth,
            config.num_heads,
            config.head_dim,
            config.context_width,
            config.time_embed_dim,
        )

        layout = self.layout
        self._index_cache: dict = {}
        self.register_buffer(
            "attention_mask",
            build_attention_mask(
                layout.n_first_visual,
                layout.n_visual,
                layout.n_tactile,
                layout.n_action,
                config.variant,
                n_first_tactile=layout.n_first_tactile if config.has_tactile else None,
            ),
            persistent=False,
        )
        self.register_buffer(
            "default_instruction_tokens",
            tokenize_instruction(config.default_instruction, config.instruction_length, config.instruction_vocab),
            persistent=False,
        )
        self.register_buffer("proprio_mean", torch.zeros(config.proprio_dim))
        self.register_buffer("proprio_std", torch.ones(config.proprio_dim))
        self.register_buffer("action_mean", torch.zeros(config.action_dim))
        self.register_buffer("action_std", torch.ones(config.action_dim))
        self.register_buffer("tactile_mean", torch.zeros(config.tactile_shape[0]))
        self.register_buffer("tactile_std", torch.ones(config.tactile_shape[0]))

    # ------------------------------------------------------------------------------- layout
    @staticmethod
    def _make_layout(config: VTWAMConfig) -> TokenLayout:
        per_visual, per_tactile = config.visual_tokens_per_frame, config.tactile_tokens_per_frame
        visual_frames = config.num_visual_frames if config.predicts_future else 1
        tactile_frames = (config.num_tactile_frames if config.predicts_future else 1) if config.has_tactile else 0
        return TokenLayout(
            n_first_visual=per_visual,
            n_visual=visual_frames * per_visual,
            n_first_tactile=per_tactile if config.has_tactile else 0,
            n_tactile=tactile_frames * per_tactile,
            n_action=config.action_horizon,
        )

    def _readout(self, flat_width: int) -> nn.Module:
        """A context token from one whole frame's tokens, flattened (so it knows where each token sits)."""
        width = self.config.context_width
        return nn.Sequential(nn.Linear(flat_width, width), nn.SiLU(), nn.Linear(width, width))

    # ------------------------------------------------------------------------ normalisation
    def set_normalization(self, stats: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        """Set per-channel ``mean`` / ``std`` for ``proprio`` (17,), ``action`` (7,), ``tactile`` (6,)
        (raw units). The tactile statistics also scale the tactile VAE's input, so set them
        before pretraining that VAE. Missing keys keep their current values."""
        for key in stats:
            if key not in NORMALIZATION_KEYS:
                raise ValueError(f"unknown normalisation key {key!r}; expected {NORMALIZATION_KEYS}")
        for key, entry in stats.items():
            for part in ("mean", "std"):
                buffer = getattr(self, f"{key}_{part}")
                value = torch.as_tensor(entry[part], dtype=torch.float32)
                if value.shape != buffer.shape:
                    raise ValueError(
                        f"stats[{key!r}][{part!r}] must have shape {tuple(buffer.shape)}, got {tuple(value.shape)}"
                    )
                if part == "std" and not bool((value > 0).all()):
                    raise ValueError(f"stats[{key!r}]['std'] must be positive")
                buffer.copy_(value)
        if self.tactile_vae is not None:
            self.tactile_vae.frame_mean.copy_(self.tactile_mean)
            self.tactile_vae.frame_std.copy_(self.tactile_std)

    def get_normalization(self) -> dict[str, dict[str, torch.Tensor]]:
        return {
            key: {part: getattr(self, f"{key}_{part}").clone() for part in ("mean", "std")}
            for key in NORMALIZATION_KEYS
        }

    # ----------------------------------------------------------------------------- encoding
    def _require_visual_vae(self) -> nn.Module:
        if self.visual_vae is None:
            raise RuntimeError(
                "config.visual_tokenizer='wan' needs a visual VAE: "
                "VTWAM(config, visual_vae=WanVisualVAE.from_pretrained(local_dir))"
            )
        return self.visual_vae

    @torch.no_grad()
    def encode_visual(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 frames (B, T, H, W, 3) -> visual tokens (B, T * P_v, C_v * p * p)."""
        batch, frames_count = frames.shape[:2]
        latents = self._require_visual_vae().encode(images_to_unit(frames.flatten(0, 1)))
        latents = latents.reshape(batch, frames_count, *latents.shape[1:])
        return patchify(latents, (self.config.visual_patch, self.config.visual_patch))

    @torch.no_grad()
    def decode_visual(self, tokens: torch.Tensor, frames: int) -> torch.Tensor:
        """Visual tokens (B, T * P_v, D_v) -> uint8 frames (B, T, H, W, 3)."""
        side = self.config.visual_latent_side
        latents = unpatchify(
            tokens,
            frames,
            self.config.visual_latent_channels,
            (side, side),
            (self.config.visual_patch, self.config.visual_patch),
        )
        images = self._require_visual_vae().decode(latents.flatten(0, 1))
        return unit_to_images(images).reshape(tokens.shape[0], frames, *unit_to_images(images).shape[1:])

    @torch.no_grad()
    def encode_tactile(self, frames_mm: torch.Tensor) -> torch.Tensor:
        """Tactile frames in mm (B, T, 6, 35, 20) -> tactile tokens (B, T * P_t, C_t * ph * pw)."""
        batch, frames_count = frames_mm.shape[:2]
        latents = self.tactile_vae.encode(frames_mm.flatten(0, 1).float())
        return patchify(latents.reshape(batch, frames_count, *latents.shape[1:]), self.config.tactile_patch)

    @torch.no_grad()
    def decode_tactile(self, tokens: torch.Tensor, frames: int) -> torch.Tensor:
        """Tactile tokens (B, T * P_t, D_t) -> frames in mm (B, T, 6, 35, 20)."""
        latents = unpatchify(
            tokens,
            frames,
            self.config.tactile_latent_channels,
            self.config.tactile_latent_hw,
            self.config.tactile_patch,
        )
        decoded = self.tactile_vae.decode(latents.flatten(0, 1))
        return decoded.reshape(tokens.shape[0], frames, *decoded.shape[1:])

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.action_mean) / self.action_std

    def denormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return action * self.action_std + self.action_mean

    def encode_context(
        self,
        proprio: torch.Tensor,
        instruction_tokens: torch.Tensor | None = None,
        anchor_tokens: torch.Tensor | None = None,
        touch_tokens: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Conditioning for the experts' cross-attention: ``[instruction words; proprio]``, then with
        ``config.anchor_readout`` a token read from the whole anchor frame and with ``config.tactile_readout``
        one read from the whole current tactile frame (which the visual expert does not see).

        proprio: (B, 17) raw; instruction_tokens: (B, L) int64 or None (the config's default);
        anchor_tokens: the anchor frame's visual tokens (B, P_v, D_v), required with ``anchor_readout``;
        touch_tokens: the current tactile frame's tokens (B, P_t, D_t), required with ``tactile_readout``.
        Returns context (B, L + 1 + readouts, context_width) and, per expert, which of its tokens it may
        attend to: modality -> (B, L + 1 + readouts) bool."""
        batch = proprio.shape[0]
        if instruction_tokens is None:
            instruction_tokens = self.default_instruction_tokens.expand(batch, -1)
        if instruction_tokens.shape != (batch, self.config.instruction_length):
            raise ValueError(
                f"instruction_tokens must have shape ({batch}, {self.config.instruction_length}), "
                f"got {tuple(instruction_tokens.shape)}"
            )
        words = self.instruction_embedding(instruction_tokens) + self.instruction_positions
        pieces = [words, self.proprio_projection((proprio.float() - self.proprio_mean) / self.proprio_std)[:, None]]
        valid = torch.cat([instruction_tokens != 0, torch.ones_like(instruction_tokens[:, :1], dtype=torch.bool)], 1)
        seen_by = dict.fromkeys(self.backbone.modalities, valid)
        readouts = (  # (name, module, frame tokens, their shape, experts that may not see the token)
            (
                "anchor_readout",
                self.anchor_readout,
                anchor_tokens,
                (self.layout.n_first_visual, self.visual_token_dim),
                (),
            ),
            (
                "tactile_readout",
                self.tactile_readout,
                touch_tokens,
                (self.layout.n_first_tactile, self.tactile_token_dim),
                ("visual",),  # the paper's vision never sees touch
            ),
        )
        for name, readout, frame, shape, hidden_from in readouts:
            if readout is None:
                continue
            if frame is None or tuple(frame.shape) != (batch, *shape):
                got = None if frame is None else tuple(frame.shape)
                raise ValueError(f"{name} needs its frame's tokens of shape {(batch, *shape)}, got {got}")
            pieces.append(readout(frame.float().flatten(1))[:, None])
            for modality in seen_by:
                visible = torch.full_like(valid[:, :1], modality not in hidden_from)
                seen_by[modality] = torch.cat([seen_by[modality], visible], 1)
        return torch.cat(pieces, dim=1), seen_by

    # --------------------------------------------------------------------------- denoiser
    def _embed(
        self,
        tokens: dict[str, torch.Tensor],
        times: dict[str, torch.Tensor],
        starts: dict[str, int] | None = None,
    ) -> tuple[dict[str, torch.Tensor], dict[str, TimeEmbedding]]:
        """Token projections + positions per stream (a stream may start ``starts[m]`` tokens into
        its modality), and time embeddings computed once per distinct flow time (see
        :class:`~vtwam_policy.mot.TimeEmbedding`)."""
        starts = starts or {}
        streams = {}
        for name, value in tokens.items():
            start = starts.get(name, 0)
            positions = self.position_embeddings[name][:, start : start + value.shape[1]]
            grid = getattr(self, f"grid_positions_{name}", None)
            if grid is not None:
                positions = positions + grid[:, start : start + value.shape[1]]
            streams[name] = self.input_projections[name](value) + positions
        names = list(tokens)
        flat = torch.cat([times[name].reshape(-1) for name in names])
        distinct, inverse = torch.unique(flat, return_inverse=True)
        table = self.time_mlp(timestep_embedding(distinct, self.config.time_embed_dim))
        pieces = inverse.split([times[name].numel() for name in names])
        embeddings = {
            name: TimeEmbedding(table, piece.reshape(times[name].shape))
            for name, piece in zip(names, pieces, strict=True)
        }
        return streams, embeddings

    def _full_indices(self, tokens: dict[str, torch.Tensor], starts: dict[str, int]) -> tuple[int, ...]:
        """Positions of the given streams' tokens in the full ``[visual; tactile; action]`` order."""
        layout = self.layout
        base = {"visual": 0, "tactile": layout.n_visual, "action": layout.n_visual + layout.n_tactile}
        indices: list[int] = []
        for name in self.backbone.modalities:
            if name in tokens:
                first = base[name] + starts.get(name, 0)
                indices += range(first, first + tokens[name].shape[1])
        return tuple(indices)

    def _mask_and_probe(
        self, query_rows: tuple[int, ...], key_columns: tuple[int, ...]
    ) -> tuple[torch.Tensor, AttentionProbe | None]:
        """The attention mask restricted to the given query rows / key columns (full-order
        indices), and AVTAG's index sets read off it: action query rows and the visual and
        tactile key columns the action may attend to. Memoised: both depend on the layout only."""
        cache_key = (query_rows, key_columns, self.attention_mask.device)
        if cache_key not in self._index_cache:
            device = self.attention_mask.device
            rows = torch.tensor(query_rows, device=device)
            mask = self.attention_mask[rows][:, torch.tensor(key_columns, device=device)]
            layout = self.layout
            first_action = layout.n_visual + layout.n_tactile
            action_rows = [i for i, row in enumerate(query_rows) if row >= first_action]
            probe = None
            if action_rows:
                visible = self.attention_mask[first_action]
                visual = [k for k, c in enumerate(key_columns) if c < layout.n_visual and visible[c]]
                tactile = [k for k, c in enumerate(key_columns) if layout.n_visual <= c < first_action and visible[c]]
                probe = AttentionProbe(
                    *(torch.tensor(x, dtype=torch.long, device=device) for x in (action_rows, visual, tactile))
                )
            self._index_cache[cache_key] = (mask, probe)
        return self._index_cache[cache_key]

    def predict_velocity(
        self,
        tokens: dict[str, torch.Tensor],
        times: dict[str, torch.Tensor],
        context: torch.Tensor | list,
        context_valid: dict[str, torch.Tensor],
        prefix: PrefixCache | None = None,
        starts: dict[str, int] | None = None,
        with_attention_stats: bool = False,
    ) -> dict[str, torch.Tensor]:
        """One pass of the denoiser.

        tokens: modality -> latent tokens (B, N_m, D_m) in token space; by default a stream holds
        its whole modality (clean conditioning tokens included), or it starts ``starts[m]`` tokens
        in. times: modality -> per-token flow time (B, N_m). prefix: cached keys/values of clean
        conditioning tokens (:meth:`encode_prefix`) that the streams then leave out. context:
        :meth:`encode_context`'s output or ``self.backbone.context_key_values`` of it (to reuse it
        across denoising steps). Returns modality -> velocity (B, N_m, D_m), plus ``p_v``, ``p_t``
        (B, S_a) when ``with_attention_stats`` and actions are among the streams.
        """
        starts = starts or {}
        query_names = [m for m in self.backbone.modalities if m in tokens]
        query_rows = self._full_indices(tokens, starts)
        prefix_columns = prefix.columns if prefix is not None else ()
        mask, probe = self._mask_and_probe(query_rows, prefix_columns + query_rows)
        streams, time_embeddings = self._embed(tokens, times, starts)
        output = self.backbone(
            streams,
            time_embeddings,
            context,
            context_valid,
            mask,
            prefix_key_values=prefix.key_values if prefix is not None else None,
            probe=probe if with_attention_stats else None,
        )
        velocities = {m: self.output_heads[m](output.tokens[m], time_embeddings[m]) for m in query_names}
        if with_attention_stats and probe is not None:
            velocities["p_v"], velocities["p_t"] = output.p_visual, output.p_tactile
        return velocities

    def encode_prefix(
        self,
        clean_tokens: dict[str, torch.Tensor],
        context: torch.Tensor | list,
        context_valid: dict[str, torch.Tensor],
    ) -> PrefixCache:
        """Per-layer keys/values of clean conditioning tokens at the start of their modality:
        the visual anchor (B, P_v, D_v) and, if given, the current tactile frame (B, P_t, D_t).

        Exact because the mask lets these tokens attend only to the anchor and themselves, never
        to the tokens being denoised; visual-cache inference computes them once per chunk."""
        times = {name: torch.zeros(value.shape[:2], device=value.device) for name, value in clean_tokens.items()}
        columns = self._full_indices(clean_tokens, {})
        mask, _ = self._mask_and_probe(columns, columns)
        outside = torch.ones(self.layout.total, dtype=torch.bool, device=mask.device)
        outside[list(columns)] = False
        if bool(self.attention_mask[list(columns)][:, outside].any()):
            raise ValueError("the prefix tokens attend to tokens outside the prefix; they cannot be cached")
        streams, time_embeddings = self._embed(clean_tokens, times)
        output = self.backbone(streams, time_embeddings, context, context_valid, mask, record_key_values=True)
        return PrefixCache(output.layer_key_values, columns)

    # ------------------------------------------------------------------------------ training
    def _frame_validity(
        self, is_pad: torch.Tensor | None, batch: int, frames: int, per_frame: int, device: torch.device
    ) -> torch.Tensor:
        """Per-token validity (B, frames * per_frame) from a per-frame padding mask."""
        if is_pad is None:
            return torch.ones(batch, frames * per_frame, dtype=torch.bool, device=device)
        return (~is_pad.bool()).repeat_interleave(per_frame, dim=1)

    def loss(self, batch: TensorDict, generator: torch.Generator | None = None) -> TensorDict:
        """Joint flow-matching loss of a training batch (see the data contract in docs/policy.md).

        Returns a TensorDict of scalars: ``loss`` (what to minimise), ``loss_v``, ``loss_t``,
        ``loss_a`` and ``loss_avtag``. ``loss_avtag`` is part of ``loss`` only for the ``vtwam``
        variant; for the other tactile variants it is reported, detached, as a diagnostic.
        ``generator`` fixes flow times and noise (e.g. to overfit a fixed set of targets).
        """
        config, layout = self.config, self.layout
        action = batch["action"].float()
        batch_size, device = action.shape[0], action.device
        frames_used = {
            "visual": config.num_visual_frames if config.predicts_future else 1,
            "tactile": config.num_tactile_frames if config.predicts_future else 1,
        }
        visual_clean = self._clean_tokens(batch, "visual", frames_used["visual"])
        tactile_clean = self._clean_tokens(batch, "tactile", frames_used["tactile"]) if config.has_tactile else None
        context, context_valid = self.encode_context(
            batch["proprio"],
            batch.get("instruction_tokens", None),
            visual_clean[:, : layout.n_first_visual],
            None if tactile_clean is None else tactile_clean[:, : layout.n_first_tactile],
        )
        flow_time = sample_flow_time(batch_size, generator, device)
        tokens, times, targets, valid = {}, {}, {}, {}
        # Noise order (tactile, action, visual) matches inference.
        if config.has_tactile:
            self._add_flow_stream(
                "tactile", tactile_clean, layout.n_first_tactile, flow_time, generator, tokens, times, targets
            )
            valid["tactile"] = self._frame_validity(
                batch.get("tactile_is_pad", None),
                batch_size,
                config.num_tactile_frames,
                config.tactile_tokens_per_frame,
                device,
            )[:, layout.n_first_tactile : layout.n_tactile]
        action_tokens = self.normalize_action(action)
        self._add_flow_stream("action", action_tokens, 0, flow_time, generator, tokens, times, targets)
        action_valid = (
            ~batch["action_is_pad"].bool()
            if "action_is_pad" in batch.keys()
            else torch.ones(action.shape[:2], dtype=torch.bool, device=device)
        )
        self._add_flow_stream(
            "visual", visual_clean, layout.n_first_visual, flow_time, generator, tokens, times, targets
        )
        valid["visual"] = self._frame_validity(
            batch.get("wrist_rgb_is_pad", None),
            batch_size,
            config.num_visual_frames,
            config.visual_tokens_per_frame,
            device,
        )[:, layout.n_first_visual : layout.n_visual]

        tokens = {m: tokens[m] for m in self.backbone.modalities}
        times = {m: times[m] for m in self.backbone.modalities}
        wants_stats = config.has_tactile
        velocities = self.predict_velocity(tokens, times, context, context_valid, with_attention_stats=wants_stats)

        zero = action.new_zeros(())
        loss_action = masked_mse(velocities["action"], targets["action"], action_valid)
        loss_visual = (
            masked_mse(velocities["visual"][:, layout.n_first_visual :], targets["visual"], valid["visual"])
            if config.predicts_future
            else zero
        )
        loss_tactile = (
            masked_mse(velocities["tactile"][:, layout.n_first_tactile :], targets["tactile"], valid["tactile"])
            if config.has_tactile and config.predicts_future
            else zero
        )
        if wants_stats:
            contact = (
                batch["contact"].bool() & action_valid if "contact" in batch.keys() else torch.zeros_like(action_valid)
            )
            loss_guidance = avtag_loss(velocities["p_v"], velocities["p_t"], contact)
        else:
            loss_guidance = zero
        total = (
            config.lambda_visual * loss_visual
            + config.lambda_tactile * loss_tactile
            + config.lambda_action * loss_action
        )
        if config.uses_avtag:
            total = total + config.lambda_avtag * loss_guidance
        else:
            loss_guidance = loss_guidance.detach()
        return TensorDict(
            {
                "loss": total,
                "loss_v": loss_visual,
                "loss_t": loss_tactile,
                "loss_a": loss_action,
                "loss_avtag": loss_guidance,
            },
            batch_size=[],
        )

    def _clean_tokens(self, batch: TensorDict, modality: str, frames: int) -> torch.Tensor:
        """Clean tokens of the window's first ``frames`` frames of ``modality`` ("visual" or
        "tactile"): the batch's pre-encoded ``<modality>_tokens`` (a latent table, see
        ``vtwam_policy.latents``) where it has them, else the frozen tokenizer's encoding of
        ``wrist_rgb`` / ``tactile``. (B, frames * P_m, D_m)."""
        config = self.config
        per_frame = config.visual_tokens_per_frame if modality == "visual" else config.tactile_tokens_per_frame
        cached = f"{modality}_tokens"
        if cached in batch.keys():
            tokens = batch[cached]
            width = self.visual_token_dim if modality == "visual" else self.tactile_token_dim
            if tokens.ndim != 3 or tokens.shape[1] < frames * per_frame or tokens.shape[2] != width:
                raise ValueError(
                    f"batch[{cached!r}] has shape {tuple(tokens.shape)}, expected (B, >= {frames * per_frame}, {width})"
                )
            return tokens[:, : frames * per_frame].float()
        if modality == "visual":
            return self.encode_visual(batch["wrist_rgb"][:, :frames])
        return self.encode_tactile(batch["tactile"][:, :frames])

    def _add_flow_stream(
        self,
        name: str,
        clean: torch.Tensor,
        n_conditioning: int,
        flow_time: torch.Tensor,
        generator: torch.Generator | None,
        tokens: dict,
        times: dict,
        targets: dict,
    ) -> None:
        """Noise the non-conditioning part of a stream; keep the first ``n_conditioning`` tokens clean."""
        conditioning, future = clean[:, :n_conditioning], clean[:, n_conditioning:]
        batch = clean.shape[0]
        if future.shape[1] == 0:
            tokens[name] = conditioning
            times[name] = torch.zeros(batch, n_conditioning, device=clean.device)
            return
        noise = torch.randn(future.shape, generator=generator, device=clean.device)
        tokens[name] = torch.cat([conditioning, interpolate(future, noise, flow_time)], dim=1)
        times[name] = torch.cat(
            [
                torch.zeros(batch, n_conditioning, device=clean.device),
                flow_time[:, None].expand(batch, future.shape[1]),
            ],
            dim=1,
        )
        targets[name] = velocity_target(future, noise)

    # ----------------------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_action_chunk(
        self,
        observation: TensorDict,
        mode: str = "visual_cache",
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> TensorDict:
        """Sample an action chunk (and, for world-model variants, the future it predicts).

        observation: TensorDict [B] with ``wrist_rgb`` (B, 128, 128, 3) uint8, ``tactile``
        (B, 6, 35, 20) mm (not for ``fastwam``), ``proprio`` (B, 17), optional
        ``instruction_tokens`` (B, L).
        mode: ``visual_cache`` (keys/values of the clean visual anchor and current tactile frame
        computed once; only future tactile and action tokens are denoised) or ``joint`` (every
        token passes through the model at every step and future vision is denoised too).
        ``sym`` lets tactile/action attend to future vision, so it supports ``joint`` only.
        Noise is drawn tactile first, then action, then (joint mode) vision, so both modes see the
        same tactile/action noise from the same generator.

        Returns TensorDict [B]: ``action`` (B, S_a, 7) in [-1, 1]; ``tactile`` (B, Tf, 6, 35, 20) mm
        (variants that predict touch); ``wrist_rgb`` (B, F, 128, 128, 3) uint8 (joint mode,
        variants that predict vision); ``p_v``, ``p_t`` (B, S_a): the action tokens' relative
        visual / tactile attention at the last denoising step.
        """
        if mode not in ("visual_cache", "joint"):
            raise ValueError(f"mode must be 'visual_cache' or 'joint', got {mode!r}")
        config, layout = self.config, self.layout
        if mode == "visual_cache" and not config.flags.visual_cache_exact:
            raise ValueError(
                f"variant {config.variant!r} lets tactile and action tokens attend to future vision, so "
                "visual-cache inference would change its output; use mode='joint'"
            )
        steps = num_steps or config.num_inference_steps
        proprio = observation["proprio"]
        batch, device = proprio.shape[0], proprio.device
        clean, noisy = {"visual": self.encode_visual(observation["wrist_rgb"].unsqueeze(1))}, {}
        if config.has_tactile:
            clean["tactile"] = self.encode_tactile(observation["tactile"].unsqueeze(1))
            if config.predicts_future:
                shape = (batch, layout.n_tactile - layout.n_first_tactile, self.tactile_token_dim)
                noisy["tactile"] = torch.randn(shape, generator=generator, device=device)
        noisy["action"] = torch.randn(batch, layout.n_action, config.action_dim, generator=generator, device=device)
        if mode == "joint" and config.predicts_future:
            shape = (batch, layout.n_visual - layout.n_first_visual, self.visual_token_dim)
            noisy["visual"] = torch.randn(shape, generator=generator, device=device)

        context, context_valid = self.encode_context(
            proprio, observation.get("instruction_tokens", None), clean["visual"], clean.get("tactile")
        )
        context = self.backbone.context_key_values(context)  # constant over the denoising steps
        if mode == "visual_cache":  # clean tokens: keys/values once, then only noisy streams
            prefix = self.encode_prefix(clean, context, context_valid)
            in_streams, starts = {}, {"tactile": layout.n_first_tactile}
        else:
            prefix, in_streams, starts = None, clean, {}
        query_names = [m for m in self.backbone.modalities if m in noisy or m in in_streams]
        schedule = euler_times(steps)
        stats: dict[str, torch.Tensor] = {}
        for step, (t_now, t_next) in enumerate(zip(schedule[:-1], schedule[1:], strict=True)):
            tokens, times = {}, {}
            for name in query_names:
                parts = [p for p in (in_streams.get(name), noisy.get(name)) if p is not None]
                tokens[name] = torch.cat(parts, dim=1)
                n_clean = in_streams[name].shape[1] if name in in_streams else 0
                times[name] = torch.cat(
                    [
                        torch.zeros(batch, n_clean, device=device),
                        torch.full((batch, tokens[name].shape[1] - n_clean), t_now, device=device),
                    ],
                    1,
                )
            last = step == steps - 1
            velocities = self.predict_velocity(
                tokens, times, context, context_valid, prefix, starts, with_attention_stats=last
            )
            for name in noisy:
                n_clean = in_streams[name].shape[1] if name in in_streams else 0
                noisy[name] = noisy[name] + (t_next - t_now) * velocities[name][:, n_clean:]
            if last:
                stats = {"p_v": velocities["p_v"], "p_t": velocities["p_t"]}

        result = {"action": self.denormalize_action(noisy["action"]).clamp(-1.0, 1.0), **stats}
        if "tactile" in noisy:
            result["tactile"] = self.decode_tactile(noisy["tactile"], len(config.tactile_offsets))
        if "visual" in noisy:
            result["wrist_rgb"] = self.decode_visual(noisy["visual"], len(config.visual_offsets))
        return TensorDict(result, batch_size=[batch])

    def dummy_observation(self, batch_size: int = 1) -> TensorDict:
        """A valid observation TensorDict [batch_size] (mid-grey image, no touch, zero proprio)."""
        device = self.action_mean.device
        size, tactile_shape = self.config.image_size, self.config.tactile_shape
        return TensorDict(
            {
                "wrist_rgb": torch.full((batch_size, size, size, 3), 128, dtype=torch.uint8, device=device),
                "tactile": torch.zeros(batch_size, *tactile_shape, device=device),
                "proprio": torch.zeros(batch_size, self.config.proprio_dim, device=device),
                "instruction_tokens": self.default_instruction_tokens.expand(batch_size, -1).clone(),
            },
            batch_size=[batch_size],
        )

    # --------------------------------------------------------------------------- checkpoints
    def _checkpoint_state(self) -> dict[str, torch.Tensor]:
        """Everything saved: parameters and persistent buffers, minus a user-supplied Wan VAE."""
        state = self.state_dict()
        if self.config.visual_tokenizer == "wan":
            state = {k: v for k, v in state.items() if not k.startswith("visual_vae.")}
        return {k: v.detach().contiguous().cpu() for k, v in state.items()}

    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``config.json`` and ``model.safetensors`` (normalisation stats are buffers in it)
        into ``directory``. Each file is written to a temporary file and renamed into place; the
        config goes last, so a directory with a config always has complete weights."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        _atomic_write(directory / WEIGHTS_FILE, lambda path: save_file(self._checkpoint_state(), str(path)))
        payload = {
            "format_version": CHECKPOINT_FORMAT_VERSION,
            "config": self.config.to_dict(),
            "normalization": {k: {p: v.tolist() for p, v in e.items()} for k, e in self.get_normalization().items()},
        }
        _atomic_write(directory / CONFIG_FILE, lambda path: path.write_text(json.dumps(payload, indent=2)))
        return directory

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        expected_config: VTWAMConfig | None = None,
        visual_vae: nn.Module | None = None,
        map_location: str | torch.device = "cpu",
    ) -> VTWAM:
        """Load a checkpoint written by :meth:`save`; refuse it (ValueError) if it is incomplete,
        corrupt, or built from a config other than ``expected_config`` (when given)."""
        config = read_checkpoint_config(directory)
        if expected_config is not None and config != expected_config:
            raise ValueError(
                f"checkpoint {directory} was saved with another config; differing fields "
                f"(checkpoint, expected): {config.differences(expected_config)}"
            )
        model = cls(config, visual_vae=visual_vae)
        model.load_weights(directory, map_location=map_location)
        return model

    def load_weights(self, directory: str | os.PathLike, map_location: str | torch.device = "cpu") -> None:
        """Load weights into this model; refuse a checkpoint of another config."""
        config = read_checkpoint_config(directory)
        if config != self.config:
            raise ValueError(
                f"checkpoint {directory} was saved with another config; differing fields "
                f"(checkpoint, this model): {config.differences(self.config)}"
            )
        path = Path(directory) / WEIGHTS_FILE
        if not path.is_file():
            raise ValueError(f"checkpoint weights file is missing: {path}")
        try:
            state = load_file(str(path), device=str(map_location))
        except (SafetensorError, OSError, ValueError) as error:
            raise ValueError(f"cannot read checkpoint weights file {path}: {error}") from error
        expected = self._checkpoint_state()
        missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
        if missing or unexpected:
            raise ValueError(
                f"weights file {path} does not match the model: missing {missing[:5]}, unexpected {unexpected[:5]}"
            )
        for key, value in state.items():
            if value.shape != expected[key].shape:
                raise ValueError(
                    f"weights file {path}: {key} has shape {tuple(value.shape)}, "
                    f"the model expects {tuple(expected[key].shape)}"
                )
        self.load_state_dict(state, strict=self.config.visual_tokenizer != "wan")
        if self.tactile_vae is not None:
            self.tactile_vae.frame_mean.copy_(self.tactile_mean)
            self.tactile_vae.frame_std.copy_(self.tactile_std)


def read_checkpoint_config(directory: str | os.PathLike) -> VTWAMConfig:
    """Read and validate ``config.json`` of a checkpoint directory (ValueError naming the file)."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise ValueError(f"checkpoint config file is missing: {path}")
    try:
        payload = json.loads(path.read_text())
        if payload.get("format_version") != CHECKPOINT_FORMAT_VERSION:
            raise ValueError(f"unsupported format_version {payload.get('format_version')!r}")
        return VTWAMConfig.from_dict(payload["config"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as error:
        raise ValueError(f"invalid checkpoint config file {path}: {error}") from error


def grid_positions(rows: int, cols: int, width: int) -> torch.Tensor:
    """Fixed 2-D sine-cosine position codes (rows * cols, width) of a row-major token grid, as MAE and DiT
    use: the first half of the channels encodes the row, the second half the column, each as sin / cos
    pairs at frequencies 1 / 10000^(k / (width / 4)). Values in [-1, 1] (rms 1/sqrt(2)), so a token's place
    in the frame is as loud as its content from the first step on; learned embeddings start at 0.02 and,
    in 3000 steps of the tiny preset, stay there (rms 0.023), which leaves attention nearly blind to
    where in the image a token is."""
    if width % 4:
        raise ValueError(f"grid position codes need a width divisible by 4, got {width}")
    quarter = width // 4
    frequencies = 1.0 / 10000.0 ** (torch.arange(quarter, dtype=torch.float32) / quarter)
    row, col = torch.meshgrid(
        torch.arange(rows, dtype=torch.float32), torch.arange(cols, dtype=torch.float32), indexing="ij"
    )
    angles = [axis.reshape(-1, 1) * frequencies for axis in (row, col)]
    return torch.cat([torch.sin(angles[0]), torch.cos(angles[0]), torch.sin(angles[1]), torch.cos(angles[1])], dim=1)


def _atomic_write(path: Path, write) -> None:
    """Write through ``write(tmp_path)`` into a temporary file beside ``path``, then rename it."""
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(handle)
    try:
        write(Path(temporary))
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save_figure(figure, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Lay out a matplotlib ``figure``, write it to ``path`` as PNG atomically (folders made as needed) and
    close it; returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        figure.tight_layout()
        _atomic_write(path, lambda temporary: figure.savefig(temporary, format="png", dpi=dpi))
    finally:
        plt.close(figure)
    return path


def compute_normalization(data: TensorDict | Iterable[TensorDict]) -> dict[str, dict[str, torch.Tensor]]:
    """Per-channel mean/std of ``proprio`` (17,), ``action`` (7,) and ``tactile`` (6,) over one
    training batch or an iterable of them, skipping padded action steps and tactile frames.
    Standard deviations are floored at 1e-2 (in each channel's units)."""
    batches = [data] if isinstance(data, TensorDict) else data
    sums: dict[str, list[torch.Tensor]] = {}

    def accumulate(key: str, values: torch.Tensor) -> None:
        values = values.double()
        entry = sums.setdefault(key, [torch.zeros(values.shape[-1], dtype=torch.float64)] * 2 + [torch.zeros(())])
        entry[0] = entry[0] + values.sum(0)
        entry[1] = entry[1] + values.pow(2).sum(0)
        entry[2] = entry[2] + values.shape[0]

    for batch in batches:
        accumulate("proprio", batch["proprio"].reshape(-1, batch["proprio"].shape[-1]))
        action = batch["action"]
        if "action_is_pad" in batch.keys():
            action = action[~batch["action_is_pad"].bool()]
        accumulate("action", action.reshape(-1, action.shape[-1]))
        if "tactile" in batch.keys():
            tactile = batch["tactile"]
            if "tactile_is_pad" in batch.keys():
                tactile = tactile[~batch["tactile_is_pad"].bool()]
            accumulate("tactile", tactile.movedim(-3, -1).reshape(-1, tactile.shape[-3]))
    stats = {}
    for key, (total, squares, count) in sums.items():
        if count == 0:
            continue
        mean = total / count
        std = (squares / count - mean.pow(2)).clamp_min(0).sqrt().clamp_min(STD_FLOOR)
        stats[key] = {"mean": mean.float(), "std": std.float()}
    return stats


def make_synthetic_batch(config: VTWAMConfig, batch_size: int, seed: int = 0) -> TensorDict:
    """A training batch that follows the data contract exactly, with structured random content
    (smooth images, sparse tactile bumps, actions in [-1, 1], a padded tail, some contact steps).

    For tests, benchmarks and examples; real windows come from the dataset module."""
    generator = torch.Generator().manual_seed(seed)
    size, (channels, height, width) = config.image_size, config.tactile_shape
    visual_frames, tactile_frames, horizon = (
        config.num_visual_frames,
        config.num_tactile_frames,
        config.action_horizon,
    )
    coarse = torch.rand(batch_size * visual_frames, 3, 8, 8, generator=generator)
    images = torch.nn.functional.interpolate(coarse, size=(size, size), mode="bilinear", align_corners=False)
    wrist_rgb = (images * 255).to(torch.uint8).reshape(batch_size, visual_frames, 3, size, size).movedim(2, -1)
    rows = torch.arange(height).float()[:, None]
    columns = torch.arange(width).float()[None, :]
    centre_row = torch.rand(batch_size, tactile_frames, 1, 1, 1, generator=generator) * height
    centre_column = torch.rand(batch_size, tactile_frames, 1, 1, 1, generator=generator) * width
    bump = torch.exp(-((rows - centre_row) ** 2 + (columns - centre_column) ** 2) / 8.0)
    depth = torch.rand(batch_size, tactile_frames, channels, 1, 1, generator=generator) * 1.5
    tactile = (bump * depth).float()
    action = torch.tanh(torch.randn(batch_size, horizon, config.action_dim, generator=generator)).cumsum(1) / horizon
    action_is_pad = torch.zeros(batch_size, horizon, dtype=torch.bool)
    action_is_pad[0, -3:] = True  # one window runs past its episode end
    contact = torch.rand(batch_size, horizon, generator=generator) > 0.5
    wrist_pad = torch.zeros(batch_size, visual_frames, dtype=torch.bool)
    wrist_pad[0, -1:] = True
    tactile_pad = torch.zeros(batch_size, tactile_frames, dtype=torch.bool)
    tactile_pad[0, -1:] = True
    instruction = tokenize_instruction(config.default_instruction, config.instruction_length, config.instruction_vocab)
    return TensorDict(
        {
            "wrist_rgb": wrist_rgb,
            "tactile": tactile,
            "proprio": torch.randn(batch_size, config.proprio_dim, generator=generator) * 0.1,
            "action": action.clamp(-1, 1),
            "action_is_pad": action_is_pad,
            "wrist_rgb_is_pad": wrist_pad,
            "tactile_is_pad": tactile_pad,
            "contact": contact,
            "instruction_tokens": instruction.expand(batch_size, -1).clone(),
        },
        batch_size=[batch_size],
    )
