"""LeRobotDataset v3.0 export and import of demonstration folders, without depending on ``lerobot``.

    python -m vtwam_policy.lerobot export data/WipeVase exports/WipeVase [--codec av1] [--crf 30]
    python -m vtwam_policy.lerobot import exports/WipeVase data/WipeVase-from-lerobot

The export is the layout ``lerobot`` 0.4.4 reads (``LeRobotDataset(repo_id, root=folder)``; checked with
``scripts/check_lerobot_export.py`` in a separate virtual env, see the README)::

    meta/info.json                         codebase_version "v3.0", fps 30, the features below
    meta/stats.json                        min / max / mean / std / count / q01 … q99 of every feature
    meta/tasks.parquet                     the task's instruction (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: its frame range and video time range
    meta/vtwam_dataset.json                the native dataset.json (seeds, disturbance plans, contact rule)
    data/chunk-000/file-000.parquet        one row per frame
    videos/observation.images.wrist/chunk-000/file-000.mp4   the wrist camera of every episode, in order

Frames: an episode of ``T`` actions has ``T + 1`` frames, as in the native format: frame ``t`` holds the
observation ``o_t``, the expert's action ``a_t``, the reward of that step (``next.reward``) and whether it
ended the episode (``next.done``); the last frame is the final observation, with a zero action,
``action_is_pad`` true, reward 0 and ``next.done`` true. Features: ``observation.images.wrist`` (video,
128×128×3), ``observation.state`` (17,) proprio, ``observation.tactile`` (6, 35, 20) mm, ``action`` (7,),
``action_is_pad``, ``next.reward``, ``next.done``, ``contact`` (the AVTAG label), ``contact_force`` [N] and
``score`` (privileged, for analysis), and LeRobot's ``timestamp``, ``frame_index``, ``episode_index``,
``index``, ``task_index``.

What is lossy, and by how much: the wrist video (AV1 or H.264 at ``crf``; mean absolute error ~1–2 of 255
levels at the default), and the tactile field, rounded to ``tactile_mantissa_bits`` bits of float32 mantissa
(10 by default: a relative error ≤ 2^-11, ≤ 0.5 µm on these fields) so that it compresses; everything else
round-trips bit for bit. The native format does not store rewards, so the export replays every episode's
collection (the expert from the episode's seed, with the collection's execution noise, camera off) and takes the
environment's rewards, refusing the export if the replay does not reproduce the stored proprio, touch and action
labels exactly.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from vtwam_policy.data import (
    EPISODE_KEYS,
    EPISODES_DIR,
    METADATA_FILE,
    ActionNoise,
    DatasetError,
    DemoDataset,
    _atomic_write_json,
    _episode_dirname,
    _rollout,
    _write_episode,
    atomic_folder,
    write_dataset_stats,
)
from vtwam_policy.video import Mp4Writer, iter_video

CODEBASE_VERSION = "v3.0"
FPS = 30  # the environments' control rate [Hz]
VIDEO_KEY = "observation.images.wrist"
NATIVE_METADATA = "meta/vtwam_dataset.json"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's q01 … q99

#: native key -> LeRobot feature name (the wrist camera is the video stream)
FEATURE_NAMES = {
    "proprio": "observation.state",
    "tactile": "observation.tactile",
    "action": "action",
    "action_is_pad": "action_is_pad",
    "contact": "contact",
    "contact_force": "contact_force",
    "score": "score",
}
#: LeRobot's per-frame index features
INDEX_FEATURES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
RL_FEATURES = {"next.reward": "float32", "next.done": "bool"}


# ------------------------------------------------------------------------------------------- features


def _features(height: int, width: int, codec: str) -> dict[str, dict]:
    """``info.json``'s ``features``: dtype, shape and names of every feature (LeRobot's layout)."""
    features = {
        VIDEO_KEY: {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": height,
                "video.width": width,
                "video.codec": codec,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": FPS,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    }
    for key, name in FEATURE_NAMES.items():
        row_shape, dtype = EPISODE_KEYS[key]
        features[name] = {
            "dtype": str(dtype).removeprefix("torch."),
            "shape": list(row_shape) or [1],
            "names": None,
        }
    for name, dtype in {**RL_FEATURES, **INDEX_FEATURES}.items():
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def round_mantissa(values: np.ndarray, bits: int) -> np.ndarray:
    """float32 ``values`` rounded (to nearest) to ``bits`` bits of mantissa, the rest zero: a relative error of
    at most 2^-(bits+1), and byte streams that compress (the low bytes are all zero). 23 keeps them exact."""
    if not 1 <= bits <= 23:
        raise ValueError(f"mantissa bits must be in [1, 23], got {bits}")
    values = np.ascontiguousarray(values, dtype=np.float32)
    if bits == 23:
        return values
    dropped = 23 - bits
    words = values.view(np.uint32).astype(np.uint64) + (1 << (dropped - 1))
    rounded = (words & ~np.uint64((1 << dropped) - 1)).astype(np.uint32)
    return rounded.view(np.float32).reshape(values.shape)


def _column(values: np.ndarray):
    """A (N, *shape) array as one parquet column: a plain column for one value a row, nested fixed-size lists
    (innermost last) otherwise."""
    import pyarrow as pa

    if values.ndim == 1:
        return pa.array(values)
    column = pa.array(np.ascontiguousarray(values).reshape(-1))
    for size in reversed(values.shape[1:]):
        column = pa.FixedSizeListArray.from_arrays(column, size)
    return column


def _column_values(column, shape: list[int], dtype: str) -> np.ndarray:
    """The inverse of :func:`_column`: (N, *shape) numpy values of a parquet column."""
    import pyarrow as pa

    column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    rows = len(column)
    while pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type):
        column = column.flatten()
    values = column.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    row_shape = [] if shape == [1] else shape
    if values.size != rows * math.prod(row_shape):
        raise DatasetError(f"a column holds {values.size} values, expected {rows} rows of shape {shape}")
    return values.reshape(rows, *row_shape)


def _stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics over the frames (axis 0)."""
    values = values.astype(np.float64)
    stats = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
        "mean": values.mean(axis=0),
        "std": values.std(axis=0),
        "count": np.array([len(values)]),
    }
    for q, quantile in zip(QUANTILES, np.quantile(values, QUANTILES, axis=0), strict=True):
        stats[f"q{round(q * 100):02d}"] = quantile
    return {name: np.atleast_1d(value).tolist() for name, value in stats.items()}


