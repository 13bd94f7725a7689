"""Drawing the tactile fields: colour for the normal indentation ``dz``, arrows for the shear ``(dx, dy)``.

Pure numpy (no matplotlib), so ``env.render()`` stays cheap enough to record videos of every trial.
"""

from __future__ import annotations

import numpy as np

# A perceptually ordered colour ramp (dark blue → teal → yellow), sampled at 5 points and interpolated.
_RAMP = np.array(
    [[20, 24, 64], [35, 90, 140], [40, 160, 140], [170, 210, 70], [250, 240, 80]], dtype=float
)


def colormap(values: np.ndarray, vmax: float) -> np.ndarray:
    """Map ``values`` (...,) in [0, vmax] to RGB uint8 (..., 3)."""
    t = np.clip(values / max(vmax, 1e-9), 0.0, 1.0) * (len(_RAMP) - 1)
    lo = np.floor(t).astype(int)
    hi = np.minimum(lo + 1, len(_RAMP) - 1)
    frac = (t - lo)[..., None]
    return ((1 - frac) * _RAMP[lo] + frac * _RAMP[hi]).astype(np.uint8)


def _draw_line(img: np.ndarray, r0: float, c0: float, r1: float, c1: float, color) -> None:
    n = int(max(abs(r1 - r0), abs(c1 - c0))) + 1
    rows = np.clip(np.rint(np.linspace(r0, r1, n)).astype(int), 0, img.shape[0] - 1)
    cols = np.clip(np.rint(np.linspace(c0, c1, n)).astype(int), 0, img.shape[1] - 1)
    img[rows, cols] = color


def tactile_panel(field: np.ndarray, cell_px: int = 6, dz_max_mm: float = 1.0,
                  shear_px_per_mm: float = 12.0, stride: int = 3) -> np.ndarray:
    """Render one pad's deformation field ``field`` (3, rows, cols) [mm] as an RGB image.

    Rows (along the finger) run down the image, columns across it.  ``dz`` is the colour; every
    ``stride``-th taxel gets a white arrow of its shear ``(dx, dy)`` scaled by ``shear_px_per_mm``.
    Returns uint8 (rows·cell_px, cols·cell_px, 3).
    """
    dx, dy, dz = field
    img = np.repeat(np.repeat(colormap(dz, dz_max_mm), cell_px, axis=0), cell_px, axis=1)
    half = cell_px / 2
    for r in range(stride // 2, dz.shape[0], stride):
        for c in range(stride // 2, dz.shape[1], stride):
            r0, c0 = r * cell_px + half, c * cell_px + half
            r1, c1 = r0 + dx[r, c] * shear_px_per_mm, c0 + dy[r, c] * shear_px_per_mm
            if abs(r1 - r0) + abs(c1 - c0) < 1.0:
                img[int(r0), int(c0)] = (255, 255, 255)
                continue
            _draw_line(img, r0, c0, r1, c1, (255, 255, 255))
            img[int(np.clip(r1, 0, img.shape[0] - 1)), int(np.clip(c1, 0, img.shape[1] - 1))] = (255, 60, 60)
    return img


def compose_view(scene: np.ndarray, tactile: np.ndarray, gap: int = 6) -> np.ndarray:
    """Place the scene image (H, W, 3) and the two pads' panels of ``tactile`` (6, rows, cols) side by side."""
    height = scene.shape[0]
    rows = tactile.shape[1]
    cell = max(2, (height - 2 * gap) // rows)
    panels = [tactile_panel(tactile[3 * k : 3 * k + 3], cell_px=cell) for k in range(2)]
    pw = panels[0].shape[1]
    out = np.full((height, scene.shape[1] + 2 * (pw + gap) + gap, 3), 255, dtype=np.uint8)
    out[:, : scene.shape[1]] = scene
    top = (height - panels[0].shape[0]) // 2
    for k, panel in enumerate(panels):
        left = scene.shape[1] + gap + k * (pw + gap)
        out[top : top + panel.shape[0], left : left + pw] = panel
    return out
