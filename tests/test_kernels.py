"""The compiled kernels (vtwam_gym/_kernels.c), the sim Xense model and the IK step: built where a compiler
is, equal to their numpy references to rounding, and refusing arguments that would make them read or write out
of bounds."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from pad_rig import Rig

import vtwam_gym
from vtwam_gym import control as control_module
from vtwam_gym import numerics
from vtwam_gym.control import CartesianController, _axis_angle_to_mat
from vtwam_gym.sensors import xense as xense_module
from vtwam_gym.sensors.xense import XenseConfig, XensePads, in_contact

needs_kernels = pytest.mark.skipif(not numerics.native_kernels(), reason="compiled kernels not built")
SPHERE = '<geom type="sphere" size="0.006" mass="0.05" friction="FRICTION"/>'
BALL = '<geom type="sphere" size="0.0205" mass="0.05" friction="FRICTION"/>'
TOLERANCE = 1e-12  # mm and N: rounding of the spectral products (the fields are O(1))


def _compiler_available() -> bool:
    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    return shutil.which(compiler) is not None


def test_kernels_are_built_wherever_a_compiler_is():
    """The install builds the extension as optional: this catches a build that failed silently (only a
    machine without a C compiler, or VTWAM_DISABLE_KERNELS, may run without it)."""
    disabled = os.environ.get(numerics.DISABLE_KERNELS_VARIABLE, "0") not in ("", "0")
    assert numerics.native_kernels() or disabled or not _compiler_available(), (
        "a C compiler is present but vtwam_gym._kernels was not built")


def test_disable_variable_switches_the_kernels_off():
    code = "from vtwam_gym.numerics import native_kernels; print(native_kernels())"
    env = {**os.environ, numerics.DISABLE_KERNELS_VARIABLE: "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _assert_readings_match(native, reference) -> None:
    for field in ("deformation", "force", "resultant"):
        np.testing.assert_allclose(getattr(native, field), getattr(reference, field), rtol=0, atol=TOLERANCE,
                                   err_msg=field)
    untouched = ~reference.deformation.any(axis=(1, 2, 3))  # pads whose gel is not indented read +0.0
    assert not native.resultant[untouched].any() and not np.signbit(native.resultant[untouched]).any()


def _pads_both_ways(model) -> tuple[XensePads, XensePads]:
    return XensePads(model, ("left", "right"), native=True), XensePads(model, ("left", "right"), native=False)


@needs_kernels
@pytest.mark.parametrize("load", [
    (0.0, 0.0, -4.0),  # a press
    (0.05, 0.0, -6.0),  # a gentle drag: the shear clip is idle
    (3.0, -1.0, -6.0),  # a hard drag: the shear clip binds
])
def test_native_sensor_equals_numpy_reference_on_the_rig(load):
    rig = Rig(SPHERE, two_pads=True, start=(0.0011, -0.0007, -0.0135))
    rig.settle([0, 0, load[2]])
    rig.settle(list(load), 0.05)
    native, reference = (pads.measure(rig.data) for pads in _pads_both_ways(rig.model))
    assert reference.deformation[0, ..., 2].max() > 0.1
    assert not reference.deformation[1].any()  # the small ball never reaches the upper pad: it must read +0.0
    _assert_readings_match(native, reference)
    if load[0] >= 1.0:  # the hard drag really saturates the shear at the gel thickness
        config = xense_module.XenseConfig()
        assert np.abs(reference.force[0, ..., 0]).max() / config.taxel_shear_stiffness > config.gel_thickness_mm


@needs_kernels
def test_native_sensor_equals_numpy_reference_in_a_squeeze():
    rig = Rig(BALL, two_pads=True, start=(0.0024, 0.0017, 0.0))
    rig.settle([0.8, -0.5, 0.3], 0.3)
    native, reference = (pads.measure(rig.data) for pads in _pads_both_ways(rig.model))
    assert (reference.deformation[..., 2].max(axis=(1, 2)) > 0.1).all()
    _assert_readings_match(native, reference)


@needs_kernels
@pytest.mark.parametrize("task", ["WipeVase", "InsertPlug"])
def test_native_sensor_equals_numpy_reference_along_an_expert_rollout(task):
    env = gym.make(vtwam_gym.task_id(task), camera=False)
    pads = env.unwrapped.xense
    assert pads.native
    reference = XensePads(env.unwrapped.model, pads.sides, pads.config, native=False)
    obs, _ = env.reset(seed=3)
    expert = vtwam_gym.make_expert(env)
    touched = 0
    for _ in range(40):
        obs, *_ = env.step(expert(obs))
        expected = reference.measure(env.unwrapped.data)
        _assert_readings_match(pads.measure(env.unwrapped.data), expected)
        touched += bool(expected.deformation[..., 2].max() > 0.1)
    env.close()
    assert touched >= 30


def _kernel_arguments(pads: XensePads, data) -> list:
    pads.measure(data)  # makes the kernel's constants
    cfg = pads.config
    raw_depth = pads.indentation.depths(data)
    return [data.sensordata, raw_depth, data.site_xpos, data.site_xmat, *pads._kernel_constants,
            np.array([1e3, cfg.gel_thickness_mm, 1.0 / cfg.taxel_shear_stiffness, -0.625]),
            np.empty((pads.n_pads, 3, cfg.rows, cfg.cols)), np.empty((pads.n_pads, 3, cfg.rows, cfg.cols)),
            np.empty((pads.n_pads, 6))]


@needs_kernels
def test_xense_kernel_refuses_arguments_that_would_overrun():
    rig = Rig(SPHERE, two_pads=True)
    pads = XensePads(rig.model, ("left", "right"), native=True)
    kernel = numerics.KERNELS.xense_measure
    kernel(*_kernel_arguments(pads, rig.data))  # the valid call

    def refused(index, value, match):
        args = _kernel_arguments(pads, rig.data)
        args[index] = value(args[index])
        with pytest.raises(ValueError, match=match):
            kernel(*args)

    refused(0, lambda a: a[:5], "outside")  # a shorter sensordata: the contact sensors' addresses out of range
    refused(1, lambda a: a.ravel()[:-1], "raw_depth must hold 1400 values")
    refused(4, lambda a: np.where(np.arange(a.size) == 1, -1, a), r"contact_address\[1\] = -1")
    refused(5, lambda a: a + 10_000, "frame_sites")
    refused(4, lambda a: a.astype(np.int32), "contact_address must have dtype int64")
    refused(10, lambda a: a[:, :2], "deformation_out")  # too small an output
    refused(12, lambda a: a[:, ::2], "wrench_out must be a C-contiguous")
    refused(11, lambda a: np.frombuffer(a.tobytes()), "force_out must be a C-contiguous writable")
    with pytest.raises(TypeError, match="13 arguments"):
        kernel(*_kernel_arguments(pads, rig.data)[:-1])
    shape = (pads.n_pads * 3, pads.config.rows, pads.config.cols)
    for observation, match in ((np.empty(shape), "must have dtype float32"),
                               (np.empty(shape, np.float32)[:-1], "must hold 4200 values")):
        with pytest.raises(ValueError, match=f"observation_out {match}"):
            kernel(*_kernel_arguments(pads, rig.data), observation)
    kernel(*_kernel_arguments(pads, rig.data), None)  # None: no observation


@needs_kernels
@pytest.mark.parametrize("config", [XenseConfig(), XenseConfig(noise_std_mm=0.01, latency_frames=1)])
def test_the_observation_written_by_the_sensor_is_its_reading_in_float32(config):
    """The kernel writes the tactile observation as it goes (an ideal sensor without latency); otherwise read()
    converts the reading it reports.  Either way the observation is that reading, cast like numpy casts it."""
    env = gym.make(vtwam_gym.task_id("InsertPlug"), camera=False)
    u = env.unwrapped
    obs, _ = env.reset(seed=1)
    expert = vtwam_gym.make_expert(env)
    native = XensePads(u.model, ("left", "right"), config, native=True)
    reference = XensePads(u.model, ("left", "right"), config, native=False)
    for pads in (native, reference):
        pads.reset(np.random.default_rng(7))
    for _ in range(25):
        obs, *_ = env.step(expert(obs))
        for pads in (native, reference):
            observation = np.full((6, 35, 20), np.nan, np.float32)
            reading = pads.read(u.data, observation)
            np.testing.assert_array_equal(observation, xense_module.deformation_observation(reading))
            channel_first = reading.deformation.transpose(0, 3, 1, 2).reshape(6, 35, 20)
            np.testing.assert_array_equal(observation, channel_first.astype(np.float32))
    assert np.abs(observation[2::3]).max() > 0.05  # pressed: the comparison covered a real field
    env.close()


def test_native_sensor_without_kernels_is_refused(monkeypatch):
    monkeypatch.setattr(xense_module, "KERNELS", None)
    rig = Rig(SPHERE)
    with pytest.raises(ValueError, match="compiled kernels"):
        XensePads(rig.model, ("left",), native=True)
    assert not XensePads(rig.model, ("left",)).native  # the default falls back to numpy


@pytest.fixture(scope="module")
def wipe_vase():
    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    env.reset(seed=0)
    yield env
    env.close()


def _controllers(env) -> tuple[CartesianController, CartesianController]:
    model, rest = env.unwrapped.model, env.unwrapped.controller.rest_qpos
    native, reference = CartesianController(model, native=True), CartesianController(model, native=False)
    native.rest_qpos, reference.rest_qpos = rest.copy(), rest.copy()
    return native, reference


@needs_kernels
@pytest.mark.parametrize("iterations", [1, 5, 200])
def test_native_ik_equals_numpy_reference(wipe_vase, iterations):
    native, reference = _controllers(wipe_vase)
    start = wipe_vase.unwrapped.controller
    rng = np.random.default_rng(iterations)
    moved = 0.0
    for _ in range(30):
        q_init = start.q_target + rng.normal(0.0, 0.05, 7)
        pos = start.target_pos + rng.normal(0.0, 0.01, 3)
        mat = _axis_angle_to_mat(rng.normal(0.0, 0.3, 3)) @ start.target_mat
        for controller in (native, reference):
            controller.iterations = iterations
        expected = reference.solve_ik(pos, mat, q_init)
        np.testing.assert_allclose(native.solve_ik(pos, mat, q_init), expected, rtol=0, atol=1e-11)
        moved = max(moved, float(np.abs(expected - q_init).max()))
    assert moved > 0.01  # the solves really moved the joints


@needs_kernels
def test_native_ik_keeps_joint_limits_and_accepts_strided_targets(wipe_vase):
    native, reference = _controllers(wipe_vase)
    start = wipe_vase.unwrapped.controller
    for controller in (native, reference):  # a joint range of ±0.1 mrad around the start: a 1 cm move hits it
        controller._qlow, controller._qhigh = start.q_target - 1e-4, start.q_target + 1e-4
    target = start.target_pos + np.array([0.01, 0.0, 0.0])
    mat_fortran = np.asfortranarray(start.target_mat)  # a layout the kernel does not take directly
    q = native.solve_ik(target, mat_fortran, start.q_target)
    np.testing.assert_allclose(q, reference.solve_ik(target, start.target_mat, start.q_target), atol=1e-12)
    assert (q >= native._qlow).all() and (q <= native._qhigh).all()
    assert ((q == native._qlow) | (q == native._qhigh)).sum() >= 2


@needs_kernels
def test_ik_kernel_refuses_arguments_that_would_overrun(wipe_vase):
    native, _ = _controllers(wipe_vase)
    kernel = numerics.KERNELS.ik_step
    eye = np.eye(3)

    def arguments() -> list:
        return [native._jac, native._dofadr, np.zeros(3), np.zeros(3), eye.copy(), eye.copy(), np.zeros(7),
                np.zeros(7), native._qlow, native._qhigh, np.array([1e-4, 0.05]), np.empty(7)]

    kernel(*arguments())
    for index, value, match in [
        (1, native._dofadr + 1000, "dof_index"),
        (1, native._dofadr.astype(np.int32), "dof_index must have dtype int64"),
        (0, native._jac[:5], r"jacobian must hold \(6, nv\)"),
        (6, np.zeros(6), "q must hold 7 values"),
        (4, eye.T, "target_mat must be a C-contiguous"),
        (11, np.frombuffer(np.zeros(7).tobytes()), "q_out must be a C-contiguous writable"),
        (10, np.array([0.0, 0.05]), "positive definite"),  # zero damping at a singular Jacobian
    ]:
        args = arguments()
        args[index] = value
        if index == 10:
            args[0] = np.zeros_like(native._jac)
        with pytest.raises(ValueError, match=match):
            kernel(*args)


def test_native_ik_without_kernels_is_refused(wipe_vase, monkeypatch):
    monkeypatch.setattr(control_module, "KERNELS", None)
    with pytest.raises(ValueError, match="compiled kernels"):
        CartesianController(wipe_vase.unwrapped.model, native=True)
    assert not CartesianController(wipe_vase.unwrapped.model).native


@needs_kernels
def test_native_command_equals_numpy_reference(wipe_vase):
    """The pose update (delta, lead clamp, workspace clip, rotation) and the IK it feeds, step after step."""
    native, reference = _controllers(wipe_vase)
    start = wipe_vase.unwrapped.controller
    lim = start.limits
    for controller in (native, reference):
        controller.target_pos, controller.target_mat = start.target_pos.copy(), start.target_mat.copy()
        controller.q_target = start.q_target.copy()
    measured = start.target_pos.copy()
    rng = np.random.default_rng(7)
    clamped = False
    for step in range(60):
        delta_pos = rng.uniform(-1.0, 1.0, 3) * lim.max_delta_pos
        delta_rot = rng.uniform(-1.0, 1.0, 3) * lim.max_delta_rot * (step % 3 != 0)  # some steps do not turn
        if step >= 40:
            measured = measured - np.array([0.0, 0.0, 0.004])  # the arm "sinks": the lead clamp acts
        expected = reference.command_within_limits(delta_pos, delta_rot, measured)
        np.testing.assert_allclose(native.command_within_limits(delta_pos, delta_rot, measured), expected,
                                   rtol=0, atol=1e-10)
        np.testing.assert_allclose(native.target_pos, reference.target_pos, rtol=0, atol=1e-13)
        np.testing.assert_allclose(native.target_mat, reference.target_mat, rtol=0, atol=1e-13)
        clamped |= np.linalg.norm(reference.target_pos - measured) > lim.max_lead - 1e-9
    assert clamped
    wide = np.array([10.0, 10.0, 10.0])
    native.command_within_limits(np.zeros(3), np.zeros(3), wide)  # the measured TCP far away: workspace clip
    reference.command_within_limits(np.zeros(3), np.zeros(3), wide)
    np.testing.assert_allclose(native.target_pos, reference.target_pos, atol=1e-13)


@needs_kernels
def test_command_kernel_refuses_bad_arguments():
    kernel = numerics.KERNELS.command_pose
    args = [np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), -np.ones(3), np.ones(3),
            np.array([0.025, 1e-12, 1.0, 1.0])]
    kernel(*args)
    for index, value, match in [(0, np.zeros(4), "target_pos must hold 3 values"),
                                (7, np.array([0.025, 1e-12]), "params must hold 4 values"),
                                (1, np.frombuffer(np.eye(3).tobytes()), "target_mat must be a C-contiguous writable"),
                                (7, np.zeros(4, np.float32), "params must have dtype float64")]:
        bad = list(args)
        bad[index] = value
        with pytest.raises(ValueError, match=match):
            kernel(*bad)


@needs_kernels
def test_contact_rule_compiled_equals_numpy_rule(monkeypatch):
    rng = np.random.default_rng(5)
    threshold = XenseConfig().contact_threshold_mm
    cases = []
    for count in (0, 2, 3, 4, 50):
        tactile = rng.normal(0.0, 0.01, (6, 35, 20)).astype(np.float32)
        pad = int(rng.integers(2))
        flat = tactile[3 * pad + 2].reshape(-1)
        flat[rng.choice(700, count, replace=False)] = rng.uniform(0.06, 1.0, count)
        tactile[2, 0, 0] = tactile[5, 0, 0] = np.float32(threshold)  # exactly at the threshold: not above it
        tactile[0, 1, 1] = tactile[3, 1, 1] = 5.0  # shear does not count
        cases.append((tactile, count >= 3))
    compiled = [in_contact(tactile) for tactile, _ in cases]
    monkeypatch.setattr(xense_module, "KERNELS", None)
    assert compiled == [in_contact(tactile) for tactile, _ in cases] == [expected for _, expected in cases]


@needs_kernels
def test_action_validation_compiled_equals_numpy(wipe_vase, monkeypatch):
    from vtwam_gym import env as env_module

    u = wipe_vase.unwrapped
    rng = np.random.default_rng(2)
    actions = [rng.uniform(-3.0, 3.0, 7).astype(dtype) for dtype in (np.float32, np.float64)]
    actions += [np.arange(7), [0.5] * 7, np.full(7, 1e308)]
    compiled = [u._validate_action(a) for a in actions]
    monkeypatch.setattr(env_module, "KERNELS", None)
    for action, result in zip(actions, compiled, strict=True):
        assert result.dtype == np.float64
        np.testing.assert_array_equal(result, u._validate_action(action))
    for bad in (np.array([np.nan, 0, 0, 0, 0, 0, 0], np.float32), np.full(7, np.inf)):
        monkeypatch.setattr(env_module, "KERNELS", numerics.KERNELS)
        with pytest.raises(ValueError, match="finite"):
            u._validate_action(bad)


@needs_kernels
@pytest.mark.parametrize("change", [{"gel_thickness_mm": 0.3}, {"shear_modulus_mpa": 0.02}, {"spread_mm": 1.4}])
def test_native_sensor_follows_a_config_change(change):
    """A new config after the first measure: its parameters (cached per config) and, for a new spread, the
    filter and the kernel's constants made from it."""
    rig = Rig(SPHERE, two_pads=True, start=(0.0, 0.0, -0.0135))
    rig.settle([1.0, 0.0, -6.0])
    native, reference = _pads_both_ways(rig.model)
    before = native.measure(rig.data)  # the first config's parameters and constants made
    native.config = reference.config = native.config.with_imperfections(**change)
    expected = reference.measure(rig.data)
    assert not np.allclose(expected.deformation, before.deformation)  # the change matters
    _assert_readings_match(native.measure(rig.data), expected)


