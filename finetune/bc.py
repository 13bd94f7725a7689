"""Imitation pretraining of VT-WAM (or a baseline) on expert demonstrations, then the paper's evaluation.

With no arguments: WipeVase, 100 demonstrations (collected into data/WipeVase if absent), tokenizer
pretraining, VT-WAM at the tiny preset, 20 nominal evaluation trials, a result table and a run folder
(runs/bc/WipeVase-vtwam: config.json, metrics.jsonl, checkpoints/, tokenizers.json, loss_curve.png,
tensorboard/, eval.json, eval_video.mp4).

    MUJOCO_GL=egl python finetune/bc.py [--task WipeVase] [--variant vtwam] [--demos 100] [--steps N]
        [--batch-size B] [--preset tiny|paper] [--model KEY=VALUE ...] [--device cpu|cuda] [--eval-trials 20]
        [--disturbance] [--out RUN] [--quick]
    MUJOCO_GL=egl python finetune/bc.py --resume RUN          # continue a killed run from its last checkpoint
    torchrun --nproc_per_node 2 finetune/bc.py ...             # data parallel (gloo on CPU, NCCL on CUDA)

``--quick``: 5 demonstrations (data/<task>-quick), 50 steps, 2 trials: a smoke run of a few minutes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402

# Run from a checkout without installing: make the repository root importable.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vtwam_policy.config import PRESETS, VARIANTS, config_override_argument  # noqa: E402
from vtwam_policy.train import (  # noqa: E402
    PRECISIONS,
    TrainConfig,
    read_metrics,
    read_run_config,
    setup_distributed,
    train,
)

DEFAULTS = {"eval_trials": 20}
QUICK = {
    "demos": 5,
    "steps": 50,
    "batch_size": 8,
    "eval_trials": 2,
    "tactile_vae_steps": 50,
    "visual_vae_steps": 50,
    "tokenizer_windows": 200,
    "checkpoint_every": 25,
}
TRAIN_FLAGS = (
    "task",
    "variant",
    "preset",
    "steps",
    "batch_size",
    "device",
    "precision",
    "ema_decay",
    "seed",
    "start_steps",
    "start_share",
)  # flags onto TrainConfig


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    # Every default is None, so that an explicitly given flag can be told apart (on --resume).
    parser.add_argument("--task", default=None, help="task name, e.g. WipeVase (default WipeVase)")
    parser.add_argument("--variant", default=None, choices=list(VARIANTS), help="model variant (default vtwam)")
    parser.add_argument("--preset", default=None, choices=list(PRESETS), help="model size (default tiny)")
    parser.add_argument(
        "--model",
        type=config_override_argument,
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="override a model config field of the preset (repeatable), e.g. --model visual_patch=2 "
        '--model \'visual_expert={"width": 256, "ffn_width": 1024}\'',
    )
    parser.add_argument(
        "--demos",
        type=int,
        default=None,
        help="train on the first N demos of the data folder (default: all of them; 100 are "
        "collected if the folder is missing)",
    )
    parser.add_argument("--data", default=None, help="dataset folder (default data/<task>, data/<task>-quick)")
    parser.add_argument("--steps", type=int, default=None, help=f"optimiser steps (default {TrainConfig.steps})")
    parser.add_argument(
        "--start-share",
        type=float,
        default=None,
        help="share of every epoch drawn from the windows of each episode's first --start-steps steps "
        f"(default {TrainConfig.start_share}: every window equally often)",
    )
    parser.add_argument(
        "--start-steps",
        type=int,
        default=None,
        help=f"what --start-share counts as the start (default {TrainConfig.start_steps})",
    )
    parser.add_argument(
        "--batch-size", type=int, default=None, help=f"per-rank batch (default {TrainConfig.batch_size})"
    )
    parser.add_argument("--device", default=None, help="cpu or cuda (default cpu)")
    parser.add_argument(
        "--precision",
        default=None,
        choices=list(PRECISIONS),
        help=f"training precision (default {TrainConfig.precision}: bf16 autocast; fp32 is faster on a CPU "
        "without native bf16)",
    )
    parser.add_argument(
        "--ema-decay",
        type=float,
        default=None,
        help="keep an exponential moving average of the weights with this decay (e.g. 0.999) and evaluate it "
        "(default 0: none)",
    )
    parser.add_argument("--seed", type=int, default=None, help="training seed (default 0)")
    parser.add_argument(
        "--tokenizer-steps",
        type=int,
        default=None,
        help=f"pretraining steps of each tokenizer VAE (default {TrainConfig.tactile_vae_steps})",
    )
    parser.add_argument("--eval-trials", type=int, default=None, help="evaluation trials (default 20; 0 skips)")
    parser.add_argument("--disturbance", action="store_true", help="evaluate with contact disturbances on")
    parser.add_argument(
        "--mode",
        default=None,
        choices=["visual_cache", "joint"],
        help="inference mode (default visual_cache; sym: joint)",
    )
    parser.add_argument("--out", default=None, help="run folder (default runs/bc/<task>-<variant>[-quick])")
    parser.add_argument(
        "--resume", default=None, metavar="RUN", help="continue the run in RUN from its last checkpoint"
    )
    parser.add_argument("--quick", action="store_true", help="few demos, few steps, few trials (~3 minutes)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    if args.tokenizer_steps is not None and args.tokenizer_steps < 0:
        parser.error(f"--tokenizer-steps must be >= 0, got {args.tokenizer_steps}")
    for name in ("demos", "steps", "batch_size"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            parser.error(f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.eval_trials is not None and args.eval_trials < 0:
        parser.error(f"--eval-trials must be >= 0, got {args.eval_trials}")
    if args.task is not None:
        import vtwam_gym

        try:
            vtwam_gym.task_id(args.task)
        except ValueError as error:
            parser.error(str(error))
    return args


def resolve_config(args: argparse.Namespace) -> tuple[TrainConfig, Path]:
    """Training config and run folder: defaults <- --quick <- explicit flags (or, with --resume, the run's
    saved config <- explicit flags, which train() then checks for changes)."""
    given = {name: getattr(args, name) for name in TRAIN_FLAGS if getattr(args, name) is not None}
    if args.model is not None:
        given["model_overrides"] = dict(args.model)
    if args.tokenizer_steps is not None:
        given |= {"tactile_vae_steps": args.tokenizer_steps, "visual_vae_steps": args.tokenizer_steps}
    preset = QUICK if args.quick else {}
    if args.resume:
        saved, _, _ = read_run_config(args.resume)
        given |= {"progress": not args.no_progress} | ({"data": args.data} if args.data else {})
        if args.demos is not None:
            given["demos"] = args.demos  # train() refuses a change of the training data on resume
        config = TrainConfig.from_dict(saved.to_dict() | given)
        return config, Path(args.resume)
    task = given.get("task", "WipeVase")
    values = {k: v for k, v in preset.items() if k in TrainConfig.__dataclass_fields__} | given
    values["data"] = args.data or f"data/{task}{'-quick' if args.quick else ''}"
    values["progress"] = not args.no_progress
    values["demos"] = args.demos or preset.get("demos")  # None: every episode of the folder
    config = TrainConfig(**values)
    try:
        config.validate()
    except ValueError as error:
        raise SystemExit(f"bc.py: {error}") from error
    default_out = f"runs/bc/{task}-{config.variant}{'-quick' if args.quick else ''}"
    return config, Path(args.out or default_out)


def ensure_dataset(config: TrainConfig, is_main: bool) -> None:
    """Make sure ``config.data`` holds the demonstrations to train on (rank 0 collects what is missing,
    :func:`~vtwam_policy.data.ensure_demonstrations`; the other ranks wait for it). A LeRobotDataset folder
    (``vtwam_policy.lerobot`` export) is imported once into ``<folder>-native``, and ``config.data`` then
    names that folder."""
    from vtwam_policy.data import ensure_demonstrations
    from vtwam_policy.lerobot import is_lerobot_folder, native_folder

    lerobot = is_lerobot_folder(config.data)
    if is_main:
        if lerobot:
            native_folder(config.data, progress=config.progress)
        else:
            ensure_demonstrations(config.task, config.data, config.demos, config.progress)
    if dist.is_initialized():
        dist.barrier()
    if lerobot:
        config.data = str(native_folder(config.data))  # (rank 0 made it above; here it is only found)


def print_table(config: TrainConfig, result: dict | None, run_dir: Path, wall_s: float) -> None:
    rows = read_metrics(run_dir)
    tail = rows[-max(1, len(rows) // 20) :]
    final = {k: sum(r[k] for r in tail) / len(tail) for k in ("loss", "loss_a")} if tail else {}
    print()
    print("| task | variant | steps | final loss | final loss_a | mode | trials | mean score | wall (min) |")
    print("|---|---|---|---|---|---|---|---|---|")
    trials = result["trials"] if result else 0
    score = f"{result['mean_score']:.3f}" if result else "-"
    mode = result["mode"] + (" +disturbance" if result and result["disturbance"] else "") if result else "-"
    print(
        f"| {config.task} | {config.variant} | {config.steps} | {final.get('loss', float('nan')):.4f} | "
        f"{final.get('loss_a', float('nan')):.4f} | {mode} | {trials} | {score} | {wall_s / 60:.1f} |"
    )
    if result:
        print(f"scores per trial: {result['scores']}")
    print(f"run folder: {run_dir}")


def main(argv: list[str] | None = None) -> dict | None:
    started = time.perf_counter()
    args = parse_args(argv)
    config, run_dir = resolve_config(args)
    context = setup_distributed(config.device)
    ensure_dataset(config, context.is_main)

    summary = train(config, run_dir, resume=args.resume is not None)

    result = None
    trials = DEFAULTS["eval_trials"] if args.eval_trials is None else args.eval_trials
    if args.quick and args.eval_trials is None:
        trials = QUICK["eval_trials"]
    if context.is_main and trials:
        from vtwam_policy.evaluation import evaluate_policy, write_eval
        from vtwam_policy.model import VTWAM

        evaluated = summary["checkpoint_ema"] or summary["checkpoint"]  # the averaged weights where kept
        model = VTWAM.load(evaluated, map_location=context.device).to(context.device)
        result = evaluate_policy(
            model,
            config.task,
            trials=trials,
            mode=args.mode,
            disturbance=args.disturbance,
            checkpoint=evaluated,
            video_path=run_dir / "eval_video.mp4",
            progress=config.progress,
        )
        name = "eval_disturbance.json" if args.disturbance else "eval.json"
        write_eval(run_dir / name, result)
    if context.is_main:
        print_table(config, result, run_dir, time.perf_counter() - started)
    if dist.is_initialized():
        dist.destroy_process_group()
    return {"train": summary, "eval": result}


if __name__ == "__main__":
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", torch.get_num_threads())))
    main()
