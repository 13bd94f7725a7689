"""Paired runs of ``benchmarks/env_throughput.py``: a baseline commit's code against this tree's, alternating.

This machine changes speed within minutes, so two versions are compared only in runs taken in the same minutes:
``--pairs`` pairs, the order swapped every pair.  The baseline is checked out in a git worktree (under the
system's temporary folder, reused if it is there) and its compiled kernels built there; each run imports the
package of its own tree (``PYTHONPATH``; checked before the first run).  Every run's JSON goes to ``--out-dir``
as ``pair<i>_baseline_<commit>.json`` and ``pair<i>_this_tree.json``, and the summary (JSON on stdout, and
``summary.json`` there) gives per task the camera steps/s of both and the median and range of their ratio.

    MUJOCO_GL=egl python benchmarks/paired_runs.py --baseline fb6738d --pairs 6 \\
        --out-dir benchmarks/results/env_throughput_runs/indentation_ab
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def baseline_tree(commit: str) -> Path:
    """A worktree of ``commit`` with its kernels built in place."""
    sha = subprocess.run(["git", "rev-parse", "--short", commit], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    tree = Path(tempfile.gettempdir()) / f"vtwam-baseline-{sha}"
    if not tree.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), sha], cwd=ROOT, check=True,
                       capture_output=True)
    subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--inplace"], cwd=tree, check=True,
                   capture_output=True)
    return tree


def _environment(tree: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(tree), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def check_imports(tree: Path) -> None:
    """Fail unless a process run for ``tree`` imports that tree's package and its compiled kernels."""
    probe = "import vtwam_gym, vtwam_gym.numerics as n; print(vtwam_gym.__file__, n.native_kernels())"
    out = subprocess.run([sys.executable, "-c", probe], cwd=tree, env=_environment(tree), check=True,
                         capture_output=True, text=True).stdout.split()
    if not Path(out[0]).resolve().is_relative_to(tree.resolve()) or out[1] != "True":
        raise RuntimeError(f"a run for {tree} imports {out[0]} (compiled kernels: {out[1]})")


def run(tree: Path, steps: int, out: Path) -> dict:
    subprocess.run([sys.executable, "benchmarks/env_throughput.py", "--steps", str(steps), "--out", str(out)],
                   cwd=tree, env=_environment(tree), check=True, capture_output=True)
    return json.loads(out.read_text())


def _camera_speed(report: dict, task: str) -> float:
    return next(r["camera_steps_per_s"] for r in report["results"] if r["task"] == task)


def summarise(pairs: list[tuple[dict, dict]]) -> dict:
    """Per task: camera steps/s of the baseline and of this tree, and this ÷ baseline per pair."""
    summary = {}
    for task in [row["task"] for row in pairs[0][0]["results"]]:
        base = [_camera_speed(report, task) for report, _ in pairs]
        this = [_camera_speed(report, task) for _, report in pairs]
        ratios = [b_new / b_old for b_old, b_new in zip(base, this, strict=True)]
        summary[task] = {"baseline_camera_steps_per_s": base, "this_tree_camera_steps_per_s": this,
                         "speedup_median": statistics.median(ratios), "speedup_min": min(ratios),
                         "speedup_max": max(ratios)}
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="git commit of the baseline code")
    parser.add_argument("--pairs", type=int, default=6)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--out-dir", type=Path, required=True)
    args = parser.parse_args()
    if args.pairs < 1:
        parser.error("--pairs must be at least 1")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    base_tree = baseline_tree(args.baseline)
    for tree in (base_tree, ROOT):
        check_imports(tree)
    label = base_tree.name.removeprefix("vtwam-baseline-")
    pairs = []
    for i in range(1, args.pairs + 1):
        runs = {}
        order = [("baseline", base_tree), ("this", ROOT)]
        for name, tree in order if i % 2 else order[::-1]:
            file = f"pair{i}_baseline_{label}.json" if name == "baseline" else f"pair{i}_this_tree.json"
            runs[name] = run(tree, args.steps, (args.out_dir / file).resolve())
        pairs.append((runs["baseline"], runs["this"]))
    summary = {"baseline": label, "pairs": args.pairs, "steps": args.steps, "tasks": summarise(pairs)}
    text = json.dumps(summary, indent=2)
    (args.out_dir / "summary.json").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
