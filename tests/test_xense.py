"""Physics of the sim Xense sensor, each test asserting numbers on a pad rig with known loads."""

from __future__ import annotations

import re
from collections import deque

import mujoco
import numpy as np
import pytest
from pad_rig import Rig, rig_xml

from vtwam_gym.robot import RobotConfig
from vtwam_gym.sensors.xense import (
    ElastomerFilter,
    XenseConfig,
    XensePads,
    XenseSensor,
    central_difference_matrix,
    in_contact,
)

SPHERE = '<geom type="sphere" size="0.006" mass="0.05" friction="FRICTION"/>'
PITCH_MM = XenseConfig().pitch_mm


def _components(mask: np.ndarray) -> int:
    """Number of 4-connected components of a boolean grid."""
    seen = np.zeros_like(mask)
    count = 0
    for start in zip(*np.nonzero(mask), strict=True):
        if seen[start]:
            continue
        count += 1
        queue = deque([start])
        seen[start] = True
        while queue:
            r, c = queue.popleft()
            for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
                if 0 <= nr < mask.shape[0] and 0 <= nc < mask.shape[1] and mask[nr, nc] and not seen[nr, nc]:
                    seen[nr, nc] = True
                    queue.append((nr, nc))
    return count


def test_no_contact_reads_exactly_zero():
    rig = Rig(SPHERE, start=(0.0, 0.0, 0.0))  # sphere 14 mm above the pad
    rig.settle([0, 0, 0], 0.1)
    reading = rig.left.read(rig.data)
    assert rig.data.ncon == 0
    assert not reading.deformation.any() and not reading.force.any() and not reading.resultant.any()


def test_pressed_sphere_gives_one_compact_centred_patch_growing_with_force():
    rig = Rig(SPHERE, start=(0.0031, -0.0021, -0.0135))  # off-centre, off the taxel grid
    peaks, areas = [], []
    for force in (1.0, 2.0, 4.0, 8.0, 16.0):
        rig.settle([0, 0, -force])
        dz = rig.left.measure(rig.data).deformation[..., 2]
        patch = dz > 0.05
        assert _components(patch) == 1
        centroid = (rig.left.taxel_xy_mm * dz[..., None]).sum(axis=(0, 1)) / dz.sum()
        # The left pad's frame has y = −world y (it faces up, rotated 180° about x).
        contact_mm = np.array([rig.data.qpos[0], -rig.data.qpos[1]]) * 1e3
        assert np.linalg.norm(centroid - contact_mm) < PITCH_MM
        peaks.append(dz.max())
        areas.append(int(patch.sum()))
    assert np.all(np.diff(peaks) > 0), peaks
    assert np.all(np.diff(areas) > 0), areas
    assert areas[-1] < 0.5 * dz.size  # still a compact patch, not the whole pad


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_drag_under_static_friction_gives_signed_shear(direction):
    rig = Rig(SPHERE, start=(0.0, 0.0, -0.0135))
    rig.settle([0, 0, -6.0])
    rig.settle([direction * 1.0, 0, -6.0])  # 1 N tangential, well below mu * Fn = 6 N
    reading = rig.left.measure(rig.data)
    dz = reading.deformation[..., 2]
    in_patch = dz > 0.2
    shear_x = reading.deformation[..., 0][in_patch]
    assert np.sign(shear_x.sum()) == direction
    assert (np.sign(shear_x) == direction).mean() > 0.9
    assert reading.resultant[0] == pytest.approx(direction * 1.0, rel=0.05)


def test_stick_below_friction_limit_and_slip_above():
    normal = 5.0
    mu = RobotConfig().pad_friction[0]  # the pad has contact priority: its friction coefficient applies
    rig = Rig(SPHERE, start=(0.0, 0.0, -0.0135))
    rig.settle([0, 0, -normal])
    rig.settle([0.5 * mu * normal, 0, -normal])  # half the friction limit
    first = rig.left.measure(rig.data).deformation[..., 0].sum()
    x_first = rig.data.qpos[0]
    rig.settle([0.5 * mu * normal, 0, -normal], 0.4)
    second = rig.left.measure(rig.data).deformation[..., 0].sum()
    assert second == pytest.approx(first, rel=0.02)  # the shear holds
    creep_speed = abs(rig.data.qpos[0] - x_first) / 0.4

    rig.settle([1.5 * mu * normal, 0, -normal], 0.005)  # above the limit: slips
    x_slip = rig.data.qpos[0]
    sliding = rig.left.measure(rig.data).resultant
    rig.settle([1.5 * mu * normal, 0, -normal], 0.02)
    slip_speed = (rig.data.qpos[0] - x_slip) / 0.02
    assert slip_speed > 0.1  # slides at tens of centimetres per second (the slide joint's damping limits it)
    # Sticks: MuJoCo's soft friction lets a held load creep slowly, orders of magnitude below the slip.
    assert creep_speed < 0.02 * slip_speed
    # While sliding the shear sits on the friction cone: Ft = mu * Fn (Fn bounces as the ball chatters).
    assert sliding[0] == pytest.approx(mu * sliding[2], rel=0.05)


