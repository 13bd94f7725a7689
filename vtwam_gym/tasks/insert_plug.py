"""VTWAM/InsertPlug-v0: insert a hand-held plug into a socket with sub-millimetre clearance.

Scene: a socket block (a mocap body, so it can move) stands on a post in front of the robot.  Its square-ish
hole is made of four box walls and a floor: ``HOLE_HALF`` = the pin's half sizes + ``CLEARANCE`` (0.4 mm per
side, 0.8 mm in total), ``SOCKET_DEPTH`` deep, no chamfer.  The plug — a flat box body between the pads
with a 5 × 10 mm blade below the fingertips — starts held between the pads **by friction**.  (A round handle's
line contact let off-centre loads on the blade turn the plug about the pad normal by several degrees, which
tilts the blade and catches it on the hole's rim; the box body's face contact holds it square.)

Hidden parameter: the socket's true position is offset from the planned one by up to ±3 mm in x and y
(uniform, drawn per episode).  The planned position itself is randomised over ±2 cm and is what the expert
(and :meth:`InsertPlugEnv.privileged_state`) knows.  A few millimetres is a couple of pixels of a 128×128
wrist image at hover height, and in the final approach the plug hides the hole from the wrist camera; the
0.4 mm alignment the hole needs comes from touch.

Score (the paper's binary metric): 1 when the plug is seated — the pin tip is inside the hole's footprint
and at least ``SEATED_FRACTION`` (95 %) of ``SOCKET_DEPTH`` below the socket face — else 0.

Dense reward per step: ``Δφ`` with the progress potential ``φ = depth/SOCKET_DEPTH − min(1, e/5 mm)`` (``e``
the lateral distance of the pin axis from the hole axis), a bonus while the plug–socket normal force is in the
gentle band [0.5, 15] N and a penalty growing with ``F − 15 N`` for pressing too hard — the contact terms
scaled by :meth:`~vtwam_gym.env.VTWAMEnv.contact_shaping` (a whole episode of good contact earns 0.25, of the
worst violation costs 0.5), ``+ 1`` on success, ``− 1`` if the tool is dropped. Success is the step the plug
becomes seated.

Expert: :class:`vtwam_gym.experts.InsertionExpert` (shared with InsertTube) — descend over the planned hole
until the axial load on the pads shows contact with the socket face, raster search in the plane under a
light force-regulated press (lines 0.8 mm apart, twice the clearance), detect the drop into the hole (axial
load vanishes and the TCP sinks below the face height learnt by touch), then push in under force regulation
with lateral compliance to the felt shear, backing off and re-centring on a jam.  With
``tactile_feedback=False`` it descends at the planned position and pushes to the planned depth.

Disturbances (``disturbance=True``, via :mod:`vtwam_gym.disturbances`): the socket shifts 0.7–1.5 mm per
axis at a random step between 70 and 120 (after the first contact, mostly during the search), a 2–5 N
lateral push on the plug, friction and contact-softness changes of the plug–socket contact, and tactile
sensor noise.
"""

from __future__ import annotations

import mujoco
import numpy as np

from vtwam_gym.disturbances import DisturbanceSet, PushSpec, ShiftSpec
from vtwam_gym.env import VTWAMEnv
from vtwam_gym.experts import InsertionExpert, InsertionGeometry
from vtwam_gym.scene import ContactPair, add_free_tool, add_geom, add_mocap_body, add_scene_camera

# The plug body: a flat box between the pads (half sizes along world x, the closing direction y, the approach
# axis).  Its face contact resists turning about the pad normal far better than a round handle's line contact,
# so off-centre loads on the blade do not tilt it in the grasp.
HANDLE_HALF_THICKNESS, HANDLE_HALF_WIDTH, HANDLE_HALF_LENGTH = 0.008, 0.012, 0.016
PIN_HALF = (0.0025, 0.005)  # blade half sizes across the approach axis (world x, y) [m]
PIN_TOP, PIN_TIP = HANDLE_HALF_LENGTH, 0.048  # blade extent along the approach axis, from the TCP [m]
CLEARANCE = 0.0004  # per side [m]
HOLE_HALF = (PIN_HALF[0] + CLEARANCE, PIN_HALF[1] + CLEARANCE)  # world x, y [m]
SOCKET_DEPTH = 0.012  # [m]
SOCKET_HALF_WIDTH = 0.022  # the socket block's face is ±22 mm [m]
SEATED_FRACTION = 0.95
POSITION_ERROR = 0.003  # hidden offset of the true socket from the planned one, per axis [m]
NOMINAL = {"x": 0.50, "y": 0.0, "top": 0.10}
PLAN_RANGE = 0.02  # the planned socket position varies by this much per axis [m]
GENTLE_FORCE = (0.5, 15.0)  # [N]
# Plastic on plastic: friction 0.3 and a stiff contact (a soft one lets an edge sink a few tenths of a mm into the
# face and catch the hole's walls, which a rigid socket does not do).
RIGID_PLASTIC = {"friction": [0.3, 0.005, 0.0001], "solref": [0.004, 1.0], "solimp": [0.95, 0.99, 0.0002, 0.5, 2.0],
                 "condim": 3}