def test_sensor_config_may_change_the_gel_but_not_the_taxel_layout():
    rig = Rig(SPHERE)
    pads = XensePads(rig.model, ("left",))
    with pytest.raises(ValueError, match="taxel layout"):
        pads.config = pads.config.with_imperfections(pitch_mm=1.0)
    pads.config = pads.config.with_imperfections(noise_std_mm=0.01)  # imperfections: the same filter
    kept = pads._filter
    pads.config = pads.config.with_imperfections(noise_std_mm=0.02)
    assert pads._filter is kept
    pads.config = pads.config.with_imperfections(spread_mm=1.2)
    assert pads._filter is not kept


@needs_kernels
def test_contact_kernel_refuses_a_taxel_count_that_would_overrun():
    kernel = numerics.KERNELS.contact_taxels
    tactile = np.zeros(6, np.float32)
    for taxels in ((2**64 + 2) // 3, 0, -1, 3):  # a count whose 3 × wraps in 64 bits; zero; negative; too many
        with pytest.raises((ValueError, OverflowError)):
            kernel(tactile, taxels, 0.0)
    with pytest.raises(TypeError):
        kernel(tactile, 1, "0.05")
    assert kernel(np.ones(6, np.float32), 2, 0.5) == 2


@needs_kernels
def test_contact_rule_compares_a_numpy_threshold_as_numpy_does():
    tactile = np.zeros((6, 35, 20), np.float32)
    tactile[2, 0, :3] = np.float32(0.05)  # at the threshold in float32, above it in float64
    assert not in_contact(tactile, 0.05)
    assert in_contact(tactile, np.float64(0.05))  # numpy compares a float32 array with a float64 in float64


@needs_kernels
def test_action_check_takes_byte_swapped_and_inverted_bounds_as_numpy():
    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    u = env.unwrapped
    swapped = (np.arange(7) * 0.3 - 1.0).astype(">f8")
    np.testing.assert_array_equal(u._validate_action(swapped), np.clip(swapped.astype(np.float64), -1.0, 1.0))
    clipped = np.empty(3)
    assert numerics.KERNELS.finite_clipped(np.array([-2.0, 0.5, 2.0]), 1.0, -1.0, clipped)
    np.testing.assert_array_equal(clipped, np.minimum(np.maximum([-2.0, 0.5, 2.0], 1.0), -1.0))
    env.close()


@needs_kernels
def test_native_ik_of_a_nan_pose_gives_nan_targets_as_numpy(wipe_vase):
    native, reference = _controllers(wipe_vase)
    start = wipe_vase.unwrapped.controller
    q_nan = start.q_target.copy()
    q_nan[2] = np.nan
    with np.errstate(invalid="ignore"):
        expected = reference.solve_ik(start.target_pos, start.target_mat, q_nan)
    assert np.isnan(expected).all()
    assert np.isnan(native.solve_ik(start.target_pos, start.target_mat, q_nan)).all()


@needs_kernels
def test_controller_settings_changed_after_construction_reach_both_paths(wipe_vase):
    native, reference = _controllers(wipe_vase)
    start = wipe_vase.unwrapped.controller
    target = start.target_pos + np.array([0.01, 0.0, 0.0])
    for controller in (native, reference):
        controller.damping = 0.5
    np.testing.assert_allclose(native.solve_ik(target, start.target_mat, start.q_target),
                               reference.solve_ik(target, start.target_mat, start.q_target), atol=1e-12)
    before = native.solve_ik(target, start.target_mat, start.q_target)
    for controller in (native, reference):
        controller.nullspace_gain = 0.5  # the posture pull, a kernel parameter too
    after = native.solve_ik(target, start.target_mat, start.q_target)
    assert np.abs(after - before).max() > 1e-4
    np.testing.assert_allclose(after, reference.solve_ik(target, start.target_mat, start.q_target), atol=1e-12)
    for controller in (native, reference):
        controller.damping = 0.0
        with pytest.raises(ValueError, match="damping must be positive"):
            controller.solve_ik(target, start.target_mat, start.q_target)


def _pair_reads_both_ways(model, geoms_a, geoms_b):
    from vtwam_gym.scene import ContactPair

    return ContactPair(model, geoms_a, geoms_b, native=True), ContactPair(model, geoms_a, geoms_b, native=False)


def _assert_same_contacts(native, reference) -> None:
    for field in ("positions", "normal_forces", "penetrations"):
        np.testing.assert_array_equal(getattr(native, field), getattr(reference, field), err_msg=field)


@needs_kernels
@pytest.mark.parametrize("task, pair_attribute", [("WipeVase", "_head_on_vase"), ("SwipeCard", "_card_on_reader")])
def test_contact_selection_compiled_equals_numpy_along_an_expert_rollout(task, pair_attribute):
    env = gym.make(vtwam_gym.task_id(task), camera=False)
    u = env.unwrapped
    obs, _ = env.reset(seed=2)
    expert = u.make_expert()
    pair = getattr(u, pair_attribute)
    native, reference = _pair_reads_both_ways(u.model, np.flatnonzero(pair._side == 1), np.flatnonzero(pair._side == 2))
    # The pad contacts too: another pair, several contacts a step (box on box).
    pad = u.model.geom("left_pad").id
    tool = [g for g in range(u.model.ngeom) if u.model.geom_bodyid[g] == u._tool]
    pad_native, pad_reference = _pair_reads_both_ways(u.model, pad, tool)
    touching = several = 0
    for _ in range(150):
        obs, *_ = env.step(expert(obs))
        found = native.read(u.data)
        _assert_same_contacts(found, reference.read(u.data))
        _assert_same_contacts(pad_native.read(u.data), pad_reference.read(u.data))
        touching += len(found) > 0
        several += len(pad_native.read(u.data)) > 1
    assert touching > 20 and several > 20  # the comparison covered contacts, not only empty reads
    env.close()


@needs_kernels
def test_contact_kernel_skips_inactive_contacts_and_reads_strided_fields():
    kernels = numerics.KERNELS
    # Contact structs as mjData holds them: the fields are strided views of one record array.
    record = np.dtype([("dist", "f8"), ("pos", "f8", 3), ("geom", "i4", 2), ("efc_address", "i4")])
    contacts = np.zeros(4, record)
    contacts["geom"] = [[0, 2], [2, 1], [0, 1], [1, 2]]
    contacts["efc_address"] = [0, 3, 6, -1]  # the last one excluded: no constraint rows
    contacts["dist"] = [-0.001, -0.002, 0.0, -0.003]
    contacts["pos"] = np.arange(12.0).reshape(4, 3)
    efc_force = np.arange(9.0) + 0.5
    side = np.array([1, 2, 2], np.int64)  # geom 0 in set a, geoms 1 and 2 in set b
    out = np.empty((4, 3)), np.empty(4), np.empty(4)
    count = kernels.pair_contacts(contacts["geom"], contacts["efc_address"], contacts["pos"], contacts["dist"],
                                  efc_force, side, *out)
    assert count == 2  # (0, 2) and (0, 1); (2, 1) is within set b, (1, 2) is inactive
    np.testing.assert_array_equal(out[0][:2], [[0, 1, 2], [6, 7, 8]])
    np.testing.assert_array_equal(out[1][:2], [0.5, 6.5])
    np.testing.assert_array_equal(out[2][:2], [0.001, -0.0])
    assert np.signbit(out[2][1])  # -dist of +0.0 is -0.0, as numpy's negation gives


@needs_kernels
def test_contact_kernel_refuses_arguments_that_would_overrun():
    kernels = numerics.KERNELS
    geom = np.array([[0, 5]], np.int32)
    address = np.array([0], np.int32)
    pos, dist = np.zeros((1, 3)), np.zeros(1)
    side = np.array([1, 2], np.int64)
    out = np.empty((1, 3)), np.empty(1), np.empty(1)
    with pytest.raises(ValueError, match="outside"):
        kernels.pair_contacts(geom, address, pos, dist, np.zeros(1), side, *out)  # geom 5 of 2
    geom[0, 1] = 1
    with pytest.raises(ValueError, match=r"efc_address\[0\] = 4 is outside"):
        kernels.pair_contacts(geom, np.array([4], np.int32), pos, dist, np.zeros(2), side, *out)
    with pytest.raises(ValueError, match="positions_out must hold 3 values"):
        kernels.pair_contacts(geom, address, pos, dist, np.zeros(1), side, np.empty(2), *out[1:])
    with pytest.raises(ValueError, match="geom must have dtype int32"):
        kernels.pair_contacts(geom.astype(np.int64), address, pos, dist, np.zeros(1), side, *out)
    with pytest.raises(ValueError, match=r"pos must have shape \(1, 3\)"):
        kernels.pair_contacts(geom, address, np.zeros((1, 2)), dist, np.zeros(1), side, *out)
    with pytest.raises(TypeError, match="takes 9 arguments"):
        kernels.pair_contacts(geom, address, pos, dist, np.zeros(1), side)


def test_native_contact_selection_without_kernels_is_refused(wipe_vase, monkeypatch):
    from vtwam_gym import scene

    monkeypatch.setattr(scene, "KERNELS", None)
    with pytest.raises(ValueError, match="compiled kernels"):
        scene.ContactPair(wipe_vase.unwrapped.model, 0, 1, native=True)
    assert not scene.ContactPair(wipe_vase.unwrapped.model, 0, 1).native


def _coverage_cases(seed: int, cases: int):
    """Random cells and points, with points placed on a cell's radius (the boundary the rounding decides)."""
    rng = np.random.default_rng(seed)
    for _ in range(cases):
        cells, points = int(rng.integers(1, 40)), int(rng.integers(1, 5))
        centres = rng.uniform(-0.05, 0.05, (cells, 3))
        pressed = centres[rng.integers(0, cells, points)] + rng.normal(0.0, 0.004, (points, 3))
        radius = float(np.linalg.norm(pressed[0] - centres[rng.integers(0, cells)]))  # exactly at a distance
        done = rng.random(cells) < 0.3
        yield centres, pressed, radius * float(rng.choice([1.0, 1.0 + 1e-15, 1.0 - 1e-15])), done


@needs_kernels
def test_coverage_cells_are_marked_alike_by_the_kernel_and_numpy(monkeypatch):
    from vtwam_gym import env as env_module
    from vtwam_gym.env import CoverageCells

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody>" + "".join(
        f'<geom name="m{i}" type="sphere" size="0.001"/>' for i in range(40)) + "</worldbody></mujoco>")
    marked = 0
    for centres, pressed, radius, done in _coverage_cases(0, 400):
        results = []
        for kernels in (numerics.KERNELS, None):
            monkeypatch.setattr(env_module, "KERNELS", kernels)
            cells = CoverageCells(model, np.arange(len(centres)))
            cells.mark_done(done)
            cells.mark_near(lambda c=centres: c, pressed, radius)
            results.append((cells.done.copy(), cells.newly_done))
        np.testing.assert_array_equal(results[0][0], results[1][0])
        assert results[0][1] == results[1][1] == int(np.count_nonzero(results[0][0] & ~done))
        marked += results[0][1]
    assert marked > 100  # the cases mark cells, boundary ones included


