"""Demonstration data throughput: collection wall time, size on disk, and training-window sampling speed.

Collects ``--episodes`` expert episodes of ``--task`` with ``--workers`` processes into ``--out`` (target:
100 WipeVase episodes in ≤ 5 min with 2 workers on this 2-core machine), reports the dataset's size on
disk and load time, then times ``DemoDataset.sample`` at the tiny preset's window shape (3 wrist frames,
5 tactile frames, 16 actions; target ≥ 2,000 windows/s) for a few batch sizes, and
``DemoDataset.windows`` on one rank's epoch order (the DDP path).  The machine is shared: the load
average is recorded before and after.

Usage::

    MUJOCO_GL=egl python benchmarks/data_throughput.py [--task WipeVase] [--episodes 100] [--workers 2]
        [--out data/WipeVase] [--fresh] [--batch-sizes 16 64 256] [--seconds 5]
        [--json benchmarks/results/data_throughput.json]

Without ``--fresh`` an existing complete dataset in ``--out`` is reused and only read speeds are timed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from vtwam_policy import VTWAMConfig  # noqa: E402
from vtwam_policy.data import METADATA_FILE, DemoDataset, collect_demonstrations, disk_usage_bytes  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import emit_report  # noqa: E402

COLLECTION_TARGET_S = 300.0
SAMPLE_TARGET_WINDOWS_PER_S = 2000.0


def time_windows(draw, batch_size: int, seconds: float) -> dict:
    """Call ``draw(batch_size)`` repeatedly for about ``seconds``; windows per second over the run."""
    for _ in range(3):  # warm-up: page cache, allocator
        draw(batch_size)
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds or calls < 5:
        draw(batch_size)
        calls += 1
    return {
        "batch_size": batch_size,
        "calls": calls,
        "seconds": elapsed,
        "windows_per_s": calls * batch_size / elapsed,
        "ms_per_batch": 1e3 * elapsed / calls,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="WipeVase")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--disturbed-fraction", type=float, default=0.3)
    parser.add_argument("--out", default="data/WipeVase")
    parser.add_argument("--fresh", action="store_true", help="delete --out first and time a full collection")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[16, 64, 256])
    parser.add_argument("--seconds", type=float, default=5.0, help="timing length per batch size")
    parser.add_argument("--json", default=None, help="also write the report here")
    args = parser.parse_args()

    out = Path(args.out)
    report: dict = {
        "benchmark": "data_throughput",
        "command": " ".join(["python", *sys.argv]),
        "platform": platform.platform(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_start": list(os.getloadavg()),
        "task": args.task,
        "out": str(out),
    }
    if args.fresh and out.exists():
        shutil.rmtree(out)
    if (out / METADATA_FILE).exists() and json.loads((out / METADATA_FILE).read_text()).get("complete"):
        report["collection"] = {"skipped": f"complete dataset found in {out} (pass --fresh to time a collection)"}
    else:
        summary = collect_demonstrations(
            args.task, args.episodes, out, disturbed_fraction=args.disturbed_fraction, workers=args.workers
        )
        summary["target_s"] = COLLECTION_TARGET_S
        summary["met"] = summary["wall_s"] <= COLLECTION_TARGET_S and summary["shortfall"] == 0
        summary["steps_per_s"] = summary["num_steps"] / summary["wall_s"]
        report["collection"] = {"workers": args.workers, **summary}

    start = time.perf_counter()
    config = VTWAMConfig.tiny()
    dataset = DemoDataset(out, config)
    report["load_s_with_checksums"] = time.perf_counter() - start
    metadata = dataset.metadata
    report["dataset"] = {
        "episodes": dataset.num_episodes,
        "windows": dataset.num_windows,
        "steps": metadata["num_steps"],
        "disturbed_episodes": sum(e["disturbed"] for e in metadata["episodes"]),
        "failed_discarded": len(metadata["failed_discarded"]),
        "mean_score": sum(e["score"] for e in metadata["episodes"]) / dataset.num_episodes,
        "mean_length": metadata["num_steps"] / dataset.num_episodes,
        "contact_step_share": sum(e["contact_steps"] for e in metadata["episodes"]) / metadata["num_steps"],
        "size_on_disk_bytes": disk_usage_bytes(out),
        "size_on_disk_mib": disk_usage_bytes(out) / 2**20,
    }
    report["window_shape"] = {
        "wrist_rgb": [1 + len(config.visual_offsets), 128, 128, 3],
        "tactile": [1 + len(config.tactile_offsets), 6, 35, 20],
        "action": [config.action_horizon, config.action_dim],
    }
    generator = torch.Generator().manual_seed(0)
    report["sample"] = [
        time_windows(lambda b: dataset.sample(b, generator=generator), b, args.seconds) for b in args.batch_sizes
    ]
    epoch_order = dataset.epoch_indices(epoch=0, seed=0, rank=0, world_size=1)
    cursor = {"at": 0}

    def epoch_batch(batch_size: int):
        ids = epoch_order[cursor["at"] : cursor["at"] + batch_size]
        cursor["at"] = (cursor["at"] + batch_size) % (len(epoch_order) - batch_size)
        return dataset.windows(ids)

    report["windows_epoch_order"] = [time_windows(epoch_batch, b, args.seconds) for b in args.batch_sizes]
    best = max(entry["windows_per_s"] for entry in report["sample"])
    report["sample_target_windows_per_s"] = SAMPLE_TARGET_WINDOWS_PER_S
    report["sample_met_at_batch_sizes"] = [
        e["batch_size"] for e in report["sample"] if e["windows_per_s"] >= SAMPLE_TARGET_WINDOWS_PER_S
    ]
    report["sample_best_windows_per_s"] = best
    report["load_average_end"] = list(os.getloadavg())

    emit_report(report, args.json)


if __name__ == "__main__":
    main()
