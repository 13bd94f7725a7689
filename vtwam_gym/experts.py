"""Building blocks the scripted experts share: reading loads off the tactile field, holding the gripper's
orientation, turning a TCP target into an action, and constant-speed paths."""

from __future__ import annotations

import numpy as np

from vtwam_gym.control import _rotation_error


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


def action_toward(env, target_pos: np.ndarray, target_mat: np.ndarray, gripper: float = 1.0) -> np.ndarray:
    """The action (7,) float32 that moves the *commanded* TCP pose toward a target pose.

    Commands are relative to the controller's commanded pose (not the measured one), so an expert that
    lowers its target into a surface builds force in proportion, which is how force regulation acts.
    """
    delta = (np.asarray(target_pos, float) - env.controller.target_pos) / env.controller.limits.max_delta_pos
    rot = orientation_hold(env, target_mat)
    return np.concatenate([np.clip(delta, -1.0, 1.0), rot, [gripper]]).astype(np.float32)


def resample_path(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline (N, 3) at constant arc-length ``spacing`` [m]."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    samples = np.arange(0.0, arc[-1] + 1e-9, spacing)
    return np.stack([np.interp(samples, arc, points[:, i]) for i in range(points.shape[1])], axis=1)
