"""Draw what a trained run's visual tokenizer keeps: wrist frames of a dataset (top row) and their
encode-decode reconstruction through the run's frozen visual VAE (bottom row).

    MUJOCO_GL=egl .venv/bin/python scripts/tokenizer_reconstructions.py --ckpt RUN --data data/InsertPlug \
        --out results/paper/diagnostics/InsertPlug-visual-tokenizer.png [--episodes 4] [--steps 0 30 60]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vtwam_policy.data import DemoDataset  # noqa: E402
from vtwam_policy.model import VTWAM, _atomic_write  # noqa: E402
from vtwam_policy.train import resolve_checkpoint  # noqa: E402


def reconstruction_sheet(model: VTWAM, dataset: DemoDataset, episodes: int, steps: list[int]) -> np.ndarray:
    """uint8 image (2·128, n·128, 3): the chosen frames above their reconstructions."""
    frames = []
    for index in range(min(episodes, dataset.num_episodes)):
        episode = dataset.episode(index)
        frames += [episode["wrist_rgb"][min(step, episode.batch_size[0] - 1)] for step in steps]
    frames = torch.stack(frames)
    with torch.no_grad():
        reconstructed = model.decode_visual(model.encode_visual(frames[:, None]), 1)[:, 0]
    return np.concatenate([np.concatenate(list(frames.numpy()), 1), np.concatenate(list(reconstructed.numpy()), 1)])


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 30, 60])
    args = parser.parse_args(argv)
    model = VTWAM.load(resolve_checkpoint(args.ckpt))
    sheet = reconstruction_sheet(model, DemoDataset(args.data, verify_checksums=False), args.episodes, args.steps)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(out, lambda temporary: Image.fromarray(sheet).save(temporary, format="PNG"))
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
