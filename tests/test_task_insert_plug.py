"""InsertPlug: the seated check itself, the hidden socket offset, and the expert closed and open loop."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from vtwam_gym.tasks.insert_plug import (
    CLEARANCE,
    HOLE_HALF,
    POSITION_ERROR,
    SOCKET_DEPTH,
    InsertPlugEnv,
)


@pytest.fixture(scope="module")
def env():
    env = InsertPlugEnv(camera=False)
    yield env
    env.close()


def _place_pin_tip(env: InsertPlugEnv, lateral: tuple[float, float], depth: float) -> None:
    """Translate the held plug so its pin tip sits ``lateral`` (2,) [m] from the hole axis, ``depth`` [m] below
    the socket face, and re-evaluate the task's progress (no physics step)."""
    socket = env.data.mocap_pos[env._socket_mocap]
    target = np.array([socket[0] + lateral[0], socket[1] + lateral[1], socket[2] - depth])
    env.data.qpos[env._tool_qadr : env._tool_qadr + 3] += target - env.pin_tip()
    mujoco.mj_kinematics(env.model, env.data)
    env.update_progress()


@pytest.mark.parametrize(
    ("lateral", "depth", "expected"),
    [
        ((0.0, 0.0), SOCKET_DEPTH, 1.0),  # fully seated
        ((0.0, 0.0), 0.95 * SOCKET_DEPTH + 1e-5, 1.0),  # just past the 95 % line
        ((0.0, 0.0), SOCKET_DEPTH - 0.003, 0.0),  # stopped 3 mm short
        ((0.0, 0.0), 0.0, 0.0),  # resting on the face
        ((HOLE_HALF[0] + 0.001, 0.0), SOCKET_DEPTH, 0.0),  # deep enough but outside the hole's footprint
    ],
)
def test_seated_check(env, lateral, depth, expected):
    env.reset(seed=0)
    _place_pin_tip(env, lateral, depth)
    assert env.score() == expected
    reported_depth, reported_lateral, _ = env.insertion_state()
    assert reported_depth == pytest.approx(depth, abs=1e-6)
    assert reported_lateral == pytest.approx(np.hypot(*lateral), abs=1e-6)


def test_clearance_is_sub_millimetre(env):
    env.reset(seed=0)
    pin_half = env.model.geom_size[env.model.geom("plug_pin").id, :2]
    wall_px = env.model.geom("socket_wall_px").id
    wall_py = env.model.geom("socket_wall_py").id
    hole_x = env.model.geom_pos[wall_px, 0] - env.model.geom_size[wall_px, 0]
    hole_y = env.model.geom_pos[wall_py, 1] - env.model.geom_size[wall_py, 1]
    clearance = np.array([hole_x, hole_y]) - pin_half
    np.testing.assert_allclose(clearance, CLEARANCE, atol=1e-9)
    assert 2 * CLEARANCE <= 0.001  # total clearance ≤ 1 mm


def test_hidden_socket_offset_changes_between_seeds_and_is_not_in_the_plan(env):
    offsets = []
    for seed in (0, 1, 2):
        env.reset(seed=seed)
        state = env.privileged_state()
        true_pos = env.data.mocap_pos[env._socket_mocap]
        offset = true_pos - state["hole_planned_pos"]
        np.testing.assert_allclose(offset, env.socket_offset, atol=1e-12)
        assert np.all(np.abs(offset[:2]) <= POSITION_ERROR) and offset[2] == 0.0
        offsets.append(offset[:2].copy())
    assert min(np.linalg.norm(a - b) for i, a in enumerate(offsets) for b in offsets[i + 1:]) > 5e-4


def _run_expert(env: InsertPlugEnv, seed: int, tactile_feedback: bool) -> tuple[float, int]:
    expert = env.make_expert(tactile_feedback=tactile_feedback)
    obs, info = env.reset(seed=seed)
    steps = 0
    while steps < env.max_episode_steps:
        obs, _, terminated, _, info = env.step(expert(obs))
        steps += 1
        if terminated:
            break
    return info["score"], steps


def test_expert_seats_the_plug_by_touch(env):
    score, steps = _run_expert(env, seed=0, tactile_feedback=True)
    assert score == 1.0 and steps < env.max_episode_steps


def test_open_loop_plan_fails_when_the_offset_exceeds_the_clearance(env):
    env.reset(seed=0)
    assert np.abs(env.socket_offset[:2]).max() > 2 * CLEARANCE  # this seed's socket is off the plan
    score, _ = _run_expert(env, seed=0, tactile_feedback=False)
    assert score == 0.0
