"""SwipeCard: the swipe check itself, the hidden reader pose, the tactile roll cue and the expert."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from vtwam_gym.env import DOWN
from vtwam_gym.experts import action_toward
from vtwam_gym.tasks.swipe_card import (
    CARD_BOTTOM,
    CARD_HEIGHT,
    CARD_WIDTH,
    HIDDEN,
    NOMINAL,
    READ_BAND,
    SLOT_DEPTH,
    SLOT_LENGTH,
    SwipeCardEnv,
    card_tilt,
)

FULL_TRAVEL = (SLOT_LENGTH - CARD_WIDTH) / 2  # card-centre position [m] at which its edge spans a slot end


@pytest.fixture(scope="module")
def env():
    env = SwipeCardEnv(camera=False)
    yield env
    env.close()


def place_card(env: SwipeCardEnv, s: float, lateral: float = 0.0, above_floor: float = 0.0005) -> None:
    """Teleport the card upright into the slot frame: centre at ``s`` along the slot, ``lateral`` across it,
    its edge ``above_floor`` [m] over the floor; then update the swipe progress."""
    origin, rot = env.reader_pose()
    centre = origin + rot @ np.array([s, lateral, -SLOT_DEPTH + above_floor + CARD_HEIGHT / 2])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (rot @ DOWN).reshape(-1))
    # The tool body's origin sits CARD_CENTRE above the card's centre along its own (downward) z axis.
    tool_origin = centre - (rot @ DOWN) @ np.array([0.0, 0.0, CARD_BOTTOM - CARD_HEIGHT / 2])
    adr = env._tool_qadr
    env.data.qpos[adr : adr + 3] = tool_origin
    env.data.qpos[adr + 3 : adr + 7] = quat
    mujoco.mj_kinematics(env.model, env.data)
    env.update_progress()


def sweep(env: SwipeCardEnv, start: float, stop: float, **kwargs) -> None:
    for s in np.arange(start, stop + 1e-9, 0.001):
        place_card(env, s, **kwargs)


def test_full_swipe_on_the_floor_scores_one(env):
    env.reset(seed=0)
    sweep(env, -FULL_TRAVEL, FULL_TRAVEL)
    assert env.score() == 1.0 and env.progress == 1.0


def test_swipe_stopped_3mm_short_scores_zero(env):
    env.reset(seed=0)
    sweep(env, -FULL_TRAVEL, FULL_TRAVEL - 0.003)
    assert env.score() == 0.0
    assert 0.9 < env.progress < 1.0


def test_half_swipe_gives_half_progress(env):
    env.reset(seed=0)
    sweep(env, -FULL_TRAVEL, -CARD_WIDTH / 2)  # the card's leading end reaches the slot's middle
    assert env.progress == pytest.approx(0.5, abs=0.03)
    assert env.score() == 0.0


def test_card_above_the_read_band_does_not_count(env):
    env.reset(seed=0)
    sweep(env, -FULL_TRAVEL, FULL_TRAVEL, above_floor=READ_BAND + 0.001)
    assert env.progress == 0.0 and env.score() == 0.0


def test_card_outside_the_slot_does_not_count(env):
    env.reset(seed=0)
    sweep(env, -FULL_TRAVEL, FULL_TRAVEL, lateral=0.004, above_floor=SLOT_DEPTH + 0.001)  # riding on a wall top
    assert env.progress == 0.0


def test_hidden_reader_pose_changes_between_seeds(env):
    hidden, poses = [], []
    for seed in range(6):
        env.reset(seed=seed)
        hidden.append([env.hidden[k] for k in ("lateral", "along", "top", "yaw")])
        poses.append(env.reader_pose()[0])
    hidden = np.array(hidden)
    limits = np.array([HIDDEN[k] for k in ("lateral", "along", "top", "yaw")])
    assert np.all(np.abs(hidden) <= limits)
    assert np.all(np.ptp(hidden, axis=0) > 0.5 * limits)  # each parameter spreads over its range
    assert np.ptp(np.array(poses)[:, 1]) > 0.002  # the slot moves by millimetres across the slot
    assert np.ptp(np.array(poses)[:, 2]) > 0.002  # and in height


def test_card_pressing_a_wall_rolls_in_the_grip(env):
    """The steering cue: a card pushed across the slot rolls, and the sign says which wall it presses on."""
    env.reset(seed=0)
    reader = env._reader_mocap
    env.data.mocap_pos[reader] = [NOMINAL["x"], NOMINAL["y"], NOMINAL["top"]]
    env.data.mocap_quat[reader] = [1.0, 0.0, 0.0, 0.0]
    edge_in_slot = NOMINAL["top"] - SLOT_DEPTH + 0.004  # 4 mm above the floor: in the slot, clear of it
    obs = None
    for height, steps in ((0.02, 45), (0.0, 25)):  # above the slot, then straight down into it
        target = np.array([NOMINAL["x"], NOMINAL["y"], edge_in_slot + CARD_BOTTOM + height])
        for _ in range(steps):
            obs, *_ = env.step(action_toward(env, target, DOWN))
    assert env.contact_force() < 0.5  # centred: the walls barely touch the card
    centred = card_tilt(obs["tactile"])
    tilts = {}
    for dy in (0.002, -0.002):
        target = np.array([NOMINAL["x"], dy, edge_in_slot + CARD_BOTTOM])
        for _ in range(12):
            obs, *_ = env.step(action_toward(env, target, DOWN))
        tilts[dy] = card_tilt(obs["tactile"])
    assert abs(centred) < 0.2
    assert tilts[0.002] > 1.0 and tilts[-0.002] < -1.0


def test_expert_swipes_and_open_loop_misses_a_low_reader():
    env = SwipeCardEnv(camera=False)
    results = {}
    for feedback in (True, False):
        expert = env.make_expert(tactile_feedback=feedback)
        obs, info = env.reset(seed=0)
        assert env.hidden["top"] < -0.003  # seed 0's reader sits 3.7 mm low: the nominal plan hovers
        for _ in range(env.max_episode_steps):
            obs, _, terminated, truncated, info = env.step(expert(obs))
            if terminated or truncated:
                break
        results[feedback] = info
    env.close()
    assert results[True]["is_success"] and results[True]["score"] == 1.0
    assert not results[True]["tool_dropped"]
    assert results[False]["score"] == 0.0
    assert math.isfinite(results[True]["contact_force"])
