"""WipeBoard: the coverage check (force band, wipe radius, the paper's score), the hidden height and tilt, and
the expert on one nominal seed."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from task_probes import update_progress_touching

import vtwam_gym
from vtwam_gym.env import DOWN
from vtwam_gym.experts import action_toward
from vtwam_gym.tasks import wipe_board
from vtwam_gym.tasks.wipe_board import N_U, N_V, WIPE_FORCE_BAND, WIPE_RADIUS, WipeBoardEnv


@pytest.fixture(scope="module")
def env():
    env = WipeBoardEnv(camera=False)
    env.reset(seed=0)
    yield env
    env.close()


def _wipe_with(env: WipeBoardEnv, monkeypatch, contacts: list) -> None:
    """Run the env's progress update as if the eraser touched the board at ``contacts`` [(pos, force)]."""
    update_progress_touching(env, monkeypatch, "_felt_board_contacts", contacts)


def test_force_inside_band_wipes_the_cell_under_the_contact(env, monkeypatch):
    env.reset(seed=0)
    cells = env.cells_world()
    _wipe_with(env, monkeypatch, [(cells[7], 5.0)])
    assert np.flatnonzero(env.cells.done).tolist() == [7]
    assert env.model.geom_rgba[env._ink[7], 3] == 0.0  # the ink vanishes from the camera
    assert env.model.geom_rgba[env._ink[8], 3] == 1.0


@pytest.mark.parametrize("force", [WIPE_FORCE_BAND[0] - 0.5, WIPE_FORCE_BAND[1] + 0.5])
def test_force_outside_band_wipes_nothing(env, monkeypatch, force):
    env.reset(seed=0)
    _wipe_with(env, monkeypatch, [(env.cells_world()[7], force)])
    assert not env.cells.done.any()


def test_wipe_radius_is_a_distance_on_the_board(env, monkeypatch):
    env.reset(seed=0)
    cells = env.cells_world()
    outward = (cells[0] - cells[1]) / np.linalg.norm(cells[0] - cells[1])  # away from the stroke's other cells
    _wipe_with(env, monkeypatch, [(cells[0] + (WIPE_RADIUS + 0.001) * outward, 5.0)])
    assert not env.cells.done.any()
    _wipe_with(env, monkeypatch, [(cells[0] + (WIPE_RADIUS - 0.001) * outward, 5.0)])
    assert env.cells.done[0] and env.cells.done.sum() == 1


def test_score_by_coverage(env):
    env.reset(seed=0)
    n = N_U * N_V
    env.cells.mark_done(np.arange(n) < n // 2)  # exactly half: not "more than half"
    assert env.coverage == 0.5 and env.score() == 0.0
    env.cells.mark_done(np.arange(n) == n // 2)
    assert env.score() == 0.5
    env.cells.mark_done(np.ones(n, bool))
    assert env.coverage == 1.0 and env.score() == 1.0
    env.reset(seed=0)
    assert env.coverage == 0.0 and env.score() == 0.0  # progress resets


def test_hidden_height_and_tilt_change_between_seeds(env):
    poses = []
    for seed in (1, 2):
        env.reset(seed=seed)
        state = env.privileged_state()
        poses.append((state["board_pos"][2], env.board_tilt))
    (z1, tilt1), (z2, tilt2) = poses
    assert abs(z1 - z2) > 1e-3
    assert np.max(np.abs(np.subtract(tilt1, tilt2))) > np.radians(0.5)
    for z, tilt in poses:
        assert abs(z - wipe_board.NOMINAL["top"]) <= wipe_board.HEIGHT_RANGE
        assert np.all(np.abs(tilt) <= wipe_board.TILT_RANGE)


def test_real_contact_force_is_reported_and_wipes():
    """Pressing the held eraser on the board by hand (no expert) gives a contact force that the score uses."""
    env = WipeBoardEnv(camera=False)
    env.reset(seed=4)
    target_z = env.board_pose()[0][2] + wipe_board.FELT_BOTTOM - 0.003
    cell = env.cells_world()[N_U + 2]
    for _ in range(60):
        pos = np.array([cell[0], cell[1], max(target_z, env.controller.target_pos[2] - 0.002)])
        *_, info = env.step(action_toward(env, pos, DOWN))
    assert info["contact"] and WIPE_FORCE_BAND[0] < info["contact_force"] < WIPE_FORCE_BAND[1]
    assert env.cells.done[N_U + 2]
    env.close()


def test_expert_wipes_every_stroke_on_a_nominal_seed():
    env = gym.make("VTWAM/WipeBoard-v0", camera=False)
    expert = vtwam_gym.make_expert(env)
    obs, info = env.reset(seed=0)
    for _ in range(env.spec.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert(obs))
        if terminated or truncated:
            break
    assert info["score"] == 1.0 and info["is_success"] and not info["tool_dropped"]
    env.close()
