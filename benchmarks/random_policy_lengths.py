"""How long a uniformly random policy keeps its episode going, in the default 7-D action space and with
``hold_tool=True``, on every task (camera off). Prints JSON.

    MUJOCO_GL=egl .venv/bin/python benchmarks/random_policy_lengths.py [--episodes 5] [--tasks ...] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _report import emit_report, report_header  # noqa: E402

import vtwam_gym  # noqa: E402


def random_episode_lengths(task: str, hold_tool: bool, episodes: int) -> dict:
    """Lengths (control steps) and tool drops of ``episodes`` random-policy episodes from seeds 0, 1, ..."""
    env = gym.make(vtwam_gym.task_id(task), camera=False, hold_tool=hold_tool)
    env.action_space.seed(0)
    lengths, drops = [], 0
    for seed in range(episodes):
        env.reset(seed=seed)
        steps = 0
        while True:
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            steps += 1
            if terminated or truncated:
                break
        lengths.append(steps)
        drops += bool(info["tool_dropped"])
    horizon = env.unwrapped.max_episode_steps
    env.close()
    return {
        "lengths": lengths,
        "mean_length": float(np.mean(lengths)),
        "horizon": horizon,
        "mean_fraction_of_horizon": float(np.mean(lengths) / horizon),
        "tool_drops": drops,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--tasks", nargs="*", default=list(vtwam_gym.TASK_NAMES))
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    report = report_header("random_policy_lengths") | {"episodes": args.episodes, "tasks": {}}
    for task in args.tasks:
        report["tasks"][task] = {
            "hold_tool": random_episode_lengths(task, True, args.episodes),
            "default_7d": random_episode_lengths(task, False, args.episodes),
        }
    emit_report(report, args.out)
    return report


if __name__ == "__main__":
    main()
