"""Mixture-of-Transformers backbone with the (asymmetric) MoT attention mask.

Every expert (visual, tactile, action) has its own norms, QKV and output projections, FFN,
cross-attention to the conditioning context (language + proprio) and adaLN time modulation; the
experts meet in ONE attention over the concatenated tokens ``[X_v; X_t; X_a]`` whose block mask
comes from :func:`build_attention_mask` — the only place where the mask rules live.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from vtwam_policy.avtag import average_over_layers, relative_attention
from vtwam_policy.config import variant_flags

MODALITIES = ("visual", "tactile", "action")


def build_attention_mask(
    n_first_visual: int,
    n_visual: int,
    n_tactile: int,
    n_action: int,
    variant: str = "vtwam",
    n_first_tactile: int | None = None,
) -> torch.Tensor:
    """Block attention mask over tokens ordered ``[visual; tactile; action]``.

    Returns a bool tensor (N, N), N = n_visual + n_tactile + n_action, **True where the query row
    may attend to the key column** (the paper's 0 entries; False is its -inf).

    The rules follow the variant's flags (:class:`~vtwam_policy.config.VariantFlags`).
    Asymmetric mask (``vtwam``, ``asym_tseq``, ``dp_tactile``; the paper's equations):
      - visual rows: no tactile or action keys (M_{v->t}, M_{v->a} = -inf). Within vision the
        first-frame tokens see only the first frame and future-frame tokens see all vision, so the
        visual anchor never depends on noisy tokens (this makes visual-cache inference exact).
      - tactile rows: the first visual frame only (M_{t->v}), no action keys (M_{t->a}).
        Within touch, if ``n_first_tactile`` is given, the current (clean) tactile frame's tokens
        see only themselves and future tactile tokens see the whole tactile sequence — the clean
        conditioning frame must not absorb noise, and without this rule ``asym_t0``'s restriction
        would leak later frames into the action through the first frame. If it is None, full
        attention within touch.
      - action rows: the first visual frame (M_{a->v}), all tactile tokens (M_{a->t} = 0), all
        action tokens.
    ``action_sees_tactile == "first_frame"`` (``asym_t0``): as above, but action rows see only the
      first ``n_first_tactile`` tactile tokens (which must then be given).
    ``symmetric_attention`` (``sym``): every token sees every token (all True).
    no tactile expert (``fastwam``): ``n_tactile`` must be 0 (a ValueError otherwise), rules as
      the asymmetric mask on the remaining blocks.
    An unknown variant name is a ``ValueError``.
    """
    flags = variant_flags(variant)
    for name, value in (("n_visual", n_visual), ("n_tactile", n_tactile), ("n_action", n_action)):
        if value < 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
    if not 0 <= n_first_visual <= n_visual:
        raise ValueError(f"n_first_visual must be in [0, n_visual={n_visual}], got {n_first_visual}")
    if n_first_tactile is not None and not 0 <= n_first_tactile <= n_tactile:
        raise ValueError(f"n_first_tactile must be in [0, n_tactile={n_tactile}], got {n_first_tactile}")
    first_frame_only = flags.action_sees_tactile == "first_frame"
    if not flags.has_tactile_expert and n_tactile != 0:
        raise ValueError(f"variant {variant!r} has no tactile tokens; n_tactile must be 0, got {n_tactile}")
    if first_frame_only and n_first_tactile is None:
        raise ValueError(f"variant {variant!r} needs n_first_tactile (the tokens of the first tactile frame)")

    total = n_visual + n_tactile + n_action
    if flags.symmetric_attention:
        return torch.ones(total, total, dtype=torch.bool)

    mask = torch.zeros(total, total, dtype=torch.bool)
    visual = slice(0, n_visual)
    first_visual = slice(0, n_first_visual)
    tactile = slice(n_visual, n_visual + n_tactile)
    action = slice(n_visual + n_tactile, total)

    mask[first_visual, first_visual] = True
    mask[n_first_visual:n_visual, visual] = True

    mask[tactile, first_visual] = True
    if n_first_tactile is None:
        mask[tactile, tactile] = True
    else:
        first_tactile = slice(n_visual, n_visual + n_first_tactile)
        mask[first_tactile, first_tactile] = True
        mask[n_visual + n_first_tactile : n_visual + n_tactile, tactile] = True

    mask[action, first_visual] = True
    if first_frame_only:
        mask[action, n_visual : n_visual + n_first_tactile] = True
    else:
        mask[action, tactile] = True
    mask[action, action] = True
    return mask


# ------------------------------------------------------------------------------------ layers


def _modulate(normed: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return normed * (1 + scale) + shift


def attention(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Scaled dot-product attention, (B, H, N_q, Dh) x (B, H, N_k, Dh) -> (B, H, N_q, Dh); ``mask`` True = may attend.

    Under CPU bf16 autocast it runs in fp32: PyTorch's CPU flash-attention backward is ~3x slower in bf16 than
    in fp32 at these head sizes (measured here, 16 x 4 heads x 238 tokens x 16), so only the linear layers, where
    bf16 pays, run in bf16. On CUDA autocast is left to do what it does."""
    if query.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        with torch.autocast("cpu", enabled=False):
            return F.scaled_dot_product_attention(query.float(), key.float(), value.float(), attn_mask=mask)
    return F.scaled_dot_product_attention(query, key, value, attn_mask=mask)


def _heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(B, N, H * Dh) -> (B, H, N, Dh)."""
    batch, tokens, _ = x.shape
    return x.reshape(batch, tokens, num_heads, -1).transpose(1, 2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, H, N, Dh) -> (B, N, H * Dh)."""
    batch, heads, tokens, head_dim = x.shape
    return x.transpose(1, 2).reshape(batch, tokens, heads * head_dim)


class ExpertLayer(nn.Module):
    """One expert's weights in one MoT layer: adaLN-modulated self-attention projections,
    cross-attention to the context, and an adaLN-modulated FFN."""

    def __init__(
        self,
        width: int,
        ffn_width: int,
        num_heads: int,
        head_dim: int,
        context_width: int,
    ):
        super().__init__()
        attention_width = num_heads * head_dim
        self.num_heads = num_heads
        self.attention_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * attention_width)
        self.attention_out = nn.Linear(attention_width, width)
        self.cross_norm = nn.LayerNorm(width, eps=1e-6)
        self.cross_query = nn.Linear(width, attention_width)
        self.cross_key_value = nn.Linear(context_width, 2 * attention_width)
        self.cross_out = nn.Linear(attention_width, width)
        self.ffn_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ffn = nn.Sequential(nn.Linear(width, ffn_width), nn.GELU(), nn.Linear(ffn_width, width))

    def context_key_value(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention keys/values of the context (B, L, context_width) -> 2 x (B, H, L, Dh)."""
        key, value = self.cross_key_value(context).chunk(2, dim=-1)
        return _heads(key, self.num_heads), _heads(value, self.num_heads)

    def project_qkv(self, x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor):
        """x: (B, N, width) -> q, k, v: (B, H, N, Dh)."""
        qkv = self.qkv(_modulate(self.attention_norm(x), shift, scale))
        return tuple(_heads(part, self.num_heads) for part in qkv.chunk(3, dim=-1))

    def finish(
        self,
        x: torch.Tensor,
        attended: torch.Tensor,
        gate_attention: torch.Tensor,
        shift_ffn: torch.Tensor,
        scale_ffn: torch.Tensor,
        gate_ffn: torch.Tensor,
        context_key_value: tuple[torch.Tensor, torch.Tensor],
        context_mask: torch.Tensor,
    ) -> torch.Tensor:
        """Residual updates after the joint attention: attention output, cross-attention, FFN."""
        x = x + gate_attention * self.attention_out(attended)
        query = _heads(self.cross_query(self.cross_norm(x)), self.num_heads)
        key, value = context_key_value
        cross = attention(query, key, value, context_mask)
        x = x + self.cross_out(_merge_heads(cross))
        return x + gate_ffn * self.ffn(_modulate(self.ffn_norm(x), shift_ffn, scale_ffn))


@dataclass
class TimeEmbedding:
    """Per-token time embeddings stored once per distinct flow time.

    All tokens of a stream share at most a few times (0 for clean conditioning, the sample's t
    for the rest), so time-conditioned maps run on ``table`` (K, D) and are gathered to tokens
    through ``index`` (B, N): the same values as a per-token map, at a fraction of the work."""

    table: torch.Tensor
    index: torch.Tensor

    def apply(self, module: nn.Module) -> torch.Tensor:
        """``module`` applied per token: (B, N, out) from (K, out).

        ``index_select``, not advanced indexing: its backward is one ``index_add`` where
        ``table[index]``'s is an accumulating ``index_put`` (~16 % of a CPU training step)."""
        per_value = module(self.table)
        return per_value.index_select(0, self.index.reshape(-1)).reshape(*self.index.shape, per_value.shape[-1])


@dataclass
class AttentionProbe:
    """Which rows/columns AVTAG reads: action query rows and the visual / tactile key columns the
    action may attend to, as index tensors into the (query, key) axes of one layer's attention."""

    action_rows: torch.Tensor
    visual_columns: torch.Tensor
    tactile_columns: torch.Tensor


@dataclass
class BackboneOutput:
    tokens: dict[str, torch.Tensor]
    layer_key_values: list[tuple[torch.Tensor, torch.Tensor]] | None = None
    p_visual: torch.Tensor | None = None  # (B, S_a), averaged over heads and layers
    p_tactile: torch.Tensor | None = None


class MoTBackbone(nn.Module):
    """Stack of MoT layers. ``experts`` maps modality -> (width, ffn_width); present modalities
    are always concatenated in the order visual, tactile, action.

    Each expert's adaLN modulation for all layers comes from one linear map of the time
    embedding (the same parameters as one map per layer, in one call: inference on a CPU is
    bound by the number of small kernels, not by their size)."""

    def __init__(
        self,
        experts: dict[str, tuple[int, int]],
        depth: int,
        num_heads: int,
        head_dim: int,
        context_width: int,
        time_embed_dim: int,
    ):
        super().__init__()
        unknown = set(experts) - set(MODALITIES)
        if unknown:
            raise ValueError(f"unknown expert modalities: {sorted(unknown)}")
        self.modalities = [m for m in MODALITIES if m in experts]
        self.num_heads = num_heads
        self.depth = depth
        self.layers = nn.ModuleList(
            nn.ModuleDict(
                {
                    name: ExpertLayer(width, ffn_width, num_heads, head_dim, context_width)
                    for name, (width, ffn_width) in experts.items()
                }
            )
            for _ in range(depth)
        )
        # adaLN: per layer shift/scale/gate for attention and for the FFN, from the flow time.
        self.modulations = nn.ModuleDict(
            {
                name: nn.Sequential(nn.SiLU(), nn.Linear(time_embed_dim, depth * 6 * width))
                for name, (width, _) in experts.items()
            }
        )

    def context_key_values(self, context: torch.Tensor) -> list[dict[str, tuple[torch.Tensor, torch.Tensor]]]:
        """Per layer and expert, the cross-attention keys/values of the context (B, L, width_c).
        Constant while denoising one chunk, so inference computes them once."""
        return [{name: layer[name].context_key_value(context) for name in layer} for layer in self.layers]

    def forward(
        self,
        streams: dict[str, torch.Tensor],
        time_embeddings: dict[str, TimeEmbedding],
        context: torch.Tensor | list[dict[str, tuple[torch.Tensor, torch.Tensor]]],
        context_valid: dict[str, torch.Tensor],
        mask: torch.Tensor,
        prefix_key_values: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
        record_key_values: bool = False,
        probe: AttentionProbe | None = None,
    ) -> BackboneOutput:
        """Run all layers.

        streams: modality -> (B, N_m, width_m); time_embeddings: modality -> per-token time embedding;
        context: (B, L, context_width), or its :meth:`context_key_values`, with context_valid
        modality -> (B, L) bool, the context tokens each expert may attend to; mask:
        (N_q, N_prefix + N_q) bool, True = may attend, rows in stream order, columns = [prefix keys;
        stream keys]; prefix_key_values: per layer (k, v), each
        (B, H, N_prefix, Dh), keys computed earlier and reused (visual-cache inference);
        record_key_values: also return every layer's (k, v) of the streams; probe: collect
        AVTAG's relative attention (p_v, p_t) per layer.
        """
        names = [m for m in self.modalities if m in streams]
        sizes = [streams[m].shape[1] for m in names]
        context_masks = {name: context_valid[name][:, None, None, :] for name in names}
        cross = self.context_key_values(context) if isinstance(context, torch.Tensor) else context
        modulations = {
            name: time_embeddings[name].apply(self.modulations[name]).chunk(6 * self.depth, dim=-1) for name in names
        }
        hidden = dict(streams)
        recorded: list[tuple[torch.Tensor, torch.Tensor]] = []
        relative: list[tuple[torch.Tensor, torch.Tensor]] = []
        for index, layer in enumerate(self.layers):
            queries, keys, values = [], [], []
            for name in names:
                shift, scale = modulations[name][6 * index : 6 * index + 2]
                q, k, v = layer[name].project_qkv(hidden[name], shift, scale)
                queries.append(q)
                keys.append(k)
                values.append(v)
            query = torch.cat(queries, dim=2)
            key = torch.cat(keys, dim=2)
            value = torch.cat(values, dim=2)
            if record_key_values:
                recorded.append((key, value))
            if prefix_key_values is not None:
                prefix_key, prefix_value = prefix_key_values[index]
                key = torch.cat([prefix_key, key], dim=2)
                value = torch.cat([prefix_value, value], dim=2)
            if probe is not None:
                relative.append(
                    relative_attention(
                        query.index_select(2, probe.action_rows),  # (index_select: see TimeEmbedding.apply)
                        key[:, :, probe.visual_columns],
                        key[:, :, probe.tactile_columns],
                    )
                )
            attended = _merge_heads(attention(query, key, value, mask))
            for name, piece in zip(names, attended.split(sizes, dim=1), strict=True):
                gate_attention, shift_ffn, scale_ffn, gate_ffn = modulations[name][6 * index + 2 : 6 * index + 6]
                hidden[name] = layer[name].finish(
                    hidden[name],
                    piece,
                    gate_attention,
                    shift_ffn,
                    scale_ffn,
                    gate_ffn,
                    cross[index][name],
                    context_masks[name],
                )
        output = BackboneOutput(tokens=hidden, layer_key_values=recorded if record_key_values else None)
        if relative:
            output.p_visual, output.p_tactile = average_over_layers(relative)
        return output
