"""How much can a residual of a given scale fix? The task expert's force rule, written as a residual on a frozen base.

The surface tasks' VT-WAM bases fail by pressing too hard (results/paper/README.md). Before an RL run spends an
hour learning a correction, this checks that a correction of that size *can* work: on the frozen Table I base
(in :class:`~vtwam_gym.wrappers.ResidualActionWrapper`, contact disturbances on) the residual is a proportional
force loop on the height command, the rule the scripted expert uses::

    residual_z = clip(gain * (F - F_target), -1, 1)   while F > 0.5 N, else 0 (every other axis 0)

with F the axial load felt on the pads (:func:`vtwam_gym.experts.axial_load`, tared at the episode's first
step) and F_target the expert's own target. It reads only touch, so it is a residual a deployed policy could
run. Each scale is evaluated on the same disturbed validation seeds (200000+), the base alone first.

    MUJOCO_GL=egl python scripts/residual_capacity.py --task PeelCucumber --scales 0.1 0.25 0.5 --trials 20 \\
        --out results/residual_rl/capacity/PeelCucumber.json

``--rule seat`` (the insertion tasks, whose bases descend beside the socket): the residual steers the tool
toward where the visual-target probe says the insertion seats (:mod:`vtwam_policy.visual_target`; fitted on the
base's demonstrations into ``--probe-dir`` once), on x and y only, the prior a ``--seat-servo-gain`` residual run
starts from (:class:`vtwam_policy.actor.SeatServo`)::

    residual_xy = tanh(1.5 tanh(gain * visual_target_mm / (scale * 5 mm * 1.5)))   (gain 0.5: ~half the offset a step)

It reads only the camera (through the base's own tokenizer), so it too is a residual a deployed policy could run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

CONTACT_N = 0.5  # below this load the rule does nothing (free space)


def force_rule(env, target: float, gain: float):
    """``obs -> residual``: the proportional force loop above, on ``env``'s action shape."""
    from vtwam_gym.experts import axial_load

    stiffness = env.unwrapped.sensor_config.taxel_shear_stiffness
    tare = {"load": 0.0}

    def residual(observation) -> np.ndarray:
        load = axial_load(observation["tactile"], stiffness)
        if env.unwrapped.step_count == 0:
            tare["load"] = load  # the tool's weight, felt before any contact
        force = load - tare["load"]
        action = np.zeros(env.action_space.shape, np.float32)
        if force > CONTACT_N:
            action[2] = np.clip(gain * (force - target), -1.0, 1.0)
        return action

    return residual


def seat_rule(env, gain: float, scale: float):
    """``obs -> residual``: exactly the residual a ``--seat-servo-gain`` run starts from, the torchrl residual actor
    at its initial weights (learnt mean 0) with its :class:`vtwam_policy.actor.SeatServo` prior."""
    from vtwam_policy.actor import deterministic_residual, make_residual_actor
    from vtwam_policy.residual import ResidualConfig, observation_dims, seat_servo

    config = ResidualConfig(task=env.unwrapped.task_name, scale=scale, visual_target=True, seat_servo_gain=gain)
    actor = make_residual_actor(observation_dims(env), seat_servo=seat_servo(config))
    return lambda observation: deterministic_residual(actor, observation)


def expert_target(env) -> float:
    """The force [N] the task's scripted expert regulates while in contact."""
    expert = env.unwrapped.make_expert()
    for name in ("target_force", "press_force"):
        if hasattr(expert, name):
            return float(getattr(expert, name))
    raise ValueError(f"{type(expert).__name__} has no target_force or press_force; pass --target")


def main(argv: list[str] | None = None) -> dict:
    import torch

    from vtwam_policy.evaluation import VALIDATION_SEED_BASE
    from vtwam_policy.residual import evaluate_residual, load_base, make_residual_gym_env
    from vtwam_policy.residual_sweep import table1_base

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--base", default=None, help="base run folder (default: the task's Table I VT-WAM cell)")
    parser.add_argument("--table1", default="results/paper/table1.json")
    parser.add_argument("--scales", type=float, nargs="+", default=[0.1, 0.25, 0.5])
    parser.add_argument("--trials", type=int, default=20, help="disturbed validation trials per scale")
    parser.add_argument("--target", type=float, default=None, help="force target [N] (default: the expert's)")
    parser.add_argument("--rule", choices=["force", "seat"], default="force",
                        help="force: the expert's force loop (touch); seat: steer to the visual target (camera)")
    parser.add_argument("--gain", type=float, default=None,
                        help="force: residual per N of force error (default 0.15); seat: share of the visual "
                        "target's offset corrected a step (default 0.5)")
    parser.add_argument("--probe-dir", default=None,
                        help="seat: folder of the visual-target probe (default runs/residual_rl/capacity-<task>)")
    parser.add_argument("--out", default=None, help="JSON file to write")
    args = parser.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 1)))
    base_dir = args.base or table1_base(args.task, Path(args.table1))
    base = load_base(base_dir)
    gain = args.gain if args.gain is not None else {"force": 0.15, "seat": 0.5}[args.rule]
    results: dict = {"task": args.task, "base": base_dir, "rule": args.rule, "gain": gain, "trials": args.trials,
                     "scales": {}}
    probe = None
    if args.rule == "seat":
        from vtwam_policy.visual_target import REPORT_FILE, prepare_probe

        probe_dir = Path(args.probe_dir or f"runs/residual_rl/capacity-{args.task}")
        probe = prepare_probe(base, base_dir, probe_dir)
        results["probe"] = json.loads((probe_dir / REPORT_FILE).read_text())
    for scale in [None, *args.scales]:
        env = make_residual_gym_env(args.task, base, scale or 0.1, gripper_scale=0.0, visual_probe=probe)
        if args.rule == "force":
            target = args.target if args.target is not None else expert_target(env)
            results["target_n"] = target
            rule = None if scale is None else force_rule(env, target, gain)
        else:
            rule = None if scale is None else seat_rule(env, gain, scale)
        label = "base" if scale is None else f"scale {scale}"
        result = evaluate_residual(env, rule, args.trials, label, base_dir, seed_base=VALIDATION_SEED_BASE)
        results["scales"][label] = {"mean_score": result["mean_score"], "scores": result["scores"],
                                    **{key: [trial.get(key) for trial in result["per_trial"]]
                                       for key in ("coverage", "closest_lateral_error", "deepest_insertion")
                                       if any(key in trial for trial in result["per_trial"])}}
        print(f"{args.task} {label}: {result['mean_score']:.3f} {result['scores']}", flush=True)
        env.close()
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