@needs_kernels
def test_cells_near_refuses_mismatched_arguments():
    kernel = numerics.KERNELS.cells_near
    centres, points = np.zeros((4, 3)), np.zeros((2, 3))
    done, new = np.zeros(4, bool), np.zeros(4, bool)
    assert kernel(centres, points, done, new, 1e-4) == 4 and new.all()
    with pytest.raises(ValueError, match="done must hold 4 values"):
        kernel(centres, points, done[:3].copy(), new, 1e-4)
    with pytest.raises(ValueError, match="new_out must have dtype bool"):
        kernel(centres, points, done, np.zeros(4, np.uint8), 1e-4)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        kernel(centres.ravel()[:-1].copy(), points, done, new, 1e-4)


@needs_kernels
def test_command_action_is_command_within_limits_of_the_scaled_action():
    """The environment's call scales the action inside the kernel: the same pose and joint targets, bit for bit,
    as scaling it in numpy first."""
    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    env.reset(seed=0)
    u = env.unwrapped
    rng = np.random.default_rng(2)
    scaled, fused = CartesianController(u.model, native=True), CartesianController(u.model, native=True)
    for controller in (scaled, fused):
        controller.reset(u.data.qpos[u._arm_qadr])
    lim = scaled.limits
    for _ in range(30):
        action = rng.uniform(-1, 1, 7)
        measured = u.data.site_xpos[u._tcp] + rng.normal(0, 0.003, 3)
        expected = scaled.command_within_limits(action[:3] * lim.max_delta_pos, action[3:6] * lim.max_delta_rot,
                                                measured)
        np.testing.assert_array_equal(fused.command_action(action, measured), expected)
        np.testing.assert_array_equal(fused.target_mat, scaled.target_mat)
    env.close()


