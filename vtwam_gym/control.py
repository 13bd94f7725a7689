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

from vtwam_gym.numerics import ArrayViews
from vtwam_gym.robot import JOINT_NAMES


@dataclass(frozen=True)
class ControllerLimits:
    """Per-control-step limits of the Cartesian controller (SI units)."""

    max_delta_pos: float = 0.005
    max_delta_rot: float = 0.05
    max_lead: float = 0.025
    workspace_low: tuple[float, float, float] = (0.15, -0.45, 0.005)
    workspace_high: tuple[float, float, float] = (0.75, 0.45, 0.65)


@dataclass
class CartesianController:
    """Damped-least-squares IK from a commanded TCP pose to arm joint targets.

    Args:
        model: the compiled model holding the arm (joints named ``joint1`` … ``joint7``, site ``tcp``).
        site: name of the controlled site.
        damping: DLS damping λ > 0 (the solve is ``J^T (J J^T + λ² I)^{-1} e``).
        iterations: IK iterations per control step (warm-started from the previous solution), at least 1.
        nullspace_gain: pull toward ``rest_qpos`` in the Jacobian's null space (keeps the elbow posture).
        limits: the per-step limits.
    """

    model: mujoco.MjModel
    site: str = "tcp"
    damping: float = 0.02
    iterations: int = 1
    nullspace_gain: float = 0.05
    limits: ControllerLimits = field(default_factory=ControllerLimits)

    def __post_init__(self) -> None:
        if not self.damping > 0.0:  # J Jᵀ + λ² I must be positive definite
            raise ValueError(f"CartesianController.damping must be positive, got {self.damping}")
        if self.iterations < 1:
            raise ValueError(f"CartesianController.iterations must be at least 1, got {self.iterations}")
        self._kin = mujoco.MjData(self.model)  # private: kinematics only, the simulation's state is never touched
        self._kin_arrays = ArrayViews(self._kin, ("qpos", "site_xpos", "site_xmat"))
        self._site_id = self.model.site(self.site).id
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._dofadr = np.array([self.model.joint(n).dofadr[0] for n in JOINT_NAMES])
        self._qlow = np.array([self.model.joint(n).range[0] for n in JOINT_NAMES])
        self._qhigh = np.array([self.model.joint(n).range[1] for n in JOINT_NAMES])
        self._jac = np.zeros((6, self.model.nv))  # rows: translational (3), rotational (3)
        self._err = np.zeros(6)  # task-space error: position (3) [m], rotation (3) [rad]
        self.rest_qpos = np.zeros(7)
        self.q_target = np.zeros(7)
        self.target_pos = np.zeros(3)
        self.target_mat = np.eye(3)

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
    def command_action(self, action: np.ndarray, measured_pos: np.ndarray) -> np.ndarray:
        """Joint targets (7,) [rad] of an action's arm part: ``action[:3]`` × ``max_delta_pos`` and
        ``action[3:6]`` × ``max_delta_rot``, entries clipped to [-1, 1] (the environment's action mapping)."""
        lim = self.limits
        arm = np.asarray(action, dtype=float)[:6].clip(-1.0, 1.0)
        return self.command(arm[:3] * lim.max_delta_pos, arm[3:] * lim.max_delta_rot, measured_pos)

    def command(self, delta_pos: np.ndarray, delta_rot: np.ndarray, measured_pos: np.ndarray) -> np.ndarray:
        """Move the commanded pose by a delta and return the joint targets (7,) [rad].

        Args:
            delta_pos: (3,) requested TCP translation [m] in the world frame, clipped per the limits.
            delta_rot: (3,) requested rotation [rad] as a world-frame axis-angle vector, clipped.
            measured_pos: (3,) current measured TCP position [m] (bounds how far the command may lead).
        """
        lim = self.limits
        delta_pos = np.asarray(delta_pos, dtype=float).clip(-lim.max_delta_pos, lim.max_delta_pos)
        delta_rot = np.asarray(delta_rot, dtype=float).clip(-lim.max_delta_rot, lim.max_delta_rot)
        pos = self.target_pos + delta_pos
        lead = pos - measured_pos
        lead_norm = math.sqrt(lead @ lead)
        if lead_norm > lim.max_lead:  # the servo target stays within max_lead of the measured TCP
            pos = measured_pos + lead * (lim.max_lead / lead_norm)
        self.target_pos = pos.clip(lim.workspace_low, lim.workspace_high)
        angle = math.sqrt(delta_rot @ delta_rot)
        if angle >= _MIN_ROTATION:  # (a smaller rotation leaves the commanded orientation exactly as it is)
            self.target_mat = _axis_angle_to_mat(delta_rot, angle) @ self.target_mat
        self.q_target = self.solve_ik(self.target_pos, self.target_mat, self.q_target)
        return self.q_target

    def solve_ik(self, pos: np.ndarray, mat: np.ndarray, q_init: np.ndarray) -> np.ndarray:
        """Damped-least-squares IK for TCP pose (``pos`` (3,) m, ``mat`` (3, 3)) from ``q_init`` (7,) [rad]."""
        q = np.asarray(q_init, dtype=float).copy()
        err, damp = self._err, self.damping**2 * np.eye(6)
        system, step = np.empty((6, 6)), np.empty(6)
        for _ in range(self.iterations):
            cur_pos, cur_mat = self._forward_views(q)
            np.subtract(pos, cur_pos, out=err[:3])
            _rotation_error(mat, cur_mat, out=err[3:])
            mujoco.mj_jacSite(self.model, self._kin, self._jac[:3], self._jac[3:], self._site_id)
            jac = self._jac[:, self._dofadr]  # the arm's columns (6, 7)
            # Null-space posture term: the pull toward the rest posture, projected out of the task space.
            posture = self.nullspace_gain * (self.rest_qpos - q)
            # J Jᵀ + λ² I is symmetric positive definite: a Cholesky solve (MuJoCo's, for its small call cost).
            np.add(jac @ jac.T, damp, out=system)
            mujoco.mju_cholFactor(system, 0.0)
            mujoco.mju_cholSolve(step, system, err - jac @ posture)
            q = (q + jac.T @ step + posture).clip(self._qlow, self._qhigh)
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
