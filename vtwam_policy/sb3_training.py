"""What every stable-baselines3 run of this project shares: SAC's reward scale, the scaled-reward wrapper and the
checkpoint (model, SAC's replay buffer, frames and wall time) that a killed run resumes from.

Used by the from-scratch baselines (:mod:`vtwam_policy.rl_from_scratch`) and by the SB3 backend of residual RL
(:mod:`vtwam_policy.residual`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

MODEL_FILE = "model.zip"
REPLAY_FILE = "replay_buffer.pkl"
STATE_FILE = "state.json"
#: SAC's reward multiplier when a config leaves it to the algorithm.  The dense reward pays ~0.01 a step, far below
#: SAC's entropy bonus at its initial coefficient (1.0 · ~6 nats): unscaled, the soft Q-values are the entropy's
#: (~38 at 30 k frames on WipeVase against returns of ~0-2), the entropy coefficient falls to 0.001 by 55 k frames
#: and the from-scratch policy never learns to wipe (score 0.000 after 200 k frames).  PPO's advantages are
#: normalised per batch, so its reward scale does not matter (1.0).
SAC_REWARD_SCALE = 20.0


def default_reward_scale(algo: str) -> float:
    """The reward multiplier ``algo`` trains on unless a config names one (SAC ×20, PPO ×1)."""
    return SAC_REWARD_SCALE if algo == "sac" else 1.0


class ScaledReward(VecEnvWrapper):
    """Multiplies the rewards by ``scale`` above the monitors (whose episode returns stay unscaled)."""

    def __init__(self, venv: VecEnv, scale: float) -> None:
        super().__init__(venv)
        self.scale = scale

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        observations, rewards, dones, infos = self.venv.step_wait()
        return observations, rewards * self.scale, dones, infos


def with_reward_scale(venv: VecEnv, scale: float) -> VecEnv:
    """``venv`` itself at scale 1, else under :class:`ScaledReward`."""
    return venv if scale == 1.0 else ScaledReward(venv, scale)


def write_checkpoint(model, target: Path, frames: int, wall_s: float, config: dict[str, Any]) -> None:
    """Save ``model`` (and an off-policy model's replay buffer) with the run's frames and wall time into
    ``target`` (a folder that :func:`vtwam_policy.residual.save_state` swaps in atomically)."""
    model.save(target / MODEL_FILE)
    if hasattr(model, "replay_buffer"):
        model.save_replay_buffer(target / REPLAY_FILE)
    (target / STATE_FILE).write_text(json.dumps({"frames": int(frames), "wall_s": float(wall_s), "config": config}))


def has_checkpoint(folder: Path) -> bool:
    return (folder / MODEL_FILE).is_file() and (folder / STATE_FILE).is_file()


def load_checkpoint(algo_class, folder: Path, env, seed: int):
    """The model of :func:`write_checkpoint` on ``env`` with its replay buffer; returns ``(model, frames, wall_s)``.

    SB3's ``load`` reseeds with the saved seed, which would replay the first episodes and exploration noise, so
    the resumed run is reseeded with ``seed + frames`` (this also seeds ``env``). An off-policy checkpoint without
    its replay buffer (residual SAC runs written before the buffer was saved) is refused: resuming it with an
    empty buffer would be another run."""
    model = algo_class.load(folder / MODEL_FILE, env=env, device="cpu")
    if hasattr(model, "replay_buffer"):
        if not (folder / REPLAY_FILE).is_file():
            raise ValueError(f"{folder} holds an off-policy model without its {REPLAY_FILE}: cannot resume it")
        model.load_replay_buffer(folder / REPLAY_FILE)
    saved = json.loads((folder / STATE_FILE).read_text())
    frames, wall_s = int(saved["frames"]), float(saved["wall_s"])
    model.set_random_seed(seed + frames)
    return model, frames, wall_s
