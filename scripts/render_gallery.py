"""Generate the README pictures from the code: one view per task (scene + both tactile fields, colour = dz,
arrows = shear) taken mid-wipe / mid-insertion under the scripted expert, the six tasks' 128×128 wrist images
at the same steps (what a policy sees), and a WipeVase trace showing the touch-measured load, the true contact
force and the coverage through a support-drop disturbance.

Usage::

    MUJOCO_GL=egl python scripts/render_gallery.py [--tasks WipeVase ...] [--out docs/img]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

import vtwam_gym  # noqa: E402
from vtwam_gym.experts import axial_load  # noqa: E402


def task_view(env_id: str, seed: int = 0, max_steps: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """The rendered view and the wrist image at the expert's step with the largest tool contact force (a frame
    that shows touch)."""
    env = gym.make(env_id, render_mode="rgb_array", camera=True)
    expert = vtwam_gym.make_expert(env)
    obs, info = env.reset(seed=seed)
    best_force, best_frame, best_wrist = -1.0, env.render(), obs["wrist_rgb"]
    for _ in range(max_steps):
        obs, _, terminated, truncated, info = env.step(expert(obs))
        if info["contact_force"] > best_force and not (terminated or truncated):
            best_force, best_frame, best_wrist = info["contact_force"], env.render(), obs["wrist_rgb"]
        if terminated or truncated:
            break
    env.close()
    return best_frame, best_wrist


def wrist_strip(images: dict[str, np.ndarray], scale: int = 2, gap: int = 6, label_px: int = 14) -> np.ndarray:
    """The wrist images (128, 128, 3) side by side, each enlarged ``scale`` times (nearest pixel: the pixels
    are the observation's) under its task's name."""
    tiles = [np.kron(image, np.ones((scale, scale, 1), np.uint8)) for image in images.values()]
    height, width = tiles[0].shape[:2]
    strip = np.full((height + label_px, len(tiles) * (width + gap) - gap, 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        strip[label_px:, k * (width + gap): k * (width + gap) + width] = tile
    picture = Image.fromarray(strip)
    draw = ImageDraw.Draw(picture)
    for k, name in enumerate(images):
        draw.text((k * (width + gap) + 2, 1), name, fill=(0, 0, 0))
    return np.asarray(picture)


def save_png(image: np.ndarray, path: str) -> str:
    """Write ``image`` as a PNG atomically (a reader never sees half a file); returns ``path``."""
    partial = f"{path}.partial"
    Image.fromarray(image).save(partial, format="PNG")
    os.replace(partial, path)
    return path


def wipe_vase_trace(path: str, seed: int = 1) -> dict:
    """Plot one disturbed WipeVase expert episode: felt load vs true force, coverage, the support drop."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = gym.make("VTWAM/WipeVase-v0", camera=False, disturbance=True)
    expert = vtwam_gym.make_expert(env)
    obs, info = env.reset(seed=seed)
    k = env.unwrapped.sensor_config.taxel_shear_stiffness
    felt, true, coverage = [], [], []
    tare = axial_load(obs["tactile"], k)
    while True:
        obs, _, terminated, truncated, info = env.step(expert(obs))
        felt.append(axial_load(obs["tactile"], k) - tare)
        true.append(info["contact_force"])
        coverage.append(info["coverage"])
        if terminated or truncated:
            break
    plan = info["disturbance"]
    t = np.arange(1, len(felt) + 1) / 30.0
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=120)
    ax.plot(t, true, color="0.6", lw=2.5, label="true sponge–vase normal force (privileged)")
    ax.plot(t, felt, color="tab:red", lw=1.3, label="load felt by the two Xense pads (signed shear)")
    if plan["shift_body"]:
        drop = plan["shift_step"] / 30.0
        ax.axvspan(drop, drop + plan["shift_duration"] / 30.0, color="tab:blue", alpha=0.2,
                   label=f"support drops {-1000 * plan['shift_offset'][2]:.0f} mm")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax2 = ax.twinx()
    ax2.plot(t, coverage, color="tab:green", lw=1.5, ls="--", label="band coverage")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("coverage")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax.legend(lines, labels, fontsize=7, loc="upper left")
    ax.set_title(f"WipeVase expert, seed {seed}, disturbed: score {info['score']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    env.close()
    return {"score": info["score"], "steps": len(felt)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="*", default=list(vtwam_gym.TASK_NAMES))
    parser.add_argument("--out", default="docs/img")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    wrist_images = {}
    for name in args.tasks:
        frame, wrist_images[name] = task_view(vtwam_gym.task_id(name))
        print("wrote", save_png(frame, os.path.join(args.out, f"{name}.png")))
    print("wrote", save_png(wrist_strip(wrist_images), os.path.join(args.out, "wrist_views.png")))
    if "WipeVase" in args.tasks:
        path = os.path.join(args.out, "WipeVase_trace.png")
        print("wrote", path, wipe_vase_trace(path))


if __name__ == "__main__":
    main()
