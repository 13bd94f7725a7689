"""VTWAM/PeelCucumber-v0: peel a strip along the top of a cucumber held in a fixture, with a hand-held peeler.

Scene: a cucumber (a capsule lying along the fixture's x axis) rests in a fixture (a mocap body, so it can
move).  The target strip is the cucumber's top line, split into ``N_CELLS`` skin cells drawn as dark-green
patches that turn the pale colour of the flesh when peeled.  The peeler — a round handle plus a blade (a thin
capsule across the cucumber, below the fingertips) — starts held between the pads **by friction**.

Hidden parameters: the cucumber's radius (±3 mm) and the fixture's height (±10 mm) vary per episode, so the
top of the skin is ±16 mm from nominal; a 128×128 wrist camera cannot resolve the fraction of a millimetre
that separates peeling from skimming or jamming.  The fixture's yaw (±20°) and position vary too; they are
visible, and both expert modes plan along the true axis.  With ``disturbance=True`` the fixture also drops
5–12 mm at a random moment during the peel.

Depth: the blade's penetration into the skin, read from the blade–cucumber contact as ``−dist`` — for two
capsules exactly ``r_cucumber + r_blade − (distance between their axes)``.  How deep a given push goes is set
by the cucumber's soft contact (``solref``/``solimp``; about 0.65 mm at 3.5 N and 1.0 mm at 5.4 N nominally).

Score (the paper's metric): a skin cell is peeled when a blade–cucumber contact point lies within
``PEEL_RADIUS`` of the cell's centre with the depth inside ``DEPTH_BAND`` = [0.4, 1.8] mm.  Shallower peels
nothing.  Deeper **jams** the blade: while the depth exceeds the band, a resisting force of up to ``JAM_FORCE``
acts on the peeler against its horizontal motion (a saturating viscous law, applied at the peeler's centre
of mass through ``qfrc_applied``), and nothing is peeled; it is released once the blade is back inside the
band.  Coverage = peeled fraction; score 1 if every cell is peeled, 0.5 if more than half, else 0.

Dense reward per step: the newly peeled fraction of the cells, a bonus while the depth is inside the band and
a full-violation penalty while jammed — the contact terms scaled by
:meth:`~vtwam_gym.env.VTWAMEnv.contact_shaping` (a whole episode of good contact earns 0.25, of the worst
violation costs 0.5), ``+ 1`` on success, ``− 1`` if the tool is dropped.

Expert (:class:`PeelCucumberExpert`): plans along the visible axis at the nominal radius and height.  It
descends slowly until the tactile axial load (tared) shows contact, then draws the blade along the strip while
regulating that load to ``target_force``.  A jam shows as a large shear load on the pads (the resisting force
along the stroke); the expert then backs off (lifts and steps back), lowers its force target (the skin is
softer than it assumed) and resumes.  Losing contact (the fixture dropped) makes it hold its place and search
downward.  A pass that leaves green cells is repeated, with a firmer target if the pass never jammed.  With
``tactile_feedback=False`` it runs the same strokes open loop at the nominal skin height.

Disturbances: fixture drop (mocap shift), a lateral push on the peeler, friction and softness of the
blade–cucumber contact, tactile noise (the shared mechanism of :mod:`vtwam_gym.disturbances`).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from vtwam_gym.disturbances import DisturbanceSet, PushSpec, ShiftSpec
from vtwam_gym.env import DOWN, CoverageCells, SurfaceTaskEnv
from vtwam_gym.experts import TaskExpert, action_toward, axial_load, resample_path, shear_load
from vtwam_gym.scene import (
    ContactPair,
    PairContacts,
    add_free_tool,
    add_geom,
    add_mocap_body,
    add_scene_camera,
    add_stand_post,
    mocap_pose,
    set_geom_size,
)

N_CELLS = 8
CELL_PITCH = 0.010  # along the cucumber's axis [m]
PEEL_RADIUS = 0.006  # a contact point peels the cells within this distance [m]
DEPTH_BAND = (0.0004, 0.0018)  # blade penetration that peels [m]
JAM_FORCE = 12.0  # largest resisting force of a jammed blade [N]
JAM_SPEED = 0.01  # blade speed [m/s] at which the jam force saturates
NOMINAL = {"radius": 0.020, "half_length": 0.065, "base": 0.12, "x": 0.50, "y": 0.0, "yaw": 0.0}
RADIUS_RANGE = 0.003  # ± [m]
HEIGHT_RANGE = 0.010  # ± fixture height [m]
YAW_RANGE = math.radians(20.0)  # ± [rad], visible
XY_RANGE = 0.015  # ± [m], visible
BLADE_RADIUS, BLADE_HALF_LENGTH = 0.0015, 0.012  # thin capsule across the cucumber [m]
BLADE_OFFSET = 0.046  # blade axis below the TCP along the approach axis [m]
BLADE_BOTTOM = BLADE_OFFSET + BLADE_RADIUS
HANDLE_RADIUS, HANDLE_HALF_LENGTH, HANDLE_OFFSET = 0.012, 0.022, 0.010  # 9 mm clear of the palm
# Soft skin contact, the same on the blade (MuJoCo mixes the two geoms' parameters); constant impedance, so the
# depth grows in proportion to the force.
SKIN_SOLREF = (0.012, 1.0)
SKIN_SOLIMP = (0.95, 0.95, 0.001, 0.5, 2.0)
SKIN_RGBA = (0.10, 0.35, 0.12, 1.0)
FLESH_RGBA = (0.80, 0.90, 0.60, 1.0)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


class PeelCucumberEnv(SurfaceTaskEnv):
    task_name = "PeelCucumber"
    grasp_width = 2 * HANDLE_RADIUS
    instruction = "peel a strip of skin along the top of the cucumber with the peeler"
    surface_task = True
    home_tcp_pos = (0.45, 0.0, 0.30)
    disturbances = DisturbanceSet(
        shift=ShiftSpec(body="fixture", direction=(0.0, 0.0, -1.0), magnitude=(0.005, 0.012),
                        window=(35, 75), duration_steps=5),
        push=PushSpec(body="tool", magnitude=(2.0, 4.0), window=(35, 80), duration_steps=4),
        p_push=0.5,
        contact_geoms=("cucumber", "blade"),
        friction_scale=(0.6, 1.4),
        softness_scale=(1.0, 1.4),
    )

    # ----------------------------------------------------------------- scene
    def build_scene(self, spec: mujoco.MjSpec) -> None:
        fixture = add_mocap_body(spec, "fixture", [NOMINAL["x"], NOMINAL["y"], NOMINAL["base"]])
        add_geom(fixture, "fixture_base", type="box", size=[0.09, 0.035, 0.008], pos=[0, 0, -0.008],
                 rgba=[0.55, 0.42, 0.30, 1])
        add_stand_post(fixture, "fixture_post")
        # Compiled at the largest radius: the fixture's bounding-volume tree is computed at compile time and not
        # updated by set_geom_size, so a cucumber grown past it would lose contacts near its top.
        r = NOMINAL["radius"] + RADIUS_RANGE
        add_geom(fixture, "cucumber", type="capsule", size=[r, NOMINAL["half_length"]], pos=[0, 0, r],
                 quat=[math.sqrt(0.5), 0, math.sqrt(0.5), 0], rgba=[0.22, 0.50, 0.20, 1],
                 friction=[0.3, 0.005, 0.0001], condim=3, solref=list(SKIN_SOLREF), solimp=list(SKIN_SOLIMP))
        for i, u in enumerate(self._cell_u()):
            add_geom(fixture, f"skin{i}", type="box", size=[CELL_PITCH / 2, 0.004, 0.0003], pos=[u, 0, 2 * r],
                     rgba=list(SKIN_RGBA), contype=0, conaffinity=0, group=1)
        tool = add_free_tool(spec)
        add_geom(tool, "peeler_handle", type="capsule", size=[HANDLE_RADIUS, HANDLE_HALF_LENGTH],
                 pos=[0, 0, HANDLE_OFFSET], mass=0.03, rgba=[0.85, 0.35, 0.15, 1], friction=[1.0, 0.01, 0.0005],
                 condim=6)
        # The blade lies along the tool's y axis (across the cucumber when the gripper points down).
        add_geom(tool, "blade", type="capsule", size=[BLADE_RADIUS, BLADE_HALF_LENGTH], pos=[0, 0, BLADE_OFFSET],
                 quat=[math.sqrt(0.5), -math.sqrt(0.5), 0, 0], mass=0.01, rgba=[0.75, 0.75, 0.78, 1],
                 friction=[0.3, 0.005, 0.0001], condim=3, solref=list(SKIN_SOLREF), solimp=list(SKIN_SOLIMP))
        add_scene_camera(spec, pos=[0.80, -0.40, 0.40], target=[0.50, 0.0, 0.16])

    @staticmethod
    def _cell_u() -> np.ndarray:
        """Cell positions along the cucumber's axis [m] (fixture x), centred on the fixture."""
        return (np.arange(N_CELLS) - (N_CELLS - 1) / 2) * CELL_PITCH

    # ---------------------------------------------------------------- reset
    def reset_task(self, rng: np.random.Generator) -> None:
        m = self.model
        radius = NOMINAL["radius"] + rng.uniform(-RADIUS_RANGE, RADIUS_RANGE)
        base = NOMINAL["base"] + rng.uniform(-HEIGHT_RANGE, HEIGHT_RANGE)
        x = NOMINAL["x"] + rng.uniform(-XY_RANGE, XY_RANGE)
        y = NOMINAL["y"] + rng.uniform(-XY_RANGE, XY_RANGE)
        yaw = NOMINAL["yaw"] + rng.uniform(-YAW_RANGE, YAW_RANGE)
        self.cucumber_radius = float(radius)
        self.yaw = float(yaw)
        self._cucumber = m.geom("cucumber").id
        self._blade = m.geom("blade").id
        self._blade_on_cucumber = ContactPair(m, self._blade, self._cucumber)
        set_geom_size(m, self._cucumber, [radius, NOMINAL["half_length"]])
        m.geom_pos[self._cucumber] = [0.0, 0.0, radius]
        self._skin = np.array([m.geom(f"skin{i}").id for i in range(N_CELLS)])
        self.cells_local = np.stack([self._cell_u(), np.zeros(N_CELLS), np.full(N_CELLS, 2 * radius)], axis=1)
        m.geom_pos[self._skin] = self.cells_local + np.array([0.0, 0.0, 0.0003])
        self._fixture_mocap = m.body("fixture").mocapid[0]
        self.data.mocap_pos[self._fixture_mocap] = [x, y, base]
        self.data.mocap_quat[self._fixture_mocap] = _yaw_quat(yaw)
        self.cells = CoverageCells(m, self._skin, done_rgba=FLESH_RGBA)
        self.jammed = False
        self._jam_force_on = False  # whether _apply_jam left a resisting force in qfrc_applied (reset clears it)
        self.depth = 0.0

    def fixture_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Current fixture origin (3,) [m] and rotation matrix (3, 3) in the world."""
        return mocap_pose(self.data, self._fixture_mocap)

    def cells_world(self) -> np.ndarray:
        """Skin-cell centres (N_CELLS, 3) in the world frame [m]."""
        pos, mat = self.fixture_pose()
        return pos + self.cells_local @ mat.T

    # ------------------------------------------------------------- progress
    def _blade_contacts(self) -> PairContacts:
        return self.contacts(self._blade_on_cucumber)

    def contact_force(self) -> float:
        return self._blade_contacts().normal_force

    def update_progress(self) -> None:
        contacts = self._blade_contacts()
        self.depth = float(contacts.penetrations.max(initial=0.0))  # the deepest overlap [m], 0 without contact
        self.jammed = self.depth > DEPTH_BAND[1]
        in_band = len(contacts) > 0 and DEPTH_BAND[0] <= self.depth <= DEPTH_BAND[1]
        self.cells.mark_near(self.cells_world, contacts.positions if in_band else [], PEEL_RADIUS)
        self._apply_jam()

    def _apply_jam(self) -> None:
        """Resisting force on the peeler while the blade is too deep (acts during the next control step)."""
        if not (self.jammed or self._jam_force_on):
            return  # (most steps: no force to apply, none to release)
        dof = slice(self._tool_dofadr, self._tool_dofadr + 3)
        velocity = self.data.qvel[dof].copy()
        velocity[2] = 0.0  # the blade bites against its motion along the skin, not against lifting off
        speed = float(np.linalg.norm(velocity))
        self._jam_force_on = self.jammed and speed >= 1e-9
        if not self._jam_force_on:
            self.data.qfrc_applied[dof] = 0.0
            return
        self.data.qfrc_applied[dof] = -JAM_FORCE * min(1.0, speed / JAM_SPEED) * velocity / speed

    def approach_pair(self) -> ContactPair:
        """The approach term closes the gap between the peeler's blade and the cucumber."""
        return self._blade_on_cucumber

    def reward(self) -> float:
        in_band = DEPTH_BAND[0] <= self.depth <= DEPTH_BAND[1]
        return self.cells.progress_reward + self.contact_shaping(in_band, float(self.jammed))

    def task_info(self) -> dict:
        return {**super().task_info(), "depth_mm": 1e3 * self.depth, "jammed": self.jammed}

    def privileged_state(self) -> dict[str, np.ndarray]:
        state = super().privileged_state()
        pos, _ = self.fixture_pose()
        state["fixture_pos"] = pos
        state["fixture_yaw"] = np.array([self.yaw])
        state["cucumber_radius"] = np.array([self.cucumber_radius])
        state["peeled"] = self.cells.done.astype(np.float32)
        state["depth"] = np.array([self.depth])
        return state

    def make_expert(self, tactile_feedback: bool = True) -> PeelCucumberExpert:
        return PeelCucumberExpert(self, tactile_feedback=tactile_feedback)


