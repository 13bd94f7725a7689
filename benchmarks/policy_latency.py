"""VT-WAM speed benchmark: per-chunk inference latency of both modes, training throughput, and
parameter counts of the tiny and paper presets. Prints one JSON object (and writes it to --out).

    .venv/bin/python benchmarks/policy_latency.py [--out FILE] [--repeats 20] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import torch

# Run from a checkout without installing: make the repository root importable.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vtwam_policy import VTWAM, VTWAMConfig
from vtwam_policy.model import make_synthetic_batch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_report.py
from _report import emit_report  # noqa: E402

LATENCY_TARGET_MS = 50.0
SPEEDUP_TARGET = 2.5


def chunk_latency_ms(model: VTWAM, mode: str, repeats: int, num_steps: int) -> list[float]:
    """Wall time of predict_action_chunk for one observation, ``repeats`` times after a warm-up."""
    observation = model.dummy_observation(1)
    for _ in range(3):
        model.predict_action_chunk(observation, mode=mode, num_steps=num_steps)
    timings = []
    for seed in range(repeats):
        generator = torch.Generator().manual_seed(seed)
        started = time.perf_counter()
        model.predict_action_chunk(observation, mode=mode, num_steps=num_steps, generator=generator)
        timings.append((time.perf_counter() - started) * 1000)
    return timings


def interleaved_latencies(model: VTWAM, repeats: int, num_steps: int) -> dict[str, list[float]]:
    """Alternate the two modes in rounds so that machine noise hits both alike."""
    timings: dict[str, list[float]] = {"visual_cache": [], "joint": []}
    for _ in range(repeats // 5):
        for mode in timings:
            timings[mode] += chunk_latency_ms(model, mode, 5, num_steps)
    return timings


def training_throughput(config: VTWAMConfig, batch_size: int, steps: int) -> dict[str, float]:
    """Windows per second of loss + backward + AdamW step (VAE encoding included)."""
    torch.manual_seed(0)
    model = VTWAM(config)
    batch = make_synthetic_batch(config, batch_size)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step() -> None:
        loss = model.loss(batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step()
    started = time.perf_counter()
    for _ in range(steps):
        step()
    elapsed = time.perf_counter() - started
    return {
        "batch_size": batch_size,
        "steps": steps,
        "seconds_per_step": elapsed / steps,
        "windows_per_second": batch_size * steps / elapsed,
    }


def parameter_counts(model: VTWAM) -> dict[str, int]:
    """Trainable backbone/expert parameters and frozen tokenizer parameters."""

    def count(module: torch.nn.Module | None) -> int:
        return 0 if module is None else sum(p.numel() for p in module.parameters())

    counts = {"trainable": sum(p.numel() for p in model.parameters() if p.requires_grad)}
    for name in model.backbone.modalities:
        counts[f"{name}_expert_layers"] = sum(count(layer[name]) for layer in model.backbone.layers)
    counts["visual_vae"] = count(model.visual_vae)
    counts["tactile_vae"] = count(model.tactile_vae)
    return counts


def summarize(timings: list[float]) -> dict[str, float]:
    return {
        "median_ms": statistics.median(timings),
        "mean_ms": statistics.fmean(timings),
        "min_ms": min(timings),
        "max_ms": max(timings),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="also write the JSON here")
    parser.add_argument("--repeats", type=int, default=20, help="latency samples per mode (multiple of 5)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--train-batch", type=int, default=16)
    parser.add_argument("--train-steps", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    config = VTWAMConfig.tiny()
    torch.manual_seed(0)
    model = VTWAM(config).eval()
    num_steps = config.num_inference_steps
    timings = interleaved_latencies(model, max(5, args.repeats), num_steps)
    cache, joint = summarize(timings["visual_cache"]), summarize(timings["joint"])
    speedup = joint["median_ms"] / cache["median_ms"]

    with torch.device("meta"):
        paper = VTWAM(VTWAMConfig.paper())
    report = {
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_cores": os.cpu_count(),
        "load_average_1min_at_end": None,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "preset": "tiny",
        "variant": config.variant,
        "num_inference_steps": num_steps,
        "latency_visual_cache": cache,
        "latency_joint": joint,
        "speedup_joint_over_visual_cache": speedup,
        "speedup_from_min_latencies": joint["min_ms"] / cache["min_ms"],
        "targets": {
            "visual_cache_ms_max": LATENCY_TARGET_MS,
            "speedup_min": SPEEDUP_TARGET,
            "visual_cache_met": cache["median_ms"] <= LATENCY_TARGET_MS,
            "speedup_met": speedup >= SPEEDUP_TARGET,
        },
        "training_tiny": training_throughput(config, args.train_batch, args.train_steps),
        "parameters": {
            "tiny": parameter_counts(model),
            "paper": parameter_counts(paper) | {"note": "visual_vae: Wan2.2 VAE, loaded separately"},
        },
    }
    # Shared machines: the load says how much of the spread is other processes.
    report["load_average_1min_at_end"] = os.getloadavg()[0]
    emit_report(report, args.out)


if __name__ == "__main__":
    main()
