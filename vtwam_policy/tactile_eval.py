"""Tactile prediction quality (the paper's Table III): how well a world-model variant predicts future touch.

On held-out demonstrations (episodes never trained on), every ``stride``-th window: the model, in joint inference
mode, predicts the tactile frames at ``t + tactile_offsets`` from the observation at ``t``; the prediction is
compared with the recorded frames. The floor any model must beat is **copy-the-current-frame** (predict
``tactile_t`` for every future frame); the ceiling of a predictor in the tactile tokenizer's latent space is the
**tokenizer's reconstruction** of the true future frames (encode, decode).

Both metrics are computed on the *contact deformation* ``Δ = field - field_0``: the field minus the episode's
first frame, where the tool is held and touches nothing. (In simulation every taxel carries the grasp's static
deformation, so the raw field is never zero; the paper's "non-zero deformation regions" are the regions the
contact deforms.)

* ``l2`` [mm]: the root mean square over every taxel and component (2 pads × 3 × 35 × 20) of the error of Δ, per
  future frame, averaged over frames and windows (lower is better).
* ``cosine``: the cosine between the predicted and the true 3-D deformation vector of a taxel (the 3 components
  of one pad at one grid point), averaged over the taxels whose true |Δ| exceeds ``active_mm`` (0.01 mm), over
  frames and windows (higher is better). Frames without any such taxel do not count.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from vtwam_policy.config import variant_flags

#: a taxel counts as deformed by contact where its true |Δ| exceeds this [mm]
ACTIVE_MM = 0.01


def predicts_touch(variant: str) -> bool:
    """Whether ``variant`` predicts future touch (has a tactile expert and denoises the future)."""
    flags = variant_flags(variant)
    return flags.has_tactile_expert and flags.predicts_future


def _taxel_vectors(fields: torch.Tensor) -> torch.Tensor:
    """(..., 6, 35, 20) -> (..., 2, 35, 20, 3): the two pads' 3-component vectors per taxel."""
    shape = fields.shape[:-3]
    return fields.reshape(*shape, 2, 3, *fields.shape[-2:]).movedim(-3, -1)


def frame_metrics(predicted: torch.Tensor, true: torch.Tensor, reference: torch.Tensor, active_mm: float = ACTIVE_MM):
    """Per-frame ``l2`` [mm] and ``cosine`` of predicted against true fields, both (N, 6, 35, 20) mm, with the
    episodes' contact-free first frames ``reference`` (N, 6, 35, 20). Returns two (N,) arrays; cosine is NaN on
    frames without any deformed taxel."""
    delta_predicted, delta_true = predicted - reference, true - reference
    l2 = (delta_predicted - delta_true).pow(2).flatten(1).mean(1).sqrt()
    vectors_predicted, vectors_true = _taxel_vectors(delta_predicted), _taxel_vectors(delta_true)
    active = vectors_true.norm(dim=-1) > active_mm
    cosine = torch.nn.functional.cosine_similarity(vectors_predicted, vectors_true, dim=-1, eps=1e-12)
    counts = active.flatten(1).sum(1)
    mean_cosine = (cosine * active).flatten(1).sum(1) / counts.clamp(min=1)
    mean_cosine[counts == 0] = float("nan")
    return l2.numpy(), mean_cosine.numpy()


def tactile_prediction_quality(model, dataset, stride: int = 8, batch_size: int = 16, seed: int = 0) -> dict:
    """Table III's metrics of ``model`` (a variant that predicts touch, in joint mode) and of
    copy-the-current-frame on ``dataset`` (held-out demonstrations), every ``stride``-th window; future frames past
    an episode's end are left out. Returns per predictor the mean ``l2`` and ``cosine`` with their 95 % bootstrap
    intervals over windows, and the per-offset means."""
    from vtwam_policy.stats import bootstrap_mean_interval
    from vtwam_policy.tokenizers import tokenize_instruction

    config = model.config
    if not predicts_touch(config.variant):
        raise ValueError(f"variant {config.variant!r} does not predict touch")
    tokens = tokenize_instruction(dataset.metadata["instruction"], config.instruction_length, config.instruction_vocab)
    index = dataset.window_index()  # (episode, step) of every window
    picks = torch.nonzero(index[:, 1] % stride == 0).flatten()
    generator = torch.Generator().manual_seed(seed)
    predictors = ("model", "copy_current", "tokenizer_reconstruction")
    rows: dict[str, dict[str, list]] = {name: {"l2": [], "cosine": []} for name in predictors}
    offsets = list(config.tactile_offsets)
    for chunk in picks.split(batch_size):
        batch = dataset.windows(chunk)
        first_frames = torch.stack([dataset.episode(int(e))["tactile"][0] for e in index[chunk, 0]])
        observation = TensorDict(
            {
                "wrist_rgb": batch["wrist_rgb"][:, 0],
                "tactile": batch["tactile"][:, 0],
                "proprio": batch["proprio"],
                "instruction_tokens": tokens.expand(len(chunk), -1),
            },
            batch_size=[len(chunk)],
        )
        true, valid = batch["tactile"][:, 1:], ~batch["tactile_is_pad"][:, 1:]
        current = batch["tactile"][:, :1].expand_as(true)
        with torch.no_grad():
            predicted = model.predict_action_chunk(observation, mode="joint", generator=generator)["tactile"]
            # the best any prediction in the tokenizer's latent space can do
            reconstructed = model.decode_tactile(model.encode_tactile(true), true.shape[1])
        for name, guess in (
            ("model", predicted),
            ("copy_current", current),
            ("tokenizer_reconstruction", reconstructed),
        ):
            for k in range(len(offsets)):
                keep = valid[:, k]
                if keep.any():
                    l2, cosine = frame_metrics(guess[keep, k], true[keep, k], first_frames[keep])
                    rows[name]["l2"].append((k, l2))
                    rows[name]["cosine"].append((k, cosine))
    report = {"windows": int(len(picks)), "stride": stride, "offsets": offsets, "active_mm": ACTIVE_MM}
    for name, metrics in rows.items():
        entry = {}
        for metric, parts in metrics.items():
            values = np.concatenate([v for _, v in parts])
            values = values[np.isfinite(values)]
            entry[metric] = float(values.mean())
            entry[f"{metric}_ci95"] = bootstrap_mean_interval(values.tolist())
            entry[f"{metric}_per_offset"] = {
                offsets[k]: float(np.nanmean(np.concatenate([v for j, v in parts if j == k])))
                for k in range(len(offsets))
            }
        report[name] = entry
    return report
