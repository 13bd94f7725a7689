"""The paper's attention figure in simulation: the action expert's relative visual / tactile attention (p_v, p_t)
over one disturbed trial, beside the tool's contact force and the wrist view at a few moments.

    MUJOCO_GL=egl python scripts/attention_trace.py --ckpt VT-WAM=runs/paper/table1/WipeVase-vtwam-s0-<hash> \
        [--ckpt M3=runs/.../WipeVase-asym_tseq-s0-<hash>] [--task WipeVase] [--seed S] \
        [--out results/paper/attention_trace.png]

Every model runs the same disturbed trial (the same seed, so the same disturbance plan): by default the first
validation seed (200000, 200001, ...) whose plan moves the task's shift body (for WipeVase the support plane,
which drops 10–30 mm mid-episode). p_v and p_t are the action tokens' shares of attention on visual and on
tactile keys at the last denoising step of each replanned chunk (``VTWAM.predict_action_chunk``), averaged over
the chunk's action tokens, and held over the steps that chunk executes. Writes the figure and a JSON of the
traces beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402
from vtwam_policy.evaluation import VALIDATION_SEED_BASE  # noqa: E402
from vtwam_policy.model import VTWAM, save_figure  # noqa: E402
from vtwam_policy.rollout import ChunkExecutor  # noqa: E402
from vtwam_policy.train import resolve_checkpoint  # noqa: E402


def disturbed_seed(task: str, first: int = VALIDATION_SEED_BASE, tries: int = 200) -> int:
    """The first seed from ``first`` whose disturbance plan moves the task's shift body."""
    env = gym.make(vtwam_gym.task_id(task), camera=False, disturbance=True)
    try:
        for seed in range(first, first + tries):
            _, info = env.reset(seed=seed)
            if info["disturbance"].get("shift_body") is not None:
                return seed
    finally:
        env.close()
    raise ValueError(f"no seed in [{first}, {first + tries}) of {task} moves its shift body")


def trace(model: VTWAM, task: str, seed: int, snapshots: int = 4) -> dict:
    """One disturbed trial: per control step p_v, p_t (of the chunk being executed), contact force [N],
    score; the disturbance plan; and ``snapshots`` wrist frames at evenly spaced steps."""
    env = gym.make(vtwam_gym.task_id(task), disturbance=True)
    executor = ChunkExecutor(model)
    observation, info = env.reset(seed=seed)
    executor.reset(seed)
    rows: dict[str, list] = {"p_v": [], "p_t": [], "contact_force": [], "score": []}
    frames, terminated, truncated = [observation["wrist_rgb"]], False, False
    while not (terminated or truncated):
        action = executor(observation)
        chunk = executor.last_chunk
        rows["p_v"].append(float(chunk["p_v"].mean()) if "p_v" in chunk.keys() else float("nan"))
        rows["p_t"].append(float(chunk["p_t"].mean()) if "p_t" in chunk.keys() else float("nan"))
        observation, _, terminated, truncated, info = env.step(action)
        rows["contact_force"].append(float(info["contact_force"]))
        rows["score"].append(float(info["score"]))
        frames.append(observation["wrist_rgb"])
    env.close()
    picks = np.linspace(0, len(frames) - 1, snapshots).round().astype(int)
    return {
        "seed": seed,
        "disturbance": info["disturbance"],
        "steps": len(rows["score"]),
        **rows,
        "snapshot_steps": picks.tolist(),
        "snapshots": [frames[i] for i in picks],
    }


def plot(traces: dict[str, dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = len(traces)
    figure = plt.figure(figsize=(5.5 * columns, 6.5))
    grid = figure.add_gridspec(3, columns * 4, height_ratios=[2.2, 1.3, 1.2])
    for column, (label, result) in enumerate(traces.items()):
        steps = np.arange(result["steps"])
        plan = result["disturbance"]
        attention = figure.add_subplot(grid[0, column * 4 : column * 4 + 4])
        attention.plot(steps, result["p_v"], label="p_v (visual)", color="tab:blue")
        attention.plot(steps, result["p_t"], label="p_t (tactile)", color="tab:red")
        force = figure.add_subplot(grid[1, column * 4 : column * 4 + 4], sharex=attention)
        force.plot(steps, result["contact_force"], color="black")
        for axis in (attention, force):
            if plan.get("shift_body") is not None:
                start = plan["shift_step"]
                axis.axvspan(
                    start,
                    start + plan["shift_duration"],
                    color="orange",
                    alpha=0.3,
                    label=f"{plan['shift_body']} moves" if axis is attention else None,
                )
            for step in result["snapshot_steps"]:
                axis.axvline(step, color="grey", lw=0.5, ls=":")
        attention.set_title(f"{label}: seed {result['seed']}, score {result['score'][-1]:.1f}")
        attention.set_ylabel("relative attention")
        attention.legend(fontsize=8, loc="upper right")
        force.set_ylabel("|F| tool-object [N]")
        force.set_xlabel("control step (30 Hz)")
        for index, (step, frame) in enumerate(zip(result["snapshot_steps"], result["snapshots"], strict=True)):
            axis = figure.add_subplot(grid[2, column * 4 + index])
            axis.imshow(frame)
            axis.set_title(f"step {step}", fontsize=8)
            axis.axis("off")
    return save_figure(figure, path)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--ckpt",
        action="append",
        required=True,
        metavar="LABEL=RUN",
        help="a labelled run or checkpoint folder; repeat for side-by-side columns",
    )
    parser.add_argument("--task", default="WipeVase")
    parser.add_argument("--seed", type=int, default=None, help="default: the first validation seed with a shift")
    parser.add_argument("--out", default="results/paper/attention_trace.png")
    args = parser.parse_args(argv)
    seed = args.seed if args.seed is not None else disturbed_seed(args.task)
    traces = {}
    for entry in args.ckpt:
        label, _, run = entry.partition("=")
        if not run:
            parser.error(f"--ckpt takes LABEL=RUN, got {entry!r}")
        checkpoint = resolve_checkpoint(run)
        traces[label] = trace(VTWAM.load(checkpoint), args.task, seed) | {"checkpoint": str(checkpoint)}
    out = Path(args.out)
    plot(traces, out)
    summary = {label: {k: v for k, v in t.items() if k != "snapshots"} for label, t in traces.items()}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    for label, result in summary.items():
        p_v, p_t, force = (np.asarray(result[k]) for k in ("p_v", "p_t", "contact_force"))
        contact = force > 0.5
        print(
            f"{label}: score {result['score'][-1]}; in contact ({contact.sum()} steps) p_t {p_t[contact].mean():.3f} "
            f"p_v {p_v[contact].mean():.3f}; free ({(~contact).sum()} steps) p_t {p_t[~contact].mean():.3f} "
            f"p_v {p_v[~contact].mean():.3f}"
        )
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return summary


if __name__ == "__main__":
    main()
