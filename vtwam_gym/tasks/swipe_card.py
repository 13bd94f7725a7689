"""VTWAM/SwipeCard-v0: enter a held card into a reader's slot and swipe it along the slot's whole length.

Scene: a card reader (a mocap body, so it can move) whose slot is formed by two box walls and a floor: 100 mm
long, open at both ends, 12 mm deep, ``SLOT_GAP`` = card thickness + 0.8 mm wide (0.4 mm clearance a side).
The card — a 30 × 50 × 2 mm plastic key card, a thin box — stands on edge between the pads, held **by
friction** on its flat faces with its top 17 mm clear of the palm; its free (entering) edge runs along the
gripper's x axis, 34 mm below the TCP, so with the home orientation ``DOWN`` the slot runs along world x.

Hidden parameter: the slot's pose relative to its nominal one — ±3 mm across the slot, ±3 mm along it, ±4 mm
in height and ±3° in yaw, drawn per episode.  At 128×128 the wrist camera sees about 1.5 mm per pixel at
the slot, and the fingers hide most of it, so it cannot place a 2.8 mm gap to the 0.4 mm the clearance
leaves, nor the floor to the 1.5 mm the read band needs (below).

Score (binary): the slot is split into ``N_BINS`` cells of 2 mm along its length.  A cell is swiped while
the card's edge is over it *inside the slot* — within the gap across it and no more than ``READ_BAND``
(1.5 mm) above the floor, where a reader's head sits: a card that hovers higher, or rides on a wall top,
reads nothing.  Score 1 once every cell from one end of the slot to the other has been swiped, else 0
(``info["swipe_progress"]`` is the swiped fraction, ``info["card_reading"]`` whether the card is reading).

Dense reward per step: the newly swiped fraction of the cells, a bonus while the card is reading and a penalty
growing with ``F − 10 N`` for pressing harder than 10 N on the reader (``F``: card–reader normal force) — the
contact terms scaled by :meth:`~vtwam_gym.env.VTWAMEnv.contact_shaping` (a whole episode of good contact earns
0.25, of the worst violation costs 0.5), ``+ 1`` on success, ``− 1`` if the tool is dropped.

Expert (:class:`SwipeCardExpert`): plans on the reader's nominal pose and finds the true one by touch.  The
load on the card's edge shows up as signed shear along the fingers (``axial_load``, tared before contact);
a card pressing on a slot wall rolls in the soft pads, which shows up as the two pads' pressure centroids
moving apart along the fingers (:func:`card_tilt`).  It descends slowly over the slot's start until the edge
touches (the wall top, or the floor if it dropped straight in); then slides across the slot with a light
regulated press (a triangle search) until the load vanishes and the card drops in; lowers it onto the floor
until it feels the swiping load; swipes along the slot while regulating that floor load (the reader may
drop away mid-swipe) and steering away from the wall the roll says it presses on, learning the slot's yaw
from its own steering (it yaws the gripper to match); if the card rides up out of the slot it backs off and
searches again where it is.  It knows where the card sits in its grip (privileged: a card slipping under
drag would otherwise stop short).  With ``tactile_feedback=False`` it runs the same plan open loop on the
nominal pose: down onto the nominal floor, straight along the nominal slot.

Disturbances (``disturbance=True``, :mod:`vtwam_gym.disturbances`): the reader shifts mid-episode (0–2 mm
down and 0.5–1.5 mm in x and y), a 2–5 N horizontal push on the card for five steps, friction (×0.6–1.6)
and contact-softness changes of the card and the reader, and tactile noise.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from vtwam_gym.disturbances import DisturbanceSet, PushSpec, ShiftSpec
from vtwam_gym.env import DOWN, VTWAMEnv
from vtwam_gym.experts import TaskExpert, action_toward, axial_load
from vtwam_gym.scene import ContactPair, add_free_tool, add_geom, add_mocap_body, add_scene_camera, mocap_pose

# Card: a thin plastic key card standing on edge between the pads [m].
CARD_WIDTH = 0.030  # along the slot (tool x)
CARD_THICKNESS = 0.002  # across the slot, the grasp width (tool y)
CARD_HEIGHT = 0.050  # along the approach axis (tool z)
CARD_CENTRE = 0.009  # card centre below the TCP along the approach axis; its top stays 17 mm clear of the palm
CARD_BOTTOM = CARD_CENTRE + CARD_HEIGHT / 2  # bottom (entering) edge below the TCP
# Reader: two walls form a slot along the reader's x axis, open at both ends, with a floor [m].
SLOT_LENGTH = 0.100
SLOT_CLEARANCE = 0.0008  # total (both sides): the gap is the card thickness + 0.8 mm
SLOT_GAP = CARD_THICKNESS + SLOT_CLEARANCE
SLOT_DEPTH = 0.012
WALL_THICKNESS = 0.010
NOMINAL = {"x": 0.50, "y": 0.0, "top": 0.10, "yaw": 0.0}
HIDDEN = {"lateral": 0.003, "along": 0.003, "top": 0.004, "yaw": math.radians(3.0)}  # ± ranges per episode
READ_BAND = 0.0015  # the stripe passes the read head only while the card's edge is this close to the floor
N_BINS = 50  # swipe progress cells along the slot (2 mm each)
_BIN_CENTRES = (np.arange(N_BINS) + 0.5) / N_BINS * SLOT_LENGTH - SLOT_LENGTH / 2  # along the slot [m]
_READ_HEIGHT = -SLOT_DEPTH + READ_BAND  # an edge point reads below this height in the slot frame [m] ...
_READ_HALF_GAP = SLOT_GAP / 2 + 0.0005  # ... within this distance of the slot's midplane [m]
N_EDGE_SAMPLES = 16  # points along the card's edge tested against the read band
# Offsets (N_EDGE_SAMPLES,) [m] of the tested points along the card's entering edge, from its centre, end to end.
_EDGE_SAMPLES = np.linspace(-CARD_WIDTH / 2, CARD_WIDTH / 2, N_EDGE_SAMPLES)


class SwipeCardEnv(VTWAMEnv):
    task_name = "SwipeCard"
    grasp_width = CARD_THICKNESS
    instruction = "swipe the card through the reader's slot"
    surface_task = False
    home_tcp_pos = (0.45, 0.0, 0.20)
    disturbances = DisturbanceSet(
        shift=ShiftSpec(body="reader", direction=(0.0, 0.0, -1.0), magnitude=(0.0, 0.002),
                        window=(40, 90), duration_steps=6, lateral=(0.0005, 0.0015)),
        p_shift=0.7,
        push=PushSpec(body="tool", magnitude=(2.0, 5.0), window=(30, 90), duration_steps=5),
        p_push=0.5,
        contact_geoms=("card", "wall_left", "wall_right", "slot_floor"),
        friction_scale=(0.6, 1.6),
    )

    # ----------------------------------------------------------------- scene
    def build_scene(self, spec: mujoco.MjSpec) -> None:
        reader = add_mocap_body(spec, "reader", [NOMINAL["x"], NOMINAL["y"], NOMINAL["top"]])
        wall_y = SLOT_GAP / 2 + WALL_THICKNESS / 2
        contact = {"friction": [0.3, 0.005, 0.0001], "condim": 4, "solref": [0.004, 1.0]}
        for side, sign in (("left", -1.0), ("right", 1.0)):
            add_geom(reader, f"wall_{side}", type="box", size=[SLOT_LENGTH / 2, WALL_THICKNESS / 2, SLOT_DEPTH / 2],
                     pos=[0.0, sign * wall_y, -SLOT_DEPTH / 2], rgba=[0.18, 0.18, 0.2, 1], **contact)
        add_geom(reader, "slot_floor", type="box", size=[SLOT_LENGTH / 2, wall_y + WALL_THICKNESS / 2, 0.004],
                 pos=[0.0, 0.0, -SLOT_DEPTH - 0.004], rgba=[0.12, 0.12, 0.14, 1], **contact)
        add_geom(reader, "reader_post", type="box", size=[0.03, 0.02, 0.05], pos=[0.0, 0.0, -SLOT_DEPTH - 0.058],
                 rgba=[0.3, 0.3, 0.32, 1], contype=0, conaffinity=0)
        tool = add_free_tool(spec)
        add_geom(tool, "card", type="box", size=[CARD_WIDTH / 2, CARD_THICKNESS / 2, CARD_HEIGHT / 2],
                 pos=[0.0, 0.0, CARD_CENTRE], mass=0.004, rgba=[0.85, 0.2, 0.2, 1],
                 friction=[0.3, 0.005, 0.0001], condim=4)
        add_scene_camera(spec, pos=[0.72, -0.30, 0.28], target=[0.50, 0.0, 0.11])

    # ---------------------------------------------------------------- reset
    def reset_task(self, rng: np.random.Generator) -> None:
        offsets = {k: rng.uniform(-v, v) for k, v in HIDDEN.items()}
        yaw = NOMINAL["yaw"] + offsets["yaw"]
        # The hidden offsets are in the slot's frame: "lateral" across the slot, "along" it.
        c, s = math.cos(yaw), math.sin(yaw)
        pos = np.array([
            NOMINAL["x"] + c * offsets["along"] - s * offsets["lateral"],
            NOMINAL["y"] + s * offsets["along"] + c * offsets["lateral"],
            NOMINAL["top"] + offsets["top"],
        ])
        self.hidden = offsets
        self._reader_mocap = self.model.body("reader").mocapid[0]
        self.data.mocap_pos[self._reader_mocap] = pos
        self.data.mocap_quat[self._reader_mocap] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        self._card = self.model.geom("card").id
        self._reader_geoms = np.array([self.model.geom(n).id for n in ("wall_left", "wall_right", "slot_floor")])
        self._card_on_reader = ContactPair(self.model, self._card, self._reader_geoms)
        self.swiped = np.zeros(N_BINS, bool)
        self._new_bins = 0
        self._in_slot = False

    # ------------------------------------------------------------- progress
    # The slot frame: origin at the centre of the slot's top edge (the reader body's origin), x along the slot,
    # y across it, z up.  A point at ``p`` in the world is at ``R.T @ (p - origin)`` in it.
    def reader_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The slot frame now: origin (3,) [m] and rotation ``world_from_slot`` (3, 3) (columns: slot x, y, z)."""
        return mocap_pose(self.data, self._reader_mocap)

    def card_edge_in_slot_frame(self) -> np.ndarray:
        """The tested points of the card's entering edge, (N_EDGE_SAMPLES, 3) [m] in the slot frame, end to end."""
        origin, world_from_slot = self.reader_pose()
        world_from_card = self.data.geom_xmat[self._card].reshape(3, 3)  # columns: along the edge, across, toward it
        edge_mid = self.data.geom_xpos[self._card] + CARD_HEIGHT / 2 * world_from_card[:, 2] - origin  # world axes
        # The edge's midpoint and direction in slot axes, then the points along it.
        mid, direction = world_from_slot.T @ edge_mid, world_from_slot.T @ world_from_card[:, 0]
        return mid + _EDGE_SAMPLES[:, None] * direction

    def update_progress(self) -> None:
        edge = self.card_edge_in_slot_frame()
        along, across, height = edge.T
        # The edge points inside the slot's read band: low enough, between the walls, within the slot's length.
        reading = (height < _READ_HEIGHT) & (np.abs(across) < _READ_HALF_GAP) & (np.abs(along) <= SLOT_LENGTH / 2)
        n_reading = int(np.count_nonzero(reading))
        self._in_slot = n_reading > 0
        self._new_bins = 0
        if n_reading >= 2:  # the cells under the reading stretch of the edge, half a cell of reach either side
            lo, hi = along[reading].min(), along[reading].max()
            half_bin = SLOT_LENGTH / N_BINS / 2
            new = (_BIN_CENTRES >= lo - half_bin) & (_BIN_CENTRES <= hi + half_bin) & ~self.swiped
            self._new_bins = int(np.count_nonzero(new))
            self.swiped |= new

    @property
    def progress(self) -> float:
        """The swiped fraction of the slot's cells."""
        return np.count_nonzero(self.swiped) / N_BINS

    def score(self) -> float:
        return 1.0 if self.swiped.all() else 0.0

    def contact_force(self) -> float:
        return self.contacts(self._card_on_reader).normal_force

    def approach_pair(self) -> ContactPair:
        """The approach term closes the gap between the card and the reader."""
        return self._card_on_reader

    def reward(self) -> float:
        force = self.contact_force()
        return self._new_bins / N_BINS + self.contact_shaping(self._in_slot, self.force_violation(force, 10.0))

    def task_info(self) -> dict:
        return {"swipe_progress": self.progress, "card_reading": self._in_slot}

    def privileged_state(self) -> dict[str, np.ndarray]:
        state = super().privileged_state()
        origin, rot = self.reader_pose()
        state["reader_pos"] = origin
        state["reader_yaw"] = np.array([math.atan2(rot[1, 0], rot[0, 0])])
        state["card_pos"] = self.data.geom_xpos[self._card].copy()
        state["swiped"] = self.swiped.astype(np.float32)
        return state

    def make_expert(self, tactile_feedback: bool = True) -> SwipeCardExpert:
        return SwipeCardExpert(self, tactile_feedback=tactile_feedback)