class PeelCucumberExpert(TaskExpert):
    """Tactile depth-regulating peeling expert for :class:`PeelCucumberEnv` (see the module docstring)."""

    target_force = 4.0  # N, initial axial-load target while peeling
    min_force, max_force = 1.5, 8.0  # N, bounds of the adapted target
    contact_on = 0.8  # N
    contact_off = 0.3  # N
    force_gain = 0.0003  # m per N of force error, per step
    max_correction = 0.001  # m per step
    jam_shear = 5.0  # N of shear on the pads that means a jam
    backoff_lift = 0.0015  # m lifted when backing off a jam
    backoff_steps = 4  # steps back along the stroke when backing off
    open_loop_press = 0.001  # m the open-loop plan commands into the nominal skin
    path_speed = 0.002  # m per step
    overshoot = 0.012  # m beyond the end cells
    hover = 0.025  # m above the nominal skin before the first touch (the skin may be 16 mm higher)
    hover_after_touch = 0.006  # m above the last touched height afterwards
    descend_speed = 0.001  # m per step
    max_passes = 3


    def _start_episode(self) -> None:
        env = self.env
        state = env.privileged_state()
        fixture = state["fixture_pos"].copy()
        fixture[2] = NOMINAL["base"]  # the height and the radius are hidden: plan on the nominal skin
        yaw = float(state["fixture_yaw"][0])  # visible
        self.axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        self.top_plan = fixture + np.array([0.0, 0.0, 2 * NOMINAL["radius"] + BLADE_BOTTOM])
        self.taxel_k = env.sensor_config.taxel_shear_stiffness
        self.tare: float | None = None
        self.shear_tare: np.ndarray | None = None
        self.force_target = self.target_force
        self.surface_offset: float | None = None
        self.passes = 0
        self.pass_jammed = False
        self.done = False
        self._begin_pass()

    def _begin_pass(self) -> None:
        self.passes += 1
        half = (N_CELLS - 1) / 2 * CELL_PITCH + self.overshoot
        sign = 1.0 if self.passes % 2 == 1 else -1.0
        ends = np.stack([self.top_plan - sign * half * self.axis, self.top_plan + sign * half * self.axis])
        self.path = resample_path(ends, self.path_speed)
        self.k = 0
        self.offset = 0.0
        self.phase = "transfer"
        self.lost_steps = 0
        self.jam_steps = 0
        self.pass_jammed = False

    def _after_pass(self) -> None:
        if self.env.cells.done.all() or self.passes >= self.max_passes:
            self.done = True
            return
        if self.tactile_feedback and not self.pass_jammed:
            # Green cells left without a jam: the blade skimmed.  Press a little firmer.
            self.force_target = min(self.max_force, self.force_target * 1.3)
        self._begin_pass()

    @property
    def hover_offset(self) -> float:
        if self.surface_offset is None or not self.tactile_feedback:
            return self.hover
        return self.surface_offset + self.hover_after_touch

    def __call__(self, obs) -> np.ndarray:
        env = self.env
        self._sync_episode()
        tactile = obs["tactile"]
        axial = axial_load(tactile, self.taxel_k)
        shear = shear_load(tactile, self.taxel_k)[1]
        if self.tare is None:
            self.tare, self.shear_tare = axial, shear  # the peeler's weight, before any contact
        target = self._step_plan(axial - self.tare, abs(shear - self.shear_tare), env.controller.target_pos,
                                 obs["proprio"][:3].astype(float))
        return action_toward(env, target, DOWN)

    def _step_plan(self, force: float, shear: float, commanded: np.ndarray, measured: np.ndarray) -> np.ndarray:
        """Advance the state machine by one step and return the TCP target (3,) [m]."""
        if self.done:
            return self.path[-1] + np.array([0.0, 0.0, 0.05])
        waypoint = self.path[min(self.k, len(self.path) - 1)]
        if self.phase == "transfer":
            hover = waypoint + np.array([0.0, 0.0, self.hover_offset])
            if np.linalg.norm(commanded[:2] - hover[:2]) > 0.002:
                return np.array([hover[0], hover[1], max(hover[2], commanded[2])])
            if abs(commanded[2] - hover[2]) > 0.001 or np.linalg.norm(measured - commanded) > 0.002:
                return hover
            self.offset = self.hover_offset
            self.phase = "descend"
        if self.phase == "descend":
            self.offset -= self.descend_speed
            if self.tactile_feedback and force > self.contact_on:
                self.offset = measured[2] - waypoint[2]
                self.surface_offset = self.offset
                self.phase = "peel"
            elif not self.tactile_feedback and self.offset <= -self.open_loop_press:
                self.phase = "peel"
        elif self.phase == "peel":
            self._peel_step(force, shear)
            if self.k >= len(self.path) and np.linalg.norm((measured - commanded)[:2]) < 0.002:
                self.phase = "lift"
        elif self.phase == "backoff":
            self.offset += self.backoff_lift / 3
            self.k = max(0, self.k - 1)
            self.jam_steps -= 1
            if self.jam_steps <= 0:
                self.phase = "peel"
        elif self.phase == "lift":
            self.offset += 0.004
            waypoint = self.path[-1]
            if self.offset >= self.hover_offset:
                self._after_pass()
                if self.done:
                    return waypoint + np.array([0.0, 0.0, self.offset])
                return self._step_plan(force, shear, commanded, measured)
        return waypoint + np.array([0.0, 0.0, self.offset])

    def _peel_step(self, force: float, shear: float) -> None:
        if not self.tactile_feedback:
            self.k = min(self.k + 1, len(self.path))
            return
        if shear > self.jam_shear:
            # Jammed: the blade went too deep for this skin.  Back off, and aim lighter from now on.
            self.pass_jammed = True
            self.force_target = max(self.min_force, self.force_target * 0.75)
            self.phase = "backoff"
            self.jam_steps = self.backoff_steps
            return
        self.lost_steps = self.lost_steps + 1 if force < self.contact_off else 0
        if self.lost_steps >= 3:
            self.offset -= 0.002  # contact lost (the fixture dropped): search downward in place
            return
        error = self.force_target - force
        self.offset -= float(np.clip(self.force_gain * error, -self.max_correction, self.max_correction))
        self.surface_offset = self.offset
        self.k = min(self.k + 1, len(self.path))