class _PixelStats:
    """Per-channel pixel statistics of the video on LeRobot's 0–1 scale, accumulated frame by frame."""

    def __init__(self) -> None:
        self.count, self.total, self.total_sq = 0, np.zeros(3), np.zeros(3)
        self.low, self.high = np.full(3, np.inf), np.full(3, -np.inf)

    def add(self, frames: np.ndarray) -> None:
        pixels = frames.reshape(-1, 3).astype(np.float64) / 255.0
        self.count += len(frames)
        self.total += pixels.sum(axis=0)
        self.total_sq += (pixels**2).sum(axis=0)
        self.low, self.high = np.minimum(self.low, pixels.min(axis=0)), np.maximum(self.high, pixels.max(axis=0))

    def result(self, pixels_per_frame: int) -> dict[str, list]:
        n = self.count * pixels_per_frame
        mean = self.total / n
        std = np.sqrt(np.maximum(self.total_sq / n - mean**2, 0.0))
        shaped = {"min": self.low, "max": self.high, "mean": mean, "std": std}
        return {k: v.reshape(3, 1, 1).tolist() for k, v in shaped.items()} | {"count": [self.count]}


# ------------------------------------------------------------------------------------------- rewards


def replay_rewards(env, record: dict, steps: TensorDict, noise: ActionNoise) -> np.ndarray:
    """The environment's reward of every step of a stored episode, by replaying its collection
    (``vtwam_policy.data._rollout``: the task's expert from the episode's seed, its actions perturbed by the
    collection's ``noise``) in ``env`` (``camera=False`` is enough). (T,) float32.

    DatasetError if the replay's proprio, touch or action labels differ from the stored ones anywhere (another
    version of the environment or the expert, another task): its rewards would be another episode's.
    """
    from vtwam_gym import make_expert

    rewards: list[float] = []
    _, replayed = _rollout(
        env, make_expert(env, tactile_feedback=True), record["seed"], record["disturbed"], noise, rewards=rewards
    )
    for key in ("proprio", "tactile", "action"):
        if replayed[key].shape != steps[key].shape or not torch.equal(replayed[key], steps[key]):
            raise DatasetError(
                f"episode seed {record['seed']}: replaying its collection does not reproduce its {key}; it was "
                "collected by another version of the environment or expert, so its rewards cannot be recovered"
            )
    return np.asarray(rewards, dtype=np.float32)


# ------------------------------------------------------------------------------------------- export


