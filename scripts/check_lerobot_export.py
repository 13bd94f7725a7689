"""Check a vtwam LeRobot export with LeRobot's own reader, in a virtual env that has lerobot (not vtwam).

    python3.11 -m venv /tmp/lrenv && /tmp/lrenv/bin/pip install lerobot==0.4.4     # torch 2.10, ~8 GB
    HF_HUB_OFFLINE=1 /tmp/lrenv/bin/python scripts/check_lerobot_export.py exports/WipeVase [--frames 200]

``lerobot.datasets.lerobot_dataset.LeRobotDataset`` opens the folder offline; the check compares what it
returns (frames from the mp4 through LeRobot's decoder, the parquet columns through ``datasets``) with the
files read directly (PyAV, pyarrow), for every feature, on frames spread over every episode, and loads a
window with ``delta_timestamps`` as a policy would. It prints a JSON report and exits 1 on any mismatch.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.lerobot_dataset import LeRobotDataset

VIDEO_KEY = "observation.images.wrist"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("root")
    parser.add_argument("--frames", type=int, default=200, help="frames to compare, spread over the dataset")
    args = parser.parse_args()
    root = Path(args.root)
    dataset = LeRobotDataset("local/vtwam-export", root=root, video_backend="pyav")
    info = json.loads((root / "meta" / "info.json").read_text())
    table = pq.read_table(sorted((root / "data").glob("*/*.parquet"))[0])
    with av.open(str(sorted((root / "videos" / VIDEO_KEY).glob("*/*.mp4"))[0])) as container:
        video = np.stack([frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)])
    problems = []
    if len(dataset) != info["total_frames"] or dataset.num_episodes != info["total_episodes"]:
        problems.append(f"length {len(dataset)} / episodes {dataset.num_episodes} disagree with info.json")
    if len(video) != info["total_frames"]:
        problems.append(f"the video holds {len(video)} frames for {info['total_frames']} rows")
    picks = np.unique(np.linspace(0, len(dataset) - 1, args.frames).round().astype(int))
    pixel_error = []
    for index in picks:
        item = dataset[int(index)]
        frame = item[VIDEO_KEY]
        if tuple(frame.shape) != (3, *info["features"][VIDEO_KEY]["shape"][:2]):
            problems.append(f"frame {index}: shape {tuple(frame.shape)}")
        pixel_error.append(float(np.abs(frame.permute(1, 2, 0).numpy() * 255 - video[index]).max()))
        for name, feature in info["features"].items():
            if feature["dtype"] == "video":
                continue
            stored = np.asarray(table[name][int(index)].as_py(), dtype=feature["dtype"])
            got = item[name].numpy()
            if got.shape != tuple(s for s in feature["shape"] if feature["shape"] != [1]) or not np.array_equal(
                got.reshape(stored.shape), stored
            ):
                problems.append(f"frame {index}: {name} differs from its parquet column")
        if item["task"] != dataset.meta.tasks.index[0]:
            problems.append(f"frame {index}: task {item['task']!r}")
    # A policy's window: the current and a future frame, with LeRobot's padding past the episode's end.
    windowed = LeRobotDataset(
        "local/vtwam-export",
        root=root,
        video_backend="pyav",
        delta_timestamps={VIDEO_KEY: [0.0, 0.2], "action": [i / info["fps"] for i in range(16)]},
    )
    window = windowed[0]
    report = {
        "frames": len(dataset),
        "episodes": dataset.num_episodes,
        "fps": dataset.fps,
        "task": dataset.meta.tasks.index[0],
        "checked_frames": len(picks),
        "max_pixel_difference_lerobot_vs_pyav": max(pixel_error),
        "features": {k: v["shape"] for k, v in info["features"].items()},
        "window_shapes": {k: list(window[k].shape) for k in (VIDEO_KEY, "action")},
        "problems": problems,
    }
    if max(pixel_error) > 1.0:
        problems.append(f"LeRobot's decoded frames differ from PyAV's by {max(pixel_error)} levels")
    print(json.dumps(report, indent=1))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
