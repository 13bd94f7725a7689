"""VTWAM/InsertTube-v0: insert a hand-held transparent tube into one hole of a rack, with tight clearance.

Scene: a tube rack (a mocap body, so it can move) with ``N_HOLES`` square holes in a row along y, built from
box walls and a floor: each hole is ``HOLE_HALF`` = the tube radius + ``CLEARANCE`` (0.4 mm per side),
``RACK_DEPTH`` deep, no chamfer.  The target hole is drawn per episode and is part of the plan (marked beside
its rim).  The tube — an 8 mm flat-bottomed glass cylinder, 100 mm long, ``rgba`` alpha 0.15 so that the wrist
camera barely sees it (as in the paper) — starts held near its top between the pads **by friction**; its
tip is ``TUBE_TIP`` = 75 mm below the TCP, so a small tilt in the grasp moves the tip a lot and a tilted tube
jams in the hole.

Hidden parameter: the rack's true position is offset from the planned one by up to ±3 mm in x and y (uniform,
per episode).  The planned position (randomised over ±2 cm) is what the expert and
:meth:`InsertTubeEnv.privileged_state` know.  The transparent tube and the rack's uniform colour leave the
wrist camera nothing to align to at the 0.4 mm the hole needs; touch does it.

Score (binary): 1 when the tube is fully seated in the target hole — its tip inside the hole's footprint and
at least ``SEATED_FRACTION`` (95 %) of ``RACK_DEPTH`` below the rim — else 0.

Dense reward per step: ``Δφ`` with ``φ = depth/RACK_DEPTH − min(1, e/5 mm)`` (``e`` the lateral distance of
the tube tip from the target hole's axis), a bonus while the tube–rack normal force is in [0.5, 15] N, and a
penalty for the worse of pressing beyond 15 N and tilting the tube beyond 2° while in the hole (a jam in the
making; full at 5° over) — the contact terms scaled by :meth:`~vtwam_gym.env.VTWAMEnv.contact_shaping` (a
whole episode of good contact earns 0.25, of the worst violation costs 0.5), ``+ 1`` on success, ``− 1`` if
the tool is dropped. Success is the step the tube becomes seated.

Expert: the shared :class:`vtwam_gym.experts.InsertionExpert` (as InsertPlug): descend over the planned hole
until the axial load shows contact with the rack, raster search under a light force-regulated press, detect
the drop, push in under force regulation; a jam (axial load high short of full depth, or the lateral shear on
the pads high: a tilted tube wedged in the hole) backs off and re-centres.  Because the round tube turns in
the grasp under off-centre loads, the expert runs with ``keep_upright``: on the way and on the face it reads
the tube's pose and turns the wrist to keep the tube vertical (not once the tip is in the hole, where turning
the wrist wedges it).  With ``tactile_feedback=False`` it pushes straight down at the planned position.

Disturbances (``disturbance=True``, via :mod:`vtwam_gym.disturbances`): the rack shifts 0.7–1.5 mm per axis at
a random step between 70 and 120, a 2–5 N lateral push on the tube, friction and contact-softness changes of
the tube–rack contact, and tactile sensor noise.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from vtwam_gym.disturbances import DisturbanceSet, PushSpec, ShiftSpec
from vtwam_gym.env import VTWAMEnv
from vtwam_gym.experts import InsertionExpert, InsertionGeometry
from vtwam_gym.scene import ContactPair, add_free_tool, add_geom, add_mocap_body, add_scene_camera
from vtwam_gym.tasks.insert_plug import RIGID_PLASTIC, insertion_measures, insertion_potential

TUBE_RADIUS = 0.004  # [m]
TUBE_TOP, TUBE_TIP = -0.025, 0.075  # tube extent along the approach axis, from the TCP [m]
TUBE_ALPHA = 0.15
CLEARANCE = 0.0004  # per side [m]
HOLE_HALF = TUBE_RADIUS + CLEARANCE  # the square hole's half width [m]
N_HOLES = 3
HOLE_SPACING = 0.024  # hole centres along y [m]
RACK_DEPTH = 0.02  # [m]
RACK_HALF_X = 0.018  # [m]
RACK_END_WALL = 0.008  # [m]
SEATED_FRACTION = 0.95
TILT_EXCESS_FULL_SCALE = 5.0  # degrees of tube tilt beyond 2° that count as a full contact violation
POSITION_ERROR = 0.003  # hidden offset of the true rack from the planned one, per axis [m]
NOMINAL = {"x": 0.50, "y": 0.0, "top": 0.08}
PLAN_RANGE = 0.02  # the planned rack position varies by this much per axis [m]
GENTLE_FORCE = (0.5, 15.0)  # [N]
DOWNWARD = np.array([0.0, 0.0, -1.0])  # world frame
# The expert's raster: the tube tip follows the commanded path only to a few tenths of a mm (the arm lags the
# command, and a 0.3° tilt in the grasp moves the tip 0.4 mm), so lines twice the clearance apart leave gaps
# that a whole pass can miss the hole through; 1.5 × the clearance does not.  The square covers the hidden
# offset plus that tracking error.  (2 × the clearance with a 1.5 mm margin scored 0.85–0.9 nominal on seeds
# 0–19 and 20–39; these score 1.0 on both, benchmarks/expert_scores.py.)
SEARCH_PITCH = 0.0006  # [m], 1.5 × CLEARANCE
SEARCH_MARGIN = 0.00075  # [m] beyond POSITION_ERROR
RACK_GEOMS = ("rack_wall_px", "rack_wall_nx", "rack_floor", *(f"rack_cross{i}" for i in range(N_HOLES + 1)))


class InsertTubeEnv(VTWAMEnv):
    task_name = "InsertTube"
    grasp_width = 2 * TUBE_RADIUS
    instruction = "put the glass tube into the marked hole of the rack"
    surface_task = False
    home_tcp_pos = (0.47, 0.0, 0.22)
    disturbances = DisturbanceSet(
        shift=ShiftSpec(body="rack", direction=(0.0, 0.0, 1.0), magnitude=(0.0, 0.0), window=(70, 120),
                        duration_steps=6, lateral=(0.0007, 0.0015)),
        push=PushSpec(body="tool", magnitude=(2.0, 5.0), window=(20, 90), duration_steps=4),
        p_push=0.5,
        contact_geoms=(*RACK_GEOMS, "tube"),
        friction_scale=(0.6, 1.5),
    )

    # ----------------------------------------------------------------- scene
    def build_scene(self, spec: mujoco.MjSpec) -> None:
        rack = add_mocap_body(spec, "rack", [NOMINAL["x"], NOMINAL["y"], NOMINAL["top"]])
        _add_rack_geoms(rack)
        tool = add_free_tool(spec)
        add_geom(tool, "tube", type="cylinder", size=[TUBE_RADIUS, (TUBE_TIP - TUBE_TOP) / 2],
                 pos=[0, 0, (TUBE_TIP + TUBE_TOP) / 2], mass=0.02, rgba=[0.85, 0.92, 1.0, TUBE_ALPHA],
                 **RIGID_PLASTIC)
        add_scene_camera(spec, pos=[0.72, -0.30, 0.30], target=[0.50, 0.0, 0.10])

    # ---------------------------------------------------------------- reset
    def reset_task(self, rng: np.random.Generator) -> None:
        planned = np.array([NOMINAL["x"], NOMINAL["y"], NOMINAL["top"]])
        planned[:2] += rng.uniform(-PLAN_RANGE, PLAN_RANGE, 2)
        self.target_hole = int(rng.integers(N_HOLES))
        self.rack_offset = np.append(rng.uniform(-POSITION_ERROR, POSITION_ERROR, 2), 0.0)
        self.planned_rack_pos = planned
        self._rack_mocap = self.model.body("rack").mocapid[0]
        self.data.mocap_pos[self._rack_mocap] = planned + self.rack_offset
        m = self.model
        marker = m.geom("rack_target_marker").id
        m.geom_pos[marker, 1] = _hole_y(self.target_hole)
        self._rack_geoms = np.array([m.geom(n).id for n in RACK_GEOMS])
        self._tube_geoms = np.array([m.geom("tube").id])
        self._tube_on_rack = ContactPair(m, self._tube_geoms, self._rack_geoms)
        self._potential = None
        self._seated = False

    # ------------------------------------------------------------- progress
    def tube_tip(self) -> np.ndarray:
        """World position (3,) [m] of the centre of the tube's bottom face."""
        return self.tool_axis_point(TUBE_TIP)

    def tube_tilt(self) -> float:
        """Angle [rad] between the tube axis (the tool's z axis, toward the tip) and straight down."""
        tube_axis = self.data.xmat[self._tool].reshape(3, 3)[:, 2]  # world frame, unit
        return math.acos(float(np.clip(tube_axis @ DOWNWARD, -1.0, 1.0)))

    def target_hole_pos(self) -> np.ndarray:
        """World position (3,) [m] of the target hole's mouth centre (the true one)."""
        return self.data.mocap_pos[self._rack_mocap] + np.array([0.0, _hole_y(self.target_hole), 0.0])

    def insertion_state(self) -> tuple[float, float, bool]:
        """(depth [m] of the tube tip below the rim, lateral distance [m] of the tip from the target hole's
        axis, whether the tip is inside that hole's footprint)."""
        return insertion_measures(self.tube_tip() - self.target_hole_pos(), (HOLE_HALF, HOLE_HALF))

    def update_progress(self) -> None:
        self._insertion = self.insertion_state()  # this control step's; task_info reports it too
        depth, lateral, inside = self._insertion
        self._seated = inside and depth >= SEATED_FRACTION * RACK_DEPTH
        self._in_hole = inside and depth > 0.0
        potential = insertion_potential(depth / RACK_DEPTH, lateral)
        self._delta_potential = 0.0 if self._potential is None else potential - self._potential
        self._potential = potential

    def score(self) -> float:
        return 1.0 if self._seated else 0.0

    def contact_force(self) -> float:
        return self.contacts(self._tube_on_rack).normal_force

    def approach_pair(self) -> ContactPair:
        """The approach term closes the gap between the tube and the rack."""
        return self._tube_on_rack

    def reward(self) -> float:
        force = self.contact_force()
        gentle = GENTLE_FORCE[0] <= force <= GENTLE_FORCE[1]
        tilt_excess = max(0.0, math.degrees(self.tube_tilt()) - 2.0) if self._in_hole else 0.0
        violation = max(self.force_violation(force, GENTLE_FORCE[1]), tilt_excess / TILT_EXCESS_FULL_SCALE)
        return self._delta_potential + self.contact_shaping(gentle, violation)

    def task_info(self) -> dict:
        depth, lateral, _ = self._insertion
        tilt_deg = math.degrees(self.tube_tilt())
        return {"insertion_depth": depth, "lateral_error": lateral, "tube_tilt_deg": tilt_deg}

    def privileged_state(self) -> dict[str, np.ndarray]:
        state = super().privileged_state()
        planned_hole = self.planned_rack_pos + np.array([0.0, _hole_y(self.target_hole), 0.0])
        state["hole_planned_pos"] = planned_hole  # the plan; the true offset is hidden
        state["tool_tip"] = self.tube_tip()
        return state

    def make_expert(self, tactile_feedback: bool = True) -> InsertionExpert:
        geometry = InsertionGeometry(depth=RACK_DEPTH, search_half_size=POSITION_ERROR + SEARCH_MARGIN,
                                     search_pitch=SEARCH_PITCH, probe_sink=-0.0003)
        return InsertionExpert(self, geometry, tactile_feedback=tactile_feedback, keep_upright=True)


