"""Demonstration datasets: windows line up with the stored episodes, padding is masked, damaged files are
refused, interrupted collections resume, failures are discarded, contact labels follow the contact."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import vtwam_gym
from vtwam_policy import VTWAM, VTWAMConfig
from vtwam_policy import data as data_module
from vtwam_policy.data import (
    CONTACT_LOAD_THRESHOLD_N,
    ActionNoise,
    DatasetError,
    DemoDataset,
    collect_demonstrations,
    compute_dataset_stats,
    contact_labels,
    ensure_demonstrations,
    is_disturbed_attempt,
)
from vtwam_policy.model import make_synthetic_batch

TASK = "WipeVase"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> Path:
    """Three real WipeVase expert episodes (attempt 1 disturbed), collected in this process.

    ``keep_failed`` so that these storage tests do not depend on the expert's success rate."""
    out = tmp_path_factory.mktemp("demos") / TASK
    summary = collect_demonstrations(TASK, 3, out, disturbed_fraction=0.3, workers=1, seed=0, keep_failed=True)
    assert summary["kept"] == 3 and summary["failed_discarded"] == 0
    return out


@pytest.fixture(scope="module")
def dataset(dataset_dir) -> DemoDataset:
    return DemoDataset(dataset_dir)


def _copy(dataset_dir: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(dataset_dir, copy)
    return copy


# ----------------------------------------------------------------------------- layout and metadata


def test_metadata_records_seeds_scores_and_disturbances(dataset_dir, dataset):
    metadata = json.loads((dataset_dir / "dataset.json").read_text())
    assert metadata["format_version"] == data_module.FORMAT_VERSION
    assert metadata["env_id"] == "VTWAM/WipeVase-v0" and metadata["complete"]
    assert [e["seed"] for e in metadata["episodes"]] == [0, 1, 2]
    assert [e["disturbed"] for e in metadata["episodes"]] == [False, True, False]
    assert metadata["episodes"][1]["disturbance"]["active"] and not metadata["episodes"][0]["disturbance"]["active"]
    for i, entry in enumerate(metadata["episodes"]):
        assert entry["score"] == float(dataset.episode(i)["score"][-1])
        assert entry["is_success"] == (entry["score"] == 1.0)
        assert entry["length"] == int(dataset.episode_lengths[i])
    assert metadata["contact_label"]["threshold_n"] == CONTACT_LOAD_THRESHOLD_N
    assert dataset.num_episodes == 3
    assert dataset.num_windows == sum(e["length"] for e in metadata["episodes"])


def test_disturbed_share_is_exact_and_spread():
    assert sum(is_disturbed_attempt(j, 0.3) for j in range(100)) == 30
    assert sum(is_disturbed_attempt(j, 0.3) for j in range(10)) == 3
    assert not any(is_disturbed_attempt(j, 0.0) for j in range(50))
    assert all(is_disturbed_attempt(j, 1.0) for j in range(50))


def test_episode_holds_steps_in_physical_units(dataset):
    episode = dataset.episode(0)
    length = int(dataset.episode_lengths[0])
    assert episode.batch_size == torch.Size([length + 1])
    assert episode["wrist_rgb"].dtype == torch.uint8 and episode["wrist_rgb"].shape[1:] == (128, 128, 3)
    assert episode["tactile"].shape[1:] == (6, 35, 20) and episode["proprio"].shape[1:] == (17,)
    assert episode["action_is_pad"].tolist() == [False] * length + [True]
    assert float(episode["action"].abs().max()) <= 1.0 and bool((episode["action"][-1] == 0).all())
    assert float(episode["score"][-1]) > 0  # the expert wiped part of the band at least
    # proprio in metres: the TCP stays in the arm's workspace and moves on the scale of the 5 mm/axis action
    # limit per step (the arm lags and catches up, so allow 2 cm), and the images change along the way.
    step = episode["proprio"][1:, :3] - episode["proprio"][:-1, :3]
    assert float(step.norm(dim=1).max()) < 0.02 and float(step.norm(dim=1).mean()) > 1e-4
    assert 0.0 < float(episode["proprio"][:, 2].min()) and float(episode["proprio"][:, :3].abs().max()) < 1.0
    assert not torch.equal(episode["wrist_rgb"][0], episode["wrist_rgb"][-1])


def test_episodes_of_one_env_equal_each_in_a_new_env(dataset_dir, dataset):
    """The collection ran its three episodes in one environment (seed 2 after the disturbed seed 1, and closed
    it at the end); each stored episode equals, bit for bit, its seed rolled out in a new environment."""
    assert not data_module._ENVS
    records = json.loads((dataset_dir / "dataset.json").read_text())["episodes"]
    assert [(r["seed"], r["disturbed"]) for r in records] == [(0, False), (1, True), (2, False)]
    for index, record in enumerate(records):
        env = data_module._make_env(vtwam_gym.task_id(TASK))
        try:
            fresh_record, fresh = data_module._rollout(
                env, vtwam_gym.make_expert(env), record["seed"], record["disturbed"]
            )
        finally:
            env.close()
        stored = dataset.episode(index)
        for key in data_module.EPISODE_KEYS:
            assert stored[key].numpy().tobytes() == fresh[key].numpy().tobytes(), (record["seed"], key)
        fresh_record = json.loads(json.dumps(fresh_record))
        assert {k: record[k] for k in fresh_record} == fresh_record


# ----------------------------------------------------------------------------- windows


def test_window_fields_line_up_with_stored_episode(dataset):
    config = dataset.config
    index = dataset.window_index()
    ids = torch.tensor([0, 5, 40, dataset.num_windows // 2, dataset.num_windows - 1])
    batch = dataset.windows(ids)
    for row, window_id in enumerate(ids.tolist()):
        episode_index, t = index[window_id].tolist()
        episode = dataset.episode(episode_index)
        length = int(dataset.episode_lengths[episode_index])
        assert torch.equal(batch["proprio"][row], episode["proprio"][t])
        for k in range(config.action_horizon):
            if t + k < length:
                assert torch.equal(batch["action"][row, k], episode["action"][t + k])
                assert bool(batch["contact"][row, k]) == bool(episode["contact"][t + k])
        for k, offset in enumerate((0, *config.visual_offsets)):
            if t + offset <= length:
                assert torch.equal(batch["wrist_rgb"][row, k], episode["wrist_rgb"][t + offset])
        for k, offset in enumerate((0, *config.tactile_offsets)):
            if t + offset <= length:
                assert torch.equal(batch["tactile"][row, k], episode["tactile"][t + offset])


def test_edits_to_an_episode_never_reach_the_files(dataset_dir, tmp_path):
    copy = _copy(dataset_dir, tmp_path)
    DemoDataset(copy).episode(0)["action"].mul_(0.5)
    reopened = DemoDataset(copy)  # CRC32 verified: the files are untouched
    assert torch.equal(reopened.episode(0)["action"], DemoDataset(dataset_dir).episode(0)["action"])


def test_window_order_follows_the_ids(dataset):
    ids = torch.tensor([dataset.num_windows - 1, 3, 200, 3])
    batch = dataset.windows(ids)
    for row, window_id in enumerate(ids.tolist()):
        assert torch.equal(batch[row]["action"], dataset.windows(torch.tensor([window_id]))[0]["action"])
        assert torch.equal(batch[row]["wrist_rgb"], dataset.windows(torch.tensor([window_id]))[0]["wrist_rgb"])


def test_padding_at_episode_end_is_masked(dataset):
    config = dataset.config
    length = int(dataset.episode_lengths[0])
    episode = dataset.episode(0)
    last_window = length - 1  # episode 0's windows come first
    batch = dataset.windows(torch.tensor([last_window, length - 8]))
    # Last window: one real action, then S_a - 1 padded copies of it, never labelled contact.
    assert batch["action_is_pad"][0].tolist() == [False] + [True] * (config.action_horizon - 1)
    assert torch.equal(batch["action"][0], episode["action"][length - 1].expand(config.action_horizon, -1))
    assert not bool(batch["contact"][0, 1:].any())
    # Frames: the anchor is real; t + 8 and t + 16 lie past the final observation T and repeat it.
    assert batch["wrist_rgb_is_pad"][0].tolist() == [False, True, True]
    assert torch.equal(batch["wrist_rgb"][0, 2], episode["wrist_rgb"][length])
    assert batch["tactile_is_pad"][0].tolist() == [False, True, True, True, True]
    # Window at T - 8: frame t + 8 is the final observation (real), t + 16 is padding.
    assert batch["wrist_rgb_is_pad"][1].tolist() == [False, False, True]
    assert torch.equal(batch["wrist_rgb"][1, 1], episode["wrist_rgb"][length])
    assert batch["action_is_pad"][1].tolist() == [False] * 8 + [True] * 8
    assert batch["tactile_is_pad"][1].tolist() == [False, False, False, True, True]


def test_approach_bump_labels_a_window_cannot_foresee_are_masked(dataset_dir, dataset, tmp_path):
    """In a bump collection a window anchored before the shove ends gets no labels from the shove on (its frame
    cannot tell which way the shove goes); a window anchored after it keeps its whole chunk (the way back)."""
    copy = _copy(dataset_dir, tmp_path)
    metadata = json.loads((copy / "dataset.json").read_text())
    metadata["collection"]["approach_bump_mm"] = 20.0
    (copy / "dataset.json").write_text(json.dumps(metadata))
    bumped, noise = DemoDataset(copy, verify_checksums=False), ActionNoise(bump_mm=20.0)
    horizon = dataset.config.action_horizon
    offset = 0
    for record in dataset.episode_records:
        length = record["length"]
        first, end = noise.bump_steps(record["seed"])
        assert end - first == 4 and data_module.BUMP_FIRST_STEP <= first <= data_module.BUMP_LAST_STEP
        ids = torch.arange(offset, offset + length)
        plain, masked = dataset.windows(ids)["action_is_pad"], bumped.windows(ids)["action_is_pad"]
        rows = torch.arange(length)[:, None] + torch.arange(horizon)
        expected = plain | ((torch.arange(length) < end)[:, None] & (rows >= first))
        assert torch.equal(masked, expected)
        assert masked[first - 1, 0] == False and masked[first - 1, 1]  # noqa: E712 (one step before the shove)
        assert torch.equal(masked[end:], plain[end:])  # after the shove: only the end-of-episode padding
        offset += length
    assert bumped.windows(torch.arange(4))["action"].equal(dataset.windows(torch.arange(4))["action"])


def test_sample_matches_the_model_contract_and_feeds_the_loss(dataset):
    config = VTWAMConfig.tiny()
    batch = dataset.sample(4, generator=torch.Generator().manual_seed(0))
    reference = make_synthetic_batch(config, 4)
    assert set(batch.keys()) == set(reference.keys())
    for key in reference.keys():
        assert batch[key].shape == reference[key].shape, key
        assert batch[key].dtype == reference[key].dtype, key
    torch.manual_seed(0)
    model = VTWAM(config)
    model.set_normalization(dataset.stats)
    losses = model.loss(batch)
    assert all(bool(torch.isfinite(value)) for value in losses.values())
    losses["loss"].backward()
    # The statistics travel into the checkpoint's buffers unchanged.
    assert torch.equal(model.get_normalization()["action"]["std"], dataset.stats["action"]["std"])


def test_sample_is_reproducible_with_a_generator(dataset):
    first = dataset.sample(8, generator=torch.Generator().manual_seed(3))
    second = dataset.sample(8, generator=torch.Generator().manual_seed(3))
    assert torch.equal(first["action"], second["action"]) and torch.equal(first["wrist_rgb"], second["wrist_rgb"])


def test_epoch_indices_partition_windows_across_ranks(dataset):
    world = 3
    shares = [dataset.epoch_indices(epoch=2, seed=7, rank=r, world_size=world) for r in range(world)]
    assert len({len(s) for s in shares}) == 1
    union = torch.cat(shares)
    assert len(union.unique()) == len(union) == dataset.num_windows - dataset.num_windows % world
    assert torch.equal(shares[1], dataset.epoch_indices(epoch=2, seed=7, rank=1, world_size=world))
    assert not torch.equal(shares[1], dataset.epoch_indices(epoch=3, seed=7, rank=1, world_size=world))
    with pytest.raises(ValueError, match="rank"):
        dataset.epoch_indices(epoch=0, rank=3, world_size=3)


def test_epoch_indices_oversample_the_episodes_first_windows_to_the_asked_share(dataset):
    steps = dataset.window_index()[:, 1]
    order = dataset.epoch_indices(epoch=1, seed=2, start_steps=8, start_share=0.4)
    assert (steps[order] < 8).float().mean() == pytest.approx(0.4, abs=0.01)
    assert torch.equal(order.unique(), torch.arange(dataset.num_windows))  # every window still comes
    counts = torch.bincount(order, minlength=dataset.num_windows)
    assert counts[steps >= 8].max() == 1 and counts[steps < 8].min() >= 2  # only the start windows repeat
    assert torch.equal(order, dataset.epoch_indices(epoch=1, seed=2, start_steps=8, start_share=0.4))
    assert torch.equal(dataset.epoch_indices(epoch=1, seed=2), dataset.epoch_indices(1, 2, start_share=0.0))
    with pytest.raises(ValueError, match="start_share"):
        dataset.epoch_indices(epoch=0, start_steps=8, start_share=1.0)
    with pytest.raises(ValueError, match="start_steps > 0"):
        dataset.epoch_indices(epoch=0, start_share=0.3)


def test_stats_are_saved_once_and_match_the_episodes(dataset_dir, dataset):
    recomputed = compute_dataset_stats([dataset.episode(i) for i in range(dataset.num_episodes)])
    for key in ("proprio", "action", "tactile"):
        for part in ("mean", "std"):
            torch.testing.assert_close(dataset.stats[key][part], recomputed[key][part])
    actions = torch.cat([dataset.episode(i)["action"][:-1] for i in range(dataset.num_episodes)])
    torch.testing.assert_close(dataset.stats["action"]["mean"], actions.mean(0), atol=1e-5, rtol=0)
    assert dataset.stats["tactile"]["mean"].shape == (6,)


# ----------------------------------------------------------------------------- contact labels


def test_contact_labels_on_while_wiping_off_in_free_approach():
    env = gym.make(vtwam_gym.task_id(TASK), camera=False)
    expert = vtwam_gym.make_expert(env)
    stiffness = env.unwrapped.sensor_config.taxel_shear_stiffness
    frames, forces, phases = [], [], []
    for seed, disturbed in ((0, False), (1, True)):
        obs, info = env.reset(seed=seed, options={"disturbance": disturbed})
        episode_frames, episode_forces, episode_phases = [obs["tactile"]], [info["contact_force"]], ["start"]
        while True:
            action = expert(obs)
            episode_phases.append(expert.phase)
            obs, _, terminated, truncated, info = env.step(action)
            episode_frames.append(obs["tactile"])
            episode_forces.append(info["contact_force"])
            if terminated or truncated:
                break
        frames.append(contact_labels(np.stack(episode_frames), stiffness))
        forces.append(np.array(episode_forces))
        phases.append(np.array(episode_phases))
    env.close()
    for labels, force, phase in zip(frames, forces, phases, strict=True):
        first_touch = int(np.argmax(force > 0))
        assert first_touch > 10 and not labels[:first_touch].any()  # the free-space approach
        assert labels[force > 1.0].all()  # every firm touch (privileged force, N) is labelled
        assert labels[force == 0.0].mean() < 0.02  # free-space moves after contact stay off
        # The expert's wiping phase: labelled wherever the sponge presses (the phase also holds steps
        # where the head has left the vase: after a support drop, and between cells).
        wiping = phase == "wipe"
        assert labels[wiping].mean() > 0.4
        assert (labels[wiping] == (force[wiping] > CONTACT_LOAD_THRESHOLD_N)).mean() > 0.95


def test_contact_labels_refuse_bad_shapes():
    with pytest.raises(ValueError, match="tactile"):
        contact_labels(np.zeros((6, 35, 20)), 0.016)


def test_stored_contact_labels_follow_the_rule(dataset):
    stiffness = dataset.metadata["contact_label"]["taxel_shear_stiffness_n_per_mm"]
    for i in range(dataset.num_episodes):
        episode = dataset.episode(i)
        expected = contact_labels(episode["tactile"], stiffness)
        assert episode["contact"].tolist() == expected.tolist()
        assert 0 < expected.sum() < len(expected)


# ----------------------------------------------------------------------------- validation on load


def _first_episode(path: Path) -> Path:
    return path / "episodes" / "ep_000000" / "data"


def test_truncated_file_is_refused(dataset_dir, tmp_path):
    copy = _copy(dataset_dir, tmp_path)
    target = _first_episode(copy) / "tactile.memmap"
    with open(target, "r+b") as handle:
        handle.truncate(target.stat().st_size - 4200 * 4)  # one frame short
    with pytest.raises(DatasetError, match="truncated") as error:
        DemoDataset(copy)
    assert str(target) in str(error.value)


def test_corrupted_file_is_refused(dataset_dir, tmp_path):
    copy = _copy(dataset_dir, tmp_path)
    target = _first_episode(copy) / "wrist_rgb.memmap"
    with open(target, "r+b") as handle:
        handle.seek(1000)
        byte = handle.read(1)
        handle.seek(1000)
        handle.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(DatasetError, match="CRC32") as error:
        DemoDataset(copy)
    assert str(target) in str(error.value)


def test_missing_file_is_refused(dataset_dir, tmp_path):
    copy = _copy(dataset_dir, tmp_path)
    target = _first_episode(copy) / "action.memmap"
    target.unlink()
    with pytest.raises(DatasetError, match="missing") as error:
        DemoDataset(copy)
    assert str(target) in str(error.value)


def test_non_finite_values_are_refused(dataset_dir, tmp_path):
    copy = _copy(dataset_dir, tmp_path)
    target = _first_episode(copy) / "proprio.memmap"
    values = np.memmap(target, dtype=np.float32, mode="r+")
    values[5] = np.nan
    values.flush()
    del values
    with pytest.raises(DatasetError, match="NaN") as error:
        DemoDataset(copy, verify_checksums=False)  # with checksums on, the CRC32 refuses it first
    assert str(target) in str(error.value)
    with pytest.raises(DatasetError, match="CRC32"):
        DemoDataset(copy)


@pytest.mark.parametrize("damage", ["version", "json", "stats", "incomplete"])
def test_damaged_metadata_is_refused(dataset_dir, tmp_path, damage):
    copy = _copy(dataset_dir, tmp_path)
    metadata_path, stats_path = copy / "dataset.json", copy / "stats.json"
    metadata = json.loads(metadata_path.read_text())
    if damage == "version":
        metadata["format_version"] = 99
        metadata_path.write_text(json.dumps(metadata))
        expected, named = "format_version 99", metadata_path
    elif damage == "json":
        metadata_path.write_text(metadata_path.read_text()[:100])
        expected, named = "not valid JSON", metadata_path
    elif damage == "stats":
        stats = json.loads(stats_path.read_text())
        stats["stats"]["action"]["std"] = [1.0] * 3
        stats_path.write_text(json.dumps(stats))
        expected, named = "shape", stats_path
    else:
        metadata["complete"] = False
        metadata_path.write_text(json.dumps(metadata))
        expected, named = "did not finish", metadata_path
    with pytest.raises(DatasetError, match=expected) as error:
        DemoDataset(copy)
    assert str(named) in str(error.value)


def test_a_subset_reads_the_first_episodes_only(dataset_dir, dataset):
    subset = DemoDataset(dataset_dir, max_episodes=2, verify_checksums=False)
    assert subset.num_episodes == 2
    assert subset.num_windows == int(dataset.episode_lengths[:2].sum()) < dataset.num_windows
    assert torch.equal(subset.episode(1)["tactile"], dataset.episode(1)["tactile"])
    with pytest.raises(DatasetError, match="holds 3 episodes, 4 were asked for"):
        DemoDataset(dataset_dir, max_episodes=4, verify_checksums=False)
    with pytest.raises(ValueError, match="max_episodes"):
        DemoDataset(dataset_dir, max_episodes=0, verify_checksums=False)


def test_missing_dataset_is_refused(tmp_path):
    with pytest.raises(DatasetError, match="missing"):
        DemoDataset(tmp_path / "nothing")


# ----------------------------------------------------------------------------- collection


def test_interrupted_collection_resumes(dataset_dir, tmp_path):
    out = tmp_path / "resume"

    def interrupt_after_first(kept, failed, total):
        if kept == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        collect_demonstrations(TASK, 2, out, workers=1, keep_failed=True, progress=interrupt_after_first)
    kept_dir = out / "episodes" / "ep_000000"
    assert kept_dir.is_dir() and not (out / "episodes" / "ep_000001").exists()
    with pytest.raises(DatasetError, match="did not finish"):
        DemoDataset(out)
    # A worker killed while writing leaves a half-written temporary folder behind.
    half_written = out / "episodes" / ".tmp-ep_000001.4242"
    shutil.copytree(kept_dir, half_written)
    (half_written / "data" / "wrist_rgb.memmap").unlink()
    before = {p.name: p.stat().st_mtime_ns for p in (kept_dir / "data").iterdir()}
    # ... and, killed, the lock file of a process that no longer runs (its flock went with it).
    finished = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (out / data_module.LOCK_FILE).write_text(finished.stdout.strip())

    summary = collect_demonstrations(TASK, 2, out, workers=1, keep_failed=True)
    assert summary["resumed_from"] == {"kept": 1, "failed": 0} and summary["kept"] == 2
    assert not half_written.exists() and not (out / data_module.LOCK_FILE).exists()
    assert {p.name: p.stat().st_mtime_ns for p in (kept_dir / "data").iterdir()} == before  # kept, not redone
    resumed, reference = DemoDataset(out), DemoDataset(dataset_dir)
    assert resumed.num_episodes == 2
    for i in range(2):  # the same seeds give bitwise the same episodes as an uninterrupted run
        assert torch.equal(resumed.episode(i)["wrist_rgb"], reference.episode(i)["wrist_rgb"])
        assert torch.equal(resumed.episode(i)["action"], reference.episode(i)["action"])


def test_failed_episodes_are_discarded_and_counted(tmp_path, monkeypatch):
    real_rollout = data_module.run_expert_episode

    def rollout_where_seed_1_fails(env_id, seed, disturbed, noise):
        # The outcome is set here, so that this bookkeeping test does not depend on the expert's skill.
        record, steps = real_rollout(env_id, seed, disturbed, noise)
        record["is_success"] = seed != 1
        return record, steps

    monkeypatch.setattr(data_module, "run_expert_episode", rollout_where_seed_1_fails)
    summary = collect_demonstrations(TASK, 2, tmp_path / "drop", disturbed_fraction=0.0, workers=1)
    assert summary["kept"] == 2 and summary["failed_discarded"] == 1
    metadata = json.loads((tmp_path / "drop" / "dataset.json").read_text())
    assert [e["seed"] for e in metadata["episodes"]] == [0, 2]
    assert [f["seed"] for f in metadata["failed_discarded"]] == [1]
    assert not (tmp_path / "drop" / "episodes" / "ep_000001").exists()
    # Rerun: nothing to do, and the failed seed is not tried again.
    again = collect_demonstrations(TASK, 2, tmp_path / "drop", disturbed_fraction=0.0, workers=1)
    assert again["resumed_from"] == {"kept": 2, "failed": 1} and again["kept"] == 2


def test_keep_failed_keeps_them(tmp_path, monkeypatch):
    real_rollout = data_module.run_expert_episode

    def rollout_that_fails(env_id, seed, disturbed, noise):
        record, steps = real_rollout(env_id, seed, disturbed, noise)
        record["is_success"] = False
        return record, steps

    monkeypatch.setattr(data_module, "run_expert_episode", rollout_that_fails)
    summary = collect_demonstrations(TASK, 1, tmp_path / "keep", disturbed_fraction=0.0, workers=1, keep_failed=True)
    assert summary["kept"] == 1 and summary["failed_discarded"] == 0
    assert DemoDataset(tmp_path / "keep").episode_records[0]["is_success"] is False


def test_bad_collection_arguments_are_refused(dataset_dir, tmp_path):
    with pytest.raises(ValueError, match="episodes"):
        collect_demonstrations(TASK, 0, tmp_path / "a")
    with pytest.raises(ValueError, match="disturbed_fraction"):
        collect_demonstrations(TASK, 1, tmp_path / "a", disturbed_fraction=1.5)
    with pytest.raises(ValueError, match="workers"):
        collect_demonstrations(TASK, 1, tmp_path / "a", workers=0)
    with pytest.raises(ValueError, match="unknown task"):
        collect_demonstrations("NoSuchTask", 1, tmp_path / "a")
    with pytest.raises(ValueError, match="other settings"):  # resuming into another collection
        collect_demonstrations(TASK, 3, _copy(dataset_dir, tmp_path), disturbed_fraction=0.5, keep_failed=True)


# ----------------------------------------------------------------------------- DART-style execution noise


def test_action_noise_is_a_stationary_ar1_process_on_the_arm_only():
    noise = ActionNoise(std=0.3, correlation=0.8)
    perturb = noise.sampler(seed=7)
    action = np.zeros(7, dtype=np.float32)
    action[6] = 1.0  # the gripper command
    deviations = np.stack([perturb(action) - action for _ in range(20000)])
    assert np.all(deviations[:, 6] == 0.0)  # a perturbed gripper would drop the tool
    arm = deviations[:, :6]
    assert np.allclose(arm.std(axis=0), 0.3, rtol=0.08)
    lag1 = [np.corrcoef(arm[:-1, i], arm[1:, i])[0, 1] for i in range(6)]
    assert np.allclose(lag1, 0.8, atol=0.03)
    again = ActionNoise(std=0.3, correlation=0.8).sampler(seed=7)
    assert np.array_equal(again(action) - action, deviations[0])  # seeded by the episode's seed
    saturated = ActionNoise(std=0.3).sampler(seed=7)(np.full(7, 0.99, dtype=np.float32))
    assert saturated.max() <= 1.0 and saturated.min() >= -1.0
    assert ActionNoise().sampler(seed=7)(action) is action
    for bad in ({"std": -0.1}, {"std": float("nan")}, {"correlation": 1.0}, {"correlation": -0.2}):
        with pytest.raises(ValueError, match="action noise"):
            ActionNoise(**bad)


def test_approach_bump_shoves_xy_once_and_keeps_the_experts_raw_actions_as_labels():
    noise = ActionNoise(bump_mm=20.0)
    assert not noise.intent_labels
    perturb = noise.sampler(seed=5)
    action = np.array([0.1, -0.2, -0.5, 0.01, 0.02, 0.03, 1.0], np.float32)
    executed = np.stack([perturb(action) for _ in range(40)])
    bumped = np.flatnonzero(np.any(executed != action, axis=1))
    assert len(bumped) == 4 and np.all(np.diff(bumped) == 1)  # ceil(20 mm / 5 mm) consecutive steps
    assert data_module.BUMP_FIRST_STEP <= bumped[0] <= data_module.BUMP_LAST_STEP
    push = executed[bumped, :2]
    assert np.allclose(push, push[0]) and np.linalg.norm(push.sum(axis=0)) * 5.0 == pytest.approx(20.0, rel=1e-5)
    assert np.all(executed[:, 2:] == action[2:])  # z, rotation and gripper stay the expert's
    assert noise.bump_steps(5) == (bumped[0], bumped[-1] + 1) and ActionNoise().bump_steps(5) is None
    again = ActionNoise(bump_mm=20.0).sampler(seed=5)
    assert np.array_equal(np.stack([again(action) for _ in range(40)]), executed)  # seeded by the episode
    with pytest.raises(ValueError, match="exclusive"):
        ActionNoise(std=0.3, bump_mm=20.0)
    with pytest.raises(ValueError, match="approach bump"):
        ActionNoise(bump_mm=-1.0)
    env = data_module._make_env(vtwam_gym.task_id(TASK))
    try:
        expert = vtwam_gym.make_expert(env)
        record, steps = data_module._rollout(env, expert, 11, False, noise)
        # The labels are what the expert commanded, including its way back after the shove: replaying the whole
        # episode from the same start with the same shove, the expert commands exactly the stored labels.
        env.reset(seed=11)
        expert = vtwam_gym.make_expert(env)
        shove = noise.sampler(11)
        shoved = []
        for t in range(record["length"]):
            observation = env.unwrapped._observation()
            label = steps["action"][t].numpy()
            assert np.array_equal(np.asarray(expert(observation), np.float32), label)
            executed = shove(label)
            shoved.append(not np.array_equal(executed, label))
            env.step(executed)
        assert sum(shoved) == 4 and record["is_success"]  # the shove happened and the expert still finished
    finally:
        env.close()


def test_noisy_demonstrations_label_the_experts_intent_on_the_states_of_the_perturbed_execution():
    """Under execution noise the stored states are the ones the perturbed actions reach, and the label is the
    expert's intended step: its action plus the last step's perturbation, which its action undoes (the
    commanded pose it corrects is not observed). The intent is smoother than the raw actions, which carry that
    correction as step-to-step noise."""
    noise = ActionNoise(std=0.3, correlation=0.8)
    env = data_module._make_env(vtwam_gym.task_id(TASK))
    try:
        record, steps = data_module._rollout(env, vtwam_gym.make_expert(env), 11, False, noise)
        assert record["action_noise_std"] == 0.3
        expert, perturb = vtwam_gym.make_expert(env), noise.sampler(11)
        obs, _ = env.reset(seed=11, options={"disturbance": False})
        states, raw, intents, offset = [obs["proprio"]], [], [], np.zeros(7, dtype=np.float32)
        for _ in range(record["length"]):
            action = np.asarray(expert(obs), dtype=np.float32)
            raw.append(action)
            intents.append(np.clip(action + offset, -1.0, 1.0))
            executed = perturb(action)
            offset = executed - action
            obs, *_ = env.step(executed)
            states.append(obs["proprio"])
    finally:
        env.close()
    assert np.array_equal(np.stack(states).astype(np.float32), steps["proprio"].numpy())
    labels = steps["action"][: record["length"]].numpy()
    assert np.array_equal(labels, np.stack(intents))
    roughness = {
        name: np.abs(np.diff(a[:, :3], axis=0)).mean() for name, a in (("raw", np.stack(raw)), ("label", labels))
    }
    assert roughness["label"] < 0.5 * roughness["raw"], roughness


def test_a_folder_keeps_the_noise_it_was_collected_with(dataset_dir, tmp_path):
    copy = _copy(dataset_dir, tmp_path)
    with pytest.raises(ValueError, match="other settings"):
        collect_demonstrations(TASK, 3, copy, disturbed_fraction=0.3, keep_failed=True, noise=ActionNoise(0.3, 0.8))
    with pytest.raises(ValueError, match="action noise std 0.0"):
        ensure_demonstrations(TASK, copy, 3, progress=False, noise=ActionNoise(0.3, 0.8))
    # A folder written before the noise settings existed is a noise-free collection, and resumes as one.
    metadata = json.loads((copy / "dataset.json").read_text())
    for key in ("action_noise", "noise_correlation", "approach_bump_mm"):
        del metadata["collection"][key]
    (copy / "dataset.json").write_text(json.dumps(metadata))
    summary = collect_demonstrations(TASK, 3, copy, disturbed_fraction=0.3, workers=1, keep_failed=True)
    assert summary["resumed_from"]["kept"] == 3


def _complete_episodes(out: Path) -> list[str]:
    return sorted(p.name for p in (out / "episodes").glob("ep_*")) if (out / "episodes").is_dir() else []


def test_a_second_collection_into_the_same_folder_is_refused(tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    with data_module.process_lock(out / data_module.LOCK_FILE, "a collection"):  # a live collector holds it
        with pytest.raises(RuntimeError, match=f"process {os.getpid()}"):
            collect_demonstrations(TASK, 1, out, workers=1)
    assert not (out / "episodes").exists() or not any((out / "episodes").iterdir())


@pytest.mark.slow
def test_cli_interrupted_by_signal_resumes_with_two_workers(tmp_path):
    """The real thing: the CLI with two worker processes gets SIGINT mid-collection, then is rerun."""
    out = tmp_path / "cli"
    command = [sys.executable, str(REPO / "finetune" / "collect.py"), "--task", TASK, "--episodes", "6"]
    command += ["--out", str(out), "--workers", "2", "--keep-failed"]
    environment = {**os.environ, "MUJOCO_GL": "egl"}
    process = subprocess.Popen(command, env=environment, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not _complete_episodes(out) and time.time() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    process.wait(timeout=60)
    assert 1 <= len(_complete_episodes(out)) < 6
    result = subprocess.run(command, env=environment, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    dataset = DemoDataset(out)
    assert dataset.num_episodes == 6
    assert not list((out / "episodes").glob(".tmp-*"))
