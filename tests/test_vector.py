"""Vector environments: gymnasium's AsyncVectorEnv (camera on, EGL in each worker) started after this process
has rendered, the tasks' registered VTWAMVectorEnv, and SB3's SubprocVecEnv."""

from __future__ import annotations

import contextlib
import signal

import gymnasium as gym
import numpy as np
import pytest

import vtwam_gym
from vtwam_gym.vector import VTWAMVectorEnv

SECONDS = 60  # per test: a hung worker fails the test instead of the run


@contextlib.contextmanager
def deadline(seconds: int = SECONDS):
    """Fail with TimeoutError when the block takes longer than ``seconds`` (a hung worker, a GL deadlock)."""

    def expired(signum, frame):
        raise TimeoutError(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def actions(num_envs: int, seed: int = 0) -> np.ndarray:
    a = np.random.default_rng(seed).uniform(-0.3, 0.3, (num_envs, 7)).astype(np.float32)
    a[:, 6] = 1.0
    return a


def check_batch(obs: dict, num_envs: int) -> None:
    assert obs["wrist_rgb"].shape == (num_envs, 128, 128, 3) and obs["wrist_rgb"].dtype == np.uint8
    assert obs["tactile"].shape == (num_envs, 6, 35, 20) and obs["tactile"].dtype == np.float32
    assert obs["proprio"].shape == (num_envs, 17) and obs["proprio"].dtype == np.float32
    for image in obs["wrist_rgb"]:
        assert image.std() > 5.0  # a rendered scene, not a blank or black buffer


@pytest.mark.parametrize("env_id", vtwam_gym.TASKS)
def test_async_vector_env_after_the_parent_rendered(env_id):
    """The fork-after-render case: this process has an EGL context and a rendered frame when gymnasium forks
    its workers; each worker renders its own frames, the same pixels as this process's for the same seed."""
    single = gym.make(env_id)
    reference, _ = single.reset(seed=0)  # renders here, before the fork
    with deadline():
        envs = gym.make_vec(env_id, num_envs=2, vectorization_mode="async")
        try:
            obs, info = envs.reset(seed=0)
            check_batch(obs, 2)
            np.testing.assert_array_equal(obs["wrist_rgb"][0], reference["wrist_rgb"])
            np.testing.assert_array_equal(obs["proprio"][0], reference["proprio"])
            assert not np.array_equal(obs["proprio"][0], obs["proprio"][1])  # seeds 0 and 1
            for step in range(3):
                expected, *_ = single.step(actions(2, seed=step)[0])
                obs, reward, terminated, truncated, info = envs.step(actions(2, seed=step))
                check_batch(obs, 2)
                np.testing.assert_array_equal(obs["wrist_rgb"][0], expected["wrist_rgb"])
                assert reward.shape == (2,) and np.all(np.isfinite(reward))
                assert info["_score"].all() and "disturbance" in info
        finally:
            envs.close()
    single.close()


def test_make_vec_default_is_the_registered_vector_env_and_matches_sync():
    """``gym.make_vec(id, num_envs=N)`` builds VTWAMVectorEnv; it returns what SyncVectorEnv returns, bit for
    bit, autoreset (NEXT_STEP) and the infos' masks included."""
    env_id = "VTWAM/SwipeCard-v0"
    rng = np.random.default_rng(1)
    steps = rng.uniform(-0.3, 0.3, (6, 3, 7)).astype(np.float32)
    with deadline():
        ours = gym.make_vec(env_id, num_envs=3, max_episode_steps=3)
        reference = gym.make_vec(env_id, num_envs=3, vectorization_mode="sync", max_episode_steps=3)
        try:
            assert isinstance(ours.unwrapped, VTWAMVectorEnv)
            assert len(ours.unwrapped._workers) == vtwam_gym.vector.default_groups(3) - 1
            results = [ours.reset(seed=5)], [reference.reset(seed=5)]
            for action in steps:
                results[0].append(ours.step(action))
                results[1].append(reference.step(action))
            for got, want in zip(*results, strict=True):
                for got_part, want_part in zip(got, want, strict=True):
                    _assert_tree_equal(got_part, want_part)
            truncated_steps = [r[3] for r in results[0][1:]]
            assert truncated_steps[2].all() and not truncated_steps[3].any()  # step 3 ends, step 4 resets
            assert np.all(results[0][4][1] == 0.0)  # the reset step's reward
            with pytest.raises(ValueError, match="finite"):
                ours.step(np.full((3, 7), np.nan, np.float32))
            obs, *_ = ours.step(steps[0])  # still usable after an error
            check_batch(obs, 3)
        finally:
            ours.close()
            reference.close()


def _assert_tree_equal(got, want) -> None:
    if isinstance(want, dict):
        assert set(got) == set(want)
        for key in want:
            _assert_tree_equal(got[key], want[key])
    else:
        np.testing.assert_array_equal(got, want)


def test_sb3_subproc_vec_env_after_the_parent_rendered():
    from stable_baselines3.common.vec_env import SubprocVecEnv

    env_id = "VTWAM/WipeBoard-v0"
    single = gym.make(env_id)
    single.reset(seed=0)  # this process has rendered
    with deadline():
        envs = SubprocVecEnv([lambda: gym.make(env_id)] * 2, start_method="fork")
        try:
            envs.seed(0)
            obs = envs.reset()
            check_batch(obs, 2)
            obs, reward, done, infos = envs.step(actions(2))
            check_batch(obs, 2)
            assert reward.shape == (2,) and len(infos) == 2 and "score" in infos[0]
        finally:
            envs.close()
    single.close()


def test_torchrl_wraps_the_vector_env():
    from gymnasium.vector import AutoresetMode
    from torchrl.envs import GymWrapper

    with deadline():
        env = GymWrapper(gym.make_vec("VTWAM/WipeVase-v0", num_envs=2, autoreset_mode=AutoresetMode.DISABLED))
        try:
            rollout = env.rollout(3)
            assert rollout.batch_size == (2, 3)
            assert rollout["next", "wrist_rgb"].shape == (2, 3, 128, 128, 3)
            assert rollout["next", "tactile"].shape == (2, 3, 6, 35, 20)
        finally:
            env.close()
