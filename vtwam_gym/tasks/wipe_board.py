"""VTWAM/WipeBoard-v0: erase marker strokes on a whiteboard with a hand-held eraser.

Scene: a whiteboard (a box on a post) is a mocap body, so it can move.  Three marker strokes run across it
along world x; each stroke is split into ``N_U`` cells, drawn as thin dark-blue segments lying on the
board that vanish when wiped.  The eraser — a round handle plus a soft, flattened-ellipsoid felt pad below
the fingertips — starts held between the pads **by friction**.

Hidden parameter: the board's surface height varies by ±15 mm and its tilt by ±5° about each horizontal
axis per episode.  A 128×128 wrist camera cannot resolve the millimetres that decide whether an eraser
presses gently, not at all, or far too hard; with ``disturbance=True`` the board also drops 8–20 mm at a
random moment during the wipe.

Score (the paper's metric): a stroke cell is wiped when an eraser–board contact point lies within
``WIPE_RADIUS`` of the cell's centre *while the total eraser–board normal force is inside the wiping band*
``WIPE_FORCE_BAND`` = [2, 9] N (lighter leaves the ink, harder smears it: a cell passed outside the band
stays).  Coverage = wiped fraction; score 1 if every cell is wiped, 0.5 if more than half, else 0.

Dense reward per step: the newly wiped fraction of the cells, a bonus while the normal force is inside the
band and a penalty growing with ``F − 9 N`` for pressing too hard — the contact terms scaled by
:meth:`~vtwam_gym.env.VTWAMEnv.contact_shaping` (a whole episode of good contact earns 0.25, of the worst
violation costs 0.5), ``+ 1`` on success, ``− 1`` if the tool is dropped.

Expert (:class:`WipeBoardExpert`): knows where the board is (visible) but assumes its nominal height and a
level surface.  Per stroke it moves above the stroke's start, descends until the tactile axial load (the
board pushing the eraser back toward the palm, tared before contact) says it touches, then wipes along the
stroke at constant speed while regulating that load to the middle of the band — which is how it follows
the tilt.  When the load vanishes (the board dropped) it holds its place on the stroke and searches
downward.  A stroke whose cells are still visible after the pass (a push, a force spike) is wiped again.
With ``tactile_feedback=False`` it runs the same strokes open loop at the nominal height and tilt.

Disturbances: board drop (mocap shift), a lateral push on the eraser, friction and softness of the
eraser–board contact, tactile noise (the shared mechanism of :mod:`vtwam_gym.disturbances`).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from vtwam_gym.disturbances import DisturbanceSet, PushSpec, ShiftSpec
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
    mocap_pose,
)

N_U, N_V = 6, 3  # cells per stroke, strokes
CELL_PITCH_U = 0.012  # along a stroke [m]
STROKE_PITCH_V = 0.016  # between strokes [m]: wider than WIPE_RADIUS, so each stroke needs its own pass
WIPE_RADIUS = 0.010  # a contact point wipes the cells within this distance [m]
WIPE_FORCE_BAND = (2.0, 9.0)  # total eraser-board normal force that wipes [N]
NOMINAL = {"top": 0.15, "x": 0.50, "y": 0.0}
HEIGHT_RANGE = 0.015  # ± board height [m]
TILT_RANGE = math.radians(5.0)  # ± roll and pitch [rad]
XY_RANGE = 0.015  # ± board position [m] (visible, known to the expert)
BOARD_HALF = (0.11, 0.08, 0.008)  # board box half-sizes [m]
FELT_SEMI_AXES = (0.022, 0.014, 0.006)  # flattened-ellipsoid felt pad [m]
FELT_OFFSET = 0.046  # felt centre below the TCP along the approach axis [m]
FELT_BOTTOM = FELT_OFFSET + FELT_SEMI_AXES[2]  # lowest felt point below the TCP [m]
HANDLE_RADIUS, HANDLE_HALF_LENGTH, HANDLE_OFFSET = 0.012, 0.022, 0.006  # round handle, along the approach axis


def cell_centres() -> np.ndarray:
    """Stroke-cell centres (N_V * N_U, 3) in the board frame (origin at the surface centre, z up)."""
    u = (np.arange(N_U) - (N_U - 1) / 2) * CELL_PITCH_U
    v = (np.arange(N_V) - (N_V - 1) / 2) * STROKE_PITCH_V
    return np.array([(ui, vi, 0.0) for vi in v for ui in u])


def _quat_from_roll_pitch(roll: float, pitch: float) -> np.ndarray:
    """Quaternion (4,) of a rotation by ``roll`` about world x, then ``pitch`` about world y [rad]."""
    qx = np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
    qy = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, qy, qx)
    return quat


class WipeBoardEnv(SurfaceTaskEnv):
    task_name = "WipeBoard"
    grasp_width = 2 * HANDLE_RADIUS
    instruction = "erase the marker strokes on the whiteboard with the eraser"
    surface_task = True
    home_tcp_pos = (0.45, 0.0, 0.30)
    disturbances = DisturbanceSet(
        shift=ShiftSpec(body="board", direction=(0.0, 0.0, -1.0), magnitude=(0.008, 0.020),
                        window=(50, 120), duration_steps=6),
        push=PushSpec(body="tool", magnitude=(2.0, 5.0), window=(40, 160), duration_steps=4),
        p_push=0.5,
        contact_geoms=("board", "felt"),
        friction_scale=(0.6, 1.4),
    )

    # ----------------------------------------------------------------- scene
    def build_scene(self, spec: mujoco.MjSpec) -> None:
        board = add_mocap_body(spec, "board", [NOMINAL["x"], NOMINAL["y"], NOMINAL["top"]])
        add_geom(board, "board", type="box", size=list(BOARD_HALF), pos=[0, 0, -BOARD_HALF[2]],
                 rgba=[0.96, 0.96, 0.94, 1], friction=[0.35, 0.005, 0.0001], solref=[0.01, 1.0], condim=3)
        add_stand_post(board, "board_post")
        # Ink segments lie just above the surface (non-zero pos: see scene.py on "same frame" geoms); adjacent
        # cells touch, so each stroke reads as one continuous marker line.
        for i, (u, v, _) in enumerate(cell_centres()):
            add_geom(board, f"ink{i}", type="box", size=[CELL_PITCH_U / 2, 0.0022, 0.0003], pos=[u, v, 0.0003],
                     rgba=[0.1, 0.15, 0.6, 1], contype=0, conaffinity=0, group=1)
        tool = add_free_tool(spec)
        add_geom(tool, "eraser_handle", type="capsule", size=[HANDLE_RADIUS, HANDLE_HALF_LENGTH],
                 pos=[0, 0, HANDLE_OFFSET], mass=0.03, rgba=[0.2, 0.3, 0.75, 1], friction=[1.0, 0.01, 0.0005],
                 condim=6)
        add_geom(tool, "felt", type="ellipsoid", size=list(FELT_SEMI_AXES), pos=[0, 0, FELT_OFFSET], mass=0.01,
                 rgba=[0.35, 0.35, 0.38, 1], friction=[0.35, 0.005, 0.0001], condim=3,
                 solref=[0.012, 1.0], solimp=[0.7, 0.95, 0.004, 0.5, 2])
        add_scene_camera(spec, pos=[0.80, -0.40, 0.42], target=[0.50, 0.0, 0.17])

    # ---------------------------------------------------------------- reset
    def reset_task(self, rng: np.random.Generator) -> None:
        m = self.model
        top = NOMINAL["top"] + rng.uniform(-HEIGHT_RANGE, HEIGHT_RANGE)
        x = NOMINAL["x"] + rng.uniform(-XY_RANGE, XY_RANGE)
        y = NOMINAL["y"] + rng.uniform(-XY_RANGE, XY_RANGE)
        roll, pitch = rng.uniform(-TILT_RANGE, TILT_RANGE, 2)
        self.board_tilt = (float(roll), float(pitch))
        self._board_mocap = m.body("board").mocapid[0]
        self.data.mocap_pos[self._board_mocap] = [x, y, top]
        self.data.mocap_quat[self._board_mocap] = _quat_from_roll_pitch(roll, pitch)
        self.cells_local = cell_centres()
        self._ink = np.array([m.geom(f"ink{i}").id for i in range(N_U * N_V)])
        self.cells = CoverageCells(m, self._ink)
        self._board = m.geom("board").id
        self._felt = m.geom("felt").id
        self._felt_on_board = ContactPair(m, self._felt, self._board)

    def board_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Current board-frame origin (3,) [m] and rotation matrix (3, 3) in the world."""
        return mocap_pose(self.data, self._board_mocap)

    def cells_world(self) -> np.ndarray:
        """Cell centres (N, 3) in the world frame [m]."""
        pos, mat = self.board_pose()
        return pos + self.cells_local @ mat.T

    # ------------------------------------------------------------- progress
    def _felt_board_contacts(self) -> PairContacts:
        return self.contacts(self._felt_on_board)

    def contact_force(self) -> float:
        return self._felt_board_contacts().normal_force

    def update_progress(self) -> None:
        contacts = self._felt_board_contacts()
        force = contacts.normal_force
        in_band = len(contacts) > 0 and WIPE_FORCE_BAND[0] <= force <= WIPE_FORCE_BAND[1]
        self.cells.mark_near(self.cells_world, contacts.positions if in_band else [], WIPE_RADIUS)

    def approach_pair(self) -> ContactPair:
        """The approach term closes the gap between the eraser's felt and the board."""
        return self._felt_on_board

    def reward(self) -> float:
        force = self.contact_force()
        in_band = WIPE_FORCE_BAND[0] <= force <= WIPE_FORCE_BAND[1]
        violation = self.force_violation(force, WIPE_FORCE_BAND[1])
        return self.cells.progress_reward + self.contact_shaping(in_band, violation)

    def privileged_state(self) -> dict[str, np.ndarray]:
        state = super().privileged_state()
        pos, _ = self.board_pose()
        state["board_pos"] = pos
        state["board_quat"] = self.data.mocap_quat[self._board_mocap].copy()
        state["wiped"] = self.cells.done.astype(np.float32)
        return state

    def make_expert(self, tactile_feedback: bool = True) -> WipeBoardExpert:
        return WipeBoardExpert(self, tactile_feedback=tactile_feedback)


