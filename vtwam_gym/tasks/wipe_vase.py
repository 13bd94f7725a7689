"""VTWAM/WipeVase-v0: wipe a band on the shoulder of a curved vase with a hand-held sponge.

Scene: a vase (an ellipsoid body, semi-axes R, R, C) stands on a support plate (a mocap body, so it can
move).  The target band is a latitude band of the vase's upper half facing the robot, split into
``N_AZ × N_EL`` cells, each drawn as a square dirt patch (a thin box tangent to the vase, edges along the
azimuth and elevation) that disappears when wiped.  The sponge — a round handle plus a foam ball head —
starts held between the pads **by friction**.

Hidden parameter: the support height varies by ±15 mm per episode (and the vase's size a little), which a
128×128 wrist camera cannot resolve to the millimetre a gentle wipe needs; with ``disturbance=True`` the
support plate also drops 10–30 mm at a random moment during the wipe (the paper's experiment), breaking
contact.

Score (the paper's metric): a cell is wiped when the sponge head touches the vase within
``WIPE_RADIUS`` of the cell's centre with a normal force of at least ``MIN_WIPE_FORCE``.  Coverage = wiped
fraction; score 1 if every cell is wiped, 0.5 if more than half, else 0.

Dense reward per step: the newly wiped fraction of the cells (an episode's sum is its coverage), a bonus while
the sponge–vase normal force is inside the gentle band [1, 12] N and a penalty growing with ``F − 12 N`` — the
contact terms scaled by :meth:`~vtwam_gym.env.VTWAMEnv.contact_shaping` (a whole episode of good contact earns
0.25, of the worst violation costs 0.5), ``+ 1`` on success, ``− 1`` if the tool is dropped.

Expert (:class:`WipeVaseExpert`): knows the vase's position and shape (visible), assumes the nominal support
height, and regulates the contact force it measures with the sensors: the vertical load on the tool shows up
as signed shear along the fingers, ``F ≈ −k_taxel · Σ dx`` over both pads (tared before contact).  It descends
until it feels contact, follows one serpentine over the band without lifting off (along a row, up the vase,
back along the next row) with force regulation, and when contact is lost (the support dropped) it stops and
searches downward until it touches again.  With ``tactile_feedback=False`` it runs the same path open loop at
the nominal height.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from vtwam_gym.disturbances import DisturbanceSet, ShiftSpec
from vtwam_gym.env import DOWN, CoverageCells, SurfaceTaskEnv
from vtwam_gym.experts import TaskExpert, action_toward, axial_load, resample_path
from vtwam_gym.scene import (
    ContactPair,
    PairContacts,
    add_free_tool,
    add_geom,
    add_mocap_body,
    add_scene_camera,
    add_stand_post,
    set_geom_size,
)

N_AZ, N_EL = 5, 2
BAND_AZ = (math.radians(150.0), math.radians(210.0))  # facing the robot (−x)
BAND_EL = (math.radians(45.0), math.radians(70.0))
WIPE_RADIUS = 0.014
DIRT_HALF_SIDE = 0.008  # a dirt patch is a 16 mm square; the cells are about 17 mm apart [m]
MIN_WIPE_FORCE = 1.0
GENTLE_FORCE = (1.0, 12.0)
NOMINAL = {"radius": 0.07, "half_height": 0.055, "support_top": 0.13, "x": 0.50, "y": 0.0}
SIZE_RANGE = 0.004  # vase radius and half-height vary by ± this [m]
HEAD_RADIUS = 0.016  # the sponge head is a foam ball [m]
HEAD_OFFSET = 0.05  # head centre below the TCP along the approach axis [m]
HANDLE_RADIUS, HANDLE_HALF_LENGTH = 0.012, 0.018  # round handle along the approach axis [m]


class WipeVaseEnv(SurfaceTaskEnv):
    task_name = "WipeVase"
    grasp_width = 2 * HANDLE_RADIUS
    instruction = "wipe the band on the vase with the sponge"
    surface_task = True
    home_tcp_pos = (0.42, 0.0, 0.36)
    disturbances = DisturbanceSet(
        shift=ShiftSpec(body="support", direction=(0.0, 0.0, -1.0), magnitude=(0.010, 0.030),
                        window=(45, 80), duration_steps=6),
        contact_geoms=("vase", "sponge_head"),
        friction_scale=(0.6, 1.4),
    )

    # ----------------------------------------------------------------- scene
    def build_scene(self, spec: mujoco.MjSpec) -> None:
        support = add_mocap_body(spec, "support", [NOMINAL["x"], NOMINAL["y"], NOMINAL["support_top"]])
        add_geom(support, "support_plate", type="box", size=[0.09, 0.09, 0.008], pos=[0, 0, -0.008],
                 rgba=[0.45, 0.35, 0.28, 1])
        add_stand_post(support, "support_post")
        # Compiled at its largest size: the body's bounding-volume tree is built at compile time and not
        # updated by set_geom_size, so a vase grown past it would lose contacts.
        largest = (NOMINAL["radius"] + SIZE_RANGE, NOMINAL["half_height"] + SIZE_RANGE)
        add_geom(support, "vase", type="ellipsoid", size=[largest[0], largest[0], largest[1]],
                 pos=[0, 0, NOMINAL["half_height"] * 0.97], rgba=[0.30, 0.52, 0.72, 1],
                 friction=[0.4, 0.005, 0.0001], solref=[0.01, 1.0], condim=3)
        # Dirt patches start at their nominal cells: a geom built at its body's origin would be compiled as
        # "same frame" and ignore the per-episode positions set in reset_task.
        nominal_cells = self._cell_centres(NOMINAL["radius"], NOMINAL["half_height"])
        # Boxes, not flattened ellipsoids: 12 triangles instead of 192 each.  On a software rasteriser the round
        # patches and post made a quarter of this task's wrist image (benchmarks/render_cost.py, variant
        # round_scene_geoms).  2 mm half-thick so that the corners of the flat 16 mm square still reach into
        # the curved surface, which falls away by up to 1 mm under them (tests/test_task_wipe_vase.py checks
        # every corner at several resets).
        for i, cell in enumerate(nominal_cells):
            add_geom(support, f"dirt{i}", type="box", size=[DIRT_HALF_SIDE, DIRT_HALF_SIDE, 0.002],
                     pos=list(cell), rgba=[0.45, 0.30, 0.12, 1], contype=0, conaffinity=0, group=1)
        tool = add_free_tool(spec)
        add_geom(tool, "sponge_handle", type="capsule", size=[HANDLE_RADIUS, HANDLE_HALF_LENGTH], mass=0.03,
                 rgba=[0.9, 0.75, 0.2, 1], friction=[1.0, 0.01, 0.0005], condim=6)
        add_geom(tool, "sponge_head", type="sphere", size=[HEAD_RADIUS], pos=[0, 0, HEAD_OFFSET],
                 mass=0.01, rgba=[0.95, 0.85, 0.35, 1], friction=[0.4, 0.005, 0.0001], condim=3,
                 solref=[0.012, 1.0], solimp=[0.7, 0.95, 0.004, 0.5, 2])
        add_scene_camera(spec, pos=[0.72, -0.33, 0.42], target=[0.48, 0.0, 0.24])

    # ---------------------------------------------------------------- reset
    def reset_task(self, rng: np.random.Generator) -> None:
        m = self.model
        radius = NOMINAL["radius"] + rng.uniform(-SIZE_RANGE, SIZE_RANGE)
        half_height = NOMINAL["half_height"] + rng.uniform(-SIZE_RANGE, SIZE_RANGE)
        top = NOMINAL["support_top"] + rng.uniform(-0.015, 0.015)
        x = NOMINAL["x"] + rng.uniform(-0.015, 0.015)
        y = NOMINAL["y"] + rng.uniform(-0.015, 0.015)
        self.vase_shape = (radius, half_height)
        vase = m.geom("vase").id
        set_geom_size(m, vase, [radius, radius, half_height])
        m.geom_pos[vase] = [0.0, 0.0, half_height * 0.97]
        support = m.body("support").mocapid[0]
        self.data.mocap_pos[support] = [x, y, top]
        self._support_mocap = support
        self.cells_local = self._cell_centres(radius, half_height)
        for i, p in enumerate(self.cells_local):
            gid = m.geom(f"dirt{i}").id
            normal = _ellipsoid_normal(p - m.geom_pos[vase], radius, half_height)
            m.geom_pos[gid] = p + 0.0006 * normal
            m.geom_quat[gid] = _patch_quat(normal)
        self.cells = CoverageCells(m, [m.geom(f"dirt{i}").id for i in range(N_AZ * N_EL)])
        self._vase = vase
        self._head = m.geom("sponge_head").id
        self._head_on_vase = ContactPair(m, self._head, self._vase)

    def _cell_centres(self, radius: float, half_height: float) -> np.ndarray:
        """Cell centres (N, 3) in the support frame, on the ellipsoid surface."""
        az = np.linspace(*BAND_AZ, N_AZ)
        el = np.linspace(*BAND_EL, N_EL)
        centre_z = half_height * 0.97
        pts = [
            (radius * math.cos(e) * math.cos(a), radius * math.cos(e) * math.sin(a),
             centre_z + half_height * math.sin(e))
            for e in el
            for a in az
        ]
        return np.array(pts)

    # ------------------------------------------------------------- progress
    def _head_vase_contacts(self) -> PairContacts:
        return self.contacts(self._head_on_vase)

    def contact_force(self) -> float:
        return self._head_vase_contacts().normal_force

    def cells_world(self) -> np.ndarray:
        """Dirt-cell centres (N, 3) in the world frame [m] (the support moves, the vase does not turn)."""
        return self.cells_local + self.data.mocap_pos[self._support_mocap]

    def update_progress(self) -> None:
        contacts = self._head_vase_contacts()
        pressed = contacts.positions[contacts.normal_forces >= MIN_WIPE_FORCE] if len(contacts) else ()
        self.cells.mark_near(self.cells_world, pressed, WIPE_RADIUS)

    def approach_pair(self) -> ContactPair:
        """The approach term closes the gap between the sponge head and the vase."""
        return self._head_on_vase

    def reward(self) -> float:
        force = self.contact_force()
        gentle = GENTLE_FORCE[0] <= force <= GENTLE_FORCE[1]
        return self.cells.progress_reward + self.contact_shaping(gentle, self.force_violation(force, GENTLE_FORCE[1]))

    def privileged_state(self) -> dict[str, np.ndarray]:
        state = super().privileged_state()
        state["support_pos"] = self.data.mocap_pos[self._support_mocap].copy()
        state["vase_shape"] = np.array(self.vase_shape)
        state["wiped"] = self.cells.done.astype(np.float32)
        return state

    def make_expert(self, tactile_feedback: bool = True) -> WipeVaseExpert:
        return WipeVaseExpert(self, tactile_feedback=tactile_feedback)


def _ellipsoid_normal(p: np.ndarray, radius: float, half_height: float) -> np.ndarray:
    n = np.array([p[0] / radius**2, p[1] / radius**2, p[2] / half_height**2])
    return n / np.linalg.norm(n)


def _patch_quat(normal: np.ndarray) -> np.ndarray:
    """Quaternion of a dirt patch's frame: z along the surface ``normal`` (3,), x along the azimuth (horizontal,
    tangent to the surface), so that the square patches line up with the band's rows."""
    z = np.asarray(normal, float)
    x = np.array([-z[1], z[0], 0.0])  # e_z × n: horizontal and tangent (the band never reaches the poles)
    x /= np.linalg.norm(x)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, np.cross(z, x), z], axis=1).reshape(-1))
    return quat