def export_lerobot(
    src: str | os.PathLike,
    out: str | os.PathLike,
    codec: str = "av1",
    crf: int = 30,
    tactile_mantissa_bits: int = 10,
    progress: bool = True,
) -> dict:
    """Export the native dataset folder ``src`` as a LeRobotDataset v3.0 folder ``out`` (the module docstring
    has the layout). ``out`` must not exist; the export is written beside it and renamed into place, so an
    interrupted export leaves nothing at ``out``. Returns a summary (frames, episodes, sizes, wall time)."""
    import gymnasium as gym
    from tqdm import tqdm

    import vtwam_gym  # noqa: F401  (registers the ids)

    start = time.perf_counter()
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; export into a new folder")
    dataset = DemoDataset(src)
    metadata = dataset.metadata
    noise = ActionNoise.of_collection(metadata.get("collection", {}))
    with contextlib.closing(gym.make(metadata["env_id"], camera=False)) as env, atomic_folder(out) as temporary:
        height, width = EPISODE_KEYS["wrist_rgb"][0][:2]
        columns: dict[str, list[np.ndarray]] = {
            name: [] for name in _features(height, width, codec) if name != VIDEO_KEY
        }
        episodes, pixels, first_frame = [], _PixelStats(), 0
        video = temporary / VIDEO_PATH.format(video_key=VIDEO_KEY, chunk_index=0, file_index=0)
        with Mp4Writer(video, FPS, codec=codec, crf=crf, gop=2) as writer:  # (gop 2, as LeRobot: cheap seeks)
            for index in tqdm(range(dataset.num_episodes), desc=f"export {out.name}", disable=not progress):
                record, steps = dataset.episode_records[index], dataset.episode(index)
                frames = steps["wrist_rgb"].numpy()
                writer.write(frames)
                pixels.add(frames)
                rows = len(frames)
                _episode_columns(columns, steps, replay_rewards(env, record, steps, noise), index, first_frame)
                episodes.append(_episode_row(index, rows, first_frame, metadata["instruction"]))
                first_frame += rows
        data = {name: np.concatenate(parts) for name, parts in columns.items()}
        data["observation.tactile"] = round_mantissa(data["observation.tactile"], tactile_mantissa_bits)
        features = _features(height, width, codec)
        _write_data(temporary, data, features)
        _write_episodes(temporary, episodes)
        _write_tasks(temporary, [metadata["instruction"]])
        stats = {name: _stats(values) for name, values in data.items()}
        stats[VIDEO_KEY] = pixels.result(height * width)
        _atomic_write_json(temporary / "meta" / "stats.json", stats)
        info = _info(features, episodes=len(episodes), frames=first_frame)
        info["vtwam"] = {"exported_from": str(src), "tactile_mantissa_bits": tactile_mantissa_bits, "crf": crf}
        _atomic_write_json(temporary / "meta" / "info.json", info)
        _atomic_write_json(temporary / NATIVE_METADATA, metadata)
    sizes = {part: _folder_bytes(out / part) for part in ("data", "videos", "meta")}
    return {
        "out": str(out),
        "episodes": len(episodes),
        "frames": first_frame,
        "bytes": sum(sizes.values()),
        "bytes_by_part": sizes,
        "native_bytes": _folder_bytes(Path(src)),
        "wall_s": time.perf_counter() - start,
    }


def _episode_columns(columns: dict, steps: TensorDict, rewards: np.ndarray, episode: int, first: int) -> None:
    rows = steps.batch_size[0]
    for key, name in FEATURE_NAMES.items():
        columns[name].append(steps[key].numpy())
    columns["next.reward"].append(np.append(rewards, np.float32(0.0)))
    done = np.zeros(rows, dtype=bool)
    done[-2:] = True  # the last action ends the episode; the final observation row is past its end
    columns["next.done"].append(done)
    frame_index = np.arange(rows, dtype=np.int64)
    columns["frame_index"].append(frame_index)
    columns["timestamp"].append((frame_index / FPS).astype(np.float32))
    columns["episode_index"].append(np.full(rows, episode, dtype=np.int64))
    columns["index"].append(first + frame_index)
    columns["task_index"].append(np.zeros(rows, dtype=np.int64))