@needs_kernels
def test_proprio_kernel_equals_the_numpy_layout(monkeypatch):
    from vtwam_gym import env as env_module

    env = gym.make("VTWAM/InsertTube-v0", camera=False)
    obs, _ = env.reset(seed=3)
    expert = vtwam_gym.make_expert(env)
    for _ in range(20):
        obs, *_ = env.step(expert(obs))
        compiled = env.unwrapped.proprio()
        monkeypatch.setattr(env_module, "KERNELS", None)
        reference = env.unwrapped.proprio()
        monkeypatch.setattr(env_module, "KERNELS", numerics.KERNELS)
        np.testing.assert_array_equal(compiled, reference)
        np.testing.assert_array_equal(obs["proprio"], compiled)
    kernel, u = numerics.KERNELS.proprio, env.unwrapped
    arrays = u.data_arrays
    with pytest.raises(ValueError, match="tcp_site 999"):
        kernel(arrays.site_xpos, arrays.site_xmat, arrays.qpos, u._finger_qadr, u._arm_qadr_array,
               np.empty(17, np.float32), 999)
    with pytest.raises(ValueError, match="finger_qpos_address"):
        kernel(arrays.site_xpos, arrays.site_xmat, arrays.qpos, u._finger_qadr + 1000, u._arm_qadr_array,
               np.empty(17, np.float32), u._tcp)
    with pytest.raises(ValueError, match="out must hold 17 values"):
        kernel(arrays.site_xpos, arrays.site_xmat, arrays.qpos, u._finger_qadr, u._arm_qadr_array,
               np.empty(16, np.float32), u._tcp)
    env.close()


