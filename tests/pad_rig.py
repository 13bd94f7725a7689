"""A one- or two-pad test rig for the sim Xense sensor: pads fixed in the world, an indenter on three slide
joints driven by force actuators, so tests can press, drag and squeeze with known loads."""

from __future__ import annotations

import mujoco
import numpy as np

from vtwam_gym.robot import RobotConfig, pad_sensors_xml
from vtwam_gym.sensors.xense import XenseConfig, XenseSensor


def _pad_xml(side: str, pos: str, quat: str, cfg: RobotConfig) -> str:
    l, w, t = cfg.pad_half_length, cfg.pad_half_width, cfg.pad_thickness / 2
    return f"""
    <body name="{side}_pad_body" pos="{pos}" quat="{quat}">
      <geom name="{side}_pad" type="box" pos="0 0 {t}" size="{l + 0.0008} {w + 0.0008} {t}"
            friction="{' '.join(map(str, cfg.pad_friction))}" solref="{' '.join(map(str, cfg.pad_solref))}"
            solimp="{' '.join(map(str, cfg.pad_solimp))}" condim="6" priority="1"/>
      <site name="{side}_pad_frame" pos="0 0 0"/>
      <geom name="{side}_pad_surface" type="mesh" mesh="plate" contype="0" conaffinity="0"/>
    </body>"""


def build_rig(indenter: str, two_pads: bool = False, friction: float = 1.0) -> mujoco.MjModel:
    """The compiled rig of :func:`rig_xml`."""
    return mujoco.MjModel.from_xml_string(rig_xml(indenter, two_pads, friction))


def rig_xml(indenter: str, two_pads: bool = False, friction: float = 1.0) -> str:
    """Pad surface(s) and an indenter geom on x/y/z slide joints with motors ``fx, fy, fz``.

    Single pad: surface at z = 0 facing +z (the gel lies below, pad z = world −z... expressed through the
    site: the pad frame's z axis points into the gel, i.e. world −z).  Two pads: facing each other across
    the x-y plane at z = ±gap, the indenter between them.
    """
    cfg = RobotConfig()
    l, w = cfg.pad_half_length, cfg.pad_half_width
    plate = f"{l - 0.5 * cfg.taxel_pitch} {w - 0.5 * cfg.taxel_pitch} 1e-6"
    # Pad frame: x along world x, z into the gel.  Lower pad: z = world −z → rotate 180° about x.
    pads = _pad_xml("left", "0 0 0", "0 1 0 0", cfg)
    if two_pads:
        pads += _pad_xml("right", "0 0 0.04", "1 0 0 0", cfg)
    z0 = 0.02
    sides = ("left", "right") if two_pads else ("left",)
    return f"""
<mujoco>
  <option timestep="{cfg.timestep}" cone="elliptic" impratio="10" integrator="implicitfast" gravity="0 0 0"/>
  <asset><mesh name="plate" builtin="plate" params="{cfg.taxel_rows} {cfg.taxel_cols}" scale="{plate}"/></asset>
  <worldbody>
    {pads}
    <body name="indenter" pos="0 0 {z0}">
      <joint name="ix" type="slide" axis="1 0 0" damping="5"/>
      <joint name="iy" type="slide" axis="0 1 0" damping="5"/>
      <joint name="iz" type="slide" axis="0 0 1" damping="5"/>
      {indenter.replace('FRICTION', f'{friction} 0.01 0.0005')}
    </body>
  </worldbody>
  <actuator>
    <motor name="fx" joint="ix"/><motor name="fy" joint="iy"/><motor name="fz" joint="iz"/>
  </actuator>
  <sensor>
    {pad_sensors_xml(sides, mesh="plate")}
  </sensor>
</mujoco>"""


class Rig:
    """Model + data + sensor(s); ``settle(force)`` applies a world force [N] to the indenter and steps."""

    def __init__(self, indenter: str, two_pads: bool = False, friction: float = 1.0,
                 start=(0.0, 0.0, 0.0), config: XenseConfig | None = None) -> None:
        self.model = build_rig(indenter, two_pads, friction)
        self.data = mujoco.MjData(self.model)
        self.data.qpos[:3] = start
        mujoco.mj_forward(self.model, self.data)
        self.left = XenseSensor(self.model, "left", config)
        self.right = XenseSensor(self.model, "right", config) if two_pads else None

    def settle(self, force, seconds: float = 0.4) -> None:
        self.data.ctrl[:] = force
        mujoco.mj_step(self.model, self.data, int(seconds / self.model.opt.timestep))

    def normal_contact_force(self, geom_name: str = "left_pad") -> float:
        """Sum of MuJoCo's normal contact forces [N] on a pad geom."""
        gid = self.model.geom(geom_name).id
        total = 0.0
        f6 = np.zeros(6)
        for c in range(self.data.ncon):
            if gid in self.data.contact.geom[c]:
                mujoco.mj_contactForce(self.model, self.data, c, f6)
                total += f6[0]
        return total