SOCKET_GEOMS = ("socket_wall_px", "socket_wall_nx", "socket_wall_py", "socket_wall_ny", "socket_floor")


class InsertPlugEnv(VTWAMEnv):
    task_name = "InsertPlug"
    grasp_width = 2 * HANDLE_HALF_WIDTH
    instruction = "insert the plug into the socket"
    surface_task = False
    home_tcp_pos = (0.47, 0.0, 0.22)
    disturbances = DisturbanceSet(
        shift=ShiftSpec(body="socket", direction=(0.0, 0.0, 1.0), magnitude=(0.0, 0.0), window=(70, 120),
                        duration_steps=6, lateral=(0.0007, 0.0015)),
        push=PushSpec(body="tool", magnitude=(2.0, 5.0), window=(20, 90), duration_steps=4),
        p_push=0.5,
        contact_geoms=(*SOCKET_GEOMS, "plug_pin"),
        friction_scale=(0.6, 1.5),
    )

    # ----------------------------------------------------------------- scene
    def build_scene(self, spec: mujoco.MjSpec) -> None:
        socket = add_mocap_body(spec, "socket", [NOMINAL["x"], NOMINAL["y"], NOMINAL["top"]])
        _add_socket_geoms(socket, HOLE_HALF, SOCKET_DEPTH, SOCKET_HALF_WIDTH, rgba=[0.92, 0.92, 0.90, 1])
        add_geom(socket, "socket_post", type="cylinder", size=[0.015, 0.5], pos=[0, 0, -0.5 - SOCKET_DEPTH - 0.01],
                 rgba=[0.3, 0.3, 0.32, 1], contype=0, conaffinity=0)
        tool = add_free_tool(spec)
        add_geom(tool, "plug_handle", type="box", size=[HANDLE_HALF_THICKNESS, HANDLE_HALF_WIDTH, HANDLE_HALF_LENGTH],
                 mass=0.03, rgba=[0.15, 0.15, 0.17, 1], friction=[1.0, 0.01, 0.0005], condim=6)
        add_geom(tool, "plug_pin", type="box", size=[*PIN_HALF, (PIN_TIP - PIN_TOP) / 2],
                 pos=[0, 0, (PIN_TIP + PIN_TOP) / 2], mass=0.01, rgba=[0.8, 0.65, 0.25, 1],
                 **RIGID_PLASTIC)
        add_scene_camera(spec, pos=[0.72, -0.30, 0.30], target=[0.50, 0.0, 0.12])

    # ---------------------------------------------------------------- reset
    def reset_task(self, rng: np.random.Generator) -> None:
        planned = np.array([NOMINAL["x"], NOMINAL["y"], NOMINAL["top"]])
        planned[:2] += rng.uniform(-PLAN_RANGE, PLAN_RANGE, 2)
        self.socket_offset = np.append(rng.uniform(-POSITION_ERROR, POSITION_ERROR, 2), 0.0)
        self.planned_socket_pos = planned
        self._socket_mocap = self.model.body("socket").mocapid[0]
        self.data.mocap_pos[self._socket_mocap] = planned + self.socket_offset
        self._socket_geoms = np.array([self.model.geom(n).id for n in SOCKET_GEOMS])
        self._plug_geoms = np.array([self.model.geom(n).id for n in ("plug_handle", "plug_pin")])
        self._plug_on_socket = ContactPair(self.model, self._plug_geoms, self._socket_geoms)
        self._potential = None
        self._seated = False

    # ------------------------------------------------------------- progress
    def pin_tip(self) -> np.ndarray:
        """World position (3,) [m] of the centre of the pin's tip face."""
        return self.tool_axis_point(PIN_TIP)

    def hole_pos(self) -> np.ndarray:
        """World position (3,) [m] of the hole's mouth centre (the true one: the socket body's origin)."""
        return self.data.mocap_pos[self._socket_mocap].copy()

    def insertion_state(self) -> tuple[float, float, bool]:
        """(depth [m] of the pin tip below the socket face, lateral distance [m] of the pin axis from the hole
        axis, whether the tip is inside the hole's footprint)."""
        return insertion_measures(self.pin_tip() - self.hole_pos(), HOLE_HALF)

    def update_progress(self) -> None:
        self._insertion = self.insertion_state()  # this control step's; task_info reports it too
        depth, lateral, inside = self._insertion
        self._seated = inside and depth >= SEATED_FRACTION * SOCKET_DEPTH
        potential = insertion_potential(depth / SOCKET_DEPTH, lateral)
        self._delta_potential = 0.0 if self._potential is None else potential - self._potential
        self._potential = potential

    def score(self) -> float:
        return 1.0 if self._seated else 0.0

    def contact_force(self) -> float:
        return self.contacts(self._plug_on_socket).normal_force

    def approach_pair(self) -> ContactPair:
        """The approach term closes the gap between the plug and the socket."""
        return self._plug_on_socket

    def reward(self) -> float:
        force = self.contact_force()
        gentle = GENTLE_FORCE[0] <= force <= GENTLE_FORCE[1]
        return self._delta_potential + self.contact_shaping(gentle, self.force_violation(force, GENTLE_FORCE[1]))

    def task_info(self) -> dict:
        depth, lateral, _ = self._insertion
        return {"insertion_depth": depth, "lateral_error": lateral}

    def privileged_state(self) -> dict[str, np.ndarray]:
        state = super().privileged_state()
        state["hole_planned_pos"] = self.planned_socket_pos.copy()  # the plan; the true offset is hidden
        state["tool_tip"] = self.pin_tip()
        return state

    def make_expert(self, tactile_feedback: bool = True) -> InsertionExpert:
        geometry = InsertionGeometry(depth=SOCKET_DEPTH, search_half_size=POSITION_ERROR + 0.0015,
                                     search_pitch=2 * CLEARANCE, search_speed=0.0005)
        return InsertionExpert(self, geometry, tactile_feedback=tactile_feedback)


