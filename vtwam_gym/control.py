"""Cartesian delta-pose control: end-effector delta pose → joint position targets by damped least squares.

The controller keeps a *commanded* TCP pose that each action moves by a bounded delta, and solves inverse
kinematics for it on a private ``MjData`` (kinematics only, the simulation's state is never touched).  The
arm's position servos then track the joint targets.  Because the commanded pose is integrated from the
actions rather than reset to the measured pose, pushing a held tool into a surface builds contact force in
proportion to the commanded penetration, like the impedance controllers real contact-rich setups use.

Per-step limits (one 30 Hz control step, action component = ±1):

* position: ``max_delta_pos`` = 5 mm per step (0.15 m/s) along each axis,
* rotation: ``max_delta_rot`` = 0.05 rad per step (≈ 86°/s) as an axis-angle vector, each component,
* the commanded position stays within ``max_lead`` = 25 mm of the measured TCP position, so the servo
  target cannot wind up far inside an obstacle,
* the commanded position is clipped to the workspace box ``workspace_low`` … ``workspace_high`` [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from vtwam_gym.numerics import KERNELS, MUJOCO_CALLS, ArrayViews, KernelChoice, as_basic_index, clip
from vtwam_gym.robot import JOINT_NAMES

try:
    # numpy.linalg.inv's own kernel without its Python wrapper, whose dtype checks and errstate context cost
    # tens of µs per control step once the render has left the caches cold.  Same LAPACK call, same numbers.
    # (The wrapper's singular-matrix error cannot occur here: J Jᵀ + λ² I is positive definite.)
    from numpy.linalg import _umath_linalg

    def _inverse(matrix: np.ndarray) -> np.ndarray:
        return _umath_linalg.inv(matrix, signature="d->d")
except ImportError:  # a numpy without the private module: the public function computes the same
    _inverse = np.linalg.inv


@dataclass(frozen=True)
class ControllerLimits:
    """Per-control-step limits of the Cartesian controller (SI units)."""

    max_delta_pos: float = 0.005
    max_delta_rot: float = 0.05
    max_lead: float = 0.025
    workspace_low: tuple[float, float, float] = (0.15, -0.45, 0.005)
    workspace_high: tuple[float, float, float] = (0.75, 0.45, 0.65)


@dataclass
class CartesianController(KernelChoice):
    """Damped-least-squares IK from a commanded TCP pose to arm joint targets.

    Args:
        model: the compiled model holding the arm (joints named ``joint1`` … ``joint7``, site ``tcp``).
        site: name of the controlled site.
        damping: DLS damping λ (the solve is ``J^T (J J^T + λ² I)^{-1} e``).
        iterations: IK iterations per control step (warm-started from the previous solution).
        nullspace_gain: pull toward ``rest_qpos`` in the Jacobian's null space (keeps the elbow posture).
        native: run each IK iteration's arithmetic in the compiled kernel (``ik_step`` in
            ``vtwam_gym/_kernels.c``: a Cholesky solve, the same step to rounding) or, if False, in numpy.  None:
            the kernel where it was built.
    """

    model: mujoco.MjModel
    site: str = "tcp"
    damping: float = 0.02
    iterations: int = 1
    nullspace_gain: float = 0.05
    limits: ControllerLimits = field(default_factory=ControllerLimits)
    native: bool | None = None

    def __post_init__(self) -> None:
        if self.native and KERNELS is None:
            raise ValueError("CartesianController(native=True) needs the compiled kernels, which this install "
                             "lacks (no C compiler when vtwam was installed, or VTWAM_DISABLE_KERNELS is set)")
        self.native = KERNELS is not None if self.native is None else bool(self.native)
        # the damping, null-space gain and limits the derived arrays below were made for
        self._damping_for: tuple[float, float] | None = None
        self._limits_for: ControllerLimits | None = None
        self._derive_settings()
        if self.iterations < 1:
            raise ValueError(f"CartesianController.iterations must be at least 1, got {self.iterations}")
        self._kin = mujoco.MjData(self.model)
        self._kin_arrays = ArrayViews(self._kin, ("qpos", "site_xpos", "site_xmat"))
        self._site_id = self.model.site(self.site).id
        self._qadr = as_basic_index([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._qadr_array = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES], dtype=np.int64)
        # Whether a whole action runs in one compiled call, MuJoCo's kinematics included (else the calls are made
        # from Python, the same numbers).
        self.mujoco_calls_from_c = self.native and MUJOCO_CALLS is not None
        self._dofadr = np.array([self.model.joint(n).dofadr[0] for n in JOINT_NAMES], dtype=np.int64)
        self._qlow = np.array([self.model.joint(n).range[0] for n in JOINT_NAMES])
        self._qhigh = np.array([self.model.joint(n).range[1] for n in JOINT_NAMES])
        self._jac = np.zeros((6, self.model.nv))  # rows: translational (3), rotational (3)
        self._jac_pos, self._jac_rot = self._jac[:3], self._jac[3:]
        self._err = np.zeros(6)  # task-space error: position (3) [m], rotation (3) [rad]
        self.rest_qpos = np.zeros(7)
        self.q_target = np.zeros(7)
        self.target_pos = np.zeros(3)
        self.target_mat = np.eye(3)

    def _derive_settings(self) -> None:
        """(Re)make what depends on ``damping`` and ``limits`` when they are new (set after construction, too)."""
        if (self.damping, self.nullspace_gain) != self._damping_for:
            if not self.damping > 0.0:  # J Jᵀ + λ² I must be positive definite: the IK inverts it unchecked
                raise ValueError(f"CartesianController.damping must be positive, got {self.damping}")
            self._damp_eye = self.damping**2 * np.eye(6)
            self._ik_params = np.array([self.damping**2, self.nullspace_gain])  # the ik_step kernel's
            self._damping_for = (self.damping, self.nullspace_gain)
        if self.limits is not self._limits_for:
            self._workspace_low = np.array(self.limits.workspace_low, dtype=float)
            self._workspace_high = np.array(self.limits.workspace_high, dtype=float)
            # The command_pose kernel's: deltas in units, or an action's entries to scale by the per-step limits.
            self._pose_params = np.array([self.limits.max_lead, _MIN_ROTATION, 1.0, 1.0])
            self._action_pose_params = np.array([self.limits.max_lead, _MIN_ROTATION, self.limits.max_delta_pos,
                                                 self.limits.max_delta_rot])
            self._limits_for = self.limits

    # ------------------------------------------------------------------ state
    def reset(self, arm_qpos: np.ndarray) -> None:
        """Start from joint positions ``arm_qpos`` (7,) [rad]: commanded pose = their forward kinematics."""
        self.q_target = np.asarray(arm_qpos, dtype=float).copy()
        self.rest_qpos = self.q_target.copy()
        self.target_pos, self.target_mat = self.forward(self.q_target)

    def forward(self, arm_qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) [m] and rotation matrix (3, 3) for arm joint positions (7,) [rad]."""
        pos, mat = self._forward_views(arm_qpos)
        return pos.copy(), mat.copy()

    def _forward_views(self, arm_qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`forward` as views into the private MjData (valid until its next kinematics call)."""
        arrays = self._kin_arrays
        arrays.qpos[self._qadr] = arm_qpos
        mujoco.mj_kinematics(self.model, self._kin)
        mujoco.mj_comPos(self.model, self._kin)  # the Jacobians need cdof
        return arrays.site_xpos[self._site_id], arrays.site_xmat[self._site_id].reshape(3, 3)

    # ---------------------------------------------------------------- control
    def command(self, delta_pos: np.ndarray, delta_rot: np.ndarray, measured_pos: np.ndarray) -> np.ndarray:
        """Move the commanded pose by a delta and return the joint targets (7,) [rad].

        Args:
            delta_pos: (3,) requested TCP translation [m] in the world frame, clipped per the limits.
            delta_rot: (3,) requested rotation [rad] as a world-frame axis-angle vector, clipped.
            measured_pos: (3,) current measured TCP position [m] (bounds how far the command may lead).
        """
        lim = self.limits
        dp = clip(delta_pos, -lim.max_delta_pos, lim.max_delta_pos)
        dr = clip(delta_rot, -lim.max_delta_rot, lim.max_delta_rot)
        return self.command_within_limits(dp, dr, measured_pos)

    def command_within_limits(self, delta_pos: np.ndarray, delta_rot: np.ndarray,
                              measured_pos: np.ndarray) -> np.ndarray:
        """:meth:`command` for deltas the caller guarantees to be within ±``max_delta_pos`` and
        ±``max_delta_rot`` per component (not checked; e.g. an action in [-1, 1] times those limits, which
        the environment passes): the same joint targets without the clip."""
        self._derive_settings()
        if self.native:
            return self._command_native(delta_pos, delta_rot, measured_pos)
        lim = self.limits
        pos = self.target_pos + delta_pos
        lead = pos - measured_pos
        lead_norm = math.sqrt(lead @ lead)  # (np.linalg.norm: the same number at a few times the call cost)
        if lead_norm > lim.max_lead:
            pos = measured_pos + lead * (lim.max_lead / lead_norm)
        self.target_pos = clip(pos, self._workspace_low, self._workspace_high)
        angle = math.sqrt(delta_rot @ delta_rot)
        if angle >= _MIN_ROTATION:  # (a smaller rotation leaves the commanded orientation exactly as it is)
            self.target_mat = _axis_angle_to_mat(delta_rot, angle) @ self.target_mat
        self.q_target = self.solve_ik(self.target_pos, self.target_mat, self.q_target)
        return self.q_target

    def command_action(self, action: np.ndarray, measured_pos: np.ndarray) -> np.ndarray:
        """:meth:`command_within_limits` of an action: ``action[:3]`` × ``max_delta_pos`` and ``action[3:6]`` ×
        ``max_delta_rot``, entries in [-1, 1] (not checked; the environment validates its actions), as float64.
        The same joint targets; the compiled path scales inside its kernel."""
        self._derive_settings()
        if self.native:
            return self._command_native(action[:3], action[3:6], measured_pos, self._action_pose_params)
        lim = self.limits
        return self.command_within_limits(action[:3] * lim.max_delta_pos, action[3:6] * lim.max_delta_rot,
                                          measured_pos)

    def command_action_native(self, action: np.ndarray, measured_pos: np.ndarray, ctrl: np.ndarray,
                              gripper_actuator: int) -> bool | None:
        """:meth:`command_action` of a raw action and the environment's gripper target, in one compiled call
        (``arm_command`` in ``vtwam_gym/_kernels.c``; needs :attr:`mujoco_calls_from_c`).

        ``action`` (7,) float32 or float64, C-contiguous, is clipped to [-1, 1]; its first six entries command the
        arm, and ``ctrl`` (the simulation's, (nu,)) receives the joint targets (7,) [rad] and then both fingers'
        target ``(1 − g) / 2 × stroke / 2`` [m] (``g``: the last entry; ``stroke``: twice the upper control limit
        of actuator ``gripper_actuator``, as VTWAMEnv.gripper_target).  The same numbers as the environment's
        validation, :meth:`command_action` and its ctrl writes.  Returns False, with nothing changed, if an entry
        is NaN or infinite; None, with nothing changed, where the kernel does not take the controller's state as
        it is (a pose set to a list or float32, ``iterations`` set below 1): the Python path then converts it or
        raises."""
        self._derive_settings()
        target_pos, target_mat, q_target = np.empty(3), np.empty((3, 3)), np.empty(len(self._qlow))
        try:
            done = KERNELS.arm_command(
                self.model, self._kin, action, measured_pos, self._qadr_array, self._dofadr, self.target_pos,
                self.target_mat, self.q_target, self.rest_qpos, self._qlow, self._qhigh, self._workspace_low,
                self._workspace_high, self._action_pose_params, self._ik_params, self._jac, target_pos,
                target_mat, q_target, ctrl, self._site_id, self.iterations, gripper_actuator)
        except (ValueError, TypeError):  # (refused before anything was written)
            return None
        if done:  # New arrays each step, as the Python path makes: a caller's copy of the old pose stays.
            self.target_pos, self.target_mat, self.q_target = target_pos, target_mat, q_target
        return done

    def __setstate__(self, state: dict) -> None:
        # A controller unpickled where the MuJoCo calls are not bound (no kernels, another MuJoCo) makes them
        # from Python.
        super().__setstate__(state)  # (numpy where this process has no kernels)
        self.mujoco_calls_from_c = bool(self.mujoco_calls_from_c and self.native and MUJOCO_CALLS is not None)

    def _command_native(self, delta_pos: np.ndarray, delta_rot: np.ndarray, measured_pos: np.ndarray,
                        pose_params: np.ndarray | None = None) -> np.ndarray:
        """:meth:`command_within_limits` with the pose update and the IK arithmetic in the compiled kernels
        (``pose_params``: the command_pose kernel's, by default for deltas in units)."""
        # The kernel updates the commanded pose in place: fresh arrays, so a caller's copy of the old pose stays.
        self.target_pos = np.array(self.target_pos, dtype=float)
        self.target_mat = np.array(self.target_mat, dtype=float)
        KERNELS.command_pose(self.target_pos, self.target_mat, np.ascontiguousarray(delta_pos, dtype=float),
                             np.ascontiguousarray(delta_rot, dtype=float),
                             np.ascontiguousarray(measured_pos, dtype=float), self._workspace_low,
                             self._workspace_high, self._pose_params if pose_params is None else pose_params)
        # (solve_ik without its checks: the settings are derived and the pose is fresh float arrays)
        self.q_target = self._solve_ik_native(self.target_pos, self.target_mat,
                                              np.ascontiguousarray(self.q_target, dtype=float))
        return self.q_target

    def solve_ik(self, pos: np.ndarray, mat: np.ndarray, q_init: np.ndarray) -> np.ndarray:
        """Damped-least-squares IK for TCP pose (``pos`` (3,) m, ``mat`` (3, 3)) from ``q_init`` (7,)."""
        self._derive_settings()
        if self.native:
            return self._solve_ik_native(np.ascontiguousarray(pos, dtype=float),
                                         np.ascontiguousarray(mat, dtype=float),
                                         np.ascontiguousarray(q_init, dtype=float))
        q = np.asarray(q_init, dtype=float).copy()
        damp, err = self._damp_eye, self._err
        for _ in range(self.iterations):
            cur_pos, cur_mat = self._forward_views(q)
            np.subtract(pos, cur_pos, out=err[:3])
            _rotation_error(mat, cur_mat, out=err[3:])
            mujoco.mj_jacSite(self.model, self._kin, self._jac_pos, self._jac_rot, self._site_id)
            jac = self._jac[:, self._dofadr]  # the arm's columns (6, 7), a contiguous copy
            pinv = jac.T @ _inverse(jac @ jac.T + damp)
            # Null-space posture term: the pull toward the rest posture, projected out of the task space.
            posture = self.nullspace_gain * (self.rest_qpos - q)
            dq = pinv @ (err - jac @ posture) + posture
            q = clip(q + dq, self._qlow, self._qhigh)
        return q

    def _solve_ik_native(self, pos: np.ndarray, mat: np.ndarray, q: np.ndarray) -> np.ndarray:
        """:meth:`solve_ik`'s iterations with their arithmetic in the compiled kernel (kinematics stay MuJoCo's);
        ``q`` is only read."""
        rest = np.ascontiguousarray(self.rest_qpos, dtype=float)
        for _ in range(self.iterations):
            cur_pos, cur_mat = self._forward_views(q)
            mujoco.mj_jacSite(self.model, self._kin, self._jac_pos, self._jac_rot, self._site_id)
            q_next = np.empty(len(q))
            KERNELS.ik_step(self._jac, self._dofadr, pos, cur_pos, mat, cur_mat, q, rest, self._qlow, self._qhigh,
                            self._ik_params, q_next)
            q = q_next
        return q


_MIN_ROTATION = 1e-12  # [rad]; below it an axis-angle vector is the identity


def _axis_angle_to_mat(rotvec: np.ndarray, angle: float | None = None) -> np.ndarray:
    """Rotation matrix (3, 3) of an axis-angle vector (3,) [rad] (``angle``: its norm, if known)."""
    if angle is None:
        angle = math.sqrt(rotvec @ rotvec)
    if angle < _MIN_ROTATION:
        return np.eye(3)
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, rotvec / angle, angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def _rotation_error(target: np.ndarray, current: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """World-frame axis-angle vector (3,) rotating ``current`` onto ``target`` (both (3, 3)), into ``out``."""
    rel = target @ current.T
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, rel.reshape(-1))
    if quat[0] < 0:
        np.negative(quat, out=quat)
    vel = np.empty(3) if out is None else out
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


# The 6-D representation's entries in a row-major (9,) rotation matrix: column 0, then column 1.
ROTATION_6D_INDEX = np.array([0, 3, 6, 1, 4, 7])
ROTATION_6D_INDEX.flags.writeable = False


def rotation_6d(mat: np.ndarray) -> np.ndarray:
    """The continuous 6-D rotation representation (first two columns of ``mat`` (3, 3), column-major)."""
    return np.asarray(mat).reshape(9)[ROTATION_6D_INDEX]


def home_joint_positions(controller: CartesianController, tcp_pos, tcp_mat, q_guess=None) -> np.ndarray:
    """Joint positions (7,) [rad] putting the TCP at ``tcp_pos`` (3,) with rotation ``tcp_mat`` (3, 3)."""
    q = np.array([0.0, -0.4, 0.0, 0.9, 0.0, 1.3, 0.0]) if q_guess is None else np.asarray(q_guess, float)
    saved = controller.iterations
    controller.iterations = 200
    try:
        q = controller.solve_ik(np.asarray(tcp_pos, float), np.asarray(tcp_mat, float), q)
    finally:
        controller.iterations = saved
    return q
