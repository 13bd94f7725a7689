"""The xArm7 arm, a parallel gripper with two Xense-carrying pads and a wrist camera, as a ``mujoco.MjSpec``.

Kinematics follow UFACTORY's published modified-DH (Craig) parameters for the xArm7; joint limits are the
ones in UFACTORY's xArm7 description.  Links are primitive geoms with plausible masses (the real arm weighs
about 13.7 kg without gripper) and gravity compensation, as the real arm's controller compensates gravity.
Every joint is position controlled; :mod:`vtwam_gym.control` turns Cartesian commands into joint targets.

The gripper is a Robotiq 2F-85-like parallel gripper: two fingers on slide joints with an 85 mm total stroke
(0 to 42.5 mm each), a force-limited position actuator per finger, and a compliant gel pad on the inner face
of each finger.  Each pad carries a ``builtin="plate"`` mesh with one vertex per taxel, where the sim Xense
sensor reads the indentation from MuJoCo's ``tactile`` sensor on that plate (:func:`pad_sensors_xml`).

Frames (all right-handed):

* ``tcp`` site: between the pad centres.  Its z axis is the approach direction (out of the palm, along the
  fingers), its y axis the closing direction of the left finger (the left finger sits at -y and closes
  toward +y).
* ``left_pad_frame`` / ``right_pad_frame`` sites: origin at the centre of the pad's contact surface, x along
  the finger (toward the fingertip), z into the gel (from the contact surface toward the finger), y = z × x.
  The two sensors are the same device rotated by 180° about the finger axis, as on the real gripper.

The sites are frames, not objects: they sit in site group 4, which MuJoCo's renderers and viewer hide by
default, so the wrist camera never sees the TCP marker between the fingers (and skips drawing it).

The arm links, the flange and the camera housing are in geom group :data:`BEHIND_WRIST_CAMERA_GROUP` (2):
the scene view and MuJoCo's viewer draw them, the wrist camera's renderer skips them.  The camera looks
along the fingers, away from the arm: the flange and housing are rigid with it and outside its view, and the
links stay behind it in every task's workspace (``tests/test_camera.py`` renders each task's expert and
perturbed rollouts with and without them and gets the same pixels).  On a software rasteriser their triangles
(seven link capsules and a cylinder are most of them) cost as much as a sixth of a frame even though none lands
in the image (``benchmarks/render_cost.py``, variant ``rear_parts_drawn``).

Tasks start from :func:`build_robot_spec` and attach their scene with ``spec.worldbody.add_body(...)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

# UFACTORY xArm7 modified-DH parameters, one row per joint i: (a_{i-1} [m], alpha_{i-1} [rad], d_i [m]).
XARM7_MDH: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.267),
    (0.0, -math.pi / 2, 0.0),
    (0.0, math.pi / 2, 0.293),
    (0.0525, math.pi / 2, 0.0),
    (0.0775, math.pi / 2, 0.3425),
    (0.0, math.pi / 2, 0.0),
    (0.076, -math.pi / 2, 0.097),
)

# UFACTORY xArm7 joint limits [rad] (joints 1, 3, 5, 7 are continuous on the real arm: ±2π here).
XARM7_JOINT_LIMITS: tuple[tuple[float, float], ...] = (
    (-2 * math.pi, 2 * math.pi),
    (-2.059, 2.0944),
    (-2 * math.pi, 2 * math.pi),
    (-0.19198, 3.927),
    (-2 * math.pi, 2 * math.pi),
    (-1.69297, math.pi),
    (-2 * math.pi, 2 * math.pi),
)

# Link masses [kg], roughly the published xArm7 link masses.
XARM7_LINK_MASSES: tuple[float, ...] = (2.4, 2.1, 1.8, 1.7, 1.6, 1.3, 0.4)

JOINT_NAMES: tuple[str, ...] = tuple(f"joint{i + 1}" for i in range(7))
FINGER_JOINT_NAMES: tuple[str, str] = ("left_finger", "right_finger")
PAD_NAMES: tuple[str, str] = ("left_pad", "right_pad")
WRIST_CAMERA = "wrist"
IMAGE_SIZE = 128
BEHIND_WRIST_CAMERA_GROUP = 2  # geom group of the robot parts the wrist camera cannot see (see above)


@dataclass(frozen=True)
class RobotConfig:
    """Geometry and contact parameters of the gripper and its pads (SI units: m, kg, N, s).

    The pad's active area is ``taxel_rows × taxel_cols`` taxels at ``taxel_pitch`` (35 × 20 at 0.8 mm gives
    28 × 16 mm, the Xense sensor's format).  ``pad_solref`` / ``pad_solimp`` make the gel soft: a 24 mm round
    handle squeezed with 10 / 40 N indents it by about 0.6 / 1.0 mm, a 12 mm ball pressed with 1 / 4 / 16 N by
    about 0.15 / 0.3 / 0.5 mm (``tests/test_xense.py`` asserts the shape of this response).
    """

    gripper_stroke: float = 0.085
    finger_force: float = 40.0
    finger_kp: float = 2500.0
    taxel_rows: int = 35
    taxel_cols: int = 20
    taxel_pitch: float = 0.0008
    pad_thickness: float = 0.003
    pad_friction: tuple[float, float, float] = (1.2, 0.01, 0.0005)
    pad_solref: tuple[float, float] = (0.004, 1.0)
    pad_solimp: tuple[float, float, float, float, float] = (0.6, 0.95, 0.001, 0.5, 2.0)
    finger_length: float = 0.045
    timestep: float = 1.0 / 510.0

    @property
    def pad_half_length(self) -> float:
        """Half extent of the pad along the finger [m]."""
        return 0.5 * self.taxel_rows * self.taxel_pitch

    @property
    def pad_half_width(self) -> float:
        """Half extent of the pad across the finger [m]."""
        return 0.5 * self.taxel_cols * self.taxel_pitch


def _mdh_body_frame(a: float, alpha: float, d: float) -> tuple[list[float], list[float]]:
    """Position and quaternion of joint frame i in frame i-1 for modified DH: RotX(α)·TransX(a)·TransZ(d)."""
    pos = [a, -math.sin(alpha) * d, math.cos(alpha) * d]
    quat = [math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0]
    return pos, quat


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _arm_xml() -> str:
    """Nested bodies of the seven arm links, each with a capsule from its origin to the next joint's origin."""
    xml = []
    for i, ((a, alpha, d), (lo, hi), mass) in enumerate(
        zip(XARM7_MDH, XARM7_JOINT_LIMITS, XARM7_LINK_MASSES, strict=True)
    ):
        pos, quat = _mdh_body_frame(a, alpha, d)
        xml.append(f'<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">')
        xml.append(
            f'<joint name="{JOINT_NAMES[i]}" axis="0 0 1" range="{lo:.6g} {hi:.6g}" '
            f'damping="2" armature="0.1"/>'
        )
        if i + 1 < len(XARM7_MDH):
            na, nalpha, nd = XARM7_MDH[i + 1]
            npos, _ = _mdh_body_frame(na, nalpha, nd)
            end = npos
        else:
            end = [0.0, 0.0, 0.0]
        seg = float(np.linalg.norm(end))
        radius = 0.045 if i < 4 else 0.038
        if seg > 1e-6:
            xml.append(
                f'<geom class="link" fromto="0 0 0 {_fmt(end)}" size="{radius}" mass="{mass}"/>'
            )
        else:
            xml.append(f'<geom class="link" type="sphere" size="{radius}" mass="{mass}"/>')
    return "\n".join(xml)


