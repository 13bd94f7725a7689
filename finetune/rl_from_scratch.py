"""From-scratch RL baselines on every task: SB3 SAC and PPO, state + touch, camera off, tool held
(logic: vtwam_policy/rl_from_scratch.py).

With no arguments: the six tasks × SAC and PPO, seed 0, 500 000 frames each over 2 environment processes,
validation on 20 seeds (200000+) every 50 000 frames keeping the best policy, then that policy on 100 test seeds
(100000+). Each run lives in runs/rl_from_scratch/<task>-<algo>-s<seed>; a finished run is skipped and a killed
one continues from its last checkpoint, so rerunning the same command resumes the sweep. After every finished
run results/rl_from_scratch/ gets that run's eval JSON and learning curve, and summary.{json,md} (beside the
expert, the Table I VT-WAM base and the residual RL result, where those exist).

    MUJOCO_GL=egl python finetune/rl_from_scratch.py [--tasks WipeBoard WipeVase] [--algos sac ppo] [--seed 0]
        [--total-frames 500000] [--eval-every 50000] [--eval-trials 20] [--test-trials 100] [--envs 2]
        [--quick] [--summarise]

``--quick``: 2 000 frames of 60-step episodes, 2 validation and 2 test trials per run (a smoke run, minutes).
``--summarise``: only rebuild summary.{json,md} from the finished runs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import vtwam_gym  # noqa: E402
from vtwam_policy.model import _atomic_write  # noqa: E402
from vtwam_policy.residual import CONFIG_FILE, PLOT_FILE, prepare_run  # noqa: E402
from vtwam_policy.rl_from_scratch import (  # noqa: E402
    ALGOS,
    ScratchConfig,
    plot_summary,
    read_scratch_payload,
    read_scratch_result,
    summarise_scratch,
    summary_markdown,
    train_scratch,
)

QUICK = {"total_frames": 2_000, "eval_every": 1_000, "eval_trials": 2, "test_trials": 2, "learning_starts": 200,
         "n_steps": 256, "batch_size": 64, "max_episode_steps": 60}
FLAGS = ("seed", "total_frames", "eval_every", "eval_trials", "test_trials", "envs", "lr", "learning_starts",
         "gradient_steps", "reward_scale")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(vtwam_gym.TASK_NAMES), help="tasks (default all six)")
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS, help="algorithms (sac ppo)")
    parser.add_argument("--seed", type=int, default=None, help="training seed (default 0)")
    parser.add_argument("--total-frames", type=int, default=None, help="frames per run (default 500000)")
    parser.add_argument("--eval-every", type=int, default=None, help="frames between validations (default 50000)")
    parser.add_argument("--eval-trials", type=int, default=None, help="validation trials (default 20)")
    parser.add_argument("--test-trials", type=int, default=None, help="test trials of the selection (default 100)")
    parser.add_argument("--envs", type=int, default=None, help="environment processes per run (default 2)")
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default 3e-4)")
    parser.add_argument("--learning-starts", type=int, default=None, help="SAC: random frames first (default 5000)")
    parser.add_argument("--gradient-steps", type=int, default=None, help="SAC: updates per vector step (default 1)")
    parser.add_argument("--reward-scale", type=float, default=None,
                        help="multiplier on the reward the learner sees (default: 20 for SAC, 1 for PPO)")
    parser.add_argument("--runs-root", default="runs/rl_from_scratch", help="run folders")
    parser.add_argument("--results", default="results/rl_from_scratch", help="summary folder")
    parser.add_argument("--expert-scores", default="benchmarks/results/expert_scores.json")
    parser.add_argument("--table1", default="results/paper/table1.json")
    parser.add_argument("--residual-root", default="results/residual_rl")
    parser.add_argument("--quick", action="store_true", help="smoke run (minutes)")
    parser.add_argument("--summarise", action="store_true", help="only rebuild the summary")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    for task in args.tasks:
        vtwam_gym.task_id(task)  # ValueError naming the unknown task
    return args


def run_config(task: str, algo: str, args: argparse.Namespace) -> ScratchConfig:
    given = {name: getattr(args, name) for name in FLAGS if getattr(args, name) is not None}
    values = (QUICK if args.quick else {}) | given
    config = ScratchConfig(task=task, algo=algo, progress=not args.no_progress, **values)
    config.validate()
    return config


def run_dir_of(config: ScratchConfig, args: argparse.Namespace) -> Path:
    return Path(args.runs_root) / f"{config.task}-{config.algo}-s{config.seed}{'-quick' if args.quick else ''}"


def publish(run_dir: Path, result: dict, results: Path) -> None:
    """Copy a finished run's eval JSON (without the per-trial records) and learning curve into ``results``."""
    results.mkdir(parents=True, exist_ok=True)
    light = {key: value for key, value in result.items() if key != "per_trial"}
    _atomic_write(results / f"{run_dir.name}.json", lambda p: p.write_text(json.dumps(light, indent=2)))
    if (run_dir / PLOT_FILE).is_file():
        shutil.copyfile(run_dir / PLOT_FILE, results / f"{run_dir.name}.png")


