"""Record, or compare byte for byte, what the environments produce along expert rollouts.

A speed change is meant to leave every number the same.  Record before the change, record after, compare:

    MUJOCO_GL=egl python benchmarks/reference_rollouts.py --out /tmp/before.npz
    ... change the code ...
    MUJOCO_GL=egl python benchmarks/reference_rollouts.py --out /tmp/after.npz
    python benchmarks/reference_rollouts.py --compare /tmp/before.npz /tmp/after.npz

Each of the six tasks runs its expert for ``--steps`` steps from ``--seed``, nominal and disturbed, with the
clean sensor and with every sensor imperfection on (noise, gain, bias, dead taxels, one frame of latency):
24 rollouts.  Recorded per step: the tactile and proprio observations, the reward, both pads' resultants and
force-field sums, and with ``--camera`` the wrist image.  ``--compare`` prints one JSON line per differing
array (byte-level: a −0.0 where +0.0 was counts) with its largest absolute difference, and exits 1 if any.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import vtwam_gym  # noqa: E402
from vtwam_gym.sensors.xense import XenseConfig  # noqa: E402

IMPERFECT_SENSOR = XenseConfig(noise_std_mm=0.02, gain_std=0.1, bias_std_mm=0.01, dead_taxel_fraction=0.05,
                               latency_frames=1)


def record(tasks: list[str], steps: int, seed: int, camera: bool) -> dict[str, np.ndarray]:
    """Arrays keyed ``task|disturbed|sensor|field``, each (steps taken, ...)."""
    arrays = {}
    for task in tasks:
        for disturbed in (False, True):
            for sensor_name, sensor in (("clean", None), ("imperfect", IMPERFECT_SENSOR)):
                env = gym.make(vtwam_gym.task_id(task), camera=camera, disturbance=disturbed, sensor_config=sensor)
                u = env.unwrapped
                obs, _ = env.reset(seed=seed)
                expert = u.make_expert()
                fields: dict[str, list] = {"tactile": [], "proprio": [], "reward": [], "resultant": []}
                if camera:
                    fields["wrist_rgb"] = []
                for _ in range(steps):
                    obs, reward, terminated, truncated, _ = env.step(expert(obs))
                    for name in fields.keys() & obs.keys():
                        fields[name].append(obs[name])
                    fields["reward"].append(reward)
                    reading = u.tactile_reading
                    fields["resultant"].append(np.concatenate([reading.resultant.ravel(),
                                                               reading.force.sum(axis=(1, 2)).ravel()]))
                    if terminated or truncated:
                        break
                env.close()
                for name, values in fields.items():
                    arrays[f"{task}|{disturbed}|{sensor_name}|{name}"] = np.array(values)
    return arrays


def compare(path_a: str, path_b: str) -> list[dict]:
    """The arrays that differ between two recordings (missing, other shape, or other bytes)."""
    a, b = np.load(path_a), np.load(path_b)
    differences = []
    for key in sorted(set(a.files) | set(b.files)):
        if key not in a.files or key not in b.files:
            differences.append({"array": key, "problem": f"only in {path_a if key in a.files else path_b}"})
        elif a[key].shape != b[key].shape:
            differences.append({"array": key, "problem": f"shape {a[key].shape} vs {b[key].shape}"})
        elif a[key].tobytes() != b[key].tobytes():
            delta = np.abs(a[key].astype(np.float64) - b[key].astype(np.float64))
            differences.append({"array": key, "problem": "values", "max_abs_difference": float(delta.max())})
    return differences


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", help="record into this .npz")
    parser.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two recordings")
    parser.add_argument("--tasks", nargs="*", default=list(vtwam_gym.TASK_NAMES))
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--camera", action="store_true", help="also record the wrist images")
    args = parser.parse_args()
    if (args.out is None) == (args.compare is None):
        parser.error("give exactly one of --out and --compare")
    if args.compare:
        differences = compare(*args.compare)
        for difference in differences:
            print(json.dumps(difference))
        print(json.dumps({"differing_arrays": len(differences)}))
        sys.exit(1 if differences else 0)
    arrays = record(args.tasks, args.steps, args.seed, args.camera)
    np.savez(args.out, **arrays)
    print(json.dumps({"arrays": len(arrays), "out": args.out}))


if __name__ == "__main__":
    main()