def _hole_y(index: int) -> float:
    """y [m] of hole ``index`` in the rack frame."""
    return (index - (N_HOLES - 1) / 2) * HOLE_SPACING


def _add_rack_geoms(body) -> None:
    """The rack below the body origin (the middle hole's mouth): two long walls along y, cross walls between and
    beside the holes, a floor, a visual post and a visual mark beside the target hole."""
    h, depth = HOLE_HALF, RACK_DEPTH
    half_y = (N_HOLES - 1) / 2 * HOLE_SPACING + h + RACK_END_WALL
    wall_x = (RACK_HALF_X - h) / 2
    z = -depth / 2
    rgba = [0.85, 0.45, 0.2, 1]
    for name, sign in (("rack_wall_px", 1), ("rack_wall_nx", -1)):
        add_geom(body, name, type="box", size=[wall_x, half_y, depth / 2], pos=[sign * (h + wall_x), 0, z],
                 rgba=rgba, **RIGID_PLASTIC)
    # Cross walls fill x ∈ [-h, h] between the hole spans along y.
    edges = [-half_y] + [y for i in range(N_HOLES) for y in (_hole_y(i) - h, _hole_y(i) + h)] + [half_y]
    for i in range(N_HOLES + 1):
        y0, y1 = edges[2 * i], edges[2 * i + 1]
        add_geom(body, f"rack_cross{i}", type="box", size=[h, (y1 - y0) / 2, depth / 2], pos=[0, (y0 + y1) / 2, z],
                 rgba=rgba, **RIGID_PLASTIC)
    add_geom(body, "rack_floor", type="box", size=[RACK_HALF_X, half_y, 0.005], pos=[0, 0, -depth - 0.005],
             rgba=[0.3, 0.3, 0.32, 1], **RIGID_PLASTIC)
    add_geom(body, "rack_post", type="box", size=[0.012, 0.012, 0.5], pos=[0, 0, -0.5 - depth - 0.01],
             rgba=[0.3, 0.3, 0.32, 1], contype=0, conaffinity=0)
    add_geom(body, "rack_target_marker", type="box", size=[0.002, 0.004, 0.0003], pos=[h + 0.005, 0, 0.0003],
             rgba=[0.1, 0.6, 0.2, 1], contype=0, conaffinity=0, group=1)
