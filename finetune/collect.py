"""Collect expert demonstrations of a task into a dataset folder (tensordict memmap episodes + metadata).

Usage::

    MUJOCO_GL=egl python finetune/collect.py --task WipeVase --episodes 100 --out data/WipeVase \
        [--disturbed-fraction 0.3] [--action-noise 0.3 --noise-correlation 0.8 | --approach-bump 20]
        [--workers 2] [--seed 0]
        [--keep-failed] [--max-attempts N]

Rerun with the same arguments after an interruption: complete episodes are kept, a half-written one is
discarded, and collection continues where it stopped.  The storage format and the training-window
sampler are documented in ``vtwam_policy/data.py``.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from tqdm import tqdm  # noqa: E402

from vtwam_policy.data import ActionNoise, collect_demonstrations  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", required=True, help="short task name (WipeVase) or full id (VTWAM/WipeVase-v0)")
    parser.add_argument("--episodes", type=int, default=100, help="successful demonstrations to keep")
    parser.add_argument("--out", required=True, help="dataset folder (created; resumed if it exists)")
    parser.add_argument(
        "--disturbed-fraction",
        type=float,
        default=0.3,
        help="share of attempts run with the task's contact disturbances on, so the data shows recovery",
    )
    parser.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="DART-style: std of the AR(1) noise added to the executed arm action (the stored label is the "
        "expert's intended step; 0.3 = 1.5 mm a step)",
    )
    parser.add_argument("--noise-correlation", type=float, default=0.8, help="AR(1) coefficient of that noise")
    parser.add_argument("--approach-bump", type=float, default=0.0, metavar="MM",
                        help="one sideways shove of MM mm per episode during the approach; the expert's raw actions "
                        "(its way back) are the labels (vtwam_policy.data.ActionNoise)")
    parser.add_argument("--workers", type=int, default=2, help="rollout processes (1: in this process)")
    parser.add_argument("--seed", type=int, default=0, help="env seed of attempt 0; attempt j uses seed + j")
    parser.add_argument("--keep-failed", action="store_true", help="keep episodes the expert did not finish")
    parser.add_argument("--max-attempts", type=int, default=None, help="default 3 x episodes + 10")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    bar = tqdm(total=args.episodes, unit="episode", desc=f"collect {args.task}")

    def progress(kept: int, failed: int, total: int) -> None:
        bar.n = kept
        bar.set_postfix(failed=failed, refresh=False)
        bar.refresh()

    try:
        summary = collect_demonstrations(
            args.task,
            args.episodes,
            args.out,
            disturbed_fraction=args.disturbed_fraction,
            workers=args.workers,
            keep_failed=args.keep_failed,
            seed=args.seed,
            max_attempts=args.max_attempts,
            progress=progress,
            noise=ActionNoise(args.action_noise, args.noise_correlation, args.approach_bump),
        )
    finally:
        bar.close()
    print(
        f"kept {summary['kept']}/{summary['episodes_requested']} episodes "
        f"({summary['disturbed_kept']} with disturbances), failed and discarded {summary['failed_discarded']}, "
        f"{summary['num_steps']} steps, {summary['wall_s']:.1f} s, "
        f"{summary['size_on_disk_bytes'] / 2**20:.1f} MiB on disk in {summary['out']}"
    )
    if summary["shortfall"]:
        print(f"warning: {summary['shortfall']} episodes short of the request after --max-attempts attempts")
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