def _episode_row(index: int, rows: int, first: int, instruction: str) -> dict[str, Any]:
    video = f"videos/{VIDEO_KEY}"
    return {
        "episode_index": index,
        "tasks": [instruction],
        "length": rows,
        "data/chunk_index": 0,
        "data/file_index": 0,
        "dataset_from_index": first,
        "dataset_to_index": first + rows,
        f"{video}/chunk_index": 0,
        f"{video}/file_index": 0,
        f"{video}/from_timestamp": first / FPS,
        f"{video}/to_timestamp": (first + rows) / FPS,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
    }


def _info(features: dict, episodes: int, frames: int) -> dict:
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "xarm7_sim",
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": f"0:{episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
    }


def _write_parquet(path: Path, table) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    # zstd over byte-split floats: a float column's exponent and mantissa bytes compress apart (parquet
    # names a nested column by its leaf path)
    float_leaves = []
    for field in table.schema:
        leaf, path_parts = field.type, [field.name]
        while pa.types.is_fixed_size_list(leaf) or pa.types.is_list(leaf):
            leaf, path_parts = leaf.value_type, [*path_parts, "list", "element"]
        if pa.types.is_floating(leaf):
            float_leaves.append(".".join(path_parts))
    pq.write_table(
        table, path, compression="zstd", compression_level=9, use_byte_stream_split=float_leaves, use_dictionary=False
    )


def _write_data(root: Path, data: dict[str, np.ndarray], features: dict) -> None:
    import pyarrow as pa

    table = pa.table({name: _column(data[name]) for name in features if name != VIDEO_KEY})
    _write_parquet(root / DATA_PATH.format(chunk_index=0, file_index=0), table)


