"""The Cartesian controller on the real robot model: accurate free-space moves, documented limits."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import vtwam_gym  # noqa: F401  (registers the tasks)
from vtwam_gym.control import CartesianController, ControllerLimits, _axis_angle_to_mat, _rotation_error
from vtwam_gym.robot import XARM7_JOINT_LIMITS, XARM7_MDH


@pytest.fixture(scope="module")
def env():
    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    yield env
    env.close()


def _tcp(env):
    u = env.unwrapped
    return u.data.site_xpos[u._tcp].copy(), u.data.site_xmat[u._tcp].reshape(3, 3).copy()


def _hold(env, steps):
    for _ in range(steps):
        env.step(np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_one_centimetre_move_lands_within_a_millimetre(env, axis):
    env.reset(seed=0)
    _hold(env, 10)
    start_pos, start_mat = _tcp(env)
    action = np.zeros(7, np.float32)
    action[axis] = 1.0  # 5 mm per step
    action[6] = 1.0
    for _ in range(2):
        env.step(action)
    _hold(env, 15)
    end_pos, end_mat = _tcp(env)
    moved = end_pos - start_pos
    assert abs(moved[axis] - 0.01) < 0.001
    others = np.delete(moved, axis)
    assert np.all(np.abs(others) < 0.001)
    assert np.degrees(np.linalg.norm(_rotation_error(end_mat, start_mat))) < 0.5


def test_rotation_command_turns_about_the_requested_axis(env):
    env.reset(seed=0)
    _hold(env, 10)
    _, start_mat = _tcp(env)
    for _ in range(4):
        env.step(np.array([0, 0, 0, 0, 0, 1.0, 1.0], np.float32))  # 0.05 rad per step about world z
    _hold(env, 15)
    _, end_mat = _tcp(env)
    turned = _rotation_error(end_mat, start_mat)
    np.testing.assert_allclose(turned, [0.0, 0.0, 0.2], atol=0.01)


def test_per_step_limits_and_lead_clamp(env):
    env.reset(seed=0)
    u = env.unwrapped
    lim = u.controller.limits
    before = u.controller.target_pos.copy()
    env.step(np.array([1, -1, 0, 0, 0, 0, 1], np.float32) * 5)  # out-of-range values are clipped to ±1
    after = u.controller.target_pos
    np.testing.assert_allclose(after - before, [lim.max_delta_pos, -lim.max_delta_pos, 0], atol=1e-9)
    for _ in range(30):  # push down into the vase: the command may not lead the arm by more than max_lead
        env.step(np.array([0, 0, -1, 0, 0, 0, 1], np.float32))
        tcp, _ = _tcp(env)
        assert np.linalg.norm(u.controller.target_pos - tcp) <= lim.max_lead + 1e-9


def test_published_xarm7_parameters():
    d = [row[2] for row in XARM7_MDH]
    a = [row[0] for row in XARM7_MDH]
    assert d == [0.267, 0.0, 0.293, 0.0, 0.3425, 0.0, 0.097]
    assert a == [0.0, 0.0, 0.0, 0.0525, 0.0775, 0.0, 0.076]
    assert XARM7_JOINT_LIMITS[1] == (-2.059, 2.0944) and XARM7_JOINT_LIMITS[3] == (-0.19198, 3.927)
    assert ControllerLimits().max_delta_pos == 0.005


def test_axis_angle_round_trip():
    rotvec = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(_rotation_error(_axis_angle_to_mat(rotvec), np.eye(3)), rotvec, atol=1e-9)


def test_arm_links_never_collide_with_each_other(env):
    """Overlapping link capsules must not fight the servos (a self-collision once cost kilonewtons)."""
    env.reset(seed=0)
    u = env.unwrapped
    arm_bodies = {u.model.body(f"link{i}").id for i in range(1, 8)} | {u.model.body("base").id,
                                                                       u.model.body("gripper").id}
    rng = np.random.default_rng(0)
    for _ in range(40):
        action = np.concatenate([rng.uniform(-1, 1, 6), [1.0]]).astype(np.float32)
        env.step(action)
        for c in range(u.data.ncon):
            b1, b2 = (u.model.geom_bodyid[g] for g in u.data.contact.geom[c])
            assert not (b1 in arm_bodies and b2 in arm_bodies)


def test_command_action_is_the_command_of_the_scaled_and_clipped_action(env):
    """An action's arm part is its entries clipped to [-1, 1] times the per-step limits; a delta beyond a limit
    moves the commanded pose exactly as far as the limit does."""
    env.reset(seed=3)
    controller = env.unwrapped.controller
    lim = controller.limits
    measured = env.unwrapped.data.site_xpos[env.unwrapped._tcp].copy()
    state = (controller.target_pos.copy(), controller.target_mat.copy(), controller.q_target.copy())

    def run(method, *args):
        controller.target_pos, controller.target_mat, controller.q_target = (x.copy() for x in state)
        return method(*args)

    rng = np.random.default_rng(0)
    for _ in range(20):
        action = rng.uniform(-1.5, 1.5, 7)
        arm = np.clip(action[:6], -1.0, 1.0)
        np.testing.assert_array_equal(
            run(controller.command_action, action, measured),
            run(controller.command, arm[:3] * lim.max_delta_pos, arm[3:] * lim.max_delta_rot, measured))
    too_far = np.array([3 * lim.max_delta_pos, 0.0, 0.0])
    at_limit = run(controller.command, too_far / 3, np.zeros(3), measured)
    np.testing.assert_array_equal(run(controller.command, too_far, np.zeros(3), measured), at_limit)
    assert not np.array_equal(at_limit, run(controller.command, too_far / 6, np.zeros(3), measured))


@pytest.mark.parametrize("bad", [{"damping": 0.0}, {"damping": float("nan")}, {"iterations": 0}])
def test_controller_refuses_settings_its_solve_cannot_take(env, bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        CartesianController(env.unwrapped.model, **bad)


def test_rotation_below_the_threshold_leaves_the_commanded_orientation_as_it_is(env):
    env.reset(seed=0)
    controller = env.unwrapped.controller
    measured = env.unwrapped.data.site_xpos[env.unwrapped._tcp].copy()
    before = controller.target_mat.copy()
    controller.command(np.zeros(3), np.array([1e-13, 0.0, 0.0]), measured)
    np.testing.assert_array_equal(controller.target_mat, before)
    controller.command(np.zeros(3), np.array([1e-6, 0.0, 0.0]), measured)
    assert not np.array_equal(controller.target_mat, before)
    np.testing.assert_allclose(controller.target_mat, _axis_angle_to_mat(np.array([1e-6, 0.0, 0.0])) @ before)
