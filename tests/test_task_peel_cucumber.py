"""PeelCucumber: the depth band (too shallow peels nothing, too deep jams), the jam force, the paper's score,
the hidden radius and height, and the expert on a nominal seed and on a skin too soft for its first guess."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from task_probes import update_progress_touching

import vtwam_gym
from vtwam_gym.tasks import peel_cucumber
from vtwam_gym.tasks.peel_cucumber import DEPTH_BAND, FLESH_RGBA, JAM_FORCE, N_CELLS, PeelCucumberEnv


@pytest.fixture(scope="module")
def env():
    env = PeelCucumberEnv(camera=False)
    env.reset(seed=0)
    yield env
    env.close()


def _blade_at(env: PeelCucumberEnv, monkeypatch, pos: np.ndarray, depth: float) -> None:
    """Run the env's progress update as if the blade touched the skin at ``pos`` with penetration ``depth``."""
    update_progress_touching(env, monkeypatch, "_blade_contacts", [(pos, 4.0)], penetration=depth)


def test_depth_inside_band_peels_the_cell_under_the_blade(env, monkeypatch):
    env.reset(seed=0)
    _blade_at(env, monkeypatch, env.cells_world()[3], 0.5 * sum(DEPTH_BAND))
    assert np.flatnonzero(env.cells.done).tolist() == [3]
    assert not env.jammed
    np.testing.assert_allclose(env.model.geom_rgba[env._skin[3]], FLESH_RGBA)  # the flesh shows
    assert not np.allclose(env.model.geom_rgba[env._skin[4]], FLESH_RGBA)


def test_too_shallow_peels_nothing(env, monkeypatch):
    env.reset(seed=0)
    _blade_at(env, monkeypatch, env.cells_world()[3], 0.5 * DEPTH_BAND[0])
    assert not env.cells.done.any() and not env.jammed


def test_too_deep_jams_and_backing_off_releases(env, monkeypatch):
    env.reset(seed=0)
    dof = slice(env._tool_dofadr, env._tool_dofadr + 3)
    env.data.qvel[dof] = [0.05, 0.0, -0.01]  # the peeler moving along +x (and a little down)
    _blade_at(env, monkeypatch, env.cells_world()[3], DEPTH_BAND[1] + 0.0005)
    assert env.jammed and not env.cells.done.any()
    force = env.data.qfrc_applied[dof]
    np.testing.assert_allclose(force, [-JAM_FORCE, 0.0, 0.0], atol=1e-9)  # resists the motion along the skin
    _blade_at(env, monkeypatch, env.cells_world()[3], 0.5 * sum(DEPTH_BAND))  # backed off into the band
    assert not env.jammed and env.cells.done[3]
    assert not env.data.qfrc_applied[dof].any()


def test_score_by_peeled_fraction(env):
    env.reset(seed=0)
    env.cells.mark_done(np.arange(N_CELLS) < N_CELLS // 2)  # exactly half: not "more than half"
    assert env.coverage == 0.5 and env.score() == 0.0
    env.cells.mark_done(np.arange(N_CELLS) == N_CELLS // 2)
    assert env.score() == 0.5
    env.cells.mark_done(np.ones(N_CELLS, bool))
    assert env.score() == 1.0
    env.reset(seed=0)
    assert env.score() == 0.0


def test_hidden_radius_and_height_change_between_seeds(env):
    tops = []
    for seed in (1, 2):
        env.reset(seed=seed)
        state = env.privileged_state()
        tops.append((state["fixture_pos"][2], state["cucumber_radius"][0]))
        assert abs(state["cucumber_radius"][0] - peel_cucumber.NOMINAL["radius"]) <= peel_cucumber.RADIUS_RANGE
        # The skin cells sit on top of the cucumber as it is this episode.
        np.testing.assert_allclose(env.cells_world()[:, 2], state["fixture_pos"][2] + 2 * state["cucumber_radius"][0])
    (z1, r1), (z2, r2) = tops
    assert abs(z1 - z2) > 1e-3 and abs(r1 - r2) > 2e-4


def test_pressing_harder_goes_deeper():
    """The depth is the contact's real penetration: it grows with the force the arm presses with."""
    from vtwam_gym.env import DOWN
    from vtwam_gym.experts import action_toward

    env = PeelCucumberEnv(camera=False)
    env.reset(seed=0)
    top = env.cells_world()[3]
    readings = []
    for press in (0.002, 0.005):
        for _ in range(25):
            target = top + np.array([0.0, 0.0, peel_cucumber.BLADE_BOTTOM - press])
            *_, info = env.step(action_toward(env, target, DOWN))
        readings.append((info["contact_force"], info["depth_mm"]))
    (f1, d1), (f2, d2) = readings
    assert 0 < f1 < f2 and 0 < d1 < d2
    env.close()


def _run_expert(env, seed: int, softer_skin: float = 1.0) -> tuple[dict, int]:
    expert = vtwam_gym.make_expert(env)
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    u.model.geom_solref[[u._cucumber, u._blade], 0] *= softer_skin
    jammed_steps = 0
    for _ in range(u.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert(obs))
        jammed_steps += info["jammed"]
        if terminated or truncated:
            break
    return info, jammed_steps


def test_expert_peels_the_strip_on_a_nominal_seed():
    env = gym.make("VTWAM/PeelCucumber-v0", camera=False)
    info, jammed = _run_expert(env, seed=0)
    assert info["score"] == 1.0 and not info["tool_dropped"] and jammed == 0
    env.close()


def test_expert_backs_off_a_jam_and_still_peels():
    """A skin twice as soft as assumed: the expert's first force target jams the blade; it must feel that,
    back off, lower its target and finish the strip."""
    env = gym.make("VTWAM/PeelCucumber-v0", camera=False)
    info, jammed = _run_expert(env, seed=0, softer_skin=2.0)
    assert jammed > 0
    assert info["score"] == 1.0 and not info["tool_dropped"]
    env.close()
