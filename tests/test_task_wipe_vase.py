"""WipeVase: the coverage check (force threshold, wipe radius), the expert's in-contact serpentine, and the
expert against the open-loop plan when the support drops (the paper's vase experiment)."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from task_probes import update_progress_touching

from vtwam_gym.env import APPROACH_BONUS_PER_EPISODE, CONTACT_BONUS_PER_EPISODE, SUCCESS_BONUS
from vtwam_gym.tasks import wipe_vase
from vtwam_gym.tasks.wipe_vase import HEAD_OFFSET, HEAD_RADIUS, MIN_WIPE_FORCE, WIPE_RADIUS, WipeVaseEnv


@pytest.fixture(scope="module")
def env():
    env = WipeVaseEnv(camera=False)
    env.reset(seed=0)
    yield env
    env.close()


def _cells_world(env: WipeVaseEnv) -> np.ndarray:
    return env.cells_local + env.privileged_state()["support_pos"]


def _wipe_with(env: WipeVaseEnv, monkeypatch, contacts: list) -> None:
    """Run the env's progress update as if the sponge touched the vase at ``contacts`` [(pos, force)]."""
    update_progress_touching(env, monkeypatch, "_head_vase_contacts", contacts)


def test_a_firm_touch_wipes_the_cells_within_reach_and_a_light_one_does_not(env, monkeypatch):
    env.reset(seed=0)
    cells = _cells_world(env)
    _wipe_with(env, monkeypatch, [(cells[3], MIN_WIPE_FORCE - 0.2)])
    assert not env.cells.done.any()
    _wipe_with(env, monkeypatch, [(cells[3], MIN_WIPE_FORCE + 0.2)])
    within = np.linalg.norm(cells - cells[3], axis=1) < WIPE_RADIUS  # the sponge spans neighbouring cells
    assert np.array_equal(env.cells.done, within) and 1 < within.sum() < len(cells) // 2
    alpha = env.model.geom_rgba[env.cells.markers, 3]
    assert np.all(alpha[within] == 0.0) and np.all(alpha[~within] > 0.0)  # wiped dirt vanishes from the camera


def test_wipe_radius(env, monkeypatch):
    env.reset(seed=0)
    cells = _cells_world(env)
    outward = (cells[0] - cells[1]) / np.linalg.norm(cells[0] - cells[1])  # away from the row's other cells
    _wipe_with(env, monkeypatch, [(cells[0] + (WIPE_RADIUS + 0.001) * outward, 3.0)])
    assert not env.cells.done.any()
    _wipe_with(env, monkeypatch, [(cells[0] + (WIPE_RADIUS - 0.001) * outward, 3.0)])
    assert env.cells.done[0] and env.cells.done.sum() == 1


def test_expert_plan_is_one_continuous_stroke_on_the_surface_over_every_cell(env):
    env.reset(seed=3)
    expert = env.make_expert()
    expert._start_episode()
    (path,) = expert.strokes
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= expert.path_speed * 1.001  # no jump: the head never leaves the surface between rows
    support = env.privileged_state()["support_pos"].copy()
    support[2] = wipe_vase.NOMINAL["support_top"]  # the expert plans at the nominal (assumed) height
    radius, half_height = env.vase_shape
    head = path - np.array([0.0, 0.0, HEAD_OFFSET]) - (support + [0.0, 0.0, half_height * 0.97])
    # The head centre lies one head radius off the ellipsoid: its scaled radius is 1 + HEAD_RADIUS / R ± curvature.
    scaled = np.sqrt((head[:, 0] ** 2 + head[:, 1] ** 2) / radius**2 + head[:, 2] ** 2 / half_height**2)
    assert np.all((scaled > 1.0 + 0.5 * HEAD_RADIUS / radius) & (scaled < 1.0 + 1.5 * HEAD_RADIUS / half_height))
    cells = env.cells_local + support
    surface_points = path - np.array([0.0, 0.0, HEAD_OFFSET])
    nearest = np.min(np.linalg.norm(cells[:, None] - surface_points[None], axis=2), axis=1)
    assert np.all(nearest < WIPE_RADIUS + HEAD_RADIUS)  # every cell is passed over