# ------------------------------------------------------------ MuJoCo calls from C

needs_mujoco_calls = pytest.mark.skipif(numerics.MUJOCO_CALLS is None,
                                        reason="kernels not compiled with MuJoCo's headers, or another MuJoCo")


def _stepped_pair(task: str, seed: int):
    """Two copies of one env at the same state: the first steps with MuJoCo's calls from C, the second from
    Python."""
    from_c = gym.make(task, camera=False).unwrapped
    from_c.reset(seed=seed)
    from_python = gym.make(task, camera=False).unwrapped
    from_python.reset(seed=seed)
    assert from_c.mujoco_calls_from_c
    from_python.mujoco_calls_from_c = False
    return from_c, from_python


@needs_mujoco_calls
@pytest.mark.parametrize("task", ["VTWAM/WipeVase-v0", "VTWAM/SwipeCard-v0"])
def test_steps_with_mujoco_calls_from_c_equal_those_from_python(task):
    """The compiled action → ctrl and physics substeps give the Python path's numbers bit for bit: state,
    controller, observation and reward, over actions beyond [-1, 1], in float32 and float64, and the expert's."""
    from_c, from_python = _stepped_pair(task, seed=4)
    expert = vtwam_gym.make_expert(from_c)
    rng = np.random.default_rng(0)
    obs = from_c._last_obs
    for step in range(60):
        if step % 3 == 0:
            action = np.asarray(expert(obs), dtype=np.float32)
        else:
            action = rng.uniform(-1.6, 1.6, 7).astype(np.float32 if step % 2 else np.float64)
        obs, reward, *_ = from_c.step(action)
        obs_py, reward_py, *_ = from_python.step(action)
        assert reward == reward_py
        for key in obs:
            np.testing.assert_array_equal(obs[key], obs_py[key])
        for name in ("qpos", "qvel", "ctrl", "act"):
            np.testing.assert_array_equal(getattr(from_c.data, name), getattr(from_python.data, name))
        for name in ("target_pos", "target_mat", "q_target"):
            np.testing.assert_array_equal(getattr(from_c.controller, name), getattr(from_python.controller, name))
        np.testing.assert_array_equal(from_c.controller._kin.qpos, from_python.controller._kin.qpos)
        assert not from_c.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_SENSOR  # the flag is restored