class WipeVaseExpert(TaskExpert):
    """Tactile-reactive wiping expert for :class:`WipeVaseEnv` (see the module docstring).

    The plan is one continuous in-contact stroke over both band rows; the expert moves above its start,
    descends until it feels contact, wipes along it under force regulation, and lifts off at its end.  Call it
    with each observation; it notices a new episode from the environment's episode counter.
    """

    target_force = 3.0  # N, vertical load on the tool while wiping
    contact_on = 0.8  # N, contact detected above this
    contact_off = 0.3  # N, contact considered lost below this
    force_gain = 0.0003  # m of height correction per N of force error, per step
    open_loop_press = 0.004  # m the open-loop plan commands into the nominal surface
    path_speed = 0.003  # m per step along a stroke
    hover = 0.02  # m above the planned contact height when moving between strokes
    max_press_lead = 0.0015  # m the command may lead the arm into the surface at the moment of touch


    # ------------------------------------------------------------ planning
    def _start_episode(self) -> None:
        env = self.env
        support = env.privileged_state()["support_pos"].copy()
        support[2] = NOMINAL["support_top"]  # the support height is the hidden parameter
        self.strokes = self._plan_strokes(support, *env.vase_shape)
        self.stroke = 0
        self.k = 0
        self.offset = self.hover
        self.phase = "transfer"
        self.lost_steps = 0
        self.tare: float | None = None
        self.taxel_k = env.sensor_config.taxel_shear_stiffness

    def _plan_strokes(self, support: np.ndarray, radius: float, half_height: float) -> list[np.ndarray]:
        """The wiping path: one array (N, 3) of TCP positions at which the head just touches the vase.

        A single serpentine that stays on the surface: along the lower band row, up the vase's meridian
        at the row's end, and back along the upper row.  Staying in contact between rows (instead of
        lifting off and coming down again at the same spot) is how one wipes by hand, and it leaves no
        stretch of the demonstration where a lift and a descent pass through the same poses in opposite
        directions — a policy that sees positions but not velocities could not tell them apart.
        """
        centre = support + np.array([0.0, 0.0, half_height * 0.97])
        az_sweep = np.linspace(BAND_AZ[0] - math.radians(14), BAND_AZ[1] + math.radians(14), 64)
        elevations = np.linspace(*BAND_EL, N_EL)
        az, el = [], []
        for row, elevation in enumerate(elevations):
            row_az = az_sweep if row % 2 == 0 else az_sweep[::-1]
            if row > 0:  # climb the meridian from the previous row's end to this row's start
                climb = np.linspace(elevations[row - 1], elevation, 16)[1:-1]
                az.append(np.full_like(climb, row_az[0]))
                el.append(climb)
            az.append(row_az)
            el.append(np.full_like(row_az, elevation))
        az, el = np.concatenate(az), np.concatenate(el)
        surface = centre + np.stack(
            [radius * np.cos(el) * np.cos(az), radius * np.cos(el) * np.sin(az), half_height * np.sin(el)], axis=1)
        normals = np.stack([_ellipsoid_normal(p - centre, radius, half_height) for p in surface])
        tcp = surface + HEAD_RADIUS * normals + np.array([0.0, 0.0, HEAD_OFFSET])
        return [resample_path(tcp, self.path_speed)]

    # ------------------------------------------------------------ feedback
    def measured_force(self, tactile: np.ndarray) -> float:
        """Vertical load on the tool [N] from the signed shear along both fingers (pad x points down)."""
        return axial_load(tactile, self.taxel_k)

    def __call__(self, obs) -> np.ndarray:
        env = self.env
        self._sync_episode()
        force_raw = self.measured_force(obs["tactile"])
        if self.tare is None:
            self.tare = force_raw  # the tool's weight, felt before any contact
        force = force_raw - self.tare
        target = self._step_plan(force, env.controller.target_pos, obs["proprio"][:3].astype(float))
        return action_toward(env, target, DOWN)

    def _step_plan(self, force: float, commanded: np.ndarray, measured: np.ndarray) -> np.ndarray:
        """Advance the state machine by one step and return the TCP target (3,) [m]."""
        if self.stroke >= len(self.strokes):
            last = self.strokes[-1][-1]
            return last + np.array([0.0, 0.0, 0.06])
        stroke = self.strokes[self.stroke]
        waypoint = stroke[min(self.k, len(stroke) - 1)]
        if self.phase == "transfer":
            hover = waypoint + np.array([0.0, 0.0, self.hover])
            if np.linalg.norm(commanded[:2] - hover[:2]) > 0.003:
                # Move sideways at the higher of the two heights, so the tool never sweeps into the vase.
                return np.array([hover[0], hover[1], max(hover[2], commanded[2])])
            self.offset = self.hover
            self.phase = "descend"
        if self.phase == "descend":
            # Fast while clearly above the planned contact height, slow near and below it: the arm lags the
            # command, and a slow approach keeps the impact force of the first touch low.
            self.offset -= self.descent_speed(self.offset)
            if not self.tactile_feedback:
                if self.offset <= -self.open_loop_press:
                    self.phase = "wipe"
            elif force > self.contact_on:
                # Touch: cap the command's lead over the lagging arm, so the first contact stays gentle.
                self.offset = max(self.offset, measured[2] - waypoint[2] - self.max_press_lead)
                self.phase = "wipe"
        elif self.phase == "wipe":
            self._wipe_step(force, measured[2] - waypoint[2])
            # Lift off only once the arm has caught up with the end of the stroke (it lags the command).
            if self.k >= len(stroke) and np.linalg.norm((measured - commanded)[:2]) < 0.002:
                self.phase = "lift"
        elif self.phase == "lift":
            self.offset += 0.004
            waypoint = stroke[-1]
            if self.offset >= self.hover:
                self.stroke += 1
                self.k = 0
                self.phase = "transfer"
        return waypoint + np.array([0.0, 0.0, self.offset])

    @staticmethod
    def descent_speed(offset: float) -> float:
        """Downward search speed [m per step] at ``offset`` [m] above the planned contact height."""
        return 0.002 if offset > 0.006 else 0.0012

    def _wipe_step(self, force: float, measured_offset: float) -> None:
        if not self.tactile_feedback:
            self.k = min(self.k + 1, len(self.strokes[self.stroke]))
            return
        if force < self.contact_off:
            self.lost_steps += 1
            if self.lost_steps >= 3:
                # Contact lost (the support dropped): hold the stroke position and search downward.
                self.offset -= self.descent_speed(self.offset)
                return
        else:
            if self.lost_steps >= 3:  # found the surface again: as at the first touch, cap the lead
                self.offset = max(self.offset, measured_offset - self.max_press_lead)
            self.lost_steps = 0
        self.offset -= float(np.clip(self.force_gain * (self.target_force - force), -0.001, 0.001))
        self.k = min(self.k + 1, len(self.strokes[self.stroke]))