def _gripper_xml(cfg: RobotConfig) -> str:
    """Gripper on the flange: palm, two fingers on slide joints, pads with tactile plates, wrist camera."""
    half_stroke = cfg.gripper_stroke / 2
    pad_l, pad_w, pad_t = cfg.pad_half_length, cfg.pad_half_width, cfg.pad_thickness / 2
    palm_depth = 0.06
    finger_z = palm_depth + cfg.finger_length / 2  # finger centre along the approach axis
    pad_z = palm_depth + cfg.finger_length - pad_l - 0.003  # pad centre, a little inside the fingertip
    finger_t = 0.006  # finger plate half-thickness
    solref = _fmt(cfg.pad_solref)
    solimp = _fmt(cfg.pad_solimp)
    friction = _fmt(cfg.pad_friction)

    def finger(side: str, sign: int) -> str:
        # The finger body's origin is on the gripper's y axis at the closed position; the slide joint opens
        # it outward by q ∈ [0, half_stroke].  sign = -1 for the left finger (at -y), +1 for the right one.
        # Pad frame: x along the approach axis (gripper z), z into the gel (outward, gripper ±y).
        if sign < 0:
            pad_quat = _fmt(_quat_from_axes(x=(0, 0, 1), z=(0, -1, 0)))
        else:
            pad_quat = _fmt(_quat_from_axes(x=(0, 0, 1), z=(0, 1, 0)))
        surf_y = 0.0  # inner surface of the pad is at the finger origin when closed
        pad_centre_y = sign * pad_t
        finger_centre_y = sign * (2 * pad_t + finger_t)
        return f"""
      <body name="{side}_finger_body" pos="0 0 0" gravcomp="1">
        <joint name="{side}_finger" type="slide" axis="0 {sign} 0" range="0 {half_stroke:.6g}"
               damping="20" armature="0.05"/>
        <geom class="finger" type="box" pos="0 {finger_centre_y:.6g} {finger_z:.6g}"
              size="0.012 {finger_t} {cfg.finger_length / 2:.6g}" mass="0.08"/>
        <geom name="{side}_pad" class="pad" type="box" pos="0 {pad_centre_y:.6g} {pad_z:.6g}"
              size="{pad_w + 0.0008:.6g} {pad_t:.6g} {pad_l + 0.0008:.6g}" mass="0.01"
              friction="{friction}" solref="{solref}" solimp="{solimp}"/>
        <site name="{side}_pad_frame" pos="0 {surf_y:.6g} {pad_z:.6g}" quat="{pad_quat}" size="0.002" group="4"/>
        <geom name="{side}_pad_surface" type="mesh" mesh="taxel_plate" contype="0" conaffinity="0"
              group="3" pos="0 {surf_y:.6g} {pad_z:.6g}" quat="{pad_quat}" rgba="0.2 0.6 1 0.3"/>
      </body>"""

    tcp_z = pad_z
    return f"""
    <body name="gripper" pos="0 0 0" gravcomp="1">
      <geom class="link" type="cylinder" pos="0 0 0.008" size="0.04 0.008" mass="0.2"/>
      <geom class="link" type="box" pos="0 0 0.035" size="0.03 0.055 0.02" mass="0.6" rgba="0.15 0.15 0.17 1"
            group="0"/>  <!-- the palm: in the wrist view -->
      <site name="tcp" pos="0 0 {tcp_z:.6g}" size="0.004" rgba="1 0 0 0.5" group="4"/>
      <camera name="{WRIST_CAMERA}" pos="0.075 0 0.035" xyaxes="0 -1 0 -0.75 0 -0.66" fovy="70"/>
      <geom class="link" type="box" pos="0.06 0 0.03" size="0.02 0.015 0.012" mass="0.05" rgba="0.1 0.1 0.1 1"/>
      {finger("left", -1)}
      {finger("right", 1)}
    </body>"""


