"""The pieces every stable-baselines3 run shares (vtwam_policy/sb3_training.py): the reward scale and the
checkpoint a killed run resumes from, replay buffer included."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from vtwam_policy import sb3_training

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py


def _pendulum(scale: float):
    monitor = Monitor(gym.make("Pendulum-v1", max_episode_steps=20))
    return monitor, sb3_training.with_reward_scale(DummyVecEnv([lambda: monitor]), scale)


def test_scaled_reward_multiplies_what_the_learner_sees_and_leaves_the_monitor_returns_alone():
    monitor, venv = _pendulum(20.0)
    assert isinstance(venv, sb3_training.ScaledReward)
    assert sb3_training.with_reward_scale(venv.venv, 1.0) is venv.venv
    venv.seed(0)
    venv.reset()
    seen = []
    for _ in range(20):
        _, reward, _, _ = venv.step(np.zeros((1, 1), np.float32))
        seen.append(float(reward[0]))
    (episode_return,) = monitor.get_episode_rewards()
    assert np.sum(seen) == pytest.approx(20.0 * episode_return, rel=1e-5) and episode_return < 0
    assert sb3_training.default_reward_scale("sac") == sb3_training.SAC_REWARD_SCALE > 1
    assert sb3_training.default_reward_scale("ppo") == 1.0


def test_sac_checkpoint_restores_the_replay_buffer_frames_and_wall_time(tmp_path):
    _, venv = _pendulum(1.0)
    model = SAC("MlpPolicy", venv, learning_starts=10, buffer_size=1000, batch_size=8, seed=0, device="cpu")
    model.learn(total_timesteps=40)
    sb3_training.write_checkpoint(model, tmp_path, frames=40, wall_s=3.5, config={"algo": "sac"})
    assert sb3_training.has_checkpoint(tmp_path)
    _, fresh_env = _pendulum(1.0)
    resumed, frames, wall_s = sb3_training.load_checkpoint(SAC, tmp_path, fresh_env, seed=0)
    assert (frames, wall_s) == (40, 3.5)
    assert fresh_env._seeds == [40]  # reseeded with seed + frames, not the saved seed: no replayed episodes
    assert resumed.replay_buffer.size() == model.replay_buffer.size() == 40
    np.testing.assert_array_equal(resumed.replay_buffer.observations[:40], model.replay_buffer.observations[:40])
    (tmp_path / sb3_training.REPLAY_FILE).unlink()
    with pytest.raises(ValueError, match="replay_buffer"):
        sb3_training.load_checkpoint(SAC, tmp_path, fresh_env, seed=0)


def test_ppo_checkpoint_has_no_replay_buffer(tmp_path):
    _, venv = _pendulum(1.0)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=8, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=16)
    sb3_training.write_checkpoint(model, tmp_path, frames=16, wall_s=1.0, config={})
    assert not (tmp_path / sb3_training.REPLAY_FILE).exists()
    resumed, frames, _ = sb3_training.load_checkpoint(PPO, tmp_path, venv, seed=0)
    assert frames == 16
    for trained, loaded in zip(model.policy.parameters(), resumed.policy.parameters(), strict=True):
        assert torch.equal(trained, loaded)
