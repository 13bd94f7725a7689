"""Gymnasium wrappers around the VT-WAM tasks (numpy only: no torch import here).

* :func:`tactile_features` — the small tactile feature vector a residual policy sees (the one place it is
  computed; :mod:`vtwam_policy.actor` documents how the policy uses it).
* :class:`ResidualActionWrapper` — residual RL on top of any frozen base policy: the agent's action is a
  correction in ``[-1, 1]`` added, scaled, to the base policy's action.  Works with any RL library
  (stable-baselines3, torchrl's ``GymWrapper``, cleanrl-style loops).
* :class:`StateTouchObservation` — one flat float32 vector (proprio, tactile features, the task's state) for
  state-based RL from scratch with an MLP policy (camera off).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: per pad, in this order (left pad first, then right): see :func:`tactile_features`
TACTILE_FEATURE_NAMES: tuple[str, ...] = tuple(
    f"{pad}_{name}"
    for pad in ("left", "right")
    for name in ("normal_load", "shear_x", "shear_y", "contact_area", "cop_x", "cop_y", "peak_dz")
)
TACTILE_FEATURE_DIM = len(TACTILE_FEATURE_NAMES)
CONTACT_THRESHOLD_MM = 0.05  # a taxel indented deeper than this counts as touching
LOAD_UNIT_MM = 0.1  # mean displacements are reported in units of 0.1 mm, so a firm grip reads ~2-4
DEFAULT_RESIDUAL_SCALE = 0.1


def tactile_features(tactile: np.ndarray) -> np.ndarray:
    """The residual policy's tactile features (14,) float32 from one tactile observation (6, rows, cols) [mm].

    Per pad (channels ``[dx, dy, dz]`` of the left pad, then of the right), seven numbers:

    * ``normal_load``: mean indentation ``dz`` over the pad [0.1 mm] (proportional to the normal force);
    * ``shear_x``, ``shear_y``: mean signed tangential displacement ``dx``, ``dy`` [0.1 mm] in the pad frame
      (x along the finger, y across it; proportional to the shear force, sign included);
    * ``contact_area``: fraction of taxels indented more than 0.05 mm, in [0, 1];
    * ``cop_x``, ``cop_y``: the ``dz``-weighted centre of pressure, in [-1, 1] along the pad's rows (x) and
      columns (y), 0 when nothing touches;
    * ``peak_dz``: the deepest indentation [mm].
    """
    tactile = np.asarray(tactile, dtype=np.float64)
    if tactile.ndim != 3 or tactile.shape[0] != 6:
        raise ValueError(f"tactile must have shape (6, rows, cols), got {tactile.shape}")
    rows, cols = tactile.shape[1:]
    row_pos = np.linspace(-1.0, 1.0, rows)[:, None]
    col_pos = np.linspace(-1.0, 1.0, cols)[None, :]
    features = []
    for pad in (tactile[0:3], tactile[3:6]):
        dx, dy, dz = pad
        pressure = np.clip(dz, 0.0, None)
        total = pressure.sum()
        cop = (
            ((pressure * row_pos).sum() / total, (pressure * col_pos).sum() / total) if total > 1e-9 else (0.0, 0.0)
        )
        features += [
            dz.mean() / LOAD_UNIT_MM,
            dx.mean() / LOAD_UNIT_MM,
            dy.mean() / LOAD_UNIT_MM,
            float((dz > CONTACT_THRESHOLD_MM).mean()),
            *cop,
            dz.max(),
        ]
    return np.asarray(features, dtype=np.float32)


def _privileged_vector(env: gym.Env) -> np.ndarray:
    """The task's privileged simulator state (``privileged_state()``, entries in sorted key order, flattened)
    followed by the episode's elapsed fraction ``step_count / max_episode_steps``."""
    base = env.unwrapped
    state = base.privileged_state()
    parts = [np.asarray(state[key], dtype=np.float64).ravel() for key in sorted(state)]
    elapsed = base.step_count / max(1, _max_steps(env))
    return np.concatenate(parts + [np.array([elapsed])]).astype(np.float32)


def _privileged_dim(env: gym.Env) -> int:
    """Size of :func:`_privileged_vector`. A task's privileged state exists only after a reset, so this resets
    ``env`` once (seed 0). No episode depends on that reset, each being a function of its seed alone; it does
    seed ``env``'s generator, which later unseeded resets then continue."""
    env.reset(seed=0)
    return int(_privileged_vector(env).shape[0])


