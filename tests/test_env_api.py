"""The environment contract of DESIGN.md, checked on every registered task (parametrised over TASKS)."""

from __future__ import annotations

import copy
import pickle
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import vtwam_gym
from vtwam_gym.env import (
    APPROACH_BONUS_PER_EPISODE,
    APPROACH_GAP_MAX,
    CONTACT_BONUS_PER_EPISODE,
    DROP_PENALTY,
    FORCE_EXCESS_FULL_SCALE,
    PROPRIO_DIM,
    TACTILE_SHAPE,
    VIOLATION_PENALTY_PER_EPISODE,
)
from vtwam_gym.scene import ContactPair

TASKS = list(vtwam_gym.TASKS)


@pytest.fixture(scope="module", params=TASKS)
def env(request):
    env = gym.make(request.param)
    yield env
    env.close()


def test_registered_ids():
    assert all(t.startswith("VTWAM/") and t.endswith("-v0") for t in TASKS)
    assert vtwam_gym.task_id("WipeVase") == "VTWAM/WipeVase-v0"
    with pytest.raises(ValueError, match="unknown task 'NoSuchTask'; known: WipeVase, WipeBoard"):
        vtwam_gym.task_id("NoSuchTask")
    # Short names and ids map both ways.
    assert [vtwam_gym.task_id(name) for name in vtwam_gym.TASK_NAMES] == list(TASKS)
    assert [vtwam_gym.task_name(t) for t in TASKS] == list(vtwam_gym.TASK_NAMES)


def test_spaces_and_metadata(env):
    u = env.unwrapped
    assert u.metadata["render_fps"] == 30
    assert abs(u.model.opt.timestep * u.n_substeps - 1 / 30) < 1e-9
    space = env.observation_space
    assert space["wrist_rgb"].shape == (128, 128, 3) and space["wrist_rgb"].dtype == np.uint8
    assert space["tactile"].shape == TACTILE_SHAPE and space["tactile"].dtype == np.float32
    assert space["proprio"].shape == (PROPRIO_DIM,)
    assert env.action_space.shape == (7,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert u.model.camera("wrist").id >= 0
    assert isinstance(u.instruction, str) and u.instruction


def test_reset_step_info_keys(env):
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float)
    for key in ("score", "is_success", "contact", "disturbance", "physics_unstable"):
        assert key in info
    assert info["score"] in (0.0, 0.5, 1.0)
    assert info["is_success"] == (info["score"] == 1.0)
    if env.unwrapped.surface_task:
        assert 0.0 <= info["coverage"] <= 1.0
    else:
        assert info["score"] in (0.0, 1.0)


def test_same_seed_same_observations_with_disturbances(env):
    env_id = env.spec.id
    a = gym.make(env_id, disturbance=True)
    b = gym.make(env_id, disturbance=True)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (25, 7)).astype(np.float32)
    oa, ia = a.reset(seed=11)
    ob, ib = b.reset(seed=11)
    assert ia["disturbance"] == ib["disturbance"]
    for action in actions:
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])
        oa, *_ = a.step(action)
        ob, *_ = b.step(action)
    a.close()
    b.close()


def test_reused_env_reset_matches_a_fresh_env(env):
    fresh = gym.make(env.spec.id)
    env.reset(seed=2)
    for _ in range(5):
        env.step(env.action_space.sample())
    used_obs, _ = env.reset(seed=9)
    fresh_obs, _ = fresh.reset(seed=9)
    for key in fresh_obs:
        np.testing.assert_array_equal(used_obs[key], fresh_obs[key])
    fresh.close()


def test_different_seeds_differ(env):
    o1, _ = env.reset(seed=1)
    o2, _ = env.reset(seed=2)
    assert not np.array_equal(o1["proprio"], o2["proprio"])


BAD_ACTIONS = [np.zeros(6), np.zeros((7, 1)), np.full(7, np.nan), np.array([0, 0, np.inf, 0, 0, 0, 0])]


