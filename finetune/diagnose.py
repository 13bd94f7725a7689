"""Contact-force profile of a trained policy beside its task's expert and demonstrations (why a policy fails).

    MUJOCO_GL=egl python finetune/diagnose.py --ckpt RUN --task WipeBoard [--trials 5] [--data data/WipeBoard]
        [--out RUN/force_profile.json]

Rolls the policy and the expert out on the same validation seeds (200000, ...; never the test seeds) and prints,
per force band, the share of steps, the mean dz action and how far the commanded TCP leads the measured one along z
(``vtwam_policy.diagnostics``), whether the tactile tokenizer keeps the load the expert regulates on, and whether
the policy's first action chunk follows where things are in the image (against the demonstrations' first chunks,
and with another episode's image swapped in), on insertion tasks how far off the hole the tool is when it
comes down and how much it still moves sideways after the first chunk, and whether a linear map of the anchor
frame's latents could (held-out R² of the next chunk's xy move), and how well it fits the episodes' first steps
against the rest.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import gymnasium as gym  # noqa: E402

import vtwam_gym  # noqa: E402
from vtwam_policy.data import DemoDataset  # noqa: E402
from vtwam_policy.diagnostics import (  # noqa: E402
    action_loss_by_phase,
    anchor_linear_probe,
    dataset_force_profile,
    first_chunk_localisation,
    force_profile,
    insertion_approach_trace,
    tactile_load_fidelity,
)
from vtwam_policy.evaluation import VALIDATION_SEED_BASE, evaluation_seeds  # noqa: E402
from vtwam_policy.model import VTWAM, _atomic_write  # noqa: E402
from vtwam_policy.rollout import ChunkExecutor  # noqa: E402
from vtwam_policy.train import CHECKPOINTS_DIR, resolve_checkpoint  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ckpt", required=True, help="run folder or checkpoint folder")
    parser.add_argument("--task", required=True)
    parser.add_argument("--trials", type=int, default=5, help="validation seeds 200000, 200001, ...")
    parser.add_argument("--data", default=None, help="the demonstrations (default data/<task>; skipped if absent)")
    parser.add_argument("--out", default=None, help="JSON path (default <run>/force_profile.json)")
    args = parser.parse_args(argv)
    try:
        checkpoint = resolve_checkpoint(args.ckpt)
        env_id = vtwam_gym.task_id(args.task)
    except ValueError as error:
        raise SystemExit(f"error: {error}") from error
    seeds = evaluation_seeds(args.trials, VALIDATION_SEED_BASE)
    model = VTWAM.load(checkpoint)
    env = gym.make(env_id)
    executor = ChunkExecutor(model, instruction=env.unwrapped.instruction)
    report = {"task": vtwam_gym.task_name(env_id), "checkpoint": str(checkpoint), "seeds": seeds}
    report["policy"] = force_profile(env, executor, seeds, reset_policy=executor.reset)
    report["expert"] = force_profile(env, vtwam_gym.make_expert(env), seeds)
    env.reset(seed=seeds[0])
    if "hole_planned_pos" in env.unwrapped.privileged_state():
        report["approach_trace"] = {
            "policy": insertion_approach_trace(env, executor, seeds, reset_policy=executor.reset),
            "expert": insertion_approach_trace(env, vtwam_gym.make_expert(env), seeds),
        }
    data = Path(args.data or f"data/{report['task']}")
    if data.is_dir():
        dataset = DemoDataset(data, verify_checksums=False)
        report["demonstrations"] = dataset_force_profile(dataset)
        if model.tactile_vae is not None:
            report["tactile_load_fidelity"] = tactile_load_fidelity(model, dataset)
        report["first_chunk_localisation"] = first_chunk_localisation(model, dataset)
        report["anchor_linear_probe"] = anchor_linear_probe(model, dataset)
        report["action_loss_by_phase"] = action_loss_by_phase(model, dataset)
    env.close()
    run_dir = checkpoint.parent.parent if checkpoint.parent.name == CHECKPOINTS_DIR else checkpoint
    out = Path(args.out) if args.out else run_dir / "force_profile.json"
    print_profile(report)
    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(out, lambda temporary: temporary.write_text(json.dumps(report, indent=2)))
    print(f"wrote {out}")
    return report


def print_profile(report: dict) -> None:
    sources = [name for name in ("policy", "expert", "demonstrations") if name in report]
    print(f"{report['task']}: share of steps / mean dz action / mean z lead of the command (mm), per force band")
    print("| force | " + " | ".join(sources) + " |")
    print("|---|" + "---|" * len(sources))
    for band in report["policy"]["bins"]:
        cells = []
        for name in sources:
            entry = report[name]["bins"][band]
            text = f"{entry['share']:.2f}"
            if "mean_dz_action" in entry:
                text += f" / {entry['mean_dz_action']:+.3f}"
            if "mean_z_lead_mm" in entry:
                text += f" / {entry['mean_z_lead_mm']:+.1f}"
            cells.append(text)
        print(f"| {band} | " + " | ".join(cells) + " |")
    for name in ("policy", "expert"):
        print(f"{name}: scores {report[name]['scores']}, lengths {report[name]['lengths']}")
    if "tactile_load_fidelity" in report:
        fidelity = report["tactile_load_fidelity"]
        print(
            f"tactile tokenizer: the axial load of {fidelity['frames']} demonstration frames correlates "
            f"{fidelity['correlation_with_force']['original']:.3f} with the contact force, their reconstruction "
            f"{fidelity['correlation_with_force']['reconstructed']:.3f}; mean abs error per band (N) "
            f"{ {band: round(error, 3) for band, error in fidelity['reconstruction_abs_error_n'].items()} }"
        )
    if "first_chunk_localisation" in report:
        local = report["first_chunk_localisation"]
        for axis in "xy":
            entry = local[axis]
            print(
                f"first chunk, {axis}: demonstrations spread {entry['demonstration_std_mm']:.1f} mm, policy "
                f"{entry['policy_std_mm']:.1f} mm; correlation {entry['correlation']}, with another episode's "
                f"image {entry['correlation_swapped_image']}"
            )
    if "action_loss_by_phase" in report:
        phases = report["action_loss_by_phase"]
        print(
            f"loss_a on windows starting in the first {phases['first_steps']} steps: {phases['start']['loss_a']:.3f}, "
            f"on the rest: {phases['rest']['loss_a']:.3f}"
        )
    if "approach_trace" in report:
        for name, trace in report["approach_trace"].items():
            print(
                f"{name}: lateral offset from the planned hole (median mm) at steps "
                f"{trace['median_offset_mm']}, near the face {trace['median_offset_near_face_mm']} "
                f"({trace['reached_near_face']} of {len(trace['trials'])} got there); sideways command after the "
                f"first chunk {trace['median_sideways_after_first_chunk_mm']:.1f} mm"
            )
    if "anchor_linear_probe" in report:
        probe = report["anchor_linear_probe"]
        for axis in "xy":
            entry = probe[axis]
            print(
                f"linear probe of the anchor latents, {axis}: held-out R² {entry['r2']:.3f} over "
                f"{probe['frames']} frames, {entry['r2_first_frames']:.3f} on first frames "
                f"(targets spread {entry['target_std_mm']:.1f} mm)"
            )


if __name__ == "__main__":
    main()