def _quat_from_axes(x, z) -> list[float]:
    """Quaternion (w, x, y, z) of the frame whose x and z axes are given in the parent frame."""
    x = np.asarray(x, float)
    z = np.asarray(z, float)
    y = np.cross(z, x)
    mat = np.stack([x, y, z], axis=1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    return quat.tolist()


def robot_xml(cfg: RobotConfig | None = None) -> str:
    """MJCF text of the robot on a table at z = 0, with options tuned for friction grasps."""
    cfg = cfg or RobotConfig()
    plate_scale = _fmt([cfg.pad_half_length - 0.5 * cfg.taxel_pitch,
                        cfg.pad_half_width - 0.5 * cfg.taxel_pitch, 1e-6])
    return f"""
<mujoco model="vtwam_xarm7">
  <compiler angle="radian" autolimits="true"/>
  <!-- island="disable": the arm, the gripper and the held tool are one kinematic tree plus one free body, so
       MuJoCo's constraint islands would rarely split the problem, and finding them costs 2-7 % of each control
       step's physics (benchmarks/island_cost.py).  The expert rollouts come out byte for byte the same either
       way (benchmarks/reference_rollouts.py). -->
  <option timestep="{cfg.timestep:.8g}" integrator="implicitfast" cone="elliptic" impratio="10"
          noslip_iterations="0">
    <flag island="disable"/>
  </option>
  <visual>
    <global offwidth="{IMAGE_SIZE}" offheight="{IMAGE_SIZE}"/>
    <!-- numquads="1": a box face is two triangles, not 4×4 quads.  On a software rasteriser the wrist image
         costs its triangles more than its pixels: this makes it 18-35 % cheaper on every task and changes only
         the per-vertex shading across box faces (and edge pixels).  benchmarks/render_cost.py measures it. -->
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="8" numquads="1"/>
    <map znear="0.01"/>
  </visual>
  <asset>
    <mesh name="taxel_plate" builtin="plate" params="{cfg.taxel_rows} {cfg.taxel_cols}" scale="{plate_scale}"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.80 0.76" rgb2="0.74 0.72 0.68"
             width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <default>
    <!-- Arm links: contype 2 / conaffinity 1, so links never collide with each other (their capsules overlap
         at the joints, and MuJoCo only filters parent-child pairs) but do collide with the scene (type 1). -->
    <default class="link">
      <geom type="capsule" rgba="0.85 0.85 0.88 1" contype="2" conaffinity="1" condim="3"
            group="{BEHIND_WRIST_CAMERA_GROUP}"/>
    </default>
    <default class="finger">
      <geom rgba="0.25 0.25 0.28 1" condim="3"/>
    </default>
    <default class="pad">
      <geom rgba="0.9 0.9 0.95 1" condim="6" priority="1"/>
    </default>
  </default>
  <worldbody>
    <light name="top" pos="0.4 0 1.5" dir="0 0 -1" directional="true" castshadow="false"/>
    <!-- A plane's third size is only its rendering grid. One cell (1.2 m) instead of 5 cm renders the wrist
         image 0.3 ms faster on a software rasteriser and changes it by at most one intensity level on < 0.4 %
         of the pixels (per-vertex specular; checked on all six tasks; WipeVase's and InsertPlug's identical). -->
    <geom name="table" type="plane" size="1.2 1.2 1.2" material="table" contype="1" conaffinity="1"/>
    <body name="base" pos="0 0 0">
      <geom class="link" type="cylinder" pos="0 0 0.05" size="0.06 0.05" mass="3"/>
      {_arm_xml()}
      {_gripper_xml(cfg)}
      {"</body>" * len(XARM7_MDH)}
    </body>
  </worldbody>
  <contact>
    <exclude body1="gripper" body2="left_finger_body"/>
    <exclude body1="gripper" body2="right_finger_body"/>
    <exclude body1="left_finger_body" body2="right_finger_body"/>
    <exclude body1="link7" body2="gripper"/>
  </contact>
  <actuator>
    {_arm_actuators_xml()}
    <position name="left_finger_act" joint="left_finger" kp="{cfg.finger_kp}" kv="30"
              ctrlrange="0 {cfg.gripper_stroke / 2:.6g}" forcerange="-{cfg.finger_force} {cfg.finger_force}"/>
    <position name="right_finger_act" joint="right_finger" kp="{cfg.finger_kp}" kv="30"
              ctrlrange="0 {cfg.gripper_stroke / 2:.6g}" forcerange="-{cfg.finger_force} {cfg.finger_force}"/>
  </actuator>
  <sensor>
    {pad_sensors_xml()}
  </sensor>
</mujoco>"""


def pad_sensors_xml(sides: tuple[str, ...] = ("left", "right"), mesh: str = "taxel_plate") -> str:
    """MJCF of the sensors the sim Xense model reads on each pad (:mod:`vtwam_gym.sensors.xense`):

    * ``{side}_tactile``: MuJoCo's tactile sensor on the taxel plate ``{side}_pad_surface`` (mesh ``mesh``), whose
      depth channel is the penetration at each taxel;
    * ``{side}_pad_contact``: the net contact wrench on geom ``{side}_pad`` (``reduce="netforce"``: force and
      torque in the world frame, at the force-weighted contact centroid), which the model turns into the pad's
      resultant and shear.
    """
    rows = []
    for side in sides:
        rows.append(f'<tactile name="{side}_tactile" geom="{side}_pad_surface" mesh="{mesh}"/>')
        rows.append(f'<contact name="{side}_pad_contact" geom1="{side}_pad" num="1" reduce="netforce" '
                    f'data="found force torque pos"/>')
    return "\n    ".join(rows)


# Position-servo stiffness per joint [N·m/rad], critically damped (dampratio 1): stiff enough that a 1 cm
# Cartesian step settles to well under 1 mm, soft enough that pressing a held tool builds force gradually.
ARM_KP: tuple[float, ...] = (3000.0, 3000.0, 2500.0, 2500.0, 1500.0, 1200.0, 800.0)
ARM_TORQUE_LIMIT: tuple[float, ...] = (50.0, 50.0, 32.0, 32.0, 32.0, 20.0, 20.0)


def _arm_actuators_xml() -> str:
    rows = []
    for name, kp, tau in zip(JOINT_NAMES, ARM_KP, ARM_TORQUE_LIMIT, strict=True):
        rows.append(
            f'<position name="{name}_act" joint="{name}" kp="{kp}" dampratio="1" '
            f'forcerange="-{tau} {tau}"/>'
        )
    return "\n    ".join(rows)


def build_robot_spec(cfg: RobotConfig | None = None) -> mujoco.MjSpec:
    """Return an editable ``MjSpec`` of the robot; tasks add their scene before ``spec.compile()``."""
    return mujoco.MjSpec.from_string(robot_xml(cfg))


def finger_opening_to_joint(opening: float) -> float:
    """Per-finger slide-joint position [m] for a total gripper opening [m] (pad surface to pad surface)."""
    return float(np.clip(opening / 2, 0.0, RobotConfig().gripper_stroke / 2))