def _max_steps(env: gym.Env) -> int:
    spec = getattr(env, "spec", None)
    if spec is not None and spec.max_episode_steps:
        return int(spec.max_episode_steps)
    return int(env.unwrapped.max_episode_steps)


class ResidualActionWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Residual actions on top of a frozen base policy.

    Args:
        env: a VT-WAM task environment (Dict observation with ``tactile`` and ``proprio``).
        base_policy: any callable ``base_policy(obs) -> action`` (7,) in [-1, 1] that takes the *inner*
            environment's observation; if it has ``reset(seed)`` it is called at every episode start (with the
            reset's seed, or a seed drawn from the wrapper's own generator for unseeded resets), which is how a
            chunked policy (:class:`vtwam_policy.rollout.ChunkExecutor`) empties its queue.
        scale: size of the largest correction of the six arm axes, in the action's own units: the applied
            action is ``clip(base + scale * residual, -1, 1)``; the default 0.1 is 10 % of each command's full
            scale (0.5 mm / step, 5 mrad / step).
        gripper_scale: the same for the gripper command (7-D actions only; ignored with ``hold_tool=True``).
            ``None``: ``scale``. 0 leaves the grip to the base: the residual then cannot loosen a held tool,
            which on these tasks ends the episode (exploration noise on the grip only risks drops).
        privileged: also put the simulator's privileged state into the observation (key ``privileged``) for an
            asymmetric critic; a deployed policy must not read it.  Sizing it resets ``env`` once
            (:func:`_privileged_dim`).

    Observation: the inner observation plus ``base_action`` (7,) (what the base policy will do now, before the
    residual) and ``tactile_features`` (14,) (:func:`tactile_features` of the current tactile frame).
    Action: the residual, ``Box(-1, 1, (7,))``; on an env made with ``hold_tool=True`` both are (6,).
    ``info`` gains ``base_action`` and ``applied_action``.
    The base policy is queried exactly once per step, on the observation its action is applied to.
    """

    def __init__(
        self,
        env: gym.Env,
        base_policy: Callable[[Mapping[str, np.ndarray]], np.ndarray],
        scale: float = DEFAULT_RESIDUAL_SCALE,
        privileged: bool = False,
        gripper_scale: float | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, base_policy=base_policy, scale=scale, privileged=privileged, gripper_scale=gripper_scale
        )
        gym.Wrapper.__init__(self, env)
        if not callable(base_policy):
            raise ValueError(f"base_policy must be callable obs -> action, got {type(base_policy).__name__}")
        if not (isinstance(scale, (int, float)) and np.isfinite(scale) and 0.0 < scale <= 2.0):
            raise ValueError(f"scale must be a finite number in (0, 2], got {scale!r}")
        gripper_scale = scale if gripper_scale is None else gripper_scale
        if not (isinstance(gripper_scale, (int, float)) and np.isfinite(gripper_scale) and 0.0 <= gripper_scale <= 2.0):
            raise ValueError(f"gripper_scale must be a finite number in [0, 2], got {gripper_scale!r}")
        inner = env.observation_space
        if not isinstance(inner, spaces.Dict) or "tactile" not in inner.spaces or "proprio" not in inner.spaces:
            raise ValueError("ResidualActionWrapper needs a Dict observation with 'tactile' and 'proprio'")
        self.base_policy, self.scale, self.privileged = base_policy, float(scale), bool(privileged)
        # The inner env's action size: 7, or 6 with hold_tool=True (the base policy then acts in that space).
        self._action_shape = tuple(env.action_space.shape)
        self.gripper_scale = float(gripper_scale) if self._action_shape[0] == 7 else None
        #: the per-axis scale (action shape,): the arm's six axes, then the gripper's
        self.scales = np.full(self._action_shape, self.scale)
        if self.gripper_scale is not None:
            self.scales[6] = self.gripper_scale
        extra = {
            "base_action": spaces.Box(-1.0, 1.0, self._action_shape, np.float32),
            "tactile_features": spaces.Box(-np.inf, np.inf, (TACTILE_FEATURE_DIM,), np.float32),
        }
        if self.privileged:
            extra["privileged"] = spaces.Box(-np.inf, np.inf, (_privileged_dim(env),), np.float32)
        self.observation_space = spaces.Dict({**inner.spaces, **extra})
        self.action_space = spaces.Box(-1.0, 1.0, self._action_shape, np.float32)
        self._seed_rng = np.random.default_rng()
        self._base_action: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        observation, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._seed_rng = np.random.default_rng(seed)
        if hasattr(self.base_policy, "reset"):
            self.base_policy.reset(int(seed) if seed is not None else int(self._seed_rng.integers(2**31)))
        return self._augment(observation), info

    def step(self, residual):
        if self._base_action is None:
            raise RuntimeError("step() called before reset()")
        residual = np.asarray(residual, dtype=np.float64)
        if residual.shape != self._action_shape:
            raise ValueError(f"residual action must have shape {self._action_shape}, got {residual.shape}")
        if not np.all(np.isfinite(residual)):
            raise ValueError(f"residual action must be finite, got {residual.tolist()}")
        base_action = self._base_action
        applied = self.apply_residual(base_action, residual)
        observation, reward, terminated, truncated, info = self.env.step(applied)
        info = {**info, "base_action": base_action, "applied_action": applied}
        return self._augment(observation), reward, terminated, truncated, info

    def apply_residual(self, base_action: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """``clip(base + scales * clip(residual, -1, 1), -1, 1)`` as float32, the env's action shape."""
        correction = self.scales * np.clip(residual, -1.0, 1.0)
        return np.clip(np.asarray(base_action, np.float64) + correction, -1.0, 1.0).astype(np.float32)

    def _augment(self, observation: dict[str, np.ndarray]) -> dict[str, Any]:
        base_action = np.asarray(self.base_policy(observation), dtype=np.float32)
        if base_action.shape != self._action_shape or not np.all(np.isfinite(base_action)):
            raise ValueError(f"base_policy must return a finite {self._action_shape} action, got {base_action!r}")
        self._base_action = np.clip(base_action, -1.0, 1.0)
        augmented = {
            **observation,
            "base_action": self._base_action.copy(),
            "tactile_features": tactile_features(observation["tactile"]),
        }
        if self.privileged:
            augmented["privileged"] = _privileged_vector(self.env)
        return augmented


class StateTouchObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """The observation as one flat float32 vector for state-based RL (an MLP policy, camera off):

    ``[proprio (17), tactile_features (14), task state (privileged_state(), keys sorted, then the elapsed
    fraction of the episode)]`` — the "state" observation of ManiSkill and robosuite (object poses included),
    plus touch. The task state tells the agent where the objects are (on the insertion tasks the *planned* hole;
    its hidden ±3 mm offset is left to touch), which the VT-WAM policy must read from the camera instead, so a
    from-scratch agent on it is a baseline of what the dense reward teaches, not a deployable visuo-tactile
    policy. Its size is task dependent (``observation_space.shape``); sizing it takes
    one ``reset(seed=0)`` of ``env`` at construction (see :func:`_privileged_dim`).
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        inner = env.observation_space
        if not isinstance(inner, spaces.Dict) or "tactile" not in inner.spaces or "proprio" not in inner.spaces:
            raise ValueError("StateTouchObservation needs a Dict observation with 'tactile' and 'proprio', "
                             f"got {inner}")
        size = inner["proprio"].shape[0] + TACTILE_FEATURE_DIM + _privileged_dim(env)
        self.observation_space = spaces.Box(-np.inf, np.inf, (size,), np.float32)

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        parts = (observation["proprio"], tactile_features(observation["tactile"]), _privileged_vector(self.env))
        return np.concatenate([np.asarray(part, np.float32).ravel() for part in parts])


def make_state_touch_env(task: str, disturbance: bool = False, max_episode_steps: int | None = None) -> gym.Env:
    """``task`` (short name or id) with the camera off and the tool held (``hold_tool=True``: action
    ``Box(-1, 1, (6,))``), its observation flattened by :class:`StateTouchObservation`: the environment of
    RL from scratch (``finetune/rl_from_scratch.py``). Torch-free, so vector-env workers stay small."""
    import vtwam_gym

    kwargs = {"max_episode_steps": max_episode_steps} if max_episode_steps else {}
    env = gym.make(vtwam_gym.task_id(task), camera=False, hold_tool=True, disturbance=disturbance, **kwargs)
    return StateTouchObservation(env)
