"""Residual RL fine-tuning of a frozen VT-WAM under contact disturbances (logic: vtwam_policy/residual.py).

With no arguments: WipeVase, the default bc.py run as base (runs/bc/WipeVase-vtwam; make it with
``python finetune/bc.py --task WipeVase``), PPO in torchrl over 2 collector workers, 60 000 frames with the
standard contact disturbances, evaluation of base + residual on the same 20 disturbed validation seeds
(200000+) every 20 000 frames, keeping the best residual, and at the end base and that residual on 100
disturbed test seeds (100000+); run folder runs/residual_rl/WipeVase-torchrl (eval.json, learning_curve.png,
metrics.jsonl, curve.jsonl, tensorboard/, checkpoint/, best/). The residual moves the six arm axes by at most
``--scale`` (0.1 = 0.5 mm and 5 mrad a step) and leaves the grip to the base (``--gripper-scale 0``).

    MUJOCO_GL=egl python finetune/residual_rl.py [--task WipeVase] [--base RUN_OR_CKPT] [--scale 0.1]
        [--gripper-scale 0] [--backend torchrl|sb3] [--algo ppo|sac] [--total-frames N] [--frames-per-batch N]
        [--workers 2] [--eval-every N] [--eval-trials 20] [--test-trials 100] [--visual-target]
        [--seat-servo-gain G] [--out RUN] [--quick]
    MUJOCO_GL=egl python finetune/residual_rl.py --resume RUN   # continue a killed run from its checkpoint

Sweep mode (vtwam_policy/residual_sweep.py): every task on its Table I VT-WAM base (results/paper/table1.json)
with its own scale (``TASK_SCALES``) and 120 000 frames, run folders runs/residual_rl/<task>-torchrl; finished
runs are read, started ones resumed, so the same command continues a killed sweep. It copies each run's result
files to results/residual_rl/<task>/ and writes results/residual_rl/summary.{json,md,png}. Another learner
(``--backend sb3 --algo sac``) keeps its own results (``<task>-sb3-sac/``, ``summary-sb3-sac.*``), and
results/residual_rl/learners.{json,md} puts the learners side by side on the tasks both ran:

    MUJOCO_GL=egl python finetune/residual_rl.py --tasks all [--workers 1] [--total-frames N]
    MUJOCO_GL=egl python finetune/residual_rl.py --tasks PeelCucumber WipeVase --backend sb3 --algo sac
    MUJOCO_GL=egl python finetune/residual_rl.py --tasks all --summarise   # only the summary of finished runs

``--quick``: the quick bc run as base (runs/bc/<task>-vtwam-quick, from ``python finetune/bc.py --quick``),
1 200 frames of 120-step episodes, 2 evaluation trials: an end-to-end smoke run of about 3 minutes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vtwam_policy.residual import ResidualConfig, read_run_config, train_residual  # noqa: E402

QUICK = {
    "total_frames": 1_200,
    "frames_per_batch": 400,
    "minibatch_size": 100,
    "ppo_epochs": 3,
    "eval_every": 1_200,
    "eval_trials": 2,
    "test_trials": 2,
    "max_episode_steps": 120,
}
FLAGS = ("task", "base", "backend", "algo", "scale", "gripper_scale", "total_frames", "frames_per_batch", "workers",
         "eval_every", "eval_trials", "test_trials", "max_episode_steps", "seed", "lr", "minibatch_size", "ppo_epochs",
         "reward_scale", "sac_initial_std", "visual_target", "seat_servo_gain")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    # Every default is None so that explicitly given flags can be told apart (and checked on --resume).
    parser.add_argument("--task", default=None, help="task name (default WipeVase)")
    parser.add_argument("--base", default=None, help="base VT-WAM run or checkpoint folder "
                        "(default runs/bc/<task>-vtwam, with --quick runs/bc/<task>-vtwam-quick)")
    parser.add_argument("--backend", default=None, choices=["torchrl", "sb3"], help="RL library (default torchrl)")
    parser.add_argument("--algo", default=None, choices=["ppo", "sac"], help="algorithm (default ppo; sac: sb3)")
    parser.add_argument("--scale", type=float, default=None,
                        help="residual scale of the six arm axes, action units (default 0.1)")
    parser.add_argument("--gripper-scale", type=float, default=None,
                        help="residual scale of the gripper command (default 0: the base holds the tool)")
    parser.add_argument("--total-frames", type=int, default=None, help="environment steps (default 60000)")
    parser.add_argument("--frames-per-batch", type=int, default=None, help="PPO batch, frames (default 2000)")
    parser.add_argument("--workers", type=int, default=None, help="collector worker processes (default 2)")
    parser.add_argument("--eval-every", type=int, default=None, help="frames between evaluations (default 20000)")
    parser.add_argument("--eval-trials", type=int, default=None,
                        help="validation trials of each periodic evaluation (default 20; 0 skips evaluation)")
    parser.add_argument("--test-trials", type=int, default=None,
                        help="test trials of the base and of the selected residual at the end (default 100)")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="shorter episodes (smoke runs)")
    parser.add_argument("--minibatch-size", type=int, default=None, help="PPO minibatch (default 250)")
    parser.add_argument("--ppo-epochs", type=int, default=None, help="PPO passes over each batch (default 5)")
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default 3e-4)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    parser.add_argument("--reward-scale", type=float, default=None,
                        help="multiplier of the reward the sb3 learner sees (default: SAC 20, PPO 1)")
    parser.add_argument("--sac-initial-std", type=float, default=None,
                        help="SAC's initial pre-tanh std of the residual (default: SB3's, near 1)")
    parser.add_argument("--visual-target", action="store_const", const=True, default=None,
                        help="insertion tasks: the residual also reads where the insertion seats, from the base's "
                        "visual tokens (a probe fitted on the base's demonstrations; vtwam_policy/visual_target.py)")
    parser.add_argument("--seat-servo-gain", type=float, default=None,
                        help="with --visual-target (torchrl): the residual starts as a servo toward the visual "
                        "target, this share of the offset a step (e.g. 0.5; default: no servo)")
    parser.add_argument("--out", default=None, help="run folder (default runs/residual_rl/<task>-<backend>...)")
    parser.add_argument("--resume", default=None, metavar="RUN", help="continue the run in RUN")
    parser.add_argument("--tasks", nargs="+", default=None, metavar="TASK",
                        help="sweep mode: these tasks ('all': the six) on their Table I VT-WAM bases and scales, "
                        "resumable, with results/residual_rl/summary.{json,md,png}")
    parser.add_argument("--summarise", action="store_true",
                        help="with --tasks: only collect the finished runs and write the summary")
    parser.add_argument("--runs", default="runs/residual_rl", help="sweep mode: run folders (default runs/residual_rl)")
    parser.add_argument("--results", default="results/residual_rl",
                        help="sweep mode: results folder (default results/residual_rl)")
    parser.add_argument("--table1", default="results/paper/table1.json",
                        help="sweep mode: the Table I results that name the bases (default results/paper/table1.json)")
    parser.add_argument("--quick", action="store_true", help="smoke run of about 3 minutes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser.parse_args(argv)


def resolve_config(args: argparse.Namespace) -> tuple[ResidualConfig, Path]:
    """Defaults <- --quick <- explicit flags (with --resume: the saved config <- explicit flags)."""
    given = {name: getattr(args, name) for name in FLAGS if getattr(args, name) is not None}
    if args.resume:
        saved = read_run_config(args.resume).to_dict()
        return ResidualConfig.from_dict(saved | given | {"progress": not args.no_progress}), Path(args.resume)
    task = given.get("task", "WipeVase")
    values = (QUICK if args.quick else {}) | given
    values.setdefault("base", f"runs/bc/{task}-vtwam{'-quick' if args.quick else ''}")
    config = ResidualConfig(**values, progress=not args.no_progress)
    config.validate()
    from vtwam_policy.residual_sweep import run_name

    return config, Path(args.out or f"runs/residual_rl/{run_name(config)}{'-quick' if args.quick else ''}")


def run_sweep_mode(args: argparse.Namespace) -> dict:
    """``--tasks``: the resumable six-task sweep (vtwam_policy/residual_sweep.py); prints its summary."""
    import vtwam_gym
    from vtwam_policy.residual_sweep import run_sweep, summary_markdown

    for flag in ("task", "base", "out", "resume"):
        if getattr(args, flag) is not None:
            raise ValueError(f"--{flag} does not go with --tasks (the sweep picks each task's base and run folder)")
    if args.quick:
        raise ValueError("--quick does not go with --tasks")
    if args.tasks == ["all"]:
        tasks = list(vtwam_gym.TASK_NAMES)
    else:
        tasks = [vtwam_gym.task_name(vtwam_gym.task_id(task)) for task in args.tasks]
    overrides = {name: getattr(args, name) for name in FLAGS if getattr(args, name) is not None}
    summary = run_sweep(tasks, overrides | {"progress": not args.no_progress}, Path(args.table1), Path(args.runs),
                        Path(args.results), train=not args.summarise)
    print(summary_markdown(summary))
    return summary


def main(argv: list[str] | None = None) -> dict:
    started = time.perf_counter()
    args = parse_args(argv)
    if args.tasks is not None:
        try:
            return run_sweep_mode(args)
        except ValueError as error:
            raise SystemExit(f"error: {error}") from error
    if args.summarise:
        raise SystemExit("error: --summarise goes with --tasks")
    try:
        config, run_dir = resolve_config(args)
        if not Path(config.base).exists():
            quick = " --quick" if args.quick else ""
            raise ValueError(f"base {config.base} does not exist; make it with "
                             f"`python finetune/bc.py --task {config.task}{quick}` or pass --base")
        result = train_residual(config, run_dir, resume=args.resume is not None)
    except ValueError as error:
        raise SystemExit(f"error: {error}") from error
    if "base" in result:
        base, residual = result["base"], result["residual"]
        print()
        print("| task | backend | frames | base score | base+residual score | improvement | wall (min) |")
        print("|---|---|---|---|---|---|---|")
        print(f"| {config.task} | {config.backend}-{config.algo} | {result['frames']} | {base['mean_score']:.3f} | "
              f"{residual['mean_score']:.3f} | {result['improvement']:+.3f} | {result['wall_s'] / 60:.1f} |")
        print(f"test scores: base {base['scores']}  residual {residual['scores']}")
        print(f"selected residual: frames {result['selected_frames']} (validation score "
              f"{result['selected_validation_score']:.3f}; 0 frames = the starting residual: the base itself, or "
              "with a seat servo the servo alone)")
    print(f"run folder: {run_dir} (this call: {(time.perf_counter() - started) / 60:.1f} min)")
    return result


if __name__ == "__main__":
    import torch

    # One intra-op thread unless OMP_NUM_THREADS says otherwise: the cores belong to the collector workers and
    # the environments, and on busy cores torch's thread pool stalls (measured on the shared 2-core machine:
    # a tiny-preset chunk took 15.6 s with 2 threads, 0.69 s with 1).
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 1)))
    main()
