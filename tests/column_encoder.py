"""A stand-in visual tokenizer for the linear-probe tests: an image's column brightness profile, blurred."""

from __future__ import annotations

import torch

from vtwam_policy.config import VTWAMConfig


class ColumnEncoder:
    """``encode_visual``: uint8 frames (B, T, H, W, 3) -> (B·T, W / 16, 16), the column profile blurred by a Gaussian
    of ``sigma_px`` pixels, so that a linear map can read (and interpolate) where a bright column is."""

    config = VTWAMConfig.tiny()

    def __init__(self, sigma_px: float = 4.0):
        self.radius = int(3 * sigma_px)
        self.kernel = torch.exp(-0.5 * (torch.arange(-self.radius, self.radius + 1.0) / sigma_px) ** 2)

    def encode_visual(self, frames: torch.Tensor) -> torch.Tensor:
        profile = frames.float().mean(dim=(-1, -3)).flatten(0, 1)  # (N, W) column brightness
        blurred = torch.nn.functional.conv1d(profile[:, None], self.kernel[None, None], padding=self.radius)
        return blurred.reshape(len(profile), -1, 16)