def insertion_measures(tip_from_mouth: np.ndarray, hole_half: tuple[float, float]) -> tuple[float, float, bool]:
    """(depth [m] below the mouth, lateral distance [m] from the hole's axis, inside the hole's footprint) of a
    tool tip for a rectangular hole of half widths ``hole_half`` (2,) [m] along world x, y.

    ``tip_from_mouth`` (3,) [m]: the tip's position minus the hole's mouth centre, world axes (the holes of the
    insertion tasks do not turn: their axis is world z, pointing out of the hole)."""
    lateral = tip_from_mouth[:2]
    inside = bool((np.abs(lateral) <= hole_half).all())
    return float(-tip_from_mouth[2]), float(np.linalg.norm(lateral)), inside


def insertion_potential(depth_fraction: float, lateral: float) -> float:
    """The insertion tasks' shaping potential φ = clip(depth fraction, 0, 1) − min(1, lateral / 5 mm)."""
    return min(max(depth_fraction, 0.0), 1.0) - min(1.0, lateral / 0.005)


def _add_socket_geoms(body, hole_half, depth: float, half_width: float, rgba, prefix: str = "socket") -> None:
    """A block with a rectangular hole (``hole_half`` (2,) [m]) of ``depth`` [m] below the body origin: four
    box walls around the hole and a floor.  The body origin is the centre of the hole's mouth.  Plastic on
    plastic (:data:`RIGID_PLASTIC`)."""
    hx, hy = hole_half
    material = RIGID_PLASTIC
    wall_x = (half_width - hx) / 2  # half thickness of the ±x walls
    wall_y = (half_width - hy) / 2
    z = -depth / 2
    add_geom(body, f"{prefix}_wall_px", type="box", size=[wall_x, half_width, depth / 2], pos=[hx + wall_x, 0, z],
             rgba=rgba, **material)
    add_geom(body, f"{prefix}_wall_nx", type="box", size=[wall_x, half_width, depth / 2],
             pos=[-hx - wall_x, 0, z], rgba=rgba, **material)
    add_geom(body, f"{prefix}_wall_py", type="box", size=[hx, wall_y, depth / 2], pos=[0, hy + wall_y, z],
             rgba=rgba, **material)
    add_geom(body, f"{prefix}_wall_ny", type="box", size=[hx, wall_y, depth / 2], pos=[0, -hy - wall_y, z],
             rgba=rgba, **material)
    add_geom(body, f"{prefix}_floor", type="box", size=[half_width, half_width, 0.005], pos=[0, 0, -depth - 0.005],
             rgba=[0.2, 0.2, 0.22, 1], **material)

