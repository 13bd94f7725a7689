"""The environments plug into the RL libraries users bring: torchrl, stable-baselines3, gymnasium vectors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import vtwam_gym  # noqa: F401


def test_torchrl_gymenv_passes_check_env_specs():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv("VTWAM/WipeVase-v0")
    env.set_seed(0)
    check_env_specs(env)
    # (random actions below +0.8 on the gripper release the tool, which ends the episode: keep going past it)
    rollout = env.rollout(5, break_when_any_done=False)
    assert rollout["next", "tactile"].shape == (5, 6, 35, 20)
    assert rollout["next", "wrist_rgb"].shape == (5, 128, 128, 3)
    env.close()


def test_sb3_ppo_multi_input_policy_learns_steps():
    from stable_baselines3 import PPO

    env = gym.make("VTWAM/WipeVase-v0", max_episode_steps=40)
    model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=64)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (7,) and np.all(np.abs(action) <= 1.0)
    env.close()


@pytest.mark.parametrize("vector", ["async", "sync"])
def test_gymnasium_vector_envs_run(vector):
    make = gym.make_vec if hasattr(gym, "make_vec") else None
    envs = make("VTWAM/WipeVase-v0", num_envs=2, vectorization_mode=vector)
    obs, info = envs.reset(seed=[0, 1])
    assert obs["tactile"].shape == (2, 6, 35, 20) and obs["wrist_rgb"].shape == (2, 128, 128, 3)
    assert not np.array_equal(obs["proprio"][0], obs["proprio"][1])
    for _ in range(3):
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert reward.shape == (2,) and "score" in info
    envs.close()
