"""An episode is a function of its seed alone: a reused environment's ``reset(seed=s)`` gives, bit for bit, the
episode a fresh environment's ``reset(seed=s)`` gives, whatever episodes ran before it.

Each test builds two environments of a task (disturbances on: they scale friction and contact softness, move a
mocap body, push the tool and add sensor noise).  The *used* one first runs other episodes: a disturbed one
chosen to carry every disturbance kind its task has, run with the expert until its shift and push have
fired; an undisturbed one driven by random actions; and one cut off in the middle of its shift (mocap moved,
force applied).  Then both run ``reset(seed=s)`` and the same expert, and everything they return is compared
bit for bit: observations, rewards, termination flags and infos (the disturbance plan and what it applied
included), and, right after the reset, every array of the MjModel and the MjData (the simulator's whole
state: what tasks and disturbances change in the model, mocap poses, applied forces, warm starts), the
controller's commanded pose and posture target, and the sensor's per-episode draws.
"""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import vtwam_gym

SEED = 5  # the compared episode (disturbed on every task: friction, softness, noise or an early push)
FAST_STEPS = 40
SLOW_STEPS = 400  # whole episodes (the longest task is 400 steps): past every shift and push window
HISTORY_SEEDS = range(100, 300)  # candidates for the disturbed history episode
MJDATA_SKIP = ("timer",)  # wall-clock profiling, not state
# The constraint Jacobian's sparse-structure arrays, which MuJoCo fills only for a sparse Jacobian: with the
# dense one these tasks use (nv = 15) they are unwritten arena memory, whatever an earlier step left there.
SPARSE_JACOBIAN_PREFIXES = ("efc_J_", "efc_JT_")


def _bits(value):
    """``value`` in a form whose equality is bit-for-bit equality (arrays by dtype, shape and bytes; floats by
    their hex form), nested dicts and sequences kept as such so that a failure shows where they differ."""
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, (float, np.floating)):
        return float(value).hex()
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, dict):
        return {key: _bits(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_bits(item) for item in value]
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"no bit-for-bit form for {type(value).__name__}")


def _struct_arrays(struct, skip=()) -> dict[str, np.ndarray]:
    """Copies of every numpy array attribute of a MuJoCo struct (MjModel, MjData, MjOption)."""
    arrays = {}
    for name in dir(struct):
        if name.startswith("_") or name in skip:
            continue
        value = getattr(struct, name)
        if isinstance(value, np.ndarray):
            arrays[name] = value.copy()
    return arrays


