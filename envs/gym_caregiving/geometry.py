"""Rotation helpers over MuJoCo's own `mju_*` functions (quaternions are MuJoCo's w, x, y, z), and
small geometry MuJoCo has no function for."""

from __future__ import annotations

import mujoco
import numpy as np


def quat_axis_angle(axis, angle: float) -> np.ndarray:
    """The quaternion of a rotation by `angle` about the unit vector `axis`."""
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, dtype=float), float(angle))
    return q


def quat_mul(a, b) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mulQuat(q, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return q


def quat_conj(q) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_negQuat(out, np.asarray(q, dtype=float))
    return out


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (world frame) of the rotation taking ``R`` to ``R_target``."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, (R_target @ R.T).reshape(9))
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def look_at_xyaxes(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera ``xyaxes`` for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return np.concatenate([x, y])


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each point of ``p`` (N, 3) to the segment ``a``-``b``."""
    ab = b - a
    denom = float(ab @ ab)
    if denom < 1e-12:
        return np.linalg.norm(p - a, axis=-1)
    t = np.clip(((p - a) @ ab) / denom, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=-1)
