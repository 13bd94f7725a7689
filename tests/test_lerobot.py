"""LeRobotDataset v3.0 export and import, without lerobot: the layout and schema LeRobot 0.4.4 reads, a
round trip that keeps every stored value (bit for bit, but for the lossy video and the rounded touch), rewards
that equal the environment's, and clear refusals of folders that are not what they claim."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

import vtwam_gym
from vtwam_policy.data import ActionNoise, DatasetError, DemoDataset, collect_demonstrations
from vtwam_policy.lerobot import (
    EPISODES_PATH,
    FEATURE_NAMES,
    FPS,
    VIDEO_KEY,
    export_lerobot,
    import_lerobot,
    is_lerobot_folder,
    native_folder,
    read_info,
    round_mantissa,
)

TASK = "WipeVase"


@pytest.fixture(scope="module")
def native(tmp_path_factory) -> Path:
    """Three WipeVase demonstrations collected under DART noise, one of them disturbed: the export's replay
    must reproduce both."""
    out = tmp_path_factory.mktemp("lerobot") / "native"
    collect_demonstrations(
        TASK, 3, out, disturbed_fraction=0.3, workers=1, keep_failed=True, noise=ActionNoise(0.3, 0.8)
    )
    return out


@pytest.fixture(scope="module")
def exported(native) -> Path:
    out = native.parent / "export"
    summary = export_lerobot(native, out, progress=False)
    assert summary["episodes"] == 3 and summary["bytes"] < summary["native_bytes"] / 4
    return out


def test_export_has_lerobot_v3_layout_and_schema(exported, native):
    info = read_info(exported)
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    table = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet")
    features = info["features"]
    # LeRobot (datasets) casts the table to the features: every non-video feature is a column and no more.
    assert set(table.column_names) == {name for name, f in features.items() if f["dtype"] != "video"}
    dataset = DemoDataset(native)
    frames = sum(r["length"] + 1 for r in dataset.episode_records)
    assert info["total_frames"] == frames == table.num_rows and info["total_episodes"] == 3
    assert np.array_equal(table["index"].to_numpy(), np.arange(frames))
    assert np.allclose(table["timestamp"].to_numpy(), table["frame_index"].to_numpy() / FPS)
    for name in ("observation.tactile", "observation.state", "action"):
        row = np.asarray(table[name][0].as_py())
        assert list(row.shape) == features[name]["shape"]
    episodes = pq.read_table(exported / EPISODES_PATH).to_pylist()
    assert [e["episode_index"] for e in episodes] == [0, 1, 2]
    assert episodes[0]["dataset_from_index"] == 0 and episodes[-1]["dataset_to_index"] == frames
    for before, after in zip(episodes, episodes[1:], strict=False):
        assert before["dataset_to_index"] == after["dataset_from_index"]
    for episode in episodes:  # the video time range of an episode is its frame range
        first = episode[f"videos/{VIDEO_KEY}/from_timestamp"] * FPS
        assert round(first) == episode["dataset_from_index"]
    video = exported / "videos" / VIDEO_KEY / "chunk-000" / "file-000.mp4"
    with av.open(str(video)) as container:
        times = [float(frame.pts * frame.time_base) for frame in container.decode(video=0)]
    assert np.allclose(times, np.arange(frames) / FPS, atol=1e-6)  # LeRobot looks frames up by timestamp
    tasks = pq.read_table(exported / "meta" / "tasks.parquet")
    pandas_index = json.loads(tasks.schema.metadata[b"pandas"])["index_columns"]
    assert pandas_index == ["task"] and tasks["task"].to_pylist() == [dataset.metadata["instruction"]]
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    assert np.array(stats[VIDEO_KEY]["mean"]).shape == (3, 1, 1) and 0 < np.max(stats[VIDEO_KEY]["mean"]) < 1
    assert np.array(stats["observation.tactile"]["q50"]).shape == (6, 35, 20)


def test_rewards_are_the_environments_and_done_marks_the_end(exported, native):
    """``next.reward`` (replayed with the camera off) equals the rewards of the collection itself, rerun with the
    camera on as it was collected."""
    from vtwam_policy import data as data_module

    table = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet")
    dataset = DemoDataset(native)
    record = dataset.episode_records[1]
    assert record["disturbed"]
    env = data_module._make_env(vtwam_gym.task_id(TASK))
    rewards: list[float] = []
    data_module._rollout(env, vtwam_gym.make_expert(env), record["seed"], True, ActionNoise(0.3, 0.8), rewards=rewards)
    env.close()
    first = dataset.episode_records[0]["length"] + 1
    exported_rewards = table["next.reward"].to_numpy()[first : first + record["length"]]
    assert len(rewards) == record["length"] and np.array_equal(exported_rewards, np.asarray(rewards, dtype=np.float32))
    assert np.abs(exported_rewards).sum() > 0
    done = table["next.done"].to_numpy()[first : first + record["length"] + 1]
    assert not done[:-2].any() and done[-2:].all()


def test_round_trip_keeps_every_value(exported, native, tmp_path):
    back = tmp_path / "back"
    import_lerobot(exported, back, progress=False)
    original, imported = DemoDataset(native), DemoDataset(back)

    def without_checksums(records):  # (the video and the touch are lossy, so their files' CRCs differ)
        return [{k: v for k, v in record.items() if k != "files"} for record in records]

    assert without_checksums(imported.episode_records) == without_checksums(original.episode_records)
    for index in range(original.num_episodes):
        a, b = original.episode(index), imported.episode(index)
        for key in FEATURE_NAMES:
            if key == "tactile":
                assert np.array_equal(b[key].numpy(), round_mantissa(a[key].numpy(), 10))
                assert np.abs(b[key].numpy() - a[key].numpy()).max() <= 2.0**-11 * np.abs(a[key].numpy()).max()
            else:
                assert np.array_equal(a[key].numpy(), b[key].numpy()), key
        error = a["wrist_rgb"].numpy().astype(float) - b["wrist_rgb"].numpy().astype(float)
        psnr_db = 10 * np.log10(255.0**2 / np.mean(error**2))
        assert psnr_db > 30.0  # (AV1 at LeRobot's crf 30, 4:2:0 chroma: lossy; the visual VAE keeps ~22 dB)
    assert imported.num_windows == original.num_windows


def test_native_folder_imports_a_lerobot_folder_once(exported, tmp_path):
    copy = tmp_path / "WipeVase-lerobot"
    shutil.copytree(exported, copy)
    assert is_lerobot_folder(copy) and not is_lerobot_folder(tmp_path)
    native = native_folder(copy, progress=False)
    assert native == tmp_path / "WipeVase-lerobot-native" and DemoDataset(native).num_episodes == 3
    stamp = (native / "dataset.json").stat().st_mtime_ns
    assert native_folder(copy) == native and (native / "dataset.json").stat().st_mtime_ns == stamp
    info = json.loads((copy / "meta" / "info.json").read_text())
    info["robot_type"] = "another"
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="another version"):
        native_folder(copy)


def test_bad_folders_are_refused(exported, native, tmp_path):
    with pytest.raises(FileExistsError):
        export_lerobot(native, exported, progress=False)
    copy = tmp_path / "copy"
    shutil.copytree(exported, copy)
    info_path = copy / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.tactile"]["shape"] = [6, 35, 21]
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="observation.tactile"):
        import_lerobot(copy, tmp_path / "a", progress=False)
    info_path.write_text(json.dumps(info | {"codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match="v2.1"):
        read_info(copy)
    shutil.copytree(exported, tmp_path / "foreign")
    (tmp_path / "foreign" / "meta" / "vtwam_dataset.json").unlink()
    with pytest.raises(DatasetError, match="only folders written by vtwam"):
        import_lerobot(tmp_path / "foreign", tmp_path / "b", progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_export_refuses_episodes_its_replay_does_not_reproduce(native, tmp_path):
    """A record whose disturbance flag is wrong replays into other states: the rewards would be wrong, so the
    export stops, naming the episode, and leaves no folder behind."""
    copy = tmp_path / "native"
    shutil.copytree(native, copy)
    metadata = json.loads((copy / "dataset.json").read_text())
    entry = metadata["episodes"][1]
    record_path = copy / entry["dir"] / "episode.json"
    record = json.loads(record_path.read_text())
    record["disturbed"] = False
    record_path.write_text(json.dumps(record))
    with pytest.raises(DatasetError, match=f"episode seed {record['seed']}"):
        export_lerobot(copy, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists() and not any(p.name.startswith(".tmp") for p in tmp_path.iterdir())


def test_round_mantissa_bounds_the_relative_error():
    values = np.random.default_rng(0).normal(size=10000).astype(np.float32) * 3.0
    for bits in (23, 12, 10):
        rounded = round_mantissa(values, bits)
        assert np.all(np.abs(rounded - values) <= 2.0 ** -(bits + 1) * np.abs(values))
    assert np.array_equal(round_mantissa(values, 23), values)
    with pytest.raises(ValueError, match="mantissa bits"):
        round_mantissa(values, 0)