@pytest.mark.parametrize("bad", BAD_ACTIONS)
def test_bad_actions_raise_value_error(env, bad):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_huge_finite_actions_are_clipped_silently(env):
    """Finite values of any size are valid actions (clipped to ±1): no error and no numpy overflow warning,
    and the step equals the one with the clipped action."""
    huge = np.array([1e300, -1e300, 1e200, 0.0, -1e308, 1e308, 1e300])
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs_huge, *_ = env.step(huge)
    env.reset(seed=0)
    obs_clipped, *_ = env.step(np.clip(huge, -1.0, 1.0))
    np.testing.assert_array_equal(obs_huge["proprio"], obs_clipped["proprio"])


def test_unknown_options_raise_value_error(env):
    with pytest.raises(ValueError, match="unknown option"):
        gym.make(env.spec.id, no_such_option=1)
    with pytest.raises(ValueError, match="unknown option"):
        env.reset(seed=0, options={"colour": "red"})


def test_camera_off_drops_wrist_rgb(env):
    fast = gym.make(env.spec.id, camera=False)
    obs, _ = fast.reset(seed=0)
    assert "wrist_rgb" not in obs and set(obs) == {"tactile", "proprio"}
    fast.close()


def test_render_rgb_array_shows_scene_and_tactile(env):
    viewer = gym.make(env.spec.id, render_mode="rgb_array")
    viewer.reset(seed=0)
    frame = viewer.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3
    assert frame.shape[1] > frame.shape[0]  # the tactile panels sit beside the scene view
    assert frame.std() > 5
    viewer.close()


def test_unstable_physics_truncates_without_nan(env):
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    u.data.qvel[:] = 1e12  # provoke a blow-up
    obs2, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert truncated and info["physics_unstable"]
    for value in obs2.values():
        assert np.all(np.isfinite(value))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(7, np.float32))
    env.reset(seed=0)


def test_tool_is_held_by_friction_not_welded(env):
    u = env.unwrapped
    assert u.model.body_jntnum[u._tool] == 1  # a free joint
    assert u.model.neq == 0 or not any(
        u.model.body(u.model.eq_obj1id[i]).id == u._tool for i in range(u.model.neq)
    )
    obs, _ = env.reset(seed=0)
    assert obs["tactile"][2].max() > 0.05 and obs["tactile"][5].max() > 0.05  # both pads feel the grasp