def finished_runs(args: argparse.Namespace) -> list[dict]:
    """Every finished run: from its folder in ``--runs-root``, or, where that folder is not here (a fresh clone has
    no runs), from the copy :func:`publish` left in ``--results``."""
    found = {folder.name: result for folder in sorted(Path(args.runs_root).glob("*"))
             if folder.name.endswith("-quick") == args.quick and (result := read_scratch_result(folder))}
    for path in sorted(Path(args.results).glob("*.json")):
        name = path.stem
        if name not in found and name != "summary" and name.endswith("-quick") == args.quick:
            found[name] = read_scratch_payload(path)
    return [found[name] for name in sorted(found)]


def write_summary(args: argparse.Namespace) -> dict:
    """summary.{json,md} from every finished run (all tasks, so a partial sweep keeps the rest)."""
    results = Path(args.results)
    finished = finished_runs(args)
    summary = summarise_scratch(finished, list(vtwam_gym.TASK_NAMES), Path(args.expert_scores), Path(args.table1),
                                Path(args.residual_root))
    summary["command"] = "MUJOCO_GL=egl python finetune/rl_from_scratch.py " + " ".join(sys.argv[1:])
    results.mkdir(parents=True, exist_ok=True)
    _atomic_write(results / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=2)))
    _atomic_write(results / "summary.md", lambda p: p.write_text(summary_markdown(summary)))
    plot_summary(summary, results / "summary.png")
    return summary


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if args.quick and args.results == "results/rl_from_scratch":
        args.results = "runs/rl_from_scratch/quick-results"  # a smoke run never overwrites the committed results
    try:
        for task in () if args.summarise else args.tasks:
            for algo in args.algos:
                config = run_config(task, algo, args)
                run_dir = run_dir_of(config, args)
                started_before = (run_dir / CONFIG_FILE).is_file()
                if started_before:  # a run of other settings in that folder is refused, finished or not
                    prepare_run(config, run_dir, resume=True)
                result = read_scratch_result(run_dir)
                if result is None:
                    started = time.perf_counter()
                    result = train_scratch(config, run_dir, resume=started_before)
                    print(f"{task} {algo}: test {result['mean_score']:.3f} over {result['trials']} trials "
                          f"({(time.perf_counter() - started) / 60:.1f} min this call)")
                publish(run_dir, result, Path(args.results))
                write_summary(args)
        summary = write_summary(args)
    except ValueError as error:
        raise SystemExit(f"error: {error}") from error
    print(summary_markdown(summary))
    print(f"summary: {Path(args.results) / 'summary.md'}")
    return summary


if __name__ == "__main__":
    import torch

    # One intra-op thread: the cores belong to the environment processes (see residual_rl.py).
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 1)))
    main()
