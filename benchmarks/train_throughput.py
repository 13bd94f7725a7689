"""Training throughput of the imitation job: windows/s and where a step's time goes, on a real dataset.

Runs the training step of ``vtwam_policy.train`` (batch from the dataset, the model's joint loss, backward,
gradient clipping, fused AdamW) in three ways, alternated in rounds in one process (in reverse order every other
round) so that the shared machine's load falls on all alike:

- ``frames``: fp32, the window's frames gathered and encoded by the frozen VAEs inside every step (the job
  before the latent table);
- ``latents_fp32``: the frames encoded once (``vtwam_policy.latents.encode_dataset_frames``), every step
  gathers tokens (what ``train()`` does), no autocast (``TrainConfig.precision="fp32"``);
- ``latents_bf16``: the same under bf16 autocast (``precision="bf16"``, the default);
- ``compare`` (only with ``--compare KEY=VALUE ...``): ``latents_bf16`` of a second model with those config
  overrides on top of ``--model``'s (e.g. ``--compare 'visual_offsets=[16]'``), timed in the same rounds, so
  that its speed-up over ``latents_bf16`` is a ratio of one run.

Each step is cut into sample / encode / forward / backward / optimiser (clip + AdamW) with wall clocks.
The report also gives the projected minutes of the default job's 3000 steps at the measured rate.

    MUJOCO_GL=egl .venv/bin/python benchmarks/train_throughput.py [--data data/WipeVase] [--variant vtwam]
        [--steps 40] [--rounds 3] [--batch-size 16] [--threads N] [--model KEY=VALUE ...] [--compare KEY=VALUE ...]
        [--out benchmarks/results/train_throughput.json]

``--data`` is collected (100 demonstrations, ~1 min) if absent.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _report import emit_report, report_header  # noqa: E402

from vtwam_policy import VTWAM, VTWAMConfig  # noqa: E402
from vtwam_policy.config import config_override_argument  # noqa: E402
from vtwam_policy.data import DemoDataset, ensure_demonstrations  # noqa: E402
from vtwam_policy.latents import FrameLatents, encode_dataset_frames  # noqa: E402
from vtwam_policy.train import TrainConfig, make_optimizer, training_autocast  # noqa: E402

PHASES = ("sample", "encode", "forward", "backward", "optimizer")
DEFAULT_STEPS = TrainConfig.steps


def timed_steps(
    model: VTWAM,
    dataset: DemoDataset,
    optimizer: torch.optim.Optimizer,
    latents: FrameLatents | None,
    steps: int,
    batch_size: int,
    generator: torch.Generator,
    precision: str = "fp32",
) -> dict[str, list[float]]:
    """``steps`` training steps in ``precision``; per phase the wall seconds of each step."""
    trainable = [p for p in model.parameters() if p.requires_grad]
    times: dict[str, list[float]] = {phase: [] for phase in PHASES}
    for _ in range(steps):
        started = time.perf_counter()
        batch = dataset.windows(torch.randint(dataset.num_windows, (batch_size,), generator=generator), latents)
        sampled = time.perf_counter()
        if latents is None:  # what the loss would do inside, done here so that it is timed on its own
            batch["visual_tokens"] = model.encode_visual(batch["wrist_rgb"])
            if model.tactile_vae is not None:
                batch["tactile_tokens"] = model.encode_tactile(batch["tactile"])
        encoded = time.perf_counter()
        with training_autocast(torch.device("cpu"), precision):
            losses = model.loss(batch, generator=generator)
        forwarded = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        backwarded = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(trainable, 1.0, foreach=True)
        optimizer.step()
        finished = time.perf_counter()
        for phase, seconds in zip(
            PHASES,
            (sampled - started, encoded - sampled, forwarded - encoded, backwarded - forwarded, finished - backwarded),
            strict=True,
        ):
            times[phase].append(seconds)
    return times


def summarise(times: dict[str, list[float]], batch_size: int) -> dict:
    """Median ms per phase, the step total, windows/s and the default job's projected training minutes."""
    per_step = [sum(parts) for parts in zip(*times.values(), strict=True)]
    step_ms = 1e3 * statistics.median(per_step)
    return {
        "steps": len(per_step),
        "median_ms": {phase: round(1e3 * statistics.median(values), 2) for phase, values in times.items()},
        "step_ms": round(step_ms, 1),
        "windows_per_s": round(batch_size / (step_ms / 1e3), 1),
        "default_job_training_min": round(DEFAULT_STEPS * step_ms / 1e3 / 60, 2),
    }