@needs_mujoco_calls
def test_a_bad_action_changes_nothing_on_the_compiled_path(wipe_vase):
    u = wipe_vase.unwrapped
    assert u.mujoco_calls_from_c
    ctrl, target = u.data.ctrl.copy(), u.controller.target_pos.copy()
    for bad in (np.array([0, 0, np.nan, 0, 0, 0, 1], np.float32), np.array([0, np.inf, 0, 0, 0, 0, 1.0])):
        with pytest.raises(ValueError, match="finite"):
            u.step(bad)
        np.testing.assert_array_equal(u.data.ctrl, ctrl)
        np.testing.assert_array_equal(u.controller.target_pos, target)
    with pytest.raises(ValueError, match="shape"):
        u.step(np.zeros(6, np.float32))
    u.step(np.zeros(7, np.int64))  # (another dtype takes the Python path: the same numbers)


@needs_mujoco_calls
def test_instability_is_detected_alike_from_c_and_from_python():
    for from_c_path in (True, False):
        env = gym.make("VTWAM/WipeVase-v0", camera=False).unwrapped
        env.reset(seed=0)
        env.mujoco_calls_from_c = from_c_path
        env.data.qvel[:] = 1e12  # diverges within the step
        _, _, _, truncated, info = env.step(np.zeros(7, np.float32))
        assert truncated and info["physics_unstable"], from_c_path


@needs_mujoco_calls
def test_a_mujoco_error_in_the_compiled_step_raises_fatal_error_and_leaves_mujoco_usable():
    """An out-of-memory error inside MuJoCo (a scene whose arena is far too small for its contacts) is
    raised as mujoco.FatalError, as the bindings raise it, and the sensor flag is restored."""
    boxes = "".join(f'<body pos="0 0 {0.05 + 0.1 * i}"><freejoint/><geom type="box" size=".05 .05 .05"/></body>'
                    for i in range(20))
    model = mujoco.MjModel.from_xml_string(
        f'<mujoco><size memory="16K"/><worldbody><geom type="plane" size="1 1 .1"/>{boxes}</worldbody></mujoco>')
    data = mujoco.MjData(model)
    with pytest.raises(mujoco.FatalError) as from_python:
        for _ in range(200):
            mujoco.mj_step(model, data)
    data = mujoco.MjData(model)
    with pytest.raises(mujoco.FatalError) as from_c:
        for _ in range(200):
            numerics.KERNELS.simulate(model, data, 2)
    assert str(from_c.value) == str(from_python.value)
    assert not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_SENSOR
    ball = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><freejoint/><geom size=".1"/></body></worldbody>'
                                          '</mujoco>')
    ball_data = mujoco.MjData(ball)
    assert numerics.KERNELS.simulate(ball, ball_data, 3) and ball_data.time > 0  # both work on afterwards
    mujoco.mj_step(ball, ball_data)