def test_symmetric_squeeze_gives_mirror_consistent_fields():
    rig = Rig('<geom type="sphere" size="0.0205" mass="0.05" friction="FRICTION"/>', two_pads=True,
              start=(0.0024, 0.0017, 0.0))
    rig.settle([0, 0, 0], 0.3)
    left = rig.left.measure(rig.data).deformation
    right = rig.right.measure(rig.data).deformation
    assert left[..., 2].max() > 0.1
    # The sensors are the same device rotated 180° about the finger axis: columns and dy flip.
    mirrored = right[:, ::-1].copy()
    mirrored[..., 1] *= -1
    np.testing.assert_allclose(mirrored, left, atol=0.02 * left[..., 2].max())
    assert left[..., 2].sum() == pytest.approx(right[..., 2].sum(), rel=0.02)


@pytest.mark.parametrize("force", [2.0, 8.0])
def test_resultant_normal_force_matches_mujoco_contacts(force):
    rig = Rig(SPHERE, start=(0.001, 0.0, -0.0135))
    rig.settle([0, 0, -force])
    reading = rig.left.measure(rig.data)
    assert reading.resultant[2] == pytest.approx(rig.normal_contact_force(), rel=0.10)
    assert reading.resultant[2] == pytest.approx(force, rel=0.05)  # statics: the pad carries the push
    assert reading.force[..., 2].sum() == pytest.approx(reading.resultant[2], rel=1e-6)


def test_imperfections_are_seeded_and_latency_delays_one_frame():
    config = XenseConfig(noise_std_mm=0.02, gain_std=0.1, bias_std_mm=0.01, dead_taxel_fraction=0.05,
                         latency_frames=1)
    rig = Rig(SPHERE, start=(0.0, 0.0, -0.0135), config=config)
    rig.left.reset(np.random.default_rng(5))
    rig.settle([0, 0, -2.0])
    first = rig.left.read(rig.data)  # latency buffer holds only this frame
    rig.settle([0, 0, -8.0])
    delayed = rig.left.read(rig.data)  # still reports the 2 N frame (plus fresh noise)
    assert abs(delayed.resultant[2] - 2.0) < 0.1
    again = Rig(SPHERE, start=(0.0, 0.0, -0.0135), config=config)
    again.left.reset(np.random.default_rng(5))
    again.settle([0, 0, -2.0])
    np.testing.assert_array_equal(again.left.read(again.data).deformation, first.deformation)
    dead = first.deformation[..., 2] == 0
    assert 0.02 < dead.mean() < 0.9


def test_elastomer_filter_is_a_clamped_smoothing():
    filt = ElastomerFilter(35, 20, spread_taxels=1.0)
    point = np.zeros((35, 20))
    point[17, 10] = 1.0
    out = filt(point)
    assert out[17, 10] < 1.0 and out[17, 10] == out.max()
    assert out[16, 10] > 0 and out[17, 11] > 0  # spread to neighbours
    np.testing.assert_allclose(out[16, 10], out[18, 10], rtol=1e-6)  # symmetric
    flat = filt(np.ones((35, 20)))
    assert flat[17, 10] == pytest.approx(1.0, abs=0.01)  # unit gain far from the clamped border
    assert flat[0, 10] < 0.8  # clamped at the frame


def test_invalid_config_is_refused():
    with pytest.raises(ValueError, match="pitch_mm"):
        XenseConfig(pitch_mm=0)
    with pytest.raises(ValueError, match="dead_taxel_fraction"):
        XenseConfig(dead_taxel_fraction=1.5)


def _mujoco_pad_wrench(rig: Rig, side: str) -> np.ndarray:
    """Reference: the wrench (6,) on pad ``side`` summed contact by contact from ``mj_contactForce`` (force and
    frictional torque in each contact frame), about the pad centre, in the pad frame."""
    model, data = rig.model, rig.data
    pad = model.geom(f"{side}_pad").id
    site = model.site(f"{side}_pad_frame").id
    centre, frame = data.site_xpos[site], data.site_xmat[site].reshape(3, 3)
    force, moment, f6 = np.zeros(3), np.zeros(3), np.zeros(6)
    for c in range(data.ncon):
        contact = data.contact[c]
        if pad not in contact.geom or contact.efc_address < 0:
            continue
        mujoco.mj_contactForce(model, data, c, f6)
        basis = contact.frame.reshape(3, 3)  # rows: normal, tangents (world); the wrench acts on geom2
        sign = 1.0 if contact.geom[1] == pad else -1.0
        f, tau = sign * basis.T @ f6[:3], sign * basis.T @ f6[3:]
        force += f
        moment += tau + np.cross(contact.pos - centre, f)
    return np.concatenate([frame.T @ force, frame.T @ moment])