def test_held_tool_survives_shaking(env):
    env.reset(seed=0)
    u = env.unwrapped
    start = u.data.xpos[u._tool] - u.data.site_xpos[u._tcp]
    for k in range(40):
        action = np.zeros(7, np.float32)
        action[k % 3] = 1.0 if (k // 3) % 2 == 0 else -1.0  # ±5 mm jerks on each axis
        action[6] = 1.0
        _, _, terminated, truncated, info = env.step(action)
        assert not info["tool_dropped"]
    end = u.data.xpos[u._tool] - u.data.site_xpos[u._tcp]
    assert np.linalg.norm(end - start) < 0.005


def test_dropping_the_tool_ends_the_episode_with_the_drop_penalty(env):
    env.reset(seed=0)
    open_and_lift = np.array([0, 0, 1, 0, 0, 0, -1], np.float32)
    for _ in range(60):
        _, reward, terminated, truncated, info = env.step(open_and_lift)
        if terminated or truncated:
            break
    assert terminated and info["tool_dropped"] and not info["is_success"]
    assert reward <= -DROP_PENALTY + 0.05  # the penalty outweighs that step's progress and contact terms


def test_contact_shaping_is_bounded_over_an_episode(env):
    u = env.unwrapped
    horizon = u.max_episode_steps
    assert u.contact_shaping(True, 0.0) * horizon == pytest.approx(CONTACT_BONUS_PER_EPISODE)
    assert u.contact_shaping(False, 3.0) * horizon == pytest.approx(-VIOLATION_PENALTY_PER_EPISODE)  # clipped
    assert u.contact_shaping(True, 0.5) * horizon == pytest.approx(
        CONTACT_BONUS_PER_EPISODE - 0.5 * VIOLATION_PENALTY_PER_EPISODE
    )
    assert u.force_violation(4.0, 5.0) == 0.0
    assert u.force_violation(5.0 + FORCE_EXCESS_FULL_SCALE / 2, 5.0) == pytest.approx(0.5)
    assert u.force_violation(100.0, 5.0) == 1.0


def test_gymnasium_env_checker(env):
    from gymnasium.utils.env_checker import check_env

    check_env(env.unwrapped, skip_render_check=True)


def test_sb3_env_checker(env):
    from stable_baselines3.common.env_checker import check_env

    check_env(env.unwrapped, warn=True)


def _reference_normal_forces(model, data, geoms_a, geoms_b) -> list[float]:
    """Normal forces of the active a–b contacts, from mj_contactForce contact by contact."""
    forces, f6 = [], np.zeros(6)
    for c in range(data.ncon):
        g1, g2 = data.contact.geom[c]
        between = (g1 in geoms_a and g2 in geoms_b) or (g2 in geoms_a and g1 in geoms_b)
        if between and data.contact.efc_address[c] >= 0:
            mujoco.mj_contactForce(model, data, c, f6)
            forces.append(f6[0])
    return forces


def test_contact_pair_reads_mujocos_contacts_once_per_step():
    env = gym.make("VTWAM/InsertPlug-v0", camera=False).unwrapped
    obs, _ = env.reset(seed=0)
    expert = env.make_expert()
    pair = env._plug_on_socket
    touching = 0
    for _ in range(120):
        obs, *_ = env.step(expert(obs))
        found = env.contacts(pair)
        assert env.contacts(pair) is found  # read once per control step
        reference = _reference_normal_forces(env.model, env.data, env._plug_geoms, env._socket_geoms)
        np.testing.assert_allclose(np.sort(found.normal_forces), np.sort(reference), atol=1e-12)
        assert found.positions.shape == (len(reference), 3)
        touching += len(found) > 0
    assert touching > 10  # the expert does touch the socket
    with pytest.raises(ValueError, match="overlap"):
        ContactPair(env.model, env._plug_geoms, env._plug_geoms[:1])
    env.close()


def test_a_copied_env_steps_its_own_state_never_the_original():
    """The env keeps views of its MjData's arrays (data_arrays, the controller's and the sensor's): a copy or an
    unpickled env must view its own MjData, not write into the original's."""
    env = gym.make("VTWAM/WipeVase-v0", camera=False).unwrapped
    obs, _ = env.reset(seed=0)
    for twin in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        qpos, kin_qpos = env.data.qpos.copy(), env.controller._kin.qpos.copy()
        for name in ("qpos", "ctrl", "site_xpos", "mocap_pos"):
            assert np.shares_memory(getattr(twin.data_arrays, name), getattr(twin.data, name)), name
            assert not np.shares_memory(getattr(twin.data_arrays, name), getattr(env.data, name)), name
        assert np.shares_memory(twin.data_arrays.warning_number, twin.data.warning.number)
        twin._model_arrays.opt.disableflags |= 1  # the copy's model options, not the original's
        assert twin.model.opt.disableflags & 1 and not env.model.opt.disableflags & 1
        twin._model_arrays.opt.disableflags &= ~1
        twin_obs = obs
        for _ in range(5):
            twin_obs, *_ = twin.step(np.array([1.0, 0, -1.0, 0, 0, 0, 1.0]))
        np.testing.assert_array_equal(env.data.qpos, qpos)  # the original did not move
        np.testing.assert_array_equal(env.controller._kin.qpos, kin_qpos)
        assert np.abs(twin.data.qpos - qpos).max() > 1e-4  # the copy did
        # and its observation is of its own state: the same as the original stepped the same way
    reference = copy.deepcopy(env)
    for _ in range(5):
        expected, *_ = reference.step(np.array([1.0, 0, -1.0, 0, 0, 0, 1.0]))
    np.testing.assert_array_equal(twin_obs["proprio"], expected["proprio"])
    np.testing.assert_array_equal(twin_obs["tactile"], expected["tactile"])


def test_each_observation_is_new_arrays_that_a_user_may_change():
    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        previous = obs
        previous["tactile"][:] = 99.0  # e.g. normalised in place by the user's pipeline
        previous["proprio"][:] = 99.0
        obs, _, _, _, info = env.step(np.array([0.0, 0, 0, 0, 0, 0, 1.0]))
        for key in ("tactile", "proprio"):
            assert not np.shares_memory(obs[key], previous[key])
            assert np.abs(obs[key]).max() < 10.0, key  # the env's state did not take the user's edit
        assert info["contact"]  # the sponge is held: read from the env's own field
    env.close()


def test_proprio_follows_its_layout():
    from vtwam_gym.control import rotation_6d

    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.array([0.5, -0.5, 0.2, 0.3, 0, -0.2, 1.0]))
    d, tcp = u.data, u.model.site("tcp").id
    fingers = [u.model.joint(n).qposadr[0] for n in ("left_finger", "right_finger")]
    arm = [u.model.joint(f"joint{i}").qposadr[0] for i in range(1, 8)]
    expected = np.concatenate([d.site_xpos[tcp], rotation_6d(d.site_xmat[tcp].reshape(3, 3)),
                               [d.qpos[fingers].sum()], d.qpos[arm]]).astype(np.float32)
    np.testing.assert_array_equal(obs["proprio"], expected)
    mat = d.site_xmat[tcp].reshape(3, 3)
    np.testing.assert_array_equal(rotation_6d(mat), np.concatenate([mat[:, 0], mat[:, 1]]))  # two columns
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_hold_tool_drops_the_gripper_command_and_keeps_the_tool(task):
    held = gym.make(task, camera=False, hold_tool=True)
    plain = gym.make(task, camera=False)
    assert held.action_space == gym.spaces.Box(-1.0, 1.0, (6,), np.float32)
    assert plain.action_space.shape == (7,)  # the default stays the paper's
    held.reset(seed=0)
    with pytest.raises(ValueError, match="hold_tool"):
        held.step(np.zeros(7, np.float32))
    # The held tool is the 7-D space with the gripper closed (+1): the same seed steps bit for bit alike.
    rng = np.random.default_rng(0)
    held_obs, _ = held.reset(seed=3)
    plain_obs, _ = plain.reset(seed=3)
    for _ in range(15):
        arm = rng.uniform(-1, 1, 6).astype(np.float32)
        held_obs, held_reward, *_ = held.step(arm)
        plain_obs, plain_reward, *_ = plain.step(np.append(arm, np.float32(1.0)))
        assert held_reward == plain_reward
        assert all(np.array_equal(held_obs[k], plain_obs[k]) for k in plain_obs)
    # A uniformly random policy keeps the tool for the whole horizon (in the 7-D space it drops it in ~4 steps).
    held.action_space.seed(1)
    held.reset(seed=1)
    steps = 0
    while True:
        _, _, terminated, truncated, info = held.step(held.action_space.sample())
        steps += 1
        if terminated or truncated:
            break
    assert steps == held.unwrapped.max_episode_steps and not info["tool_dropped"]
    held.close()
    plain.close()


