"""The taxel indentation (vtwam_gym.sensors.indentation): bit for bit the depth channel of MuJoCo's native tactile
sensor, on every primitive and along every task's rollouts, in the compiled kernel and in numpy."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from pad_rig import Rig

import vtwam_gym
from vtwam_gym import numerics
from vtwam_gym.robot import RobotConfig, native_tactile_sensors_xml
from vtwam_gym.sensors.indentation import SHAPE_SKIPPED, TaxelIndentation

needs_kernels = pytest.mark.skipif(not numerics.native_kernels(), reason="compiled kernels not built")
IMPLEMENTATIONS = [pytest.param(True, marks=needs_kernels, id="kernel"), pytest.param(False, id="numpy")]


def native_depths(model: mujoco.MjModel, data: mujoco.MjData, sides=("left", "right")) -> np.ndarray:
    """The depth channel (P, N) [m] of the native sensors ``{side}_tactile`` (the first third of each)."""
    rows = []
    for side in sides:
        sensor = model.sensor(f"{side}_tactile")
        rows.append(data.sensordata[sensor.adr[0] : sensor.adr[0] + sensor.dim[0] // 3])
    return np.stack(rows)


def assert_bitwise_equal(actual: np.ndarray, expected: np.ndarray) -> None:
    assert actual.shape == expected.shape
    different = actual.view(np.int64) != expected.view(np.int64)  # (+0.0 and -0.0 differ too)
    assert not different.any(), (f"{int(different.sum())} taxels differ, largest by "
                                 f"{np.abs(actual - expected).max():.3g} m")


def plates(model: mujoco.MjModel, sides=("left", "right")) -> list[int]:
    return [model.geom(f"{side}_pad_surface").id for side in sides]


def computed(indentation: TaxelIndentation, data: mujoco.MjData) -> np.ndarray:
    """The depths by the compiled kernel, or by the numpy implementation (not read from the native sensors that
    these models carry to compare against)."""
    return indentation.depths(data) if indentation.native else indentation.depths_numpy(data)


@pytest.mark.parametrize("native", IMPLEMENTATIONS)
@pytest.mark.parametrize("task", vtwam_gym.TASKS)
def test_depths_are_the_native_sensors_along_a_perturbed_expert_rollout(task, native):
    """The expert with disturbances and, every third step, a strong random action: grasps, presses, slips and
    drops of every task's tools, against MuJoCo's own sensor on the same model."""
    env = gym.make(task, camera=False, disturbance=True, robot_config=RobotConfig(native_tactile_sensors=True))
    model, data = env.unwrapped.model, env.unwrapped.data
    indentation = TaxelIndentation(model, plates(model), native=native)
    obs, _ = env.reset(seed=5)
    expert = vtwam_gym.make_expert(env)
    rng = np.random.default_rng(0)
    touched = 0
    for step in range(80):
        action = expert(obs)
        if step % 3 == 0:
            action = np.clip(action + 0.6 * rng.standard_normal(7), -1, 1)
        obs, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        expected = native_depths(model, data)
        assert_bitwise_equal(computed(indentation, data), expected)
        touched += int(np.count_nonzero(expected) > 20)
        if terminated or truncated:
            obs, _ = env.reset(seed=100 + step)
    env.close()
    assert touched >= 40  # the comparison covered real indentations, on most steps


# Indenters on the rig's slide joints, their lowest point 0.5 mm above the pad, and their shape's name.
PRIMITIVES = {
    "sphere": ('<geom type="sphere" size="0.006" mass="0.05" friction="FRICTION"/>', 0.006),
    "capsule": ('<geom type="capsule" size="0.004 0.008" euler="0 1.5708 0.3" mass="0.05" friction="FRICTION"/>',
                0.004),
    "ellipsoid": ('<geom type="ellipsoid" size="0.009 0.005 0.004" euler="0.2 0 0.5" mass="0.05" '
                  'friction="FRICTION"/>', 0.004 * np.cos(0.2) + 0.005 * np.sin(0.2)),
    "cylinder": ('<geom type="cylinder" size="0.005 0.004" mass="0.05" friction="FRICTION"/>', 0.004),
    "box": ('<geom type="box" size="0.008 0.005 0.003" euler="0 0 0.4" mass="0.05" friction="FRICTION"/>', 0.003),
}


@pytest.mark.parametrize("native", IMPLEMENTATIONS)
@pytest.mark.parametrize("shape", sorted(PRIMITIVES))
def test_every_primitive_pressed_on_a_pad_gives_the_native_depths(shape, native):
    """Each analytic distance, pressed flat and tilted (a cylinder's and a box's faces put whole taxel patches
    inside the geom: the box's inner field and the cylinder's inner branch), at three loads."""
    geom_xml, half_height = PRIMITIVES[shape]
    rig = Rig(geom_xml, start=(0.0012, -0.0007, -(0.02 - half_height - 0.0005)))
    indentation = TaxelIndentation(rig.model, plates(rig.model, ("left",)), native=native)
    deepest = []
    for force in (1.0, 4.0, 12.0):
        rig.settle([0.0, 0.0, -force])
        expected = native_depths(rig.model, rig.data, ("left",))
        assert_bitwise_equal(computed(indentation, rig.data), expected)
        assert np.count_nonzero(expected) >= 9  # a patch of taxels, not one
        deepest.append(float(expected.max()))
    assert deepest[0] < deepest[1] < deepest[2]  # deeper with the load


@pytest.mark.parametrize("native", IMPLEMENTATIONS)
def test_a_pad_pressed_on_a_plane_gives_the_native_depths(native):
    """A free pad body, tilted, falling onto the world plane (the plane's distance is its height)."""
    cfg = RobotConfig()
    half = f"{cfg.pad_half_length + 0.0008} {cfg.pad_half_width + 0.0008} 0.0015"
    plate = f"{cfg.pad_half_length - 0.5 * cfg.taxel_pitch} {cfg.pad_half_width - 0.5 * cfg.taxel_pitch} 1e-6"
    model = mujoco.MjModel.from_xml_string(f"""
<mujoco>
  <option timestep="0.002" cone="elliptic"/>
  <asset><mesh name="plate" builtin="plate" params="35 20" scale="{plate}"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 1"/>
    <body name="pad_body" pos="0 0 0.02" euler="3.1416 0.08 0.05">
      <freejoint/>
      <geom name="left_pad" type="box" size="{half}" pos="0 0 0.0015" mass="0.2" solref="0.01 1"/>
      <geom name="left_pad_surface" type="mesh" mesh="plate" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <sensor>{native_tactile_sensors_xml(("left",), mesh="plate")}</sensor>
</mujoco>""")
    data = mujoco.MjData(model)
    indentation = TaxelIndentation(model, plates(model, ("left",)), native=native)
    compared_pressed = 0
    for _ in range(60):
        mujoco.mj_step(model, data, 5)
        expected = native_depths(model, data, ("left",))
        assert_bitwise_equal(computed(indentation, data), expected)
        compared_pressed += int(np.count_nonzero(expected) > 0)
    assert compared_pressed > 20


def test_without_the_kernels_the_robot_carries_native_sensors_and_the_depths_come_from_them(monkeypatch):
    """numpy would cost 4-8 times MuJoCo's sensor, so a robot built without the kernels carries it."""
    from vtwam_gym import robot

    assert RobotConfig(native_tactile_sensors=True).with_native_tactile_sensors
    assert not RobotConfig(native_tactile_sensors=False).with_native_tactile_sensors
    monkeypatch.setattr(robot, "native_kernels", lambda: False)
    assert RobotConfig().with_native_tactile_sensors
    env = gym.make("VTWAM/InsertPlug-v0", camera=False)
    model, data = env.unwrapped.model, env.unwrapped.data
    assert {model.sensor(i).name for i in range(model.nsensor)} >= {"left_tactile", "right_tactile"}
    indentation = TaxelIndentation(model, plates(model), native=False)
    assert indentation.native_sensor_index is not None
    obs, _ = env.reset(seed=0)
    expert = vtwam_gym.make_expert(env)
    for _ in range(20):
        obs, *_ = env.step(expert(obs))
        from_sensors = indentation.depths(data)
        assert np.count_nonzero(from_sensors) > 20
        assert_bitwise_equal(from_sensors, indentation.depths_numpy(data))
    env.close()
    monkeypatch.setattr(robot, "native_kernels", lambda: True)
    assert not RobotConfig().with_native_tactile_sensors


def test_geoms_without_an_analytic_distance_are_refused_where_they_can_touch_a_pad():
    model = mujoco.MjModel.from_xml_string("""
<mujoco>
  <asset>
    <hfield name="bumps" nrow="3" ncol="3" size="0.05 0.05 0.01 0.005" elevation="0 1 0 1 0 1 0 1 0"/>
    <mesh name="plate" builtin="plate" params="4 3" scale="0.01 0.01 1e-6"/>
  </asset>
  <worldbody>
    <geom type="hfield" hfield="bumps"/>
    <body name="pad_body" pos="0 0 0.05">
      <freejoint/>
      <geom name="left_pad" type="box" size="0.012 0.012 0.002" mass="0.1"/>
      <geom name="left_pad_surface" type="mesh" mesh="plate" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>""")
    with pytest.raises(ValueError, match=r"analytic signed distance.*HFIELD"):
        TaxelIndentation(model, [model.geom("left_pad_surface").id])
    model.geom_contype[0] = model.geom_conaffinity[0] = 0  # a height field that cannot touch the pad is fine
    indentation = TaxelIndentation(model, [model.geom("left_pad_surface").id])
    assert indentation.geom_shape[0] == SHAPE_SKIPPED


def test_a_plate_must_be_a_mesh_geom():
    rig = Rig(PRIMITIVES["sphere"][0])
    with pytest.raises(ValueError, match="must be a mesh geom"):
        TaxelIndentation(rig.model, [rig.model.geom("left_pad").id])


@needs_kernels
def test_kernel_refuses_arguments_that_would_overrun():
    rig = Rig(PRIMITIVES["box"][0], two_pads=True, start=(0.0, 0.0, -0.0165))
    rig.settle([0.0, 0.0, -2.0])
    indentation = TaxelIndentation(rig.model, plates(rig.model), native=True)
    kernel = numerics.KERNELS.taxel_depths

    def arguments():
        model, data = rig.model, rig.data
        return [data.contact.geom, indentation.geom_weld, indentation.geom_shape, model.geom_size, data.geom_xpos,
                data.geom_xmat, indentation.plate_geoms, indentation._reach, indentation._vertex_rows,
                np.empty(indentation.shape)]

    kernel(*arguments())  # the valid call
    assert rig.data.ncon > 0

    def refused(index, change, match):
        args = arguments()
        args[index] = change(args[index])
        with pytest.raises(ValueError, match=match):
            kernel(*args)

    refused(0, lambda geom: np.where(np.arange(geom.size).reshape(geom.shape) == 1, 10_000, geom).astype(np.int32),
            r"contact_geom\[0\] = \(.*\) is outside")
    refused(2, lambda shapes: shapes[:-1], "geom_shape must hold")
    refused(4, lambda xpos: xpos[:-1], "geom_xpos must hold")
    refused(6, lambda ids: ids + 10_000, "plate_geoms")
    refused(7, lambda reach: reach[:1].copy(), "plate_reach must hold 2 values")
    refused(8, lambda vertices: np.ascontiguousarray(vertices[:, :, :-1]), "vertices must hold")
    refused(8, lambda vertices: vertices.astype(np.float64), "vertices must have dtype float32")
    refused(9, lambda out: np.empty(out.size + 1), "same number of taxels")
    refused(9, lambda out: out.astype(np.float32), "depth_out must have dtype float64")