def test_pad_wrench_is_the_sum_of_mujoco_contact_wrenches():
    rig = Rig('<geom type="sphere" size="0.0205" mass="0.05" friction="FRICTION"/>', two_pads=True,
              start=(0.0024, 0.0017, 0.0))
    rig.settle([0.8, -0.5, 0.3], 0.3)  # squeezed, with a tangential load and a twist-free offset
    assert rig.data.ncon >= 2
    for sensor in (rig.left, rig.right):
        reference = _mujoco_pad_wrench(rig, sensor.side)
        assert abs(reference[2]) > 0.5  # a real squeeze
        np.testing.assert_allclose(sensor.pad_wrench(rig.data), reference, atol=1e-9)


def test_pads_read_together_equal_pads_read_one_by_one():
    rig = Rig('<geom type="sphere" size="0.0205" mass="0.05" friction="FRICTION"/>', two_pads=True,
              start=(0.0024, 0.0017, 0.0))
    rig.settle([0.8, -0.5, 0.3], 0.3)
    both = XensePads(rig.model, ("left", "right")).measure(rig.data)
    for index, sensor in enumerate((rig.left, rig.right)):
        alone = sensor.measure(rig.data)
        assert alone.deformation[..., 2].max() > 0.1
        for field in ("deformation", "force", "resultant"):
            np.testing.assert_allclose(getattr(both.pad(index), field), getattr(alone, field), atol=1e-12)


def test_pad_untouched_while_the_other_is_pressed_reads_exactly_zero():
    rig = Rig(SPHERE, two_pads=True, start=(0.0, 0.0, -0.0135))  # the ball rests on the lower pad only
    rig.settle([0, 0, -4.0])
    reading = XensePads(rig.model, ("left", "right")).measure(rig.data)
    assert reading.deformation[0, ..., 2].max() > 0.1
    upper = reading.pad(1)
    assert not upper.deformation.any() and not upper.force.any() and not upper.resultant.any()
    assert not np.signbit(upper.resultant).any()  # +0.0, not -0.0 left over from the pad's contact wrench


def test_elastomer_gradients_are_central_differences_of_the_smoothed_field():
    rng = np.random.default_rng(0)
    depth = np.zeros((2, 35, 20))
    depth[:, 10:16, 5:9] = rng.uniform(0.0, 1.5, (2, 6, 4))
    filt = ElastomerFilter(35, 20, spread_taxels=1.0, spacing=0.8)
    smooth, d_row, d_col = filt.with_gradient(depth)
    np.testing.assert_allclose(smooth, filt(depth), atol=1e-12)
    np.testing.assert_allclose(d_row, central_difference_matrix(35, 0.8) @ smooth, atol=1e-12)
    np.testing.assert_allclose(d_col, smooth @ central_difference_matrix(20, 0.8).T, atol=1e-12)
    assert d_row[0, 12, 6] == pytest.approx((smooth[0, 13, 6] - smooth[0, 11, 6]) / 1.6)
    _, bulge_row, bulge_col = ElastomerFilter(35, 20, 1.0, spacing=0.8, gradient_gain=-0.5).with_gradient(depth)
    np.testing.assert_allclose(bulge_row, -0.5 * d_row, atol=1e-12)
    np.testing.assert_allclose(bulge_col, -0.5 * d_col, atol=1e-12)


def test_model_without_pad_contact_sensor_is_refused():
    xml = rig_xml(SPHERE)
    without = re.sub(r"<contact name=\"left_pad_contact\"[^>]*/>", "", xml)
    assert without != xml
    with pytest.raises(ValueError, match="left_pad_contact"):
        XenseSensor(mujoco.MjModel.from_xml_string(without), "left")


def test_in_contact_needs_three_taxels_on_one_pad():
    tactile = np.zeros((6, 35, 20), np.float32)
    threshold = XenseConfig().contact_threshold_mm
    tactile[2, 0, :2] = tactile[5, 0, :2] = 2 * threshold  # two taxels on each pad: not contact
    tactile[0, 5, :5] = tactile[3, 5, :5] = 1.0  # shear alone is not contact
    assert not in_contact(tactile)
    tactile[5, 10, 10] = threshold  # at the threshold does not count
    assert not in_contact(tactile)
    tactile[5, 10, 11] = 1.01 * threshold  # a third taxel above it on the right pad
    assert in_contact(tactile)


@pytest.mark.parametrize("missing", ["left_tactile", "right_pad_contact"])
def test_pads_refuse_a_model_without_the_sensors_they_read(missing):
    from vtwam_gym.robot import build_robot_spec

    spec = build_robot_spec()
    spec.delete(spec.sensor(missing))
    with pytest.raises(ValueError, match=f"no sensor '{missing}'.*pad_sensors_xml"):
        XensePads(spec.compile())
