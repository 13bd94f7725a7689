"""Scripted-expert scores per task: nominal, with disturbances, and open loop with disturbances.

Each setting runs the same fixed seeds (``--first-seed`` … ``--first-seed`` + N − 1, by default 0 … N−1) and
reports the paper's score per trial and the mean.
Targets (per task): expert ≥ 0.9 nominal and ≥ 0.8 with disturbances; the same plan open loop
(``tactile_feedback=False``) ≤ 0.5 with disturbances — the task needs touch.

Usage::

    MUJOCO_GL=egl python benchmarks/expert_scores.py [--tasks WipeVase ...] [--seeds 20] [--workers 2]
        [--out benchmarks/results/expert_scores.json] [--table]

``--table`` also prints a Markdown table for the README.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import emit_report  # noqa: E402

SETTINGS = {
    "nominal": {"disturbance": False, "tactile_feedback": True},
    "disturbed": {"disturbance": True, "tactile_feedback": True},
    "open_loop_disturbed": {"disturbance": True, "tactile_feedback": False},
}
TARGETS = {"nominal": (">=", 0.9), "disturbed": (">=", 0.8), "open_loop_disturbed": ("<=", 0.5)}


def run_episode(env_id: str, seed: int, disturbance: bool, tactile_feedback: bool) -> dict:
    """One expert episode; returns its score, coverage and length."""
    import gymnasium as gym

    import vtwam_gym

    env = gym.make(env_id, camera=False, disturbance=disturbance)
    expert = vtwam_gym.make_expert(env, tactile_feedback=tactile_feedback)
    obs, info = env.reset(seed=seed)
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(expert(obs))
        steps += 1
        if terminated or truncated:
            break
    env.close()
    return {
        "seed": seed,
        "score": info["score"],
        "coverage": info.get("coverage"),
        "steps": steps,
        "tool_dropped": info["tool_dropped"],
        "physics_unstable": info["physics_unstable"],
    }


def _run_job(job: tuple) -> tuple:
    env_id, setting, seed = job
    return env_id, setting, run_episode(env_id, seed, **SETTINGS[setting])


def main() -> None:
    import vtwam_gym

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="*", default=list(vtwam_gym.TASK_NAMES))
    parser.add_argument("--seeds", type=int, default=20, help="number of seeds per setting")
    parser.add_argument("--first-seed", type=int, default=0,
                        help="seeds first_seed ... first_seed + seeds - 1 (the evaluation seeds start at 100000)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--settings", nargs="*", default=list(SETTINGS))
    parser.add_argument("--out", default=None)
    parser.add_argument("--table", action="store_true")
    args = parser.parse_args()

    env_ids = [vtwam_gym.task_id(t) for t in args.tasks]
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = [(e, s, seed) for e in env_ids for s in args.settings for seed in seeds]
    start = time.perf_counter()
    episodes: dict[str, dict[str, list]] = {e: {s: [] for s in args.settings} for e in env_ids}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for env_id, setting, episode in pool.map(_run_job, jobs):
            episodes[env_id][setting].append(episode)
    results = []
    for env_id in env_ids:
        row = {"task": env_id}
        for setting in args.settings:
            eps = sorted(episodes[env_id][setting], key=lambda e: e["seed"])
            scores = [e["score"] for e in eps]
            op, bound = TARGETS[setting]
            mean = sum(scores) / len(scores)
            row[setting] = {
                "mean_score": mean,
                "target": f"{op} {bound}",
                "met": mean >= bound if op == ">=" else mean <= bound,
                "scores": scores,
                "mean_steps": sum(e["steps"] for e in eps) / len(eps),
                "tool_dropped": sum(e["tool_dropped"] for e in eps),
                "physics_unstable": sum(e["physics_unstable"] for e in eps),
            }
        results.append(row)
    report = {
        "benchmark": "expert_scores",
        "command": " ".join(["python"] + sys.argv),
        "platform": platform.platform(),
        "cores": os.cpu_count(),
        "seeds": list(seeds),
        "wall_s": time.perf_counter() - start,
        "results": results,
    }
    emit_report(report, args.out)
    if args.table:
        print(markdown_table(results, args.settings))


def markdown_table(results: list[dict], settings: list[str]) -> str:
    head = "| task | " + " | ".join(settings) + " |\n|---|" + "---|" * len(settings)
    lines = [head]
    for row in results:
        cells = [f"{row[s]['mean_score']:.2f} ({'ok' if row[s]['met'] else 'missed'} {row[s]['target']})"
                 for s in settings]
        lines.append(f"| {row['task'].split('/')[1]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