@needs_mujoco_calls
def test_mujoco_calling_kernels_refuse_bad_arguments(wipe_vase):
    u = wipe_vase.unwrapped
    kernels, c = numerics.KERNELS, u.controller
    with pytest.raises(TypeError, match="MjModel"):
        kernels.simulate(u.data, u.data, 17)
    with pytest.raises(TypeError, match="MjData"):
        kernels.simulate(u.model, u.model, 17)
    with pytest.raises(ValueError, match="at least 1"):
        kernels.simulate(u.model, u.data, 0)

    def command(**changes):
        args = dict(action=np.zeros(7, np.float32), measured=u.data.site_xpos[u._tcp], qadr=c._qadr_array,
                    dof=c._dofadr, pos=c.target_pos, mat=c.target_mat, q=c.q_target, rest=c.rest_qpos,
                    low=c._qlow, high=c._qhigh, wlow=c._workspace_low, whigh=c._workspace_high,
                    pose=c._action_pose_params, ik=c._ik_params, jac=c._jac, pos_out=np.empty(3),
                    mat_out=np.empty((3, 3)), q_out=np.empty(7), ctrl=u.data.ctrl, site=c._site_id,
                    iterations=1, gripper=7)
        args.update(changes)
        return kernels.arm_command(u.model, c._kin, *args.values())

    assert command() is True
    with pytest.raises(ValueError, match="7 float32 or float64"):
        command(action=np.zeros(6))
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        command(action=np.zeros((7, 1)))
    with pytest.raises(ValueError, match="jacobian must hold"):
        command(jac=np.zeros((6, 3)))
    with pytest.raises(ValueError, match="dof_index"):
        command(dof=c._dofadr + u.model.nv)
    with pytest.raises(ValueError, match="qpos_address"):
        command(qadr=c._qadr_array + u.model.nq)
    with pytest.raises(ValueError, match="ctrl must hold"):
        command(ctrl=np.zeros(8))
    with pytest.raises(ValueError, match="site"):
        command(site=u.model.nsite)
    with pytest.raises(ValueError, match="q_out must be a C-contiguous writable"):
        command(q_out=np.empty(14)[::2])
    with pytest.raises(TypeError, match="MjData"):
        kernels.arm_command(u.model, u.model, *([None] * 22))


@needs_mujoco_calls
def test_contact_kernels_read_an_mjdata_in_place_as_its_strided_views():
    """pair_contacts and taxel_depths given the MjData read its contact structs in place: the same numbers as
    given data.contact's strided views, and outputs too short for its contacts are refused."""
    kernels = numerics.KERNELS
    env = gym.make("VTWAM/SwipeCard-v0", camera=False)
    u = env.unwrapped
    obs, _ = env.reset(seed=2)
    expert = u.make_expert()
    ind = u.xense.indentation
    pad = u.model.geom("left_pad").id
    side = np.zeros(u.model.ngeom, np.int64)
    side[pad] = 1
    side[[g for g in range(u.model.ngeom) if u.model.geom_bodyid[g] == u._tool]] = 2
    geometry = (ind.geom_weld, ind.geom_shape, u.model.geom_size, u.data.geom_xpos, u.data.geom_xmat,
                ind.plate_geoms, ind._reach, ind._vertex_rows)
    found = 0
    for _ in range(60):
        obs, *_ = env.step(expert(obs))
        data, contact, n = u.data, u.data.contact, u.data.ncon
        in_place, viewed = [(np.empty((n, 3)), np.empty(n), np.empty(n)) for _ in range(2)]
        count = kernels.pair_contacts(data, side, *in_place)
        assert count == kernels.pair_contacts(contact.geom, contact.efc_address, contact.pos, contact.dist,
                                              data.efc_force, side, *viewed)
        for a, b in zip(in_place, viewed, strict=True):
            assert a[:count].tobytes() == b[:count].tobytes()
        found += count
        depth_in_place, depth_viewed = np.empty(ind.shape), np.empty(ind.shape)
        kernels.taxel_depths(data, *geometry, depth_in_place)
        kernels.taxel_depths(contact.geom, *geometry, depth_viewed)
        assert depth_in_place.tobytes() == depth_viewed.tobytes()
    assert found > 60 and np.count_nonzero(depth_in_place) > 0
    with pytest.raises(ValueError, match="positions_out must hold"):
        kernels.pair_contacts(u.data, side, np.empty((n - 1, 3)), np.empty(n - 1), np.empty(n - 1))
    env.close()


@needs_mujoco_calls
def test_xense_read_in_place_equals_the_two_kernels_on_views():
    """The one-call sensor (depths and model on the MjData in place) gives the bits of taxel_depths then
    xense_measure on the data's views, and refuses geometry that is not the model's."""
    kernels = numerics.KERNELS
    env = gym.make("VTWAM/PeelCucumber-v0", camera=False)
    u = env.unwrapped
    obs, _ = env.reset(seed=5)
    expert = u.make_expert()
    pads = u.xense
    ind = pads.indentation
    shape = pads._field_shape
    for _ in range(40):
        obs, *_ = env.step(expert(obs))
        one = [np.empty(shape), np.empty(shape), np.empty((2, 6)), np.empty((6, 35, 20), np.float32)]
        two = [np.empty(shape), np.empty(shape), np.empty((2, 6)), np.empty((6, 35, 20), np.float32)]
        depth_one, depth_two = np.empty(ind.shape), np.empty(ind.shape)
        kernels.xense_read(u.model, u.data, *ind.kernel_geometry, depth_one, *pads._kernel_constants,
                           pads._kernel_params, *one)
        weld, shapes, plates, reach, rows = ind.kernel_geometry
        kernels.taxel_depths(u.data.contact.geom, weld, shapes, u.model.geom_size, u.data.geom_xpos,
                             u.data.geom_xmat, plates, reach, rows, depth_two)
        kernels.xense_measure(u.data.sensordata, depth_two, u.data.site_xpos, u.data.site_xmat,
                              *pads._kernel_constants, pads._kernel_params, *two)
        assert depth_one.tobytes() == depth_two.tobytes()
        for a, b in zip(one, two, strict=True):
            assert a.tobytes() == b.tobytes()
    assert np.count_nonzero(depth_one) > 0
    with pytest.raises(ValueError, match="geom_weld must hold the model's"):
        kernels.xense_read(u.model, u.data, weld[:-1].copy(), shapes[:-1].copy(), plates, reach, rows, depth_one,
                           *pads._kernel_constants, pads._kernel_params, *one)
    with pytest.raises(ValueError, match="observation_out must have dtype float32"):
        kernels.xense_read(u.model, u.data, *ind.kernel_geometry, depth_one, *pads._kernel_constants,
                           pads._kernel_params, *one[:3], np.empty((6, 35, 20)))
    env.close()


