"""From-scratch RL: the flat state + touch observation, the run folder of vtwam_policy.rl_from_scratch (training,
selection on validation seeds, test evaluation, resume of a killed run) and the summary table."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import vtwam_gym
from vtwam_gym.wrappers import TACTILE_FEATURE_DIM, StateTouchObservation, _privileged_vector, tactile_features
from vtwam_policy.evaluation import EVAL_KEYS, EVAL_SEED_BASE
from vtwam_policy.rl_from_scratch import (
    ScratchConfig,
    _make_vec_env,
    read_scratch_result,
    summarise_scratch,
    summary_markdown,
    train_scratch,
)
from vtwam_policy.sb3_training import SAC_REWARD_SCALE

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py


@pytest.mark.parametrize("task", ["VTWAM/WipeBoard-v0", "VTWAM/InsertPlug-v0"])
def test_state_touch_observation_is_proprio_touch_features_and_task_state(task):
    from stable_baselines3.common.env_checker import check_env

    inner = gym.make(task, camera=False, hold_tool=True)
    env = StateTouchObservation(inner)
    check_env(env)
    observation, _ = env.reset(seed=3)
    for _ in range(5):
        observation, *_ = env.step(np.zeros(6, np.float32))
    proprio_dim = inner.observation_space["proprio"].shape[0]
    raw = env.unwrapped._observation()  # what the Dict observation holds now
    assert observation.shape == env.observation_space.shape and observation.dtype == np.float32
    np.testing.assert_allclose(observation[:proprio_dim], raw["proprio"], rtol=1e-6)
    touch = observation[proprio_dim : proprio_dim + TACTILE_FEATURE_DIM]
    np.testing.assert_allclose(touch, tactile_features(raw["tactile"]), rtol=1e-6)
    np.testing.assert_allclose(observation[proprio_dim + TACTILE_FEATURE_DIM :], _privileged_vector(env), rtol=1e-6)
    env.close()


def test_state_touch_observation_needs_the_dict_observation():
    with pytest.raises(ValueError, match="Dict observation"):
        StateTouchObservation(gym.make("Pendulum-v1"))


def test_scratch_config_names_what_is_wrong():
    with pytest.raises(ValueError, match="algo"):
        ScratchConfig(algo="ddpg").validate()
    with pytest.raises(ValueError, match="total_frames"):
        ScratchConfig(total_frames=0).validate()
    with pytest.raises(ValueError, match="unknown from-scratch settings"):
        ScratchConfig.from_dict({"task": "WipeBoard", "entropy": 0.1})
    with pytest.raises(ValueError, match="reward_scale"):
        ScratchConfig(reward_scale=0.0).validate()


def test_a_run_saved_before_the_reward_scale_resumes_only_at_its_own_scale(tmp_path):
    from vtwam_policy.residual import prepare_run

    for algo in ("sac", "ppo"):
        saved = {k: v for k, v in ScratchConfig(algo=algo).to_dict().items() if k != "reward_scale"}
        assert ScratchConfig.from_dict(saved).reward_scale == 1.0
        (tmp_path / "config.json").write_text(json.dumps(saved))
        prepare_run(ScratchConfig(algo=algo, reward_scale=1.0), tmp_path, resume=True)
        if algo == "sac":  # today's default is 20: refused rather than mixing two scales in one replay buffer
            with pytest.raises(ValueError, match="reward_scale"):
                prepare_run(ScratchConfig(algo=algo), tmp_path, resume=True)
        else:  # PPO's default is the raw reward: its old runs stay finished runs of the default command
            prepare_run(ScratchConfig(algo=algo), tmp_path, resume=True)
    (tmp_path / "config.json").write_text(json.dumps(ScratchConfig(algo="sac").to_dict() | {"reward_scale": None}))
    prepare_run(ScratchConfig(algo="sac"), tmp_path, resume=True)  # a run saved with None: the default it ran at


def test_the_learner_sees_scaled_rewards_and_the_monitor_logs_task_rewards():
    """SAC's default scale reaches the learner's rewards; episode returns stay in the task's units; PPO is
    unscaled."""
    assert ScratchConfig(algo="sac").reward_scale == SAC_REWARD_SCALE > 1
    assert ScratchConfig(algo="ppo").reward_scale == 1.0
    assert ScratchConfig(algo="ppo", reward_scale=3.0).reward_scale == 3.0
    config = ScratchConfig(task="WipeVase", algo="sac", envs=1, max_episode_steps=40, progress=False)
    scaled, plain = _make_vec_env(config), _make_vec_env(dataclasses.replace(config, reward_scale=1.0))
    down = np.zeros((1, 6), np.float32)
    down[0, 2] = -1.0  # descend onto the vase: the approach term pays every step
    scaled.reset(), plain.reset()
    learner, task, returns = [], [], []
    for _ in range(40):
        _, reward_scaled, done, info = scaled.step(down)
        _, reward_plain, _, _ = plain.step(down)
        learner.append(reward_scaled[0]), task.append(reward_plain[0])
        if done[0]:
            returns.append(info[0]["episode"]["r"])
    scaled.close(), plain.close()
    assert np.abs(task).max() > 1e-3
    np.testing.assert_allclose(learner, SAC_REWARD_SCALE * np.asarray(task), rtol=1e-5, atol=1e-7)
    assert returns and returns[0] == pytest.approx(sum(task), rel=1e-4)  # VecMonitor sits below the scaling


def _tiny(algo: str, **changes) -> ScratchConfig:
    values = dict(task="WipeBoard", algo=algo, total_frames=64, envs=1, eval_every=32, eval_trials=1, test_trials=2,
                  batch_size=16, learning_starts=16, n_steps=32, ppo_epochs=1, hidden=(16,), max_episode_steps=16,
                  progress=False)
    return ScratchConfig(**(values | changes))


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_tiny_run_selects_on_validation_tests_on_test_seeds_and_resumes(algo, tmp_path):
    run = tmp_path / algo
    result = train_scratch(_tiny(algo), run)
    assert set(EVAL_KEYS) <= set(result) and result["frames"] == 64
    assert result["seeds"] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1] and result["mode"] == "state+touch"
    curve = [json.loads(line) for line in (run / "curve.jsonl").read_text().splitlines()]
    assert [row["frames"] for row in curve] == [32, 64] and curve[0]["selected"]  # the first always beats NO_SCORE
    assert result["selected_frames"] in (32, 64)
    assert read_scratch_result(run)["scores"] == result["scores"]
    # A run killed after its last checkpoint: eval.json is missing, the checkpoint holds all frames.
    (run / "eval.json").unlink()
    again = train_scratch(_tiny(algo), run, resume=True)
    assert again["frames"] == 64 and again["scores"] == result["scores"]  # same selected policy, same test seeds
    with pytest.raises(ValueError, match="changed settings"):
        train_scratch(_tiny(algo, total_frames=96), run, resume=True)
    with pytest.raises(ValueError, match="already holds a run"):
        train_scratch(_tiny(algo), run)


def test_a_run_killed_mid_way_resumes_with_its_replay_buffer_and_one_curve_row_per_checkpoint(tmp_path, monkeypatch):
    import pickle

    from vtwam_policy import rl_from_scratch

    real_save_state, calls = rl_from_scratch.save_state, []

    def save_then_die(*args, **kwargs):
        path = real_save_state(*args, **kwargs)
        calls.append(path)
        if len(calls) == 1:
            raise KeyboardInterrupt  # killed after the first checkpoint, before its validation
        return path

    run = tmp_path / "killed"
    monkeypatch.setattr(rl_from_scratch, "save_state", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_scratch(_tiny("sac"), run)
    assert not (run / "curve.jsonl").is_file() or not (run / "curve.jsonl").read_text().strip()
    result = train_scratch(_tiny("sac"), run, resume=True)
    curve = [json.loads(line) for line in (run / "curve.jsonl").read_text().splitlines()]
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [row["frames"] for row in curve] == [32, 64] and [row["frames"] for row in metrics] == [32, 64]
    assert result["frames"] == 64 and result["selected_frames"] in (32, 64)
    with open(run / "checkpoint" / "replay_buffer.pkl", "rb") as file:
        assert pickle.load(file).size() == 64  # the first 32 transitions survived the kill


def test_read_scratch_result_refuses_a_corrupt_eval(tmp_path):
    assert read_scratch_result(tmp_path) is None
    (tmp_path / "eval.json").write_text(json.dumps({"task": "WipeBoard", "scores": [1.0]}))
    with pytest.raises(ValueError, match="not a finished"):
        read_scratch_result(tmp_path)


def test_summary_puts_runs_beside_the_references(tmp_path):
    expert = tmp_path / "expert.json"
    expert.write_text(json.dumps({"results": [{"task": "VTWAM/WipeBoard-v0",
                                               "nominal": {"scores": [1.0, 1.0, 0.0, 1.0]}}]}))
    table1 = tmp_path / "table1.json"
    table1.write_text(json.dumps({"cells": [{"task": "WipeBoard", "variant": "vtwam", "seed": 0, "scores": [0.5] * 4},
                                            {"task": "WipeBoard", "variant": "fastwam", "seed": 0,
                                             "scores": [0.0] * 4}]}))
    run = {"task": "WipeBoard", "variant": "sac-scratch", "scores": [0.0, 1.0], "disturbance": False,
           "checkpoint": "x", "frames": 500_000, "train_wall_s": 10.0, "selected_frames": 250_000}
    summary = summarise_scratch([run], ["WipeBoard", "WipeVase"], expert, table1, tmp_path / "no-residual")
    cells = summary["rows"][0]["cells"]
    assert cells["expert"]["mean"] == 0.75 and cells["imitation"]["mean"] == 0.5 and cells["sac"]["mean"] == 0.5
    assert "residual" not in cells and summary["rows"][1]["cells"] == {}
    table = summary_markdown(summary)
    assert "| WipeBoard | 0.750" in table and "(2, 500 k frames)" in table and "| WipeVase | – |" in table


def test_cli_quick_sweep_publishes_runs_and_summary(tmp_path):
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    args = [sys.executable, str(repo / "finetune" / "rl_from_scratch.py"), "--quick", "--tasks", "InsertPlug",
            "--algos", "ppo", "--total-frames", "256", "--eval-every", "256", "--envs", "1", "--no-progress",
            "--runs-root", str(tmp_path / "runs"), "--results", str(tmp_path / "results")]
    done = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=repo)
    assert done.returncode == 0, done.stderr[-3000:]
    published = json.loads((tmp_path / "results" / "InsertPlug-ppo-s0-quick.json").read_text())
    assert published["trials"] == 2 and "per_trial" not in published
    summary = json.loads((tmp_path / "results" / "summary.json").read_text())
    row = next(r for r in summary["rows"] if r["task"] == "InsertPlug")
    assert row["cells"]["ppo"]["frames"] == 256 and "imitation" in row["cells"]
    assert vtwam_gym.TASK_NAMES == tuple(r["task"] for r in summary["rows"])
    import shutil

    shutil.rmtree(tmp_path / "runs")  # a fresh clone: no run folders, only the published results
    again = subprocess.run([*args, "--summarise"], capture_output=True, text=True, timeout=300, cwd=repo)
    assert again.returncode == 0, again.stderr[-3000:]
    resummarised = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert next(r for r in resummarised["rows"] if r["task"] == "InsertPlug")["cells"]["ppo"]["frames"] == 256


def test_summary_plot_draws_the_cells_that_exist(tmp_path):
    from vtwam_policy.rl_from_scratch import plot_summary

    cell = {"mean": 0.5, "ci95": [0.4, 0.6]}
    summary = {"rows": [{"task": "WipeBoard", "cells": {"expert": cell, "ppo": cell}},
                        {"task": "WipeVase", "cells": {}}]}
    path = plot_summary(summary, tmp_path / "summary.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5_000