def test_experts_act_in_the_held_tool_space():
    env = gym.make("VTWAM/WipeBoard-v0", camera=False, hold_tool=True)
    expert = vtwam_gym.make_expert(env)
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        action = expert(obs)
        assert action.shape == (6,) and action.dtype == np.float32
        obs, *_ = env.step(action)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_approach_term_pays_for_closing_the_gap_and_charges_for_opening_it(task):
    """Out of contact the reward is the approach term alone: descending toward the object earns
    ``0.25 · Δgap / start gap`` a step, rising costs the same, and the episode's approach terms telescope."""
    env = gym.make(task, camera=False, hold_tool=True)
    env.reset(seed=2)
    base = env.unwrapped
    start = base.approach_gap()
    assert 0.03 < start < APPROACH_GAP_MAX  # every task starts well above its object
    down, up = np.array([0, 0, -0.5, 0, 0, 0], np.float32), np.array([0, 0, 0.5, 0, 0, 0], np.float32)
    total, gap = 0.0, start
    for action in [down] * 6 + [up] * 3:
        _, reward, *_ = env.step(action)
        now = base.approach_gap()
        assert now > 0.005 and base.contact_force() == 0.0  # still out of contact: no progress or contact terms
        expected = APPROACH_BONUS_PER_EPISODE * (min(gap, start) - min(now, start)) / start
        assert reward == pytest.approx(expected, abs=1e-9)
        total, gap = total + reward, now
    assert total > 0 and gap < start  # it went down further than up
    assert total == pytest.approx(APPROACH_BONUS_PER_EPISODE * (1 - gap / start), abs=1e-9)
    env.close()