def test_coverage_fraction_is_the_done_count_and_the_mask_is_read_only():
    """The coverage comes from a count kept as cells get done (no pass over the mask each step): it stays the
    mask's own count through mark_near and mark_done, and the mask refuses writes that would bypass it."""
    from vtwam_gym.env import CoverageCells

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody>" + "".join(
        f'<geom name="m{i}" type="sphere" size="0.001"/>' for i in range(40)) + "</worldbody></mujoco>")
    rng = np.random.default_rng(3)
    centres = rng.uniform(-0.05, 0.05, (40, 3))
    cells = CoverageCells(model, np.arange(40))
    for step in range(30):
        if step % 3 == 0:
            cells.mark_done(rng.random(40) < 0.05)
        else:
            cells.mark_near(centres, rng.uniform(-0.05, 0.05, (2, 3)), 0.01)
        assert cells.fraction == np.count_nonzero(cells.done) / 40
    assert 0 < cells.fraction < 1
    with pytest.raises(ValueError, match="read-only"):
        cells.done[0] = True


@needs_kernels
def test_kernels_are_compiled_with_mujoco_headers_and_bind_to_the_installed_mujoco():
    """The build requirements pin the MuJoCo the package runs with, so the kernels are compiled with its headers
    and bind to it: else every test of the MuJoCo-calling kernels would skip unnoticed (a build without the
    headers still runs, making those calls from Python)."""
    assert hasattr(numerics.KERNELS, "bind_mujoco"), "kernels compiled without MuJoCo's headers (setup.py)"
    assert numerics.MUJOCO_CALLS is numerics.KERNELS
    env = gym.make("VTWAM/WipeVase-v0", camera=False)
    assert env.unwrapped.mujoco_calls_from_c and env.unwrapped.controller.mujoco_calls_from_c
    env.close()


@needs_mujoco_calls
def test_several_ik_iterations_and_state_the_kernel_does_not_take_match_the_python_path():
    from_c, from_python = _stepped_pair("VTWAM/InsertTube-v0", seed=1)
    rng = np.random.default_rng(1)
    for step in range(12):
        for env in (from_c, from_python):
            env.controller.iterations = 3 if step < 8 else 0  # (0: the kernel refuses, the Python path holds q)
            if step == 4:  # a pose the kernel does not take as it is: the Python path converts it
                env.controller.target_pos = env.controller.target_pos.tolist()
        action = rng.uniform(-1, 1, 7).astype(np.float32)
        for env in (from_c, from_python):
            env.step(action)
        np.testing.assert_array_equal(from_c.data.qpos, from_python.data.qpos)
        np.testing.assert_array_equal(from_c.controller.q_target, from_python.controller.q_target)


@needs_mujoco_calls
def test_simulate_of_one_substep_is_one_mj_step_with_sensors():
    env = gym.make("VTWAM/SwipeCard-v0", camera=False).unwrapped
    env.reset(seed=0)
    copy = mujoco.MjData(env.model)
    mujoco.mj_copyData(copy, env.model, env.data)
    assert numerics.KERNELS.simulate(env.model, env.data, 1)
    mujoco.mj_step(env.model, copy)
    np.testing.assert_array_equal(env.data.qpos, copy.qpos)
    np.testing.assert_array_equal(env.data.sensordata, copy.sensordata)


@needs_mujoco_calls
def test_a_python_callback_exception_inside_the_compiled_step_is_raised_as_itself():
    """A raising MuJoCo callback stops the compiled substeps with its own exception, as mujoco.mj_step raises it;
    a kernel called from inside another's MuJoCo call leaves the outer one's error handling intact."""
    env = gym.make("VTWAM/WipeVase-v0", camera=False).unwrapped
    env.reset(seed=0)
    ball = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><freejoint/><geom size=".1"/></body></worldbody>'
                                          '</mujoco>')
    ball_data = mujoco.MjData(ball)

    def nested_then_raise(model, data):
        if model is not ball:
            numerics.KERNELS.simulate(ball, ball_data, 2)  # a whole guarded call inside the outer mj_step
            raise ZeroDivisionError("from the callback")

    try:
        mujoco.set_mjcb_control(nested_then_raise)
        with pytest.raises(ZeroDivisionError, match="from the callback"):
            numerics.KERNELS.simulate(env.model, env.data, 3)
        with pytest.raises(ZeroDivisionError, match="from the callback"):
            mujoco.mj_step(env.model, env.data)
    finally:
        mujoco.set_mjcb_control(None)
    assert ball_data.time > 0 and numerics.KERNELS.simulate(env.model, env.data, 2)


@needs_mujoco_calls
def test_mujoco_calling_kernels_refuse_data_of_another_model(wipe_vase):
    u = wipe_vase.unwrapped
    other = mujoco.MjData(mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/>"
                                                          "</body></worldbody></mujoco>"))
    with pytest.raises(ValueError, match="data was made for a model of other sizes"):
        numerics.KERNELS.simulate(u.model, other, 17)
    twin = __import__("copy").deepcopy(u.data)  # (a deep copy of an MjData copies its model: same sizes, taken)
    assert numerics.KERNELS.simulate(u.model, twin, 2)


@needs_mujoco_calls
@pytest.mark.parametrize("elsewhere", ["kernels_unbound", "no_kernels"])
def test_an_env_pickled_on_the_compiled_path_steps_where_the_kernels_are_off(tmp_path, elsewhere):
    """Unpickled in a process whose kernels are not bound to MuJoCo (built without its headers, another MuJoCo)
    the env makes the MuJoCo calls from Python, with the same numbers; in one without kernels at all
    (VTWAM_DISABLE_KERNELS), every object that chose a kernel computes with numpy (numpy's rounding)."""
    import pickle

    env = gym.make("VTWAM/WipeVase-v0", camera=False).unwrapped
    env.reset(seed=0)
    path = tmp_path / "env.pkl"
    path.write_bytes(pickle.dumps(env))
    unbind = "numerics.MUJOCO_CALLS = None; " if elsewhere == "kernels_unbound" else ""
    code = ("import pickle, sys, numpy as np; from vtwam_gym import numerics; " + unbind +
            "env = pickle.loads(open(sys.argv[1], 'rb').read()); obs, *_ = env.step(np.zeros(7, np.float32)); "
            "print(env.mujoco_calls_from_c, env.controller.native, env.xense.native, "
            "' '.join(map(repr, obs['proprio'].tolist())))")
    variables = {**os.environ, numerics.DISABLE_KERNELS_VARIABLE: "1" if elsewhere == "no_kernels" else "0"}
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True,
                         env=variables).stdout.split()
    expected, *_ = env.step(np.zeros(7, np.float32))
    native = str(elsewhere == "kernels_unbound")
    assert out[:3] == ["False", native, native]
    proprio = np.array([float(x) for x in out[3:]], np.float32)
    if elsewhere == "kernels_unbound":
        np.testing.assert_array_equal(proprio, expected["proprio"])
    else:
        np.testing.assert_allclose(proprio, expected["proprio"], atol=1e-6)
