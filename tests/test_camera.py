"""The wrist camera's renderer: the same pixels as mujoco.Renderer, with several GL contexts in one process."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import vtwam_gym  # noqa: F401  (registers the tasks)
from vtwam_gym.camera import FixedCameraRenderer
from vtwam_gym.robot import IMAGE_SIZE, WRIST_CAMERA


def _reference_image(renderer: mujoco.Renderer, data: mujoco.MjData) -> np.ndarray:
    renderer.update_scene(data, camera=WRIST_CAMERA)
    return renderer.render()


def test_wrist_images_equal_mujoco_renderer_bit_for_bit_while_contexts_alternate():
    env = gym.make("VTWAM/InsertPlug-v0", camera=True)
    u = env.unwrapped
    obs, _ = env.reset(seed=1)
    reference = mujoco.Renderer(u.model, IMAGE_SIZE, IMAGE_SIZE)  # a second GL context, made current in turn
    rng = np.random.default_rng(0)
    changed = 0
    for _ in range(12):
        action = rng.uniform(-0.5, 0.5, 7)
        action[6] = 1.0
        previous = obs["wrist_rgb"]
        obs, *_ = env.step(action)
        expected = _reference_image(reference, u.data)
        assert obs["wrist_rgb"].dtype == np.uint8 and obs["wrist_rgb"].shape == (IMAGE_SIZE, IMAGE_SIZE, 3)
        np.testing.assert_array_equal(obs["wrist_rgb"], expected)
        changed += int(not np.array_equal(previous, obs["wrist_rgb"]))
    assert changed >= 10  # the camera moves with the arm: the comparison is over different frames
    reference.close()
    env.close()


def test_each_frame_is_a_new_array():
    env = gym.make("VTWAM/WipeVase-v0", camera=True)
    env.reset(seed=0)
    first = env.unwrapped.render_wrist()
    kept = first.copy()
    env.step(np.array([0.5, 0, 0, 0, 0, 0, 1.0]))
    env.unwrapped.render_wrist()
    np.testing.assert_array_equal(first, kept)  # the next frame did not overwrite the one handed out
    env.close()


def test_bad_camera_or_size_is_refused():
    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    model = env.unwrapped.model
    with pytest.raises(ValueError, match="no camera 'nope'"):
        FixedCameraRenderer(model, "nope", IMAGE_SIZE, IMAGE_SIZE)
    with pytest.raises(ValueError, match="offscreen buffer"):
        FixedCameraRenderer(model, WRIST_CAMERA, 4 * IMAGE_SIZE, IMAGE_SIZE)
    renderer = FixedCameraRenderer(model, WRIST_CAMERA, IMAGE_SIZE, IMAGE_SIZE)
    renderer.close()
    renderer.close()  # twice is fine
    with pytest.raises(RuntimeError, match="after close"):
        renderer.render(env.unwrapped.data)
    env.close()


def test_wrist_camera_draws_objects_not_the_robot_frame_sites():
    env = gym.make("VTWAM/InsertTube-v0", camera=True)
    u = env.unwrapped
    env.reset(seed=0)
    model = u.model
    assert model.nsite > 0 and set(model.site_group.tolist()) == {4}  # tcp and pad frames: hidden group
    scene = u._renderer.scene
    drawn = {int(scene.geoms[i].objtype) for i in range(scene.ngeom)}
    assert int(mujoco.mjtObj.mjOBJ_GEOM) in drawn and int(mujoco.mjtObj.mjOBJ_SITE) not in drawn
    # Shown on request, the red TCP marker between the fingers is in view: hiding it changes the image.
    u._renderer.option.sitegroup[4] = 1
    with_sites = u.render_wrist()
    drawn = {int(scene.geoms[i].objtype) for i in range(scene.ngeom)}
    assert int(mujoco.mjtObj.mjOBJ_SITE) in drawn
    u._renderer.option.sitegroup[4] = 0
    assert not np.array_equal(with_sites, u.render_wrist())
    env.close()