class WipeBoardExpert(TaskExpert):
    """Tactile force-regulated erasing expert for :class:`WipeBoardEnv` (see the module docstring).

    One pass per stroke: transfer above its start, descend until contact, wipe along it with the axial load
    regulated to ``target_force``, lift.  Strokes that still show ink afterwards are passed again (at most
    ``max_passes`` per stroke).  Call it with each observation; it notices a new episode by the environment's
    episode counter.
    """

    target_force = 5.0  # N, the middle of the wiping band
    contact_on = 1.0  # N, contact detected above this
    contact_off = 0.4  # N, contact considered lost below this
    force_gain = 0.0004  # m of height correction per N of force error, per step
    max_correction = 0.0015  # m per step
    open_loop_press = 0.003  # m the open-loop plan commands into the nominal surface
    path_speed = 0.002  # m per step along a stroke
    overshoot = 0.014  # m the stroke extends beyond the end cells
    hover = 0.022  # m above the nominal contact height before the first touch (the board may be 15 mm higher)
    hover_after_touch = 0.008  # m above the last touched height for later strokes
    descend_speed = 0.001  # m per step toward the surface (slow: the arm's lag becomes force on contact)
    max_passes = 3


    # ------------------------------------------------------------ planning
    def _start_episode(self) -> None:
        env = self.env
        board = env.privileged_state()["board_pos"].copy()
        board[2] = NOMINAL["top"]  # height and tilt are the hidden parameters: plan on a level nominal board
        self.board_plan = board
        self.queue = list(range(N_V))
        self.passes = np.zeros(N_V, int)
        self._begin_stroke()
        self.taxel_k = env.sensor_config.taxel_shear_stiffness
        self.tare: float | None = None
        self.surface_offset: float | None = None  # felt height of the surface relative to the plan [m]
        self.done = False

    def _begin_stroke(self) -> None:
        row = self.queue.pop(0)
        self.row = row
        self.passes[row] += 1
        v = (row - (N_V - 1) / 2) * STROKE_PITCH_V
        half = (N_U - 1) / 2 * CELL_PITCH_U + self.overshoot
        u = np.array([-half, half]) if self.passes.sum() % 2 == 1 else np.array([half, -half])
        ends = self.board_plan + np.stack([u, [v, v], [FELT_BOTTOM, FELT_BOTTOM]], axis=1)
        self.path = resample_path(ends, self.path_speed)
        self.k = 0
        self.offset = 0.0
        self.phase = "transfer"
        self.lost_steps = 0

    def _after_stroke(self) -> None:
        """Queue again the strokes with ink left (what the camera sees), then start the next one or finish."""
        wiped = self.env.cells.done.reshape(N_V, N_U)
        for row in range(N_V):
            if not wiped[row].all() and row not in self.queue and self.passes[row] < self.max_passes:
                self.queue.append(row)
        if self.queue:
            self._begin_stroke()
        else:
            self.done = True

    # ------------------------------------------------------------ feedback
    def __call__(self, obs) -> np.ndarray:
        env = self.env
        self._sync_episode()
        force_raw = axial_load(obs["tactile"], self.taxel_k)
        if self.tare is None:
            self.tare = force_raw  # the eraser's weight, felt before any contact
        target = self._step_plan(force_raw - self.tare, env.controller.target_pos, obs["proprio"][:3].astype(float))
        return action_toward(env, target, DOWN)

    def _step_plan(self, force: float, commanded: np.ndarray, measured: np.ndarray) -> np.ndarray:
        """Advance the state machine by one step and return the TCP target (3,) [m]."""
        if self.done:
            return self.path[-1] + np.array([0.0, 0.0, 0.06])
        waypoint = self.path[min(self.k, len(self.path) - 1)]
        if self.phase == "transfer":
            hover = waypoint + np.array([0.0, 0.0, self.hover_offset])
            if np.linalg.norm(commanded[:2] - hover[:2]) > 0.002:
                # Sideways at the higher of the two heights, so the eraser never sweeps into the board.
                return np.array([hover[0], hover[1], max(hover[2], commanded[2])])
            if abs(commanded[2] - hover[2]) > 0.001 or np.linalg.norm(measured - commanded) > 0.002:
                return hover  # let the arm catch up: it lags the command, and contact must be met slowly
            self.offset = self.hover_offset
            self.phase = "descend"
        if self.phase == "descend":
            self.offset -= self.descend_speed
            if self.tactile_feedback and force > self.contact_on:
                # Snap the command back to where the arm is, so its lag does not turn into a force spike.
                self.offset = measured[2] - waypoint[2]
                self.surface_offset = self.offset
                self.phase = "wipe"
            elif not self.tactile_feedback and self.offset <= -self.open_loop_press:
                self.phase = "wipe"
        elif self.phase == "wipe":
            self._wipe_step(force)
            # Lift only once the arm has caught up with the stroke's end (it lags the command by a few mm).
            if self.k >= len(self.path) and np.linalg.norm((measured - commanded)[:2]) < 0.002:
                self.phase = "lift"
        elif self.phase == "lift":
            self.offset += 0.004
            waypoint = self.path[-1]
            if self.offset >= self.hover_offset:
                self._after_stroke()
                if self.done:
                    return waypoint + np.array([0.0, 0.0, self.offset])
                return self._step_plan(force, commanded, measured)
        return waypoint + np.array([0.0, 0.0, self.offset])

    @property
    def hover_offset(self) -> float:
        """Height [m] above the planned contact to transfer at: above the whole height range until the first
        touch, then a little above the height that touch found (tilt changes it by ~1.4 mm per stroke)."""
        if self.surface_offset is None or not self.tactile_feedback:
            return self.hover
        return self.surface_offset + self.hover_after_touch

    def _wipe_step(self, force: float) -> None:
        if not self.tactile_feedback:
            self.k = min(self.k + 1, len(self.path))
            return
        self.lost_steps = self.lost_steps + 1 if force < self.contact_off else 0
        if self.lost_steps >= 3:
            # Contact lost (the board dropped): hold the place on the stroke and search downward.
            self.offset -= 0.0025
            return
        error = self.target_force - force
        self.offset -= float(np.clip(self.force_gain * error, -self.max_correction, self.max_correction))
        self.surface_offset = self.offset  # the next stroke starts near here
        self.k = min(self.k + 1, len(self.path))