def _run(env_id: str, seed: int, disturbance: bool, tactile_feedback: bool = True) -> tuple[dict, list[float]]:
    """One expert episode: its last info (with the episode's ``rewards`` added) and the contact force per step."""
    env = gym.make(env_id, camera=False, disturbance=disturbance)
    expert = env.unwrapped.make_expert(tactile_feedback=tactile_feedback)
    obs, info = env.reset(seed=seed)
    forces, rewards = [], []
    for _ in range(env.spec.max_episode_steps):
        obs, reward, terminated, truncated, info = env.step(expert(obs))
        forces.append(info["contact_force"])
        rewards.append(reward)
        if terminated or truncated:
            break
    env.close()
    return {**info, "rewards": rewards}, forces


def test_expert_wipes_the_band_without_lifting_off_between_rows():
    info, forces = _run("VTWAM/WipeVase-v0", seed=1, disturbance=False)
    assert info["score"] == 1.0 and info["is_success"] and not info["tool_dropped"]
    touching = np.asarray(forces) > 0.3
    first = int(np.argmax(touching))
    # From the first touch to the last cell the sponge stays on the vase (a blip of a step or two at most).
    gaps = np.diff(np.flatnonzero(touching[first:]))
    assert gaps.max(initial=1) <= 3
    assert max(forces) < wipe_vase.GENTLE_FORCE[1] * 1.5
    # The return ranks finishing first: full coverage (1) plus the success bonus, paid on the last step.
    assert info["rewards"][-1] >= SUCCESS_BONUS
    # It ends with the sponge on the vase (gap 0), so it has earned the whole approach term as well.
    assert forces[-1] > 0.0
    least = 1.0 + SUCCESS_BONUS + APPROACH_BONUS_PER_EPISODE
    most = least + CONTACT_BONUS_PER_EPISODE
    assert least - 1e-9 <= sum(info["rewards"]) <= most


def test_support_drop_defeats_the_open_loop_plan_but_not_the_tactile_expert():
    seed = 2
    tactile, _ = _run("VTWAM/WipeVase-v0", seed=seed, disturbance=True)
    drop = tactile["disturbance"]
    assert drop["shift_started"] and drop["shift_offset"][2] < -0.01  # the support fell by more than 1 cm
    assert tactile["score"] == 1.0
    open_loop, _ = _run("VTWAM/WipeVase-v0", seed=seed, disturbance=True, tactile_feedback=False)
    assert open_loop["score"] < 1.0
    assert sum(open_loop["rewards"]) < sum(tactile["rewards"]) - SUCCESS_BONUS  # however long it stays in contact


def test_dirt_patches_lie_tangent_on_the_vase_in_rows_at_every_reset():
    env = WipeVaseEnv(camera=False)
    m = env.model
    for seed in range(8):
        env.reset(seed=seed)
        radius, half_height = env.vase_shape
        centre = m.geom_pos[m.geom("vase").id]
        for i, cell in enumerate(env.cells_local):
            gid = m.geom(f"dirt{i}").id
            frame = np.zeros(9)
            mujoco.mju_quat2Mat(frame, m.geom_quat[gid])
            x_axis, z_axis = frame.reshape(3, 3)[:, 0], frame.reshape(3, 3)[:, 2]
            p = cell - centre
            normal = np.array([p[0] / radius**2, p[1] / radius**2, p[2] / half_height**2])
            normal /= np.linalg.norm(normal)
            assert np.dot(z_axis, normal) > 1 - 1e-9  # the square lies on the surface...
            assert abs(x_axis[2]) < 1e-9  # ...with one edge along the azimuth (horizontal)
            # Its centre just outside the cell, and every corner of its underside inside the vase: no gap
            # shows between the flat square and the curved surface.
            np.testing.assert_allclose(m.geom_pos[gid] - cell, 0.0006 * normal, atol=1e-12)
            half_side, _, half_thickness = m.geom_size[gid]
            for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                corner = m.geom_pos[gid] + frame.reshape(3, 3) @ [sx * half_side, sy * half_side, -half_thickness]
                q = corner - centre
                assert (q[0] ** 2 + q[1] ** 2) / radius**2 + q[2] ** 2 / half_height**2 <= 1.0
    env.close()
