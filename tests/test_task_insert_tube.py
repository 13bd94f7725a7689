"""InsertTube: the seated check itself, transparency, the hidden rack offset, and the expert."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from vtwam_gym.tasks.insert_tube import (
    CLEARANCE,
    HOLE_HALF,
    POSITION_ERROR,
    RACK_DEPTH,
    TUBE_ALPHA,
    InsertTubeEnv,
)


@pytest.fixture(scope="module")
def env():
    env = InsertTubeEnv(camera=False)
    yield env
    env.close()


def _place_tube_tip(env: InsertTubeEnv, lateral: tuple[float, float], depth: float) -> None:
    """Translate the held tube so its tip sits ``lateral`` (2,) [m] from the target hole's axis, ``depth`` [m]
    below its rim, and re-evaluate the task's progress (no physics step)."""
    hole = env.target_hole_pos()
    target = np.array([hole[0] + lateral[0], hole[1] + lateral[1], hole[2] - depth])
    env.data.qpos[env._tool_qadr : env._tool_qadr + 3] += target - env.tube_tip()
    mujoco.mj_kinematics(env.model, env.data)
    env.update_progress()


@pytest.mark.parametrize(
    ("lateral", "depth", "expected"),
    [
        ((0.0, 0.0), RACK_DEPTH, 1.0),  # fully seated
        ((0.0, 0.0), RACK_DEPTH - 0.003, 0.0),  # stopped 3 mm short
        ((0.0, 0.0), 0.0, 0.0),  # resting on the rim
        ((0.0, HOLE_HALF + 0.001), RACK_DEPTH, 0.0),  # deep enough but outside the target hole's footprint
    ],
)
def test_seated_check(env, lateral, depth, expected):
    env.reset(seed=0)
    _place_tube_tip(env, lateral, depth)
    assert env.score() == expected
    reported_depth, reported_lateral, _ = env.insertion_state()
    assert reported_depth == pytest.approx(depth, abs=1e-6)
    assert reported_lateral == pytest.approx(np.hypot(*lateral), abs=1e-6)


def test_tube_is_transparent_and_the_clearance_tight(env):
    assert env.model.geom_rgba[env.model.geom("tube").id, 3] == pytest.approx(TUBE_ALPHA) and TUBE_ALPHA <= 0.2
    tube_radius = env.model.geom_size[env.model.geom("tube").id, 0]
    wall = env.model.geom("rack_wall_px").id
    hole_half = env.model.geom_pos[wall, 0] - env.model.geom_size[wall, 0]
    assert hole_half - tube_radius == pytest.approx(CLEARANCE, abs=1e-9) and CLEARANCE <= 0.0005


def test_hidden_rack_offset_changes_between_seeds_and_is_not_in_the_plan(env):
    offsets = []
    for seed in (0, 1, 2):
        env.reset(seed=seed)
        offset = env.target_hole_pos() - env.privileged_state()["hole_planned_pos"]
        np.testing.assert_allclose(offset, env.rack_offset, atol=1e-12)
        assert np.all(np.abs(offset[:2]) <= POSITION_ERROR) and offset[2] == 0.0
        offsets.append(offset[:2].copy())
    assert min(np.linalg.norm(a - b) for i, a in enumerate(offsets) for b in offsets[i + 1:]) > 5e-4


def _run_expert(env: InsertTubeEnv, seed: int, tactile_feedback: bool) -> float:
    expert = env.make_expert(tactile_feedback=tactile_feedback)
    obs, info = env.reset(seed=seed)
    for _ in range(env.max_episode_steps):
        obs, _, terminated, _, info = env.step(expert(obs))
        if terminated:
            break
    return info["score"]


def test_expert_seats_the_tube_by_touch(env):
    assert _run_expert(env, seed=2, tactile_feedback=True) == 1.0


def test_open_loop_plan_fails_when_the_offset_exceeds_the_clearance(env):
    env.reset(seed=2)
    assert np.abs(env.rack_offset[:2]).max() > 2 * CLEARANCE
    assert _run_expert(env, seed=2, tactile_feedback=False) == 0.0
