"""The shared gymnasium environment: robot + task scene + two sim Xense sensors + wrist camera.

Spaces (see ``shared/DESIGN.md``):

* ``observation_space``: ``Dict(wrist_rgb=Box(0, 255, (128, 128, 3), uint8),
  tactile=Box(-inf, inf, (6, 35, 20), float32), proprio=Box(-inf, inf, (17,), float32))``.
  ``tactile`` channels are ``[left_dx, left_dy, left_dz, right_dx, right_dy, right_dz]`` in mm, each in its pad
  frame.  ``proprio`` is ``[tcp_pos (3, m), tcp_rot6d (6), gripper_opening (1, m), arm_qpos (7, rad)]``
  (:data:`PROPRIO_LAYOUT`).  ``camera=False`` drops ``wrist_rgb``.
* ``action_space``: ``Box(-1, 1, (7,), float32)``: ``[dx, dy, dz]`` TCP translation (× 5 mm per step),
  ``[rx, ry, rz]`` world-frame axis-angle rotation (× 0.05 rad per step), and the gripper command
  ``g`` (target opening ``(1 − g)/2 × 85 mm``: −1 fully open, +1 fully closed, force-limited).

Control runs at 30 Hz with ``n_substeps = 17`` physics steps of 1/510 s.  Sensors are evaluated only in
the last substep of each control step (``mjDSBL_SENSOR`` in the others).

A task subclasses :class:`VTWAMEnv` and fills in the scene, randomisation, progress, score, reward and
expert hooks (the ``# --- task hooks`` section).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402  (MUJOCO_GL must be set before the first import)

from vtwam_gym.camera import FixedCameraRenderer, wrist_camera_renderer  # noqa: E402
from vtwam_gym.control import ROTATION_6D_INDEX, CartesianController, home_joint_positions  # noqa: E402
from vtwam_gym.disturbances import DisturbancePlan, DisturbanceSet, draw_plan  # noqa: E402
from vtwam_gym.numerics import ArrayViews  # noqa: E402
from vtwam_gym.robot import (  # noqa: E402
    FINGER_JOINT_NAMES,
    IMAGE_SIZE,
    JOINT_NAMES,
    RobotConfig,
    build_robot_spec,
)
from vtwam_gym.scene import ContactPair, PairContacts  # noqa: E402
from vtwam_gym.sensors.xense import XenseConfig, XensePads, XenseReading, in_contact  # noqa: E402
from vtwam_gym.viz import compose_view  # noqa: E402

CONTROL_HZ = 30
N_SUBSTEPS = 17
PROPRIO_LAYOUT: tuple[tuple[str, int], ...] = (
    ("tcp_pos", 3),
    ("tcp_rot6d", 6),
    ("gripper_opening", 1),
    ("arm_qpos", 7),
)
PROPRIO_DIM = sum(n for _, n in PROPRIO_LAYOUT)
# The fixed-size arrays of MjData that control steps read (VTWAMEnv.data_arrays).
DATA_ARRAYS = ("qpos", "qvel", "ctrl", "xpos", "xmat", "site_xpos", "site_xmat", "geom_xpos", "geom_xmat",
               "mocap_pos", "mocap_quat", "qfrc_applied", "xfrc_applied", "warning.number")
TACTILE_SHAPE = (6, 35, 20)
ACTION_DIM = 7
ARM_ACTION_DIM = 6  # the action without its gripper command: the space of ``hold_tool=True``
HELD_TOOL_GRIPPER = 1.0  # the gripper command of a held tool: closed, force-limited (what the experts send)
GRIPPER_ACTUATOR = 7  # the fingers' position actuators: 7 and 8, after the arm's seven
# The home orientation: approach axis pointing down, fingers closing along world y, the wrist camera on the
# robot side of the gripper looking forward and down.
DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
_SENSORS_OFF = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
_BADQPOS, _BADQVEL, _BADQACC = (int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
                                 int(mujoco.mjtWarning.mjWARN_BADQACC))
# The dense reward's scale, shared by the tasks (each task documents its progress and contact terms).  Task
# completion ranks first: an episode's progress terms sum to at most 1 and success adds SUCCESS_BONUS, while
# contact quality can add at most CONTACT_BONUS_PER_EPISODE and cost at most VIOLATION_PENALTY_PER_EPISODE
# over a whole episode.  So no amount of gentle contact pays more than finishing (the episode ends at
# success), and no contact penalty is dodged profitably by lifting off (which forfeits the progress) or by
# dropping the tool (which ends the episode with DROP_PENALTY).  The approach term (:meth:`VTWAMEnv.approach_shaping`)
# pays for closing the gap between the tool and the task's object before the first contact, at most
# APPROACH_BONUS_PER_EPISODE per episode (never less than 0 in total when the episode starts further than
# APPROACH_MIN_GAP away, as every task's does); without it an agent learning from scratch starts 64-96 mm above
# the object and finds no reward at all (SAC, 25 000 frames on WipeVase).
SUCCESS_BONUS = 1.0
DROP_PENALTY = 1.0
CONTACT_BONUS_PER_EPISODE = 0.25
VIOLATION_PENALTY_PER_EPISODE = 0.5
APPROACH_BONUS_PER_EPISODE = 0.25
APPROACH_MIN_GAP = 0.005  # m: an episode that starts closer than this is shaped as if it started this far
APPROACH_GAP_MAX = 0.5  # m: gaps are measured up to this (far beyond any task's start gap)
FORCE_EXCESS_FULL_SCALE = 10.0  # N above a task's force limit that counts as a full contact violation

_NOMINAL_ARM_GUESS = np.array([0.0, -0.3, 0.0, 1.0, 0.0, 1.3, 3.14159])


class UnknownOptionError(ValueError, TypeError):
    """An unknown ``make`` option.  A ValueError as DESIGN.md asks; also a TypeError worded like Python's own
    "unexpected keyword argument", which is what wrappers such as torchrl's ``GymEnv`` probe for when they try
    optional arguments (``frameskip``) and fall back."""

    @classmethod
    def for_options(cls, env_name: str, names: list[str]) -> UnknownOptionError:
        detail = ", ".join(f"unexpected keyword argument '{n}'" for n in names)
        return cls(f"{env_name}: unknown option(s) {names} ({detail})")


class VTWAMEnv(gym.Env):
    """Base class of the six tasks.  Subclasses set the class attributes and implement the task hooks."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    task_name: ClassVar[str] = ""
    instruction: ClassVar[str] = ""
    surface_task: ClassVar[bool] = True
    disturbances: ClassVar[DisturbanceSet] = DisturbanceSet()
    tool_body: ClassVar[str] = "tool"
    grasp_width: ClassVar[float] = 0.0  # the held tool's width between the pads [m]
    home_tcp_pos: ClassVar[tuple[float, float, float]] = (0.45, 0.0, 0.32)
    home_jitter: ClassVar[float] = 0.01
    view_camera: ClassVar[str] = "scene"

    @property
    def max_episode_steps(self) -> int:
        """The task's horizon [control steps]: ``vtwam_gym.MAX_EPISODE_STEPS``, which also registers the id's
        time limit (``gym.make(..., max_episode_steps=N)`` shortens an episode; the dense reward's per-step
        scale stays the task's)."""
        import vtwam_gym

        return vtwam_gym.MAX_EPISODE_STEPS[vtwam_gym.task_id(self.task_name)]

    def __init__(
        self,
        render_mode: str | None = None,
        camera: bool = True,
        disturbance: bool = False,
        sensor_config: XenseConfig | None = None,
        robot_config: RobotConfig | None = None,
        render_size: tuple[int, int] = (320, 320),
        hold_tool: bool = False,
        **options: Any,
    ) -> None:
        if options:
            raise UnknownOptionError.for_options(type(self).__name__, sorted(options))
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.camera = bool(camera)
        self.disturbance = bool(disturbance)
        self.hold_tool = bool(hold_tool)
        self.render_size = tuple(int(x) for x in render_size)
        self.sensor_config = sensor_config or XenseConfig()

        spec = build_robot_spec(robot_config)
        self.build_scene(spec)
        self.model: mujoco.MjModel = spec.compile()
        self.data = mujoco.MjData(self.model)
        # Views of self.data's arrays made once (an MjData attribute read builds a new array each time).
        self.data_arrays = ArrayViews(self.data, DATA_ARRAYS)
        self._model_arrays = ArrayViews(self.model, ("actuator_ctrlrange", "opt"))
        self.n_substeps = N_SUBSTEPS
        self.dt = self.model.opt.timestep * self.n_substeps
        self._nominal = self._snapshot_model()

        self.controller = CartesianController(self.model)
        self._arm_qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._arm_dofadr = np.array([self.model.joint(n).dofadr[0] for n in JOINT_NAMES])
        self._finger_qadr = np.array([self.model.joint(n).qposadr[0] for n in FINGER_JOINT_NAMES], dtype=np.int64)
        self._finger_dofadr = np.array([self.model.joint(n).dofadr[0] for n in FINGER_JOINT_NAMES])
        self._tcp = self.model.site("tcp").id
        self._tool = self.model.body(self.tool_body).id
        self._tool_qadr = self.model.jnt_qposadr[self.model.body_jntadr[self._tool]]
        self._tool_dofadr = self.model.jnt_dofadr[self.model.body_jntadr[self._tool]]
        self.controller.rest_qpos = _NOMINAL_ARM_GUESS.copy()
        self._home_q = home_joint_positions(self.controller, self.home_tcp_pos, DOWN, _NOMINAL_ARM_GUESS)
        self.xense = XensePads(self.model, ("left", "right"), self.sensor_config)
        self.tactile_reading = XenseReading.zeros(self.sensor_config.rows, self.sensor_config.cols, pads=2)
        self._renderer: FixedCameraRenderer | None = None  # the wrist camera, created at the first frame
        self._view_renderer: mujoco.Renderer | None = None

        obs_spaces = {
            "tactile": spaces.Box(-np.inf, np.inf, TACTILE_SHAPE, np.float32),
            "proprio": spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), np.float32),
        }
        if self.camera:
            obs_spaces = {"wrist_rgb": spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8), **obs_spaces}
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (ARM_ACTION_DIM if self.hold_tool else ACTION_DIM,), np.float32)

        self.plan = DisturbancePlan()
        self.step_count = 0
        self.episode_count = 0
        self._tactile = np.zeros(TACTILE_SHAPE, np.float32)
        self._last_obs: dict[str, np.ndarray] | None = None
        self._unstable = False
        self._contacts_now: dict[ContactPair, PairContacts] = {}
        self._tool_reach = 0.0  # |tool origin − TCP| in the grasp [m], set at reset

    # ------------------------------------------------------------ task hooks
    def build_scene(self, spec: mujoco.MjSpec) -> None:
        """Add the task's objects, tool and ``scene`` camera to ``spec`` (before compilation)."""
        raise NotImplementedError

    def reset_task(self, rng: np.random.Generator) -> None:
        """Randomise the scene for a new episode (model fields and mocap poses), reset progress."""
        raise NotImplementedError

    def tool_grasp_pose(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Tool pose relative to the TCP: position (3,) [m], quaternion (4,), and grasp width [m].

        By default the tool body's frame sits at the TCP, aligned with it, held at ``grasp_width``.
        """
        return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), self.grasp_width

    def update_progress(self) -> None:
        """Update the task's progress (coverage, insertion depth) from the current contacts/state."""
        raise NotImplementedError

    def score(self) -> float:
        """The paper's metric for the episode so far: {0, 0.5, 1} for surface tasks, {0, 1} for insertion."""
        raise NotImplementedError

    def reward(self) -> float:
        """Dense reward of the last control step without the approach, success and drop terms, which
        :meth:`step` adds: the task's progress plus :meth:`contact_shaping` (documented per task)."""
        raise NotImplementedError

    def approach_pair(self) -> ContactPair | None:
        """The tool–object pair whose gap the approach term of the reward closes (None: no approach term)."""
        return None

    def approach_gap(self) -> float:
        """Privileged: the distance [m] between the tool and the task's object now (0 in contact)."""
        pair = self.approach_pair()
        return 0.0 if pair is None else pair.gap(self.data, APPROACH_GAP_MAX)

    def _approach_potential(self) -> float:
        """``φ = −APPROACH_BONUS_PER_EPISODE · min(gap, g₀) / g₀`` with ``g₀`` the episode's start gap."""
        return -APPROACH_BONUS_PER_EPISODE * min(self.approach_gap(), self._approach_start) / self._approach_start

    def approach_shaping(self) -> float:
        """The approach term of the last step's reward: ``φ(s′) − φ(s)``, potential-based shaping (Ng et al.,
        1999) for an undiscounted return, so over an episode it telescopes to ``φ(end) − φ(start)`` ∈ [0, 0.25]
        (start gap ≥ ``APPROACH_MIN_GAP``): closing the whole start gap earns 0.25, and lifting off from contact
        costs what reaching it paid. For a learner with discount γ < 1 it is not exactly potential-based: it adds
        ``(1 − γ) φ(s′) ≤ 0`` a step (at most 0.0025 at γ = 0.99, the full gap away), a small pull toward the
        object."""
        potential = self._approach_potential()
        shaping, self._approach_last = potential - self._approach_last, potential
        return shaping

    def task_info(self) -> dict[str, Any]:
        """Task-specific info entries (``coverage`` for surface tasks, ...)."""
        return {}

    def make_expert(self, tactile_feedback: bool = True):
        """The task's scripted expert, a callable ``expert(obs) -> action``."""
        raise NotImplementedError

    def contact_shaping(self, good_contact: bool, violation: float) -> float:
        """The contact-quality term of the dense reward for one step.

        ``good_contact``: the contact the task asks for (e.g. a normal force inside its band) earns
        ``CONTACT_BONUS_PER_EPISODE / max_episode_steps``.  ``violation`` ∈ [0, 1] (clipped): how badly the
        step breaks the task's contact limit (1 = as bad as it measures), costing up to
        ``VIOLATION_PENALTY_PER_EPISODE / max_episode_steps``.
        """
        violation = min(max(float(violation), 0.0), 1.0)
        return (CONTACT_BONUS_PER_EPISODE * bool(good_contact) - VIOLATION_PENALTY_PER_EPISODE * violation) / (
            self.max_episode_steps
        )

    @staticmethod
    def force_violation(force: float, limit: float) -> float:
        """Violation ∈ [0, 1] of pressing ``force`` [N] against ``limit`` [N]; full FORCE_EXCESS_FULL_SCALE over it."""
        return min(max(force - limit, 0.0) / FORCE_EXCESS_FULL_SCALE, 1.0)

    def contact_force(self) -> float:
        """Privileged: total normal force [N] between the tool and the task object (for plots and labels)."""
        return 0.0

    def contacts(self, pair: ContactPair) -> PairContacts:
        """The active contacts of ``pair`` in the current physics state.  Progress, reward and info all ask for
        them; they are extracted once per control step."""
        found = self._contacts_now.get(pair)
        if found is None:
            found = self._contacts_now[pair] = pair.read(self.data)
        return found

    # ------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        disturbance = options.pop("disturbance", self.disturbance)
        if options:
            raise ValueError(f"{type(self).__name__}.reset: unknown option(s) {sorted(options)}")
        rng = self.np_random
        self._restore_model()
        mujoco.mj_resetData(self.model, self.data)
        self._contacts_now.clear()
        self.step_count = 0
        self.episode_count += 1
        self._unstable = False

        self.reset_task(rng)
        self.plan = draw_plan(self.disturbances, rng) if disturbance else DisturbancePlan()
        self._apply_episode_disturbances()
        self._place_robot_and_tool(rng)
        self._tool_reach = float(np.linalg.norm(self.tool_grasp_pose()[0]))  # the grasp is fixed per episode
        # (The sensor draws this episode's gain and bias here, from the config before a sensor-noise disturbance
        # changes it, so that disturbance adds white noise only.  Drawing them from the noisy config is what
        # disturbances.py describes, but it changes 13 of the default 100 WipeVase demonstrations and cuts the
        # default imitation job from 0.77 to 0.45-0.51 over 100 trials: results/bc/README.md.  Left as it is,
        # for the imitation work to decide.)
        self.xense.reset(rng)
        if self.plan.sensor_noise_mm > 0:
            self._set_sensor_noise(self.plan.sensor_noise_mm)
        self._settle()
        self._read_tactile()
        self.update_progress()
        self._approach_start = max(self.approach_gap(), APPROACH_MIN_GAP)
        self._approach_last = self._approach_potential()
        obs = self._observation()
        self._last_obs = obs
        return obs, self._info()

    def step(self, action):
        self._command(action)
        self._apply_step_disturbances()
        self._simulate()
        self.step_count += 1
        if self._unstable:
            info = self._info()
            return self._last_obs, 0.0, False, True, info
        self._read_tactile()
        self.update_progress()
        # Info and reward before the render: they do not need the image, and run faster while the caches
        # still hold this step's state (a software render evicts them).
        info = self._info()
        # A dropped tool falls toward the object: that step earns no approach term (and the episode ends).
        approach = 0.0 if info["tool_dropped"] else self.approach_shaping()
        reward = (float(self.reward()) + approach + SUCCESS_BONUS * info["is_success"]
                  - DROP_PENALTY * info["tool_dropped"])
        terminated = bool(info["is_success"] or info["tool_dropped"])
        obs = self._observation()
        self._last_obs = obs
        return obs, reward, terminated, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._view_renderer is None:
            h, w = self.render_size
            self.model.vis.global_.offwidth = max(w, IMAGE_SIZE)
            self.model.vis.global_.offheight = max(h, IMAGE_SIZE)
            self._view_renderer = mujoco.Renderer(self.model, h, w)
        self._view_renderer.update_scene(self.data, camera=self.view_camera)
        scene = self._view_renderer.render()
        return compose_view(scene, self._tactile)

    def close(self) -> None:
        for name in ("_renderer", "_view_renderer"):
            renderer = getattr(self, name, None)
            if renderer is not None:
                renderer.close()
                setattr(self, name, None)

    # --------------------------------------------------------------- helpers
    def _command(self, action) -> None:
        """Set the actuators' targets from ``action`` (7,): the arm's joint targets from the Cartesian controller
        and both fingers' target from the gripper command.  ValueError for a wrong shape or a NaN/inf entry;
        RuntimeError after an unstable episode's end."""
        action = self._validate_action(action)
        if self._unstable:
            raise RuntimeError("step() called after the episode ended with physics_unstable; call reset()")
        ctrl = self.data_arrays.ctrl
        ctrl[:GRIPPER_ACTUATOR] = self.controller.command_action(action, self.data_arrays.site_xpos[self._tcp])
        gripper = HELD_TOOL_GRIPPER if self.hold_tool else action[6]
        ctrl[GRIPPER_ACTUATOR:GRIPPER_ACTUATOR + 2] = self.gripper_target(gripper)

    def _validate_action(self, action) -> np.ndarray:
        """The action as float64 (7,), or (6,) with ``hold_tool``, clipped to [-1, 1]; ValueError for a wrong
        shape or a NaN/inf entry."""
        arr = np.asarray(action, dtype=np.float64)
        if arr.shape != self.action_space.shape:
            held = " (hold_tool=True: the arm's 6 commands, no gripper)" if self.hold_tool else ""
            raise ValueError(f"action must have shape {self.action_space.shape}{held}, got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"action must be finite, got {arr.tolist()}")
        return arr.clip(-1.0, 1.0)

    def gripper_target(self, command: float) -> float:
        """Per-finger joint target [m] of gripper command ``command`` ∈ [-1, 1] (+1 closed): the target opening
        is ``(1 − command) / 2`` of the stroke, shared by the two fingers."""
        stroke = 2.0 * float(self._model_arrays.actuator_ctrlrange[GRIPPER_ACTUATOR, 1])
        return (1.0 - float(command)) / 2.0 * stroke / 2.0

    def _simulate(self) -> None:
        """The control step's physics substeps, MuJoCo's sensors evaluated in the last one only; marks the
        episode unstable if MuJoCo reported a divergence or the state is no longer finite."""
        model, data, option = self.model, self.data, self._model_arrays.opt
        bad_before = self._instability_warnings()
        option.disableflags |= _SENSORS_OFF
        try:
            mujoco.mj_step(model, data, self.n_substeps - 1)
        finally:  # (the flag cleared whether or not MuJoCo raised)
            option.disableflags &= ~_SENSORS_OFF
        mujoco.mj_step(model, data)
        self._contacts_now.clear()
        finite = np.isfinite(self.data_arrays.qpos).all() and np.isfinite(self.data_arrays.qvel).all()
        if self._instability_warnings() > bad_before or not finite:
            self._unstable = True

    def _instability_warnings(self) -> int:
        """Count of MuJoCo's divergence warnings (it resets the state itself when one fires)."""
        counts = self.data_arrays.warning_number.tolist()  # per mjtWarning
        return counts[_BADQPOS] + counts[_BADQVEL] + counts[_BADQACC]

    def _settle(self, seconds: float = 0.25) -> None:
        """Let the grasp and the scene come to rest before the first observation."""
        model, data = self.model, self.data
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        mujoco.mj_step(model, data, max(1, int(seconds / model.opt.timestep)))
        model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        mujoco.mj_step(model, data)
        self._contacts_now.clear()
        self.controller.reset(data.qpos[self._arm_qadr])
        self.controller.rest_qpos = self._home_q.copy()
        self.controller.q_target = data.ctrl[:7].copy()
        self.controller.target_pos, self.controller.target_mat = self.controller.forward(self.controller.q_target)

    def _place_robot_and_tool(self, rng: np.random.Generator) -> None:
        model, data = self.model, self.data
        jitter = rng.uniform(-self.home_jitter, self.home_jitter, 3)
        # The IK's posture term pulls toward rest_qpos: reset it, so an episode never depends on the last one.
        self.controller.rest_qpos = _NOMINAL_ARM_GUESS.copy()
        q = home_joint_positions(self.controller, np.asarray(self.home_tcp_pos) + jitter, DOWN, self._home_q)
        data.qpos[self._arm_qadr] = q
        data.ctrl[:7] = q
        rel_pos, rel_quat, width = self.tool_grasp_pose()
        data.qpos[self._finger_qadr] = width / 2
        data.ctrl[7:9] = 0.0  # squeeze: the finger force limit sets the grip force
        mujoco.mj_kinematics(model, data)
        tcp_pos = data.site_xpos[self._tcp].copy()
        tcp_mat = data.site_xmat[self._tcp].reshape(3, 3)
        tcp_quat = np.zeros(4)
        mujoco.mju_mat2Quat(tcp_quat, tcp_mat.reshape(-1))
        tool_quat = np.zeros(4)
        mujoco.mju_mulQuat(tool_quat, tcp_quat, rel_quat)
        data.qpos[self._tool_qadr : self._tool_qadr + 3] = tcp_pos + tcp_mat @ rel_pos
        data.qpos[self._tool_qadr + 3 : self._tool_qadr + 7] = tool_quat
        mujoco.mj_forward(model, data)

    def _read_tactile(self) -> None:
        # A new array every step, so the observation can hand it out as it is: (pad·3 + channel, row, col)
        tactile = np.empty(TACTILE_SHAPE, np.float32)
        self.tactile_reading = self.xense.read(self.data, tactile)  # both pads: deformation, force, resultant
        self._tactile = tactile

    def _observation(self) -> dict[str, np.ndarray]:
        obs = {"tactile": self._tactile, "proprio": self.proprio()}  # (made anew by each _read_tactile)
        if self.camera:
            obs = {"wrist_rgb": self.render_wrist(), **obs}
        return obs

    def proprio(self) -> np.ndarray:
        """Proprioception (17,) float32 in :data:`PROPRIO_LAYOUT` order."""
        arrays = self.data_arrays
        out = np.empty(PROPRIO_DIM, np.float32)
        qpos = arrays.qpos  # filled in place: fewer small arrays than a concatenation
        out[:3] = arrays.site_xpos[self._tcp]
        out[3:9] = arrays.site_xmat[self._tcp][ROTATION_6D_INDEX]
        out[9] = qpos[self._finger_qadr[0]] + qpos[self._finger_qadr[1]]
        out[10:] = qpos[self._arm_qadr]
        return out

    def render_wrist(self) -> np.ndarray:
        """The 128×128 wrist-camera image, uint8 (128, 128, 3)."""
        if self._renderer is None:
            self._renderer = wrist_camera_renderer(self.model)
        return self._renderer.render(self.data)  # a new array at every call

    def _info(self) -> dict[str, Any]:
        score = float(self.score())
        info = {
            "score": score,
            "is_success": score >= 1.0,
            "contact": in_contact(self._tactile),
            "disturbance": self.plan.as_info(),
            "physics_unstable": self._unstable,
            "tool_dropped": self.tool_dropped(),
            "contact_force": float(self.contact_force()),
            "step": self.step_count,
        }
        info.update(self.task_info())
        return info

    def tool_axis_point(self, distance: float) -> np.ndarray:
        """World position (3,) [m] of the point ``distance`` [m] along the tool body's z axis from its origin."""
        tool_rotation = self.data_arrays.xmat[self._tool].reshape(3, 3)
        return self.data_arrays.xpos[self._tool] + tool_rotation @ np.array([0.0, 0.0, distance])

    def tool_dropped(self) -> bool:
        """Whether the tool has left the grasp (its origin more than 4 cm further from the TCP than in the grasp)."""
        offset = self.data_arrays.xpos[self._tool] - self.data_arrays.site_xpos[self._tcp]
        return float(offset @ offset) > (0.04 + self._tool_reach) ** 2

    # ----------------------------------------------------------- disturbances
    def _snapshot_model(self) -> dict[str, np.ndarray]:
        """Copies of the model fields that resets and disturbances change, to restore them each episode."""
        m = self.model
        return {
            "geom_friction": m.geom_friction.copy(),
            "geom_solref": m.geom_solref.copy(),
            "geom_size": m.geom_size.copy(),
            "geom_pos": m.geom_pos.copy(),
            "geom_rgba": m.geom_rgba.copy(),
            "body_pos": m.body_pos.copy(),
            "body_quat": m.body_quat.copy(),
        }

    def _restore_model(self) -> None:
        for name, value in self._nominal.items():
            getattr(self.model, name)[:] = value
        self.xense.config = self.sensor_config

    def _apply_episode_disturbances(self) -> None:
        plan, spec = self.plan, self.disturbances
        gids = [self.model.geom(name).id for name in spec.contact_geoms]
        if plan.friction_scale != 1.0:
            self.model.geom_friction[gids, 0] *= plan.friction_scale
        if plan.softness_scale != 1.0:
            self.model.geom_solref[gids, 0] *= plan.softness_scale
        self._shift_origin = None
        if plan.shift_body is not None:
            mocap = self.model.body(plan.shift_body).mocapid[0]
            if mocap < 0:
                raise ValueError(f"disturbance shift body {plan.shift_body!r} is not a mocap body")
            self._shift_mocap = mocap

    def _set_sensor_noise(self, noise_mm: float) -> None:
        noisy = self.sensor_config.with_imperfections(noise_std_mm=noise_mm, gain_std=0.05, bias_std_mm=0.2 * noise_mm)
        self.xense.config = noisy

    def _apply_step_disturbances(self) -> None:
        plan, data = self.plan, self.data
        if plan.shift_body is not None:
            if self._shift_origin is None:
                self._shift_origin = data.mocap_pos[self._shift_mocap].copy()
            frac = plan.shift_fraction(self.step_count)
            data.mocap_pos[self._shift_mocap] = self._shift_origin + frac * np.asarray(plan.shift_offset)
            if frac > 0:
                plan.applied["shift_started"] = True
        if plan.push_body is not None:
            body = self.model.body(plan.push_body).id
            active = plan.push_active(self.step_count)
            data.xfrc_applied[body, :3] = plan.push_force if active else 0.0
            if active:
                plan.applied["push_started"] = True

    # -------------------------------------------------------------- utilities
    def privileged_state(self) -> dict[str, np.ndarray]:
        """Simulator state a critic or an expert may use (not part of the observation)."""
        data = self.data
        return {
            "tool_pos": data.xpos[self._tool].copy(),
            "tool_quat": data.xquat[self._tool].copy(),
            "tcp_pos": data.site_xpos[self._tcp].copy(),
            "contact_force": np.array([self.contact_force()]),
        }


def surface_score(coverage: float) -> float:
    """The paper's surface-task metric: 1 if the whole target is done, 0.5 if more than half, else 0."""
    if coverage >= 1.0 - 1e-9:
        return 1.0
    if coverage > 0.5:
        return 0.5
    return 0.0


class CoverageCells:
    """The target cells of a surface task: which are done, and the marker geoms that show them.

    Args:
        model: the compiled model (marker colours are changed in it as cells get done).
        marker_geoms: (N,) geom ids drawing the cells.
        done_rgba: colour of a done cell's marker; ``None`` hides it (alpha 0).
    """

    def __init__(self, model: mujoco.MjModel, marker_geoms, done_rgba=None) -> None:
        self.model = model
        self.markers = np.asarray(marker_geoms, dtype=int)
        # Which cells are done, changed only by mark_near and mark_done, so that the count kept beside it stays
        # true and the coverage needs no pass over the array.
        self._done = np.zeros(len(self.markers), bool)
        self._done_count = 0
        self.done_rgba = done_rgba
        self.newly_done = 0

    @property
    def done(self) -> np.ndarray:
        """Which cells are done (N,) bool: a read-only view (:meth:`mark_near` and :meth:`mark_done` change it)."""
        view = self._done.view()
        view.flags.writeable = False
        return view

    def mark_near(self, centres_world: np.ndarray | Callable[[], np.ndarray], points, radius: float) -> None:
        """Mark every cell whose centre (N, 3) [m] lies within ``radius`` [m] of one of ``points`` (k, 3).

        ``centres_world`` may be a function returning the centres: it is called only when there are points
        (most control steps have none, and the step is cheaper without placing the cells)."""
        self.newly_done = 0
        if len(points) == 0:
            return
        points = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
        if callable(centres_world):
            centres_world = centres_world()
        offsets = centres_world[None, :, :] - points[:, None, :]  # (k, N, 3)
        near = (np.einsum("knd,knd->kn", offsets, offsets) < radius * radius).any(axis=0)
        new = near & ~self._done
        self.newly_done = int(np.count_nonzero(new))
        if self.newly_done:
            self._add_done(new, self.newly_done)

    def mark_done(self, cells) -> int:
        """Mark the cells of a boolean mask (N,) done (scripted probes and tests); returns how many are new.
        Unlike :meth:`mark_near` it leaves :attr:`newly_done` (the last update's reward) as it is."""
        new = np.asarray(cells, dtype=bool).reshape(len(self._done)) & ~self._done
        count = int(np.count_nonzero(new))
        if count:
            self._add_done(new, count)
        return count

    def _add_done(self, new: np.ndarray, count: int) -> None:
        """Mark ``count`` new cells (mask ``new``, none of them done yet) done, their markers too."""
        self._done |= new
        self._done_count += count
        if self.done_rgba is None:
            self.model.geom_rgba[self.markers[new], 3] = 0.0
        else:
            self.model.geom_rgba[self.markers[new]] = self.done_rgba

    @property
    def fraction(self) -> float:
        return self._done_count / len(self._done)  # (the count kept as cells get done: no pass over the array)

    @property
    def progress_reward(self) -> float:
        """Newly done cells of the last update, as a fraction of all cells."""
        return self.newly_done / len(self._done)


class SurfaceTaskEnv(VTWAMEnv):
    """A surface-interaction task scored by the coverage of target cells (``self.cells``, set in reset_task)."""

    surface_task: ClassVar[bool] = True
    cells: CoverageCells

    @property
    def coverage(self) -> float:
        return self.cells.fraction

    def score(self) -> float:
        return surface_score(self.coverage)

    def task_info(self) -> dict[str, Any]:
        return {"coverage": self.coverage}
