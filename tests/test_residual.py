"""Residual RL: the tactile features, ResidualActionWrapper, VTWAMActor, the residual policy at its initial
weights, and finetune/residual_rl.py end to end.

The base policy in these tests is an untrained tiny VT-WAM (a real model, real chunks; its actions are just
not useful), so no imitation run is needed. ``-m slow``: the ``--quick`` runs of both backends (torchrl PPO,
SB3 PPO, SB3 SAC).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

import vtwam_gym
from vtwam_gym.wrappers import TACTILE_FEATURE_DIM, ResidualActionWrapper, tactile_features
from vtwam_policy.actor import VTWAMActor, deterministic_residual, make_critic, make_residual_actor
from vtwam_policy.config import VTWAMConfig
from vtwam_policy.evaluation import EVAL_KEYS
from vtwam_policy.model import VTWAM
from vtwam_policy.residual import make_residual_gym_env, observation_dims
from vtwam_policy.rollout import ChunkExecutor

REPO = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py


@pytest.fixture(scope="module")
def base_model() -> VTWAM:
    torch.manual_seed(0)
    return VTWAM(VTWAMConfig.tiny("vtwam")).eval()


@pytest.fixture(scope="module")
def base_checkpoint(base_model, tmp_path_factory) -> Path:
    return base_model.save(tmp_path_factory.mktemp("residual") / "base")


# ----------------------------------------------------------------------------- tactile features


def test_tactile_features_read_load_shear_and_centre_of_pressure():
    assert np.all(tactile_features(np.zeros((6, 35, 20))) == 0.0)
    field = np.zeros((6, 35, 20))
    rows, cols = np.meshgrid(np.arange(35), np.arange(20), indexing="ij")
    bump = 0.4 * np.exp(-((rows - 30) ** 2 + (cols - 3) ** 2) / 4.0)  # near the far row end, low column
    field[2] = bump  # left dz
    field[0] = 0.05  # left dx: uniform +0.05 mm shear along the finger
    features = tactile_features(field)
    assert features.shape == (TACTILE_FEATURE_DIM,) and features.dtype == np.float32
    normal, shear_x, shear_y, area, cop_x, cop_y, peak = features[:7]
    assert normal == pytest.approx(bump.mean() / 0.1, rel=1e-5)
    assert shear_x == pytest.approx(0.5, rel=1e-5) and shear_y == 0.0
    assert 0 < area < 0.1
    assert cop_x > 0.6 and cop_y < -0.5  # the bump's side of the pad
    assert peak == pytest.approx(0.4, rel=1e-6)
    assert np.all(features[7:] == 0.0)  # right pad untouched
    with pytest.raises(ValueError, match="shape"):
        tactile_features(np.zeros((3, 35, 20)))


# ----------------------------------------------------------------------------- wrapper


class _ConstantBase:
    def __init__(self, action):
        self.action, self.resets = np.asarray(action, np.float32), []

    def reset(self, seed):
        self.resets.append(seed)

    def __call__(self, observation):
        return self.action


def test_wrapper_applies_scaled_clipped_residual_and_reports_base_action():
    env = gym.make("VTWAM/WipeVase-v0", camera=False, max_episode_steps=5)
    base = _ConstantBase([0.5, -0.95, 0.0, 0.0, 0.0, 0.0, 1.0])
    wrapped = ResidualActionWrapper(env, base, scale=0.1)
    observation, _ = wrapped.reset(seed=7)
    assert base.resets == [7]
    assert np.array_equal(observation["base_action"], base.action)
    assert observation["tactile_features"].shape == (TACTILE_FEATURE_DIM,)
    _, _, _, _, info = wrapped.step(np.array([1.0, -1.0, 0.5, 0, 0, 0, 1.0]))
    expected = np.array([0.6, -1.0, 0.05, 0, 0, 0, 1.0], np.float32)  # -0.95-0.1 and 1+0.1 clip at the bounds
    np.testing.assert_allclose(info["applied_action"], expected, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        wrapped.step(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        wrapped.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="scale"):
        ResidualActionWrapper(env, base, scale=0.0)
    with pytest.raises(ValueError, match="callable"):
        ResidualActionWrapper(env, "not a policy")
    env.close()


def test_gripper_scale_zero_leaves_the_grip_to_the_base_and_none_follows_the_arm_scale():
    env = gym.make("VTWAM/WipeVase-v0", camera=False, max_episode_steps=5)
    base = _ConstantBase([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9])
    held = ResidualActionWrapper(env, base, scale=0.25, gripper_scale=0.0)
    held.reset(seed=1)
    _, _, _, _, info = held.step(np.array([1.0, 0, -1.0, 0, 0, 0, -1.0]))
    np.testing.assert_allclose(info["applied_action"], [0.25, 0, -0.25, 0, 0, 0, 0.9], atol=1e-6)
    follows = ResidualActionWrapper(env, base, scale=0.25)
    assert follows.gripper_scale == 0.25
    follows.reset(seed=1)
    _, _, _, _, info = follows.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert info["applied_action"][6] == pytest.approx(0.65)
    with pytest.raises(ValueError, match="gripper_scale"):
        ResidualActionWrapper(env, base, gripper_scale=-0.1)
    env.close()


def test_residual_config_reads_runs_saved_before_gripper_scale_and_test_trials_as_they_ran():
    from vtwam_policy.residual import ResidualConfig

    saved = ResidualConfig().to_dict()
    for name in ("gripper_scale", "test_trials"):
        saved.pop(name)
    old = ResidualConfig.from_dict(saved | {"scale": 0.2, "eval_trials": 20})
    assert (old.gripper_scale, old.test_trials) == (0.2, 20)  # the old wrapper scaled the grip like the arm
    fresh = ResidualConfig()
    assert (fresh.gripper_scale, fresh.test_trials) == (0.0, 100)
    with pytest.raises(ValueError, match="test_trials"):
        ResidualConfig.from_dict(ResidualConfig().to_dict() | {"test_trials": 0})


def test_residual_reward_scale_is_sacs_twenty_ppos_one_and_old_runs_trained_unscaled():
    from vtwam_policy.residual import ResidualConfig
    from vtwam_policy.sb3_training import SAC_REWARD_SCALE

    assert ResidualConfig(backend="sb3", algo="sac").reward_scale == SAC_REWARD_SCALE
    assert ResidualConfig().reward_scale == ResidualConfig(backend="sb3", algo="ppo").reward_scale == 1.0
    saved = ResidualConfig(backend="sb3", algo="sac").to_dict()
    saved.pop("reward_scale")
    assert ResidualConfig.from_dict(saved).reward_scale == 1.0  # a SAC run of before trained on the raw reward
    with pytest.raises(ValueError, match="torchrl"):
        ResidualConfig(reward_scale=2.0).validate()
    with pytest.raises(ValueError, match="reward_scale"):
        ResidualConfig(backend="sb3", algo="sac", reward_scale=-1.0).validate()


def test_sb3_residual_env_scales_the_learners_reward_and_keeps_the_monitor_unscaled(base_model):
    from vtwam_policy.residual import ResidualConfig, make_sb3_env
    from vtwam_policy.sb3_training import ScaledReward

    sac = ResidualConfig(task="WipeVase", backend="sb3", algo="sac", max_episode_steps=8)
    scores, monitor, venv = make_sb3_env(sac, base_model)
    assert isinstance(venv, ScaledReward) and venv.scale == sac.reward_scale == 20.0
    venv.seed(3)
    venv.reset()
    seen, done = [], False
    while not done:  # one episode (the untrained base may end it before its 8 steps)
        _, reward, dones, _ = venv.step(np.zeros((1, 7), np.float32))
        seen.append(float(reward[0]))
        done = bool(dones[0])
    assert monitor.get_episode_rewards() == [pytest.approx(sum(seen) / 20.0, rel=1e-5, abs=1e-7)]
    assert len(scores.scores) == 1 and sum(seen) != 0  # the episode's score was recorded below the monitor
    venv.close()
    ppo = ResidualConfig(task="WipeVase", backend="sb3", algo="ppo", max_episode_steps=8)
    assert not isinstance(make_sb3_env(ppo, base_model)[2], ScaledReward)


def test_wrapper_passes_sb3_and_gymnasium_env_checkers():
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("VTWAM/InsertPlug-v0", camera=False, disturbance=True, max_episode_steps=20)
    wrapped = ResidualActionWrapper(env, vtwam_gym.make_expert(env), privileged=True)
    sb3_check_env(wrapped)
    gym_check_env(wrapped, skip_render_check=True)
    observation, _ = wrapped.reset(seed=1)
    assert observation["privileged"].shape == wrapped.observation_space["privileged"].shape
    env.close()


def test_wrapper_import_does_not_import_torch():
    code = "import sys, vtwam_gym, vtwam_gym.wrappers; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ----------------------------------------------------------------------------- actor and residual


def test_vtwam_actor_replans_every_execute_steps_and_resets_on_episode_start(base_model):
    actor = VTWAMActor(base_model, execute_steps=4)
    assert not any(p.requires_grad for p in actor.model.parameters())
    observation = base_model.dummy_observation(1)
    td = TensorDict({k: observation[k][0] for k in ("wrist_rgb", "tactile", "proprio")}, batch_size=[])
    td["is_init"] = torch.tensor([True])
    first = actor(td.clone())["action"]
    assert first.shape == (7,) and torch.all(first.abs() <= 1.0)
    td["is_init"] = torch.tensor([False])
    for _ in range(4):
        actor(td.clone())
    assert actor.executor.replans == 2  # steps 0-3 from chunk 1, step 4 replans
    td["is_init"] = torch.tensor([True])
    actor(td.clone())
    assert actor.executor.replans == 1  # a new episode empties the queue
    actor.reset(seed=5)
    a = actor(td.clone())["action"]
    actor.reset(seed=5)
    assert torch.equal(a, actor(td.clone())["action"])  # same seed, same chunk
    with pytest.raises(ValueError, match="one environment"):
        actor(TensorDict({k: observation[k].expand(2, *observation[k].shape[1:]) for k in td.keys()
                          if k != "is_init"}, batch_size=[2]))


def test_residual_at_initial_weights_gives_exactly_the_base_actions(base_model):
    """Deterministic base+residual on a disturbed episode equals the base alone, step for step."""
    def rollout(with_residual: bool, steps: int = 12) -> list[np.ndarray]:
        env = make_residual_gym_env("WipeVase", base_model, privileged=True, max_episode_steps=steps,
                                   execute_steps=2)
        actor = make_residual_actor(observation_dims(env))
        observation, _ = env.reset(seed=3)
        applied = []
        for _ in range(steps):
            residual = deterministic_residual(actor, observation) if with_residual else np.zeros(7, np.float32)
            assert np.all(residual == 0.0)
            observation, _, terminated, truncated, info = env.step(residual)
            applied.append(info["applied_action"])
            assert np.array_equal(info["applied_action"], info["base_action"])
            if terminated or truncated:
                break
        env.close()
        return applied

    with_residual, base_only = rollout(True), rollout(False)
    assert len(with_residual) == len(base_only) > 2  # crosses a replan (every 2 steps here)
    for a, b in zip(with_residual, base_only, strict=True):
        np.testing.assert_array_equal(a, b)

    # ... and the same actions as the plain ChunkExecutor evaluation path on the same seed.
    env = gym.make("VTWAM/WipeVase-v0", disturbance=True, max_episode_steps=12)
    executor = ChunkExecutor(base_model, execute_steps=2, instruction=env.unwrapped.instruction)
    observation, _ = env.reset(seed=3)  # (a new env's first reset; the residual env's was its second)
    executor.reset(3)
    for expected in base_only:
        action = executor(observation)
        np.testing.assert_array_equal(action, expected)
        observation, *_ = env.step(action)
    env.close()


def test_residual_policy_and_critic_shapes_and_gradients():
    dims = {"proprio": 17, "tactile_features": 14, "base_action": 7, "privileged": 20}
    actor, critic = make_residual_actor(dims), make_critic(dims)
    batch = TensorDict({k: torch.randn(32, d) for k, d in dims.items()}, batch_size=[32])
    out = critic(actor(batch))
    assert out["action"].shape == (32, 7) and torch.all(out["action"].abs() <= 1.0)
    assert out["action_log_prob"].shape == (32,) and torch.isfinite(out["action_log_prob"]).all()
    assert out["state_value"].shape == (32, 1)
    out["state_value"].sum().backward()
    assert all(p.grad is not None for p in critic.parameters())
    with pytest.raises(ValueError, match="privileged"):
        make_critic({k: d for k, d in dims.items() if k != "privileged"})


def test_best_on_validation_starts_at_the_base_and_keeps_only_strict_improvements(tmp_path):
    from vtwam_policy.residual import BestOnValidation

    def writer(tag: str):
        return lambda folder: (folder / "residual.txt").write_text(tag)

    selection = BestOnValidation(tmp_path, 0.5, writer("zero residual"))
    assert (selection.frames, selection.score) == (0, 0.5)
    assert not selection.offer(2000, 0.5, writer("tie"))  # a tie keeps the base
    assert not selection.offer(4000, 0.25, writer("worse"))
    assert (selection.folder / "residual.txt").read_text() == "zero residual"
    assert selection.offer(6000, 0.75, writer("better"))
    resumed = BestOnValidation(tmp_path, 0.5, writer("must not overwrite"))  # e.g. after --resume
    assert (resumed.frames, resumed.score) == (6000, 0.75)
    assert (resumed.folder / "residual.txt").read_text() == "better"


# ----------------------------------------------------------------------------- CLI


def _run_cli(args: list[str], timeout: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "finetune" / "residual_rl.py"), "--no-progress", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO)


def _check_eval(run: Path, frames: int) -> dict:
    result = json.loads((run / "eval.json").read_text())
    assert result["frames"] == frames and result["wall_s"] > 0
    for side in ("base", "residual"):
        assert all(key in result[side] for key in EVAL_KEYS)
        assert result[side]["disturbance"] is True and result[side]["seeds"] == [100_000 + i for i in range(
            result[side]["trials"])]
    assert (run / "learning_curve.png").stat().st_size > 1000
    # Selection ran on the validation seeds, which the reported (test) evaluations never use.
    validation = json.loads((run / "eval_base_validation.json").read_text())
    assert validation["seeds"] == [200_000 + i for i in range(validation["trials"])]
    assert result["curve"] and all("validation_score" in row for row in result["curve"])
    assert result["selected_frames"] in [0] + [row["frames"] for row in result["curve"]]
    assert (run / "best" / "state.json").is_file()
    return result


def test_cli_torchrl_tiny_run_and_resume(base_checkpoint, tmp_path):
    run = tmp_path / "run"
    args = ["--base", str(base_checkpoint), "--total-frames", "48", "--frames-per-batch", "24", "--minibatch-size",
            "12", "--ppo-epochs", "1", "--workers", "1", "--eval-trials", "1", "--test-trials", "1",
            "--eval-every", "48",
            "--max-episode-steps", "16", "--out", str(run)]
    done = _run_cli(args, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    _check_eval(run, 48)
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2
    again = _run_cli(args, timeout=60)  # the folder holds a run: refused without --resume
    assert again.returncode != 0 and "--resume" in again.stderr
    more = _run_cli(["--resume", str(run), "--total-frames", "72"], timeout=400)
    assert more.returncode != 0 and "changed settings" in more.stderr  # the budget is part of the run


@pytest.mark.slow
@pytest.mark.parametrize("backend", [["--backend", "torchrl"], ["--backend", "sb3", "--algo", "ppo"],
                                     ["--backend", "sb3", "--algo", "sac"]])
def test_cli_quick_runs_end_to_end(base_checkpoint, tmp_path, backend):
    run = tmp_path / "quick"
    done = _run_cli(["--quick", "--base", str(base_checkpoint), "--out", str(run), *backend], timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    _check_eval(run, 1200)


def test_ppo_loss_at_collection_weights_has_unit_ratio_and_no_clipping():
    """The log-prob stored at collection and the one ClipPPOLoss recomputes agree (TanhNormal round trip)."""
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    dims = {"proprio": 17, "tactile_features": 14, "base_action": 7, "privileged": 20}
    actor, critic = make_residual_actor(dims), make_critic(dims)
    torch.manual_seed(0)
    batch = TensorDict({k: torch.randn(64, d) for k, d in dims.items()}, batch_size=[64])
    with torch.no_grad():
        actor(batch)
    step = TensorDict({k: torch.randn(64, d) for k, d in dims.items()}, batch_size=[64])
    step["reward"] = torch.randn(64, 1)
    step["done"] = step["terminated"] = torch.zeros(64, 1, dtype=torch.bool)
    batch["next"] = step
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, normalize_advantage=True)
    GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)(batch)
    out = loss(batch)
    assert float(out["clip_fraction"]) == 0.0
    assert float(out["max_ratio"]) == pytest.approx(1.0, abs=1e-4)


def test_vtwam_actor_drives_a_torchrl_rollout_on_its_own(base_model):
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    env = TransformedEnv(GymEnv("VTWAM/WipeVase-v0", disturbance=True, max_episode_steps=10), InitTracker())
    actor = VTWAMActor(base_model, execute_steps=4)
    rollout = env.rollout(10, actor, break_when_any_done=True)
    steps = rollout.shape[0]
    assert rollout["action"].shape == (steps, 7) and torch.all(rollout["action"].abs() <= 1.0)
    assert actor.executor.replans == -(-steps // 4)  # one chunk per 4 steps, starting at the reset
    env.close()


def test_sac_initial_std_sets_the_actors_starting_spread_and_keeps_the_base_as_its_mean(base_model, tmp_path):
    from vtwam_policy.residual import ResidualConfig, make_sb3_env, make_sb3_model

    config = ResidualConfig(task="WipeVase", backend="sb3", algo="sac", sac_initial_std=0.5, max_episode_steps=8)
    _, _, venv = make_sb3_env(config, base_model)
    model = make_sb3_model(config, venv, tmp_path / "tensorboard")
    observation = venv.reset()
    mean, log_std, _ = model.actor.get_action_dist_params(model.policy.obs_to_tensor(observation)[0])
    assert torch.all(mean == 0)  # the residual starts at exactly zero: the base
    assert torch.allclose(log_std.exp(), torch.full_like(log_std, 0.5))
    venv.close()
    with pytest.raises(ValueError, match="sac_initial_std"):
        ResidualConfig(backend="sb3", algo="ppo", sac_initial_std=0.5).validate()
    old = ResidualConfig(backend="sb3", algo="sac").to_dict()
    old.pop("sac_initial_std")
    assert ResidualConfig.from_dict(old).sac_initial_std is None  # SB3's own initialisation, as those runs had
