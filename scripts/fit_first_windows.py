"""Can a trained policy fit the start of its demonstrations at all? Fine-tunes a checkpoint on the windows that start
in each episode's first steps only, with a fifth of the episodes held out, and prints their action loss and the
first-chunk localisation (``vtwam_policy.diagnostics``) before and after.

    MUJOCO_GL=egl python scripts/fit_first_windows.py --ckpt RUN --data data/InsertPlug [--steps 600] [--first-steps 8]
        [--out diagnostics/fit_first_windows.json]

Nothing is saved but the JSON: the fine-tuned weights are a probe, not a policy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from vtwam_policy.data import DemoDataset  # noqa: E402
from vtwam_policy.diagnostics import first_chunk_localisation, mean_action_loss  # noqa: E402
from vtwam_policy.model import VTWAM, _atomic_write  # noqa: E402
from vtwam_policy.train import make_optimizer, resolve_checkpoint  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ckpt", required=True, help="run folder or checkpoint folder")
    parser.add_argument("--data", required=True)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--first-steps", type=int, default=8, help="windows starting before this step are fitted")
    parser.add_argument("--out", default="diagnostics/fit_first_windows.json")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    checkpoint = resolve_checkpoint(args.ckpt)
    model = VTWAM.load(checkpoint)
    dataset = DemoDataset(args.data, model.config, verify_checksums=False)
    index = dataset.window_index()
    first = torch.nonzero(index[:, 1] < args.first_steps).flatten()
    held_out = (index[first, 0] % 5) == 0
    trained, held = first[~held_out], first[held_out]
    optimizer = make_optimizer(model, 1e-4, 1e-2)
    generator = torch.Generator().manual_seed(0)
    curve = {"steps": [0], "trained": [mean_action_loss(model, dataset, trained)]}
    curve["held_out"] = [mean_action_loss(model, dataset, held)]
    model.eval()
    before = first_chunk_localisation(model, dataset)
    model.train()
    for step in range(1, args.steps + 1):
        batch = dataset.windows(trained[torch.randint(len(trained), (16,), generator=generator)])
        loss = model.loss(batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if step % 100 == 0 or step == args.steps:
            curve["steps"].append(step)
            curve["trained"].append(mean_action_loss(model, dataset, trained))
            curve["held_out"].append(mean_action_loss(model, dataset, held))
            print(f"step {step}: loss_a trained {curve['trained'][-1]:.3f}, held out {curve['held_out'][-1]:.3f}")
    model.eval()
    report = {
        "checkpoint": str(checkpoint),
        "data": args.data,
        "first_steps": args.first_steps,
        "windows": {"trained": len(trained), "held_out": len(held)},
        "loss_a": curve,
        "first_chunk_localisation": {"before": before, "after": first_chunk_localisation(model, dataset)},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(out, lambda temporary: temporary.write_text(json.dumps(report, indent=2)))
    print(json.dumps({k: report["first_chunk_localisation"][k]["x"] for k in ("before", "after")}))
    return report


if __name__ == "__main__":
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", torch.get_num_threads())))
    main()
