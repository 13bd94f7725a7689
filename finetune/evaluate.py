"""Evaluate a trained policy by the paper's protocol: fixed seeds, N trials, the paper's score per trial.

    MUJOCO_GL=egl python finetune/evaluate.py --ckpt RUN --task WipeVase --trials 20 [--disturbance]
        [--mode visual_cache|joint] [--execute-steps 8] [--out FILE] [--video FILE]

``--ckpt`` is a run folder (its newest checkpoint is used) or a checkpoint folder. Writes ``eval.json``
(``eval_disturbance.json`` with ``--disturbance``, ``eval_joint.json`` in joint mode) into the run folder
unless ``--out`` says otherwise, and an mp4 of trial 0 with both tactile panels. Seeds, execution and score:
see ``vtwam_policy/evaluation.py``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vtwam_policy.evaluation import (  # noqa: E402
    EVAL_SEED_BASE,
    VALIDATION_SEED_BASE,
    default_mode,
    evaluate_policy,
    write_eval,
)
from vtwam_policy.model import VTWAM  # noqa: E402
from vtwam_policy.rollout import DEFAULT_EXECUTE_STEPS  # noqa: E402
from vtwam_policy.train import CHECKPOINTS_DIR, resolve_checkpoint  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ckpt", required=True, help="run folder or checkpoint folder")
    parser.add_argument("--task", default="WipeVase", help="task name (default WipeVase)")
    parser.add_argument("--trials", type=int, default=20, help="trials, from seeds 100000, 100001, ...")
    parser.add_argument("--disturbance", action="store_true", help="turn the contact disturbances on")
    parser.add_argument(
        "--validation",
        action="store_true",
        help=f"the validation seeds ({VALIDATION_SEED_BASE}, ...) instead of the test seeds: for choosing "
        "between models, so that the test seeds stay unseen",
    )
    parser.add_argument(
        "--mode", default=None, choices=["visual_cache", "joint"], help="default visual_cache; sym: joint"
    )
    parser.add_argument(
        "--execute-steps",
        type=int,
        default=DEFAULT_EXECUTE_STEPS,
        help="actions executed from each 16-action chunk before replanning",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default=None, help="eval JSON path (default: in the run folder)")
    parser.add_argument("--video", default=None, help="video path, .mp4 or .gif (default: an mp4 beside the eval JSON)")
    parser.add_argument("--no-video", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.trials <= 0:
        parser.error(f"--trials must be positive, got {args.trials}")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    try:
        checkpoint = resolve_checkpoint(args.ckpt)
        model = VTWAM.load(checkpoint, map_location=args.device).to(args.device)
    except ValueError as error:
        raise SystemExit(f"error: {error}") from error
    run_dir = checkpoint.parent.parent if checkpoint.parent.name == CHECKPOINTS_DIR else checkpoint
    mode = args.mode or default_mode(model.config.variant)
    suffix = ("_validation" if args.validation else "") + ("_disturbance" if args.disturbance else "")
    suffix += "_joint" if args.mode == "joint" else ""
    out = Path(args.out) if args.out else run_dir / f"eval{suffix}.json"
    video = None if args.no_video else Path(args.video) if args.video else out.with_name(f"{out.stem}_video.mp4")
    result = evaluate_policy(
        model,
        args.task,
        trials=args.trials,
        mode=mode,
        disturbance=args.disturbance,
        execute_steps=args.execute_steps,
        checkpoint=str(checkpoint),
        video_path=video,
        progress=not args.no_progress,
        seed_base=VALIDATION_SEED_BASE if args.validation else EVAL_SEED_BASE,
    )
    write_eval(out, result)
    print(
        f"{result['task']} {result['variant']} mode={result['mode']} disturbance={result['disturbance']}: "
        f"mean score {result['mean_score']:.3f} over {result['trials']} trials"
    )
    print(f"scores: {result['scores']}")
    print(f"wrote {out}" + (f" and {video}" if video else ""))
    return result


if __name__ == "__main__":
    main()