def training_setup(data: str, variant: str, overrides: dict):
    """The tiny ``variant`` with ``overrides`` on ``data``: ``(model, dataset, latents, optimizer, encode_s)``,
    the model in train mode with the dataset's normalisation and its latent table."""
    dataset = DemoDataset(data, VTWAMConfig.tiny(variant, **overrides))
    torch.manual_seed(0)
    model = VTWAM(VTWAMConfig.tiny(variant, default_instruction=dataset.metadata["instruction"], **overrides))
    model.set_normalization(dataset.stats)
    started = time.perf_counter()
    latents = encode_dataset_frames(model, dataset)
    encode_s = time.perf_counter() - started
    model.train()
    return model, dataset, latents, make_optimizer(model, 1e-4, 1e-2), encode_s


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default="data/WipeVase")
    parser.add_argument("--variant", default="vtwam")
    parser.add_argument("--steps", type=int, default=40, help="timed steps per way and round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument(
        "--model",
        type=config_override_argument,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="model config override, as in bc.py",
    )
    parser.add_argument(
        "--compare",
        type=config_override_argument,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="also time a second model with these overrides (way 'compare', bf16 on its own latents)",
    )
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    overrides = dict(args.model)
    torch.set_num_threads(args.threads)
    ensure_demonstrations("WipeVase", args.data, progress=False)  # 100 demonstrations if the folder has none
    report = report_header("train_throughput") | {"variant": args.variant, "batch_size": args.batch_size}
    report["model_overrides"] = overrides
    model, dataset, latents, optimizer, encode_s = training_setup(args.data, args.variant, overrides)
    report["latent_table"] = {
        "frames": latents.num_frames,
        "encode_s": round(encode_s, 2),
        "megabytes": round(latents.nbytes() / 2**20, 1),
    }
    generator = torch.Generator().manual_seed(0)
    # way -> (model, dataset, latents or None, optimizer, precision)
    settings = {
        "frames": (model, dataset, None, optimizer, "fp32"),
        "latents_fp32": (model, dataset, latents, optimizer, "fp32"),
        "latents_bf16": (model, dataset, latents, optimizer, "bf16"),
    }
    if args.compare:
        report["compare_overrides"] = dict(args.compare)
        other, other_data, other_latents, other_optimizer, _ = training_setup(
            args.data, args.variant, overrides | dict(args.compare)
        )
        settings["compare"] = (other, other_data, other_latents, other_optimizer, "bf16")
    for way_model, way_data, table, way_optimizer, precision in settings.values():  # warm-up
        timed_steps(way_model, way_data, way_optimizer, table, 5, args.batch_size, generator, precision)
    ways: dict[str, dict[str, list[float]]] = {way: {p: [] for p in PHASES} for way in settings}
    for round_index in range(args.rounds):
        order = list(settings.items())
        for way, (way_model, way_data, table, way_optimizer, precision) in order[:: 1 - 2 * (round_index % 2)]:
            times = timed_steps(way_model, way_data, way_optimizer, table, args.steps, args.batch_size, generator,
                                precision)
            for phase in PHASES:
                ways[way][phase] += times[phase]
    report["threads"] = args.threads
    report["ways"] = {way: summarise(times, args.batch_size) for way, times in ways.items()}
    step_ms = {way: summary["step_ms"] for way, summary in report["ways"].items()}
    report["speedup_latents_vs_frames"] = round(step_ms["frames"] / step_ms["latents_fp32"], 3)
    report["speedup_bf16_vs_fp32"] = round(step_ms["latents_fp32"] / step_ms["latents_bf16"], 3)
    if args.compare:
        report["speedup_compare_vs_bf16"] = round(step_ms["latents_bf16"] / step_ms["compare"], 3)
    emit_report(report, args.out)
    return report


if __name__ == "__main__":
    main()