def card_tilt(tactile: np.ndarray) -> float:
    """Rolling tilt of the held card [taxel rows]: left minus right pad's pressure centroid along the finger.

    A card whose free edge is pushed across the slot (toward −y of the TCP frame when the TCP sits at +y of
    the slot centre) rolls in the soft pads: one pad is pressed harder near the fingertip, the other near
    the palm, so the two ``dz`` centroids along pad x move apart.  Positive when the TCP is at +y (tool
    frame) of where the slot holds the card's edge; about 1.6 rows per mm of lateral offset beyond the
    clearance.  ``tactile`` (6, rows, cols) [mm].
    """
    rows = np.arange(tactile.shape[1], dtype=float)[:, None]
    left, right = np.maximum(tactile[2], 0.0), np.maximum(tactile[5], 0.0)
    total_left, total_right = left.sum(), right.sum()
    if total_left <= 0 or total_right <= 0:
        return 0.0
    return float((left * rows).sum() / total_left - (right * rows).sum() / total_right)


class SwipeCardExpert(TaskExpert):
    """Tactile-reactive card-swiping expert for :class:`SwipeCardEnv` (see the module docstring).

    Plans in the reader's nominal frame (slot axis along world x, lateral along world y); the reader's true
    lateral offset, height and yaw are hidden and found by touch.  Call it with each observation; it notices
    a new episode from the environment's episode counter.
    """

    contact_on = 0.6  # N of axial load: the card's edge touches something
    press_force = 1.2  # N, the light press held while searching across the slot
    force_gain = 0.0006  # m of height correction per N of force error, per step
    floor_force = 1.5  # N, the edge's load on the slot floor held while swiping
    open_loop_press = 0.001  # m the open-loop plan commands the edge below the nominal floor
    descend_speed = 0.001  # m per step
    search_speed = 0.00025  # m per step across the slot
    search_range = HIDDEN["lateral"] + 0.001  # m either side of the nominal slot centre line
    swipe_speed = 0.002  # m per step along the slot
    hover = HIDDEN["top"] + 0.004  # m, card edge above the nominal top while moving in
    steer_gain = 0.00015  # m of lateral correction per taxel row of tilt, per step
    steer_deadband = 0.15  # rows of tilt below which the card is taken as centred in the slot
    start_s = -(SLOT_LENGTH - CARD_WIDTH) / 2 - HIDDEN["along"] - 0.001  # card centre at the start [m]
    end_s = (SLOT_LENGTH - CARD_WIDTH) / 2 + HIDDEN["along"] + 0.002
    max_overrun = 0.015  # m the command may run past end_s to make up for a card slipping in the grip


    def _start_episode(self) -> None:
        env = self.env
        self.origin = np.array([NOMINAL["x"], NOMINAL["y"], NOMINAL["top"]])
        self.axis = np.array([math.cos(NOMINAL["yaw"]), math.sin(NOMINAL["yaw"]), 0.0])
        self.across = np.array([-self.axis[1], self.axis[0], 0.0])
        self.phase = "approach"
        self.s = self.start_s
        self.lateral = 0.0  # m, commanded card position across the slot (nominal frame)
        self.edge = NOMINAL["top"] + self.hover  # m, commanded height of the card's edge
        self.top = NOMINAL["top"]  # estimated top of the slot walls [m]
        self.search_dir = 1.0
        self.touch_edge = None
        self.entry = None  # (s, lateral) where the card entered the slot
        self.slope = 0.0  # estimated d(lateral)/ds of the slot (its yaw)
        self.tare: float | None = None
        self.taxel_k = env.sensor_config.taxel_shear_stiffness

    # ------------------------------------------------------------ geometry
    def tcp_target(self) -> np.ndarray:
        """TCP position (3,) [m] that puts the card's edge centre at (s, lateral, edge height)."""
        pos = self.origin + self.s * self.axis + self.lateral * self.across
        pos[2] = self.edge + CARD_BOTTOM
        return pos

    def tcp_orientation(self) -> np.ndarray:
        """Gripper rotation (3, 3): DOWN, yawed to the estimated slot direction."""
        yaw = NOMINAL["yaw"] + math.atan(self.slope)
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ DOWN

    # ------------------------------------------------------------ control
    def __call__(self, obs) -> np.ndarray:
        env = self.env
        self._sync_episode()
        tactile = obs["tactile"]
        load = axial_load(tactile, self.taxel_k)
        if self.tare is None:
            self.tare = load  # the card's weight and grasp preload, felt before any contact
        measured_edge = float(obs["proprio"][2]) - CARD_BOTTOM
        self._step_plan(load - self.tare, card_tilt(tactile), measured_edge)
        return action_toward(env, self.tcp_target(), self.tcp_orientation())

    def _step_plan(self, force: float, tilt: float, measured_edge: float) -> None:
        commanded_edge = self.env.controller.target_pos[2] - CARD_BOTTOM
        if self.phase == "approach":
            # Wait until the arm, not just the command, is at the hover point: it lags a fast move.
            if np.linalg.norm(self.env.data.site_xpos[self.env._tcp] - self.tcp_target()) < 0.001:
                self.phase = "descend"
        elif self.phase == "descend":
            self._descend(force, measured_edge)
        elif self.phase == "search":
            self._search(force, measured_edge)
        elif self.phase == "insert":
            self._insert(force, commanded_edge)
        elif self.phase == "swipe":
            self._swipe(force, tilt, measured_edge)
        elif self.phase == "lift":
            self.edge = min(self.edge + 0.003, self.top + 0.03)

    def _descend(self, force: float, measured_edge: float) -> None:
        if not self.tactile_feedback:
            # Open loop: straight down onto the nominal slot floor.
            floor = NOMINAL["top"] - SLOT_DEPTH - self.open_loop_press
            self.edge = max(self.edge - self.descend_speed, floor)
            if self.edge <= floor and abs(measured_edge - self.edge) < 0.002:
                self.phase = "swipe"
            return
        if force < self.contact_on:
            self.edge -= self.descend_speed
            return
        if measured_edge < NOMINAL["top"] - HIDDEN["top"] - 0.004:
            # The edge went straight into the slot and met its floor.
            self.top = measured_edge + SLOT_DEPTH
            self._entered(measured_edge)
        else:
            self.top = measured_edge
            self.touch_edge = measured_edge
            self.phase = "search"

    def _search(self, force: float, measured_edge: float) -> None:
        """Slide across the slot with a light press until the edge drops in."""
        if force < self.contact_on and measured_edge < self.touch_edge - 0.002:
            self._entered(measured_edge)
            return
        self.edge -= float(np.clip(self.force_gain * (self.press_force - force), -0.001, 0.001))
        # Triangle sweep around the expected line of the slot (nominal centre line plus the yaw estimate).
        centre = self._expected_lateral()
        self.lateral += self.search_dir * self.search_speed
        if abs(self.lateral - centre) > self.search_range:
            self.search_dir = -self.search_dir
            self.lateral = centre + np.sign(self.lateral - centre) * self.search_range

    def _expected_lateral(self) -> float:
        if self.entry is None:
            return 0.0
        return self.entry[1] + self.slope * (self.s - self.entry[0])

    def _entered(self, measured_edge: float) -> None:
        if self.entry is None:
            self.entry = (self.s, self.lateral)
        self.edge = measured_edge
        self.phase = "insert"

    def _insert(self, force: float, commanded_edge: float) -> None:
        """Lower the edge inside the slot until it rests on the floor with the swiping load."""
        if force < self.floor_force:
            self.edge -= self.descend_speed
            return
        self.top = commanded_edge + SLOT_DEPTH  # the floor is felt: refine the height estimate
        self.phase = "swipe"

    def _card_s(self) -> float:
        """Where the card's centre really is along the slot [m] (privileged: it may have slipped in the grip)."""
        return float((self.env.privileged_state()["card_pos"] - self.origin) @ self.axis)

    def _swipe(self, force: float, tilt: float, measured_edge: float) -> None:
        if not self.tactile_feedback:
            if self.s >= self.end_s:
                self.phase = "lift"
            self.s = min(self.s + self.swipe_speed, self.end_s)
            return
        if self._card_s() >= self.end_s:
            self.phase = "lift"
            return
        # Keep commanding along the slot until the card itself (it lags the arm and may slip back in the
        # grip under the floor's drag or a push) has reached the end.
        ds = min(self.swipe_speed, self.end_s + self.max_overrun - self.s)
        if measured_edge > self.top - 0.0015:
            # The card rode up onto a wall: back off and find the slot again where the card is.
            self.edge = self.top + 0.001
            self.touch_edge = self.top
            self.phase = "search"
            return
        # Keep the edge on the floor with a light load (the reader may drop away mid-swipe) ...
        self.edge -= float(np.clip(self.force_gain * (self.floor_force - force), -0.001, 0.001))
        # ... and steer away from the wall the card's roll says it is pressing on.
        excess = abs(tilt) - self.steer_deadband
        steer = -self.steer_gain * math.copysign(excess, tilt) if excess > 0 else 0.0
        self.lateral += self.slope * ds + float(np.clip(steer, -0.0003, 0.0003))
        self.s += ds
        travelled = self.s - self.entry[0]
        if travelled > 0.01:
            limit = math.tan(HIDDEN["yaw"] + math.radians(1.0))
            self.slope = float(np.clip((self.lateral - self.entry[1]) / travelled, -limit, limit))
