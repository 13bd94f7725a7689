"""Tokens of a dataset's frames, encoded once by the frozen tokenizers.

The tokenizers are pretrained and then frozen before the flow model trains (``train.py``), so
every stored frame has one fixed token sequence for the whole run. Encoding each frame once,
instead of re-encoding the window's frames at every optimiser step, removes the VAE encoders
from the training step; :meth:`DemoDataset.windows` then gathers tokens instead of frames.

The table lives in memory for the duration of one run and is rebuilt from the model's current
tokenizer weights whenever a run starts or resumes, so it can never be stale: there is no file
to go out of date. Encoding is deterministic (latent means, no sampling); the cached tokens equal
per-batch encoding up to the float rounding of a different batch composition.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: frames per encoder call (bounds the activation memory of the visual VAE at 128 x 128)
ENCODE_CHUNK = 256


@dataclass
class FrameLatents:
    """Per-frame tokens of every stored frame of a dataset, in the dataset's global frame order
    (episode after episode, each episode's ``T + 1`` frames in time order).

    visual: (F, P_v, D_v) float32, what :meth:`VTWAM.encode_visual` gives for one frame.
    tactile: (F, P_t, D_t) float32 (:meth:`VTWAM.encode_tactile`), or None for a model without touch.
    dataset: the :meth:`~vtwam_policy.data.DemoDataset.fingerprint` of the dataset it was encoded from
    (``DemoDataset.windows`` refuses a table of any other).
    """

    visual: torch.Tensor
    tactile: torch.Tensor | None
    dataset: str

    @property
    def num_frames(self) -> int:
        return self.visual.shape[0]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.visual, self.tactile) if t is not None)


def _encode_chunks(encode, frames: torch.Tensor, device: torch.device) -> torch.Tensor:
    """Frames (N, ...) -> tokens (N, P, D) on the CPU, ``ENCODE_CHUNK`` frames per call."""
    pieces = [
        encode(frames[start : start + ENCODE_CHUNK].to(device).unsqueeze(1)).float().cpu()
        for start in range(0, len(frames), ENCODE_CHUNK)
    ]
    return torch.cat(pieces)


@torch.no_grad()
def encode_dataset_frames(model, dataset, device: torch.device | str = "cpu") -> FrameLatents:
    """Encode every stored frame of ``dataset`` (a :class:`~vtwam_policy.data.DemoDataset`) with
    ``model``'s tokenizers (a :class:`~vtwam_policy.model.VTWAM` whose tokenizers are final).

    Returns a :class:`FrameLatents` on the CPU; runs the encoders on ``device``."""
    device = torch.device(device)
    visual, tactile = [], []
    was_training = model.training
    model.eval()
    try:
        for index in range(dataset.num_episodes):
            steps = dataset.episode(index)
            visual.append(_encode_chunks(model.encode_visual, steps["wrist_rgb"], device))
            if model.tactile_vae is not None:
                tactile.append(_encode_chunks(model.encode_tactile, steps["tactile"], device))
    finally:
        model.train(was_training)
    return FrameLatents(torch.cat(visual), torch.cat(tactile) if tactile else None, dataset.fingerprint())