def _write_episodes(root: Path, episodes: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(episodes)
    (root / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, root / EPISODES_PATH)


def _write_tasks(root: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes a frame indexed by the task string (LeRobot reads it with
    pandas and takes the task from the index), without needing pandas here."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_metadata = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    table = table.replace_schema_metadata({"pandas": json.dumps(pandas_metadata)})
    pq.write_table(table, root / TASKS_PATH)


def _folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


# ------------------------------------------------------------------------------------------- import


def is_lerobot_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a LeRobotDataset folder (it has ``meta/info.json``) rather than a native one."""
    return (Path(path) / "meta" / "info.json").is_file() and not (Path(path) / METADATA_FILE).is_file()


def read_info(root: str | os.PathLike) -> dict:
    """``meta/info.json`` of a LeRobot folder this module can import; DatasetError naming what is wrong."""
    root = Path(root)
    path = root / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path} is missing or not JSON ({error})") from error
    if not str(info.get("codebase_version", "")).startswith("v3."):
        raise DatasetError(f"{path}: codebase_version {info.get('codebase_version')!r}; this reads LeRobot v3.x")

    def kind(feature: dict) -> tuple:
        return feature.get("dtype"), feature.get("shape")

    features = info.get("features", {})
    expected = _features(*EPISODE_KEYS["wrist_rgb"][0][:2], codec="av1")
    wrong = {
        name: kind(features.get(name, {}))
        for name, feature in expected.items()
        if kind(features.get(name, {})) != kind(feature)
    }
    if wrong:
        raise DatasetError(f"{path}: features missing or of another dtype/shape than vtwam's: {wrong}")
    if info.get("fps") != FPS:
        raise DatasetError(f"{path}: fps {info.get('fps')}, the environments run at {FPS}")
    if not (root / NATIVE_METADATA).is_file():
        raise DatasetError(
            f"{root} has no {NATIVE_METADATA} (the seeds, disturbance plans and contact rule of its episodes): "
            "only folders written by vtwam's export can be imported"
        )
    return info


def import_lerobot(src: str | os.PathLike, out: str | os.PathLike, progress: bool = True) -> dict:
    """Import a LeRobot folder written by :func:`export_lerobot` into a native dataset folder ``out`` (which
    must not exist; written beside it and renamed into place). Returns a summary."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    start = time.perf_counter()
    src, out = Path(src), Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; import into a new folder")
    info = read_info(src)
    metadata = json.loads((src / NATIVE_METADATA).read_text())
    features = info["features"]
    data_files = sorted((src / "data").glob("*/*.parquet"))
    if not data_files:
        raise DatasetError(f"{src / 'data'} holds no parquet files")
    table = pa.concat_tables([pq.read_table(path) for path in data_files])
    if table.num_rows != info["total_frames"]:
        raise DatasetError(f"{src}: the data holds {table.num_rows} frames, info.json says {info['total_frames']}")
    episodes = pq.read_table(src / EPISODES_PATH).to_pylist()
    if len(episodes) != len(metadata["episodes"]) or len(episodes) != info["total_episodes"]:
        raise DatasetError(f"{src}: {len(episodes)} episode rows for {len(metadata['episodes'])} native records")
    columns = {
        key: _column_values(table[name], features[name]["shape"], features[name]["dtype"])
        for key, name in FEATURE_NAMES.items()
    }
    with atomic_folder(out) as temporary:
        (temporary / EPISODES_DIR).mkdir()
        frames = _video_frames(src, info)
        written = []
        for episode, entry in tqdm(
            zip(episodes, metadata["episodes"], strict=True),
            total=len(episodes),
            desc=f"import {src.name}",
            disable=not progress,
        ):
            first, last = episode["dataset_from_index"], episode["dataset_to_index"]
            if last - first != entry["length"] + 1:
                raise DatasetError(
                    f"{src}: episode {episode['episode_index']} has {last - first} frames, "
                    f"its native record {entry['length'] + 1}"
                )
            video = np.stack([next(frames) for _ in range(last - first)])
            steps = TensorDict({"wrist_rgb": torch.from_numpy(video)}, batch_size=[last - first])
            for key, (_, dtype) in EPISODE_KEYS.items():
                if key != "wrist_rgb":
                    steps[key] = torch.from_numpy(np.array(columns[key][first:last])).to(dtype)
            record = {k: v for k, v in entry.items() if k != "dir"}
            _write_episode(temporary / EPISODES_DIR, record, steps)
            written.append(steps)
        write_dataset_stats(temporary, written)
        metadata["imported_from_lerobot"] = {"folder": str(src), "info_sha256": _info_digest(src)}
        for entry in metadata["episodes"]:
            entry["dir"] = f"{EPISODES_DIR}/{_episode_dirname(entry['seed'])}"
        _atomic_write_json(temporary / METADATA_FILE, metadata)
    DemoDataset(out)  # validate what was written
    return {"out": str(out), "episodes": len(episodes), "frames": table.num_rows, "wall_s": time.perf_counter() - start}


def _video_frames(src: Path, info: dict):
    """Every frame of the wrist stream in dataset order (the video files in chunk/file order)."""
    videos = sorted((src / "videos" / VIDEO_KEY).glob("*/*.mp4"))
    if not videos:
        raise DatasetError(f"{src / 'videos' / VIDEO_KEY} holds no mp4 files")
    count = 0
    for path in videos:
        for frame in iter_video(path):
            count += 1
            yield frame
    if count < info["total_frames"]:
        raise DatasetError(f"{src}: the wrist videos hold {count} frames, info.json says {info['total_frames']}")


def native_folder(path: str | os.PathLike, progress: bool = True) -> Path:
    """A native dataset folder for ``path``: ``path`` itself, or for a LeRobot folder its import into
    ``<path>-native`` (made once; reused while the LeRobot folder's ``info.json`` is unchanged)."""
    path = Path(path)
    if not is_lerobot_folder(path):
        return path
    native = path.parent / f"{path.name}-native"
    if native.is_dir():
        imported = json.loads((native / METADATA_FILE).read_text()).get("imported_from_lerobot", {})
        if imported.get("info_sha256") == _info_digest(path):
            return native
        raise DatasetError(f"{native} holds an import of another version of {path}; remove it to import again")
    import_lerobot(path, native, progress=progress)
    return native


def _info_digest(root: Path) -> str:
    import hashlib

    return hashlib.sha256((root / "meta" / "info.json").read_bytes()).hexdigest()


# ------------------------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="LeRobotDataset v3.0 export / import of vtwam demonstrations")
    commands = parser.add_subparsers(dest="command", required=True)
    export = commands.add_parser("export", help="native dataset folder -> LeRobot v3.0 folder")
    export.add_argument("src")
    export.add_argument("out")
    export.add_argument("--codec", default="av1", choices=["av1", "h264"])
    export.add_argument("--crf", type=int, default=30, help="video quality (lower: better, larger; LeRobot's 30)")
    export.add_argument("--tactile-mantissa-bits", type=int, default=10, help="23 keeps the tactile field exact")
    imported = commands.add_parser("import", help="LeRobot v3.0 folder (from export) -> native dataset folder")
    imported.add_argument("src")
    imported.add_argument("out")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.command == "export":
        summary = export_lerobot(args.src, args.out, args.codec, args.crf, args.tactile_mantissa_bits)
    else:
        summary = import_lerobot(args.src, args.out)
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