def _data_state(model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
    arrays = _struct_arrays(data, skip=MJDATA_SKIP)
    if not mujoco.mj_isSparse(model):
        arrays = {name: value for name, value in arrays.items() if not name.startswith(SPARSE_JACOBIAN_PREFIXES)}
    return arrays


def _model_state(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    arrays = _struct_arrays(model)
    arrays.update({f"opt.{name}": np.asarray(value) for name, value in _option_values(model.opt).items()})
    return arrays


def _option_values(option) -> dict:
    values = {}
    for name in dir(option):
        if not name.startswith("_"):
            value = getattr(option, name)
            if isinstance(value, (int, float, np.ndarray)):
                values[name] = np.array(value, copy=True)
    return values


def _reset_state(env: gym.Env) -> dict:
    """Everything an episode starts from, right after a reset."""
    base = env.unwrapped
    controller, xense = base.controller, base.xense
    return {
        "model": _model_state(base.model),
        "data": _data_state(base.model, base.data),
        "data.time": base.data.time,
        "ncon": base.data.ncon,
        "warnings": [warning.number for warning in base.data.warning],
        "controller": {name: np.asarray(getattr(controller, name), dtype=float)
                       for name in ("q_target", "rest_qpos", "target_pos", "target_mat")},
        "controller_kin_qpos": controller._kin.qpos.copy(),
        "sensor": {"gain": xense._gain, "bias": xense._bias, "alive": xense._alive,
                   "history": [r.deformation for r in xense._history], "latency": xense._history.maxlen,
                   "config": repr(xense.config)},
        "plan": base.plan.as_info(),
    }


def _episode(env: gym.Env, seed: int, steps: int, options: dict | None = None) -> tuple[dict, list]:
    """``reset(seed)`` then up to ``steps`` expert steps: (the reset's state, the per-step records)."""
    obs, info = env.reset(seed=seed, options=options)
    state = _reset_state(env)
    expert = vtwam_gym.make_expert(env, tactile_feedback=True)
    records = [{"obs": obs, "info": info}]
    for _ in range(steps):
        action = np.asarray(expert(obs), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        records.append({"action": action, "obs": obs, "reward": reward, "terminated": terminated,
                        "truncated": truncated, "info": info})
        if terminated or truncated:
            break
    return state, records


def _assert_same_state(used: dict, fresh: dict) -> None:
    for group in ("model", "data"):
        assert used[group].keys() == fresh[group].keys()
        differing = [name for name in fresh[group] if _bits(used[group][name]) != _bits(fresh[group][name])]
        assert not differing, f"after reset, the reused env's {group} differs from a fresh env's in {differing}"
    for key in fresh:
        if key not in ("model", "data"):
            assert _bits(used[key]) == _bits(fresh[key]), f"after reset, {key} differs"


def _assert_same_records(used: list, fresh: list) -> None:
    assert len(used) == len(fresh), f"episode lengths differ: {len(used) - 1} vs {len(fresh) - 1} steps"
    for step, (a, b) in enumerate(zip(used, fresh, strict=True)):
        for key in b:
            assert _bits(a[key]) == _bits(b[key]), f"step {step}: {key} differs from a fresh env's"


def _fully_disturbed_seed(env: gym.Env) -> int:
    """The first history seed whose plan has every disturbance kind the task has."""
    spec = env.unwrapped.disturbances
    for seed in HISTORY_SEEDS:
        env.reset(seed=seed, options={"disturbance": True})
        plan = env.unwrapped.plan
        if ((spec.shift is None or plan.shift_body is not None) and (spec.push is None or plan.push_body is not None)
                and plan.friction_scale != 1.0 and plan.softness_scale != 1.0 and plan.sensor_noise_mm > 0):
            return seed
    raise AssertionError(f"none of the seeds {HISTORY_SEEDS} draws every disturbance")


def _run_history(env: gym.Env) -> int:
    """Other episodes on a new ``env``: disturbed until its events have fired, undisturbed with random actions,
    and one stopped mid-shift.  Checks that they changed what a reset must restore; returns the disturbed
    episode's seed."""
    base = env.unwrapped
    nominal = _model_state(base.model)

    # 1. every disturbance kind of the task, run with the expert until the shift and push have fired
    seed = _fully_disturbed_seed(env)
    obs, _ = env.reset(seed=seed, options={"disturbance": True})
    plan = base.plan
    assert not np.array_equal(base.model.geom_friction, nominal["geom_friction"])  # friction scaled
    expert = vtwam_gym.make_expert(env)
    last_event = max(plan.shift_step + plan.shift_duration, plan.push_step + plan.push_duration)
    for _ in range(last_event + 2):
        obs, _, terminated, truncated, _ = env.step(expert(obs))
        if terminated or truncated:
            break
    fired = {"shift_started": plan.shift_body is not None, "push_started": plan.push_body is not None}
    assert {key: bool(plan.applied.get(key)) for key in fired} == fired, "the history's events did not all fire"

    # 2. undisturbed, random actions (the arm and its IK far from the expert's postures)
    env.reset(seed=seed + 1, options={"disturbance": False})
    rng = np.random.default_rng(seed)
    for _ in range(30):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
        if terminated or truncated:
            break

    # 3. disturbed, cut off in the middle of its shift (mocap moved) or push (force applied)
    obs, _ = env.reset(seed=seed, options={"disturbance": True})
    plan, expert = base.plan, vtwam_gym.make_expert(env)
    stop = plan.shift_step + 2 if plan.shift_body is not None else plan.push_step + 2
    for _ in range(max(stop, 1)):
        obs, _, terminated, truncated, _ = env.step(expert(obs))
        if terminated or truncated:
            break
    changed = [name for name, value in _model_state(base.model).items() if not np.array_equal(value, nominal[name])]
    assert changed, "the history episodes left the model as built: nothing for a reset to restore"
    return seed


def _compare(task: str, steps: int, camera: bool, also_the_history_seed: bool = False) -> None:
    """A fresh env's episode ``SEED`` against the same seed on an env that ran :func:`_run_history` first (and,
    with ``also_the_history_seed``, the history's fully disturbed seed against a fresh env's, whole episodes
    in which its shift and push fire)."""
    fresh = gym.make(task, camera=camera, disturbance=True)
    used = gym.make(task, camera=camera, disturbance=True)
    try:
        # A fresh env's first reset: the same episode as the reused env's after the history.
        fresh_state, fresh_records = _episode(fresh, SEED, steps)
        assert fresh_state["plan"]["active"], "the compared episode should be disturbed"
        history_seed = _run_history(used)
        used_state, used_records = _episode(used, SEED, steps)
        _assert_same_state(used_state, fresh_state)
        _assert_same_records(used_records, fresh_records)
        # ... and the fresh env's own second reset too (its first reset is not special either).
        again_state, again_records = _episode(fresh, SEED, steps)
        _assert_same_state(again_state, fresh_state)
        _assert_same_records(again_records, fresh_records)
        if also_the_history_seed:
            used_state, used_records = _episode(used, history_seed, steps, options={"disturbance": True})
            other = gym.make(task, camera=camera, disturbance=True)
            try:
                other_state, other_records = _episode(other, history_seed, steps, options={"disturbance": True})
            finally:
                other.close()
            applied = other_records[-1]["info"]["disturbance"]
            assert applied.get("shift_started", False) == (applied["shift_body"] is not None)
            assert applied.get("push_started", False) == (applied["push_body"] is not None)
            _assert_same_state(used_state, other_state)
            _assert_same_records(used_records, other_records)
    finally:
        fresh.close()
        used.close()


@pytest.mark.parametrize("task", vtwam_gym.TASKS)
def test_reused_env_episode_equals_a_fresh_envs(task):
    _compare(task, FAST_STEPS, camera=False)


@pytest.mark.slow
@pytest.mark.parametrize("task", vtwam_gym.TASKS)
def test_reused_env_long_episode_with_camera_equals_a_fresh_envs(task):
    _compare(task, SLOW_STEPS, camera=True, also_the_history_seed=True)


def test_bits_tells_apart_what_equality_would_not():
    assert _bits(np.zeros(2)) != _bits(-np.zeros(2))  # signed zero
    assert _bits(0.0) != _bits(-0.0)
    assert _bits(np.zeros(2, np.float32)) != _bits(np.zeros(2, np.float64))
    assert _bits({"a": [1.0, math.nextafter(1.0, 2.0)]}) != _bits({"a": [1.0, 1.0]})
