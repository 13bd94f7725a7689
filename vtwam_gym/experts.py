"""Building blocks the scripted experts share: reading loads off the tactile field, holding the gripper's
orientation, turning a TCP target into an action, and constant-speed paths."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from vtwam_gym.control import _axis_angle_to_mat, _rotation_error
from vtwam_gym.env import DOWN, HELD_TOOL_GRIPPER


def shear_load(tactile: np.ndarray, taxel_shear_stiffness: float) -> np.ndarray:
    """Tangential load (2,) [N] that a held tool puts on the two pads together, in pad axes ``(x, y)``.

    ``tactile`` (6, rows, cols) [mm]; the shear part of ``dx, dy`` times the per-taxel shear stiffness sums
    to the pad's tangential force (the elastomer bulge sums to zero over the clamped pad).  Both pads
    share their x axis (along the fingers), so ``x`` adds up; their y axes are opposite, so ``y`` is the
    left pad's y-axis load.
    """
    load_x = tactile[0].sum() + tactile[3].sum()
    load_y = tactile[1].sum() - tactile[4].sum()
    return np.array([load_x, load_y]) * taxel_shear_stiffness


def axial_load(tactile: np.ndarray, taxel_shear_stiffness: float) -> float:
    """Load [N] pushing a held tool back toward the palm (along −pad x): what a press or an insertion feels."""
    return float(-shear_load(tactile, taxel_shear_stiffness)[0])


def orientation_hold(env, target_mat: np.ndarray) -> np.ndarray:
    """Action rotation components (3,) in [-1, 1] that turn the commanded orientation toward ``target_mat``."""
    err = _rotation_error(target_mat, env.controller.target_mat)
    return np.clip(err / env.controller.limits.max_delta_rot, -1.0, 1.0)


def action_toward(
    env, target_pos: np.ndarray, target_mat: np.ndarray, gripper: float = HELD_TOOL_GRIPPER
) -> np.ndarray:
    """The action (7,) float32 that moves the *commanded* TCP pose toward a target pose; (6,) on an environment
    made with ``hold_tool=True``, which holds the gripper closed itself (``gripper`` must then be closed, 1).

    Commands are relative to the controller's commanded pose (not the measured one), so an expert that
    lowers its target into a surface builds force in proportion, which is how force regulation acts.
    """
    delta = (np.asarray(target_pos, float) - env.controller.target_pos) / env.controller.limits.max_delta_pos
    rot = orientation_hold(env, target_mat)
    if getattr(env, "hold_tool", False):
        if gripper != HELD_TOOL_GRIPPER:
            raise ValueError(f"a held tool's gripper stays closed ({HELD_TOOL_GRIPPER}); got {gripper}")
        return np.concatenate([np.clip(delta, -1.0, 1.0), rot]).astype(np.float32)
    return np.concatenate([np.clip(delta, -1.0, 1.0), rot, [gripper]]).astype(np.float32)


def resample_path(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline (N, 3) at constant arc-length ``spacing`` [m]."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    samples = np.arange(0.0, arc[-1] + 1e-9, spacing)
    return np.stack([np.interp(samples, arc, points[:, i]) for i in range(points.shape[1])], axis=1)


# ----------------------------------------------------------------------------- peg-in-hole insertion
def lateral_load_world(env, tactile: np.ndarray) -> np.ndarray:
    """Horizontal load (2,) [N] that the surroundings put on the held tool, world ``(x, y)``, as the pads feel it.

    Only the pads' shared y axis carries signed shear (the closing direction shows up as a normal-force
    imbalance instead), so this is the load along the left pad's y axis, projected on the horizontal plane.
    """
    load_y = shear_load(tactile, env.sensor_config.taxel_shear_stiffness)[1]
    pad_y = env.data.site_xmat[env.xense.frame_sites[0]].reshape(3, 3)[:, 1]
    return load_y * pad_y[:2]


def raster_path(half_size: float, pitch: float, spacing: float, phase: float = 0.0) -> np.ndarray:
    """Zig-zag search path (N, 2) [m] over the square ``±half_size``, relative to its centre.

    Lines run along world y, ``pitch`` apart in x, and the x step to the next line is spread over the whole
    line (slow x motion: in the home posture the arm tracks y motion with far less height error than x
    motion, and the search must keep a light, steady press).  ``phase`` ∈ [0, 1) shifts the lines by that
    fraction of a pitch, so a second pass covers the first one's gaps.  Samples are ``spacing`` apart.
    """
    n_lines = int(np.ceil(2 * half_size / pitch)) + 1
    xs = -half_size + (np.arange(n_lines + 1) + phase) * pitch
    corners = [np.array([xs[0], -half_size])]
    for i in range(n_lines):
        y_end = half_size if i % 2 == 0 else -half_size
        corners.append(np.array([xs[i + 1], y_end]))
    corners = np.stack(corners)
    return resample_path(np.column_stack([corners, np.zeros(len(corners))]), spacing)[:, :2]


@dataclass(frozen=True)
class InsertionGeometry:
    """What an insertion expert knows about its tool and hole (SI units).

    Attributes:
        depth: hole depth [m]; the tool is pushed this far below the hole's mouth.
        search_half_size: the raster search covers the square ± this around the planned hole [m].
        search_pitch: line spacing of the raster [m]; at most twice the clearance less the tip's tracking error
            (the arm's lag, a tilt in the grasp), so no hole is missed.
        hover: height of the tool tip above the hole's mouth before the descent [m].
        search_speed: speed along the raster [m per step]; slow enough that the tool has time to drop into
            the hole while it passes over it (a short, wide plug needs it slower than a long, thin tube).
        probe_sink: how far the tip must have sunk below the face [m], with the axial load vanished, for the
            search to stop and feel for the hole.  A short, wide plug sinks into a hole it passes over: waiting
            for the sink filters out the load's flickers on the face.  A long, thin tube over a tight hole is
            over it for about one step and sinks only once it stops: it stops as soon as the load vanishes
            with the tip at the face (a negative value: up to that far above the face).
    """

    depth: float
    search_half_size: float
    search_pitch: float
    hover: float = 0.015
    search_speed: float = 0.0008
    probe_sink: float = 0.0003


class TaskExpert:
    """Base of the scripted experts: holds the environment and starts a new plan whenever the environment
    starts a new episode (it notices from ``env.episode_count``, so one expert serves a whole run).

    Subclasses implement :meth:`_start_episode` (plan from the privileged state) and call
    :meth:`_sync_episode` at the top of ``__call__(obs) -> action``.
    """

    def __init__(self, env, tactile_feedback: bool = True) -> None:
        self.env = env.unwrapped
        self.tactile_feedback = tactile_feedback
        self._episode = -1

    def _sync_episode(self) -> None:
        if self._episode != self.env.episode_count:
            self._episode = self.env.episode_count
            self._start_episode()

    def _start_episode(self) -> None:
        raise NotImplementedError


class InsertionExpert(TaskExpert):
    """Search-by-touch peg-in-hole expert shared by the insertion tasks.

    Privileged state it uses: ``hole_planned_pos`` (3,) — the *planned* centre of the hole's mouth [m], not the
    true one — and ``tool_tip`` (3,) — the tool tip [m], read once per episode to know the tool's in-hand
    offset.  Everything else is touch: the axial load on the pads (:func:`axial_load`, tared before contact)
    and the lateral shear (:func:`lateral_load_world`), plus the measured TCP height (proprio).  With
    ``keep_upright`` it also reads the tool's pose every step (``tool_tip``, ``tool_quat``) and turns the gripper
    so that the tool's axis stays vertical: a long tool that tilts in the grasp wedges in a tight hole.

    Phases: ``approach`` (tip above the planned hole) → ``descend`` (slowly, until the axial load shows
    contact with the face) → ``search`` (raster under a light force-regulated press; the face height is
    learnt from the contact) → ``probe`` (the load vanished while the TCP sank: stop and feel downward — deeper
    than ``drop_height`` below the face means the tool is in the hole, a load coming back means it was not) →
    ``insert`` (force-regulated push with lateral compliance to the felt shear; a jam — a high axial load or a
    large lateral shear short of full depth — goes to ``backoff``: lift, re-centre where the arm is, push
    again; a tool that comes back out of the hole returns to the search, centred where it was).  Open loop
    (``tactile_feedback=False``): approach, then push straight down at the planned position to the planned
    depth.
    """

    press_force = 2.0  # N, axial load held while searching on the face
    insert_force = 4.0  # N, axial load regulated while pushing in
    contact_on = 0.8  # N, contact with the face detected above this
    contact_off = 0.4  # N, the load counts as vanished below this
    force_gain = 0.0001  # m of height correction per N of force error, per step
    descend_speed = 0.002  # m per step, far above the face
    approach_speed = 0.0003  # m per step, within 3 mm of the planned face
    drop_height = 0.0015  # m below the face that means "in the hole"
    insert_speed = 0.0008  # m per step while pushing in
    jam_force = 9.0  # N, axial load that means a jam while short of full depth
    jam_shear = 3.0  # N, lateral load that means a tilt jam
    comply_gain = 0.0001  # m per N of lateral load, per step
    open_loop_press = 0.002  # m the open-loop plan commands below the planned full depth
    upright_tolerance = 0.008  # rad of tool tilt tolerated before ``keep_upright`` turns the wrist

    def __init__(self, env, geometry: InsertionGeometry, tactile_feedback: bool = True,
                 keep_upright: bool = False) -> None:
        super().__init__(env, tactile_feedback)
        self.geometry = geometry
        self.keep_upright = keep_upright
        self.target_mat = DOWN

    # ------------------------------------------------------------ planning
    def _start_episode(self) -> None:
        env = self.env
        state = env.privileged_state()
        self.hole = state["hole_planned_pos"].copy()
        self.tip_offset = state["tool_tip"] - state["tcp_pos"]  # in-hand offset of the tip from the TCP
        self.taxel_k = env.sensor_config.taxel_shear_stiffness
        self.tare: float | None = None
        self.phase = "approach"
        # Move sideways at the start height first, then down to the hover height: the arm's height tracking
        # error while moving fast sideways is over a centimetre.
        self.hover_z = self.hole[2] + self.geometry.hover
        self.tip_z = max(float(state["tool_tip"][2]), self.hover_z)  # commanded tip height [m]
        self.face_z: float | None = None  # tip height [m] at which it rests on the face (learnt by touch)
        self._new_search(self.hole[:2], passes=0)
        # Closed loop, the descent ends at the start of the raster; open loop, at the planned hole.
        self.xy = (self.path[0] if self.tactile_feedback else self.hole[:2]).copy()
        self.backoff_steps = 0
        self.jam_steps = 0

    def _new_search(self, centre: np.ndarray, passes: int) -> None:
        g = self.geometry
        self.passes = passes
        self.search_centre = np.asarray(centre, float)[:2].copy()
        self.path = self.search_centre[None, :] + raster_path(g.search_half_size, g.search_pitch, g.search_speed,
                                                               phase=0.5 * (passes % 2))
        self.k = 0

    # ------------------------------------------------------------ feedback
    def __call__(self, obs) -> np.ndarray:
        env = self.env
        self._sync_episode()
        tactile = obs["tactile"]
        raw = axial_load(tactile, self.taxel_k)
        if self.tare is None:
            self.tare = raw  # the tool's weight, felt before any contact
        force = raw - self.tare
        measured_tcp = obs["proprio"][:3].astype(float)
        if self.keep_upright and self.phase in ("approach", "descend", "search"):
            # Only on the way and on the face: once the tip is in the hole, turning the wrist wedges it.
            self._upright(env.privileged_state(), obs["proprio"][3:9].astype(float))
        if self.tactile_feedback:
            self._step_closed_loop(force, lateral_load_world(env, tactile), measured_tcp)
        else:
            self._step_open_loop(measured_tcp)
        target_tip = np.array([self.xy[0], self.xy[1], self.tip_z])
        return action_toward(env, target_tip - self.tip_offset, self.target_mat)

    def _upright(self, state: dict, tcp_rot6d: np.ndarray) -> None:
        """Aim the gripper so the tool's axis points straight down, and use the tip offset it will then have."""
        quat = np.asarray(state["tool_quat"], float)
        axis = np.zeros(9)
        mujoco.mju_quat2Mat(axis, quat)
        axis = axis.reshape(3, 3)[:, 2]
        down = np.array([0.0, 0.0, -1.0])
        turn = np.cross(axis, down)
        angle = float(np.arctan2(np.linalg.norm(turn), axis @ down))
        if angle < self.upright_tolerance and self.target_mat is not DOWN:
            return  # a dead band: turning the wrist for every small wobble shakes the light press
        correction = _axis_angle_to_mat(turn / max(np.linalg.norm(turn), 1e-12) * angle)
        col0, col1 = tcp_rot6d[:3], tcp_rot6d[3:]
        tcp_mat = np.column_stack([col0, col1, np.cross(col0, col1)])
        self.target_mat = correction @ tcp_mat
        self.tip_offset = correction @ (state["tool_tip"] - state["tcp_pos"])

    def _arrived(self, measured_tcp: np.ndarray, tol: float = 0.0015) -> bool:
        target = np.array([self.xy[0], self.xy[1], self.tip_z]) - self.tip_offset
        return bool(np.linalg.norm(self.env.controller.target_pos - target) < 1e-4
                    and np.linalg.norm(measured_tcp - target) < tol)

    def _approach_step(self, measured_tcp: np.ndarray) -> bool:
        """One step of the approach (sideways at the start height, then down to hover); True once done."""
        if not self._arrived(measured_tcp, tol=0.003 if self.tip_z > self.hover_z else 0.0015):
            return False
        if self.tip_z > self.hover_z:
            self.tip_z = self.hover_z
            return False
        return True

    def _step_open_loop(self, measured_tcp: np.ndarray) -> None:
        if self.phase == "approach":
            if self._approach_step(measured_tcp):
                self.phase = "push"
        elif self.phase == "push":
            bottom = self.hole[2] - self.geometry.depth - self.open_loop_press
            self.tip_z = max(bottom, self.tip_z - self.approach_speed)

    def _step_closed_loop(self, force: float, lateral: np.ndarray, measured_tcp: np.ndarray) -> None:
        tip = measured_tcp + self.tip_offset  # where the tool tip is
        tip_z = tip[2]
        if self.phase == "approach":
            if self._approach_step(measured_tcp):
                self.phase = "descend"
        elif self.phase == "descend":
            near = self.tip_z < self.hole[2] + 0.003
            self.tip_z -= self.approach_speed if near else self.descend_speed
            if force > self.contact_on:
                self.face_z = tip[2]
                self.tip_z = tip_z  # take back the lead the command has on the arm
                self.phase = "search"
            elif tip_z < self.hole[2] - self.drop_height:  # went straight into the hole
                self._enter_insert(tip)
        elif self.phase == "search":
            self._search_step(force, tip)
        elif self.phase == "probe":
            self.tip_z -= self.approach_speed
            if tip[2] < self.face_z - self.drop_height:
                self._enter_insert(tip)
            elif force > self.press_force:
                self.phase = "search"  # the face again: it was not the hole
        elif self.phase == "insert":
            self._insert_step(force, lateral, tip)
        elif self.phase == "backoff":
            self.tip_z += 0.0008
            self.backoff_steps -= 1
            if self.backoff_steps <= 0:
                self.xy = tip[:2]
                self.phase = "insert"

    def _search_step(self, force: float, tip: np.ndarray) -> None:
        self.tip_z -= float(np.clip(self.force_gain * (self.press_force - force), -0.0005, 0.0005))
        if 0.5 * self.press_force < force < 2.0 * self.press_force:
            self.face_z += 0.2 * (tip[2] - self.face_z)  # track the face height under a light press
        if force < self.contact_off and tip[2] < self.face_z - self.geometry.probe_sink:
            # The load vanished (while the tip sank): maybe over the hole.  Stop where the arm is and feel down.
            self.xy = tip[:2]
            self.phase = "probe"
            return
        self.k += 1
        if self.k >= len(self.path):
            self._new_search(self.search_centre, self.passes + 1)  # next pass, lines shifted half a pitch
        self.xy = self.path[self.k]

    def _enter_insert(self, tip: np.ndarray) -> None:
        # Hold the place where the tool dropped in (the command leads the arm along the raster).
        self.xy = tip[:2]
        self.tip_z = min(self.tip_z, tip[2])
        self.jam_steps = 0
        self.phase = "insert"

    def _insert_step(self, force: float, lateral: np.ndarray, tip: np.ndarray) -> None:
        if tip[2] > self.face_z + 0.0005:
            # The tool came back out of the hole (a push or a moving fixture): search again around here.
            self._new_search(tip[:2], self.passes)
            self.tip_z = tip[2]
            self.phase = "descend"
            return
        if force > self.insert_force:
            self.tip_z += min(0.0005, self.force_gain * (force - self.insert_force))
        else:
            self.tip_z -= self.insert_speed
        self.xy = self.xy + np.clip(self.comply_gain * lateral, -0.0002, 0.0002)
        jammed = force > self.jam_force or np.linalg.norm(lateral) > self.jam_shear
        self.jam_steps = self.jam_steps + 1 if jammed else 0
        if self.jam_steps >= 4:
            self.phase = "backoff"
            self.backoff_steps = 3
            self.jam_steps = 0
