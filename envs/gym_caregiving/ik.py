"""The Gen3's differential inverse kinematics: damped least squares on a site Jacobian, with a
null-space pull towards a home posture."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from .geometry import rotation_error

ARM_JOINTS = tuple(f"gen3/joint_{i}" for i in range(1, 8))


def wrap_angle(q: np.ndarray) -> np.ndarray:
    return (np.asarray(q) + np.pi) % (2 * np.pi) - np.pi


def tool_down_rotation(yaw: float) -> np.ndarray:
    """Tool frame pointing straight down (tool z = -world z), tool x at ``yaw`` about world z."""
    c, s = math.cos(yaw), math.sin(yaw)
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class DlsIK:
    """Damped-least-squares differential IK of one site on the Gen3's seven joints.

    ``solve`` iterates ``dq = J^T (J J^T + lambda^2 I)^-1 e + (I - J^+ J) k (q_home - q)`` on a scratch
    ``MjData`` (kinematics only), ``e`` stacking the position error and the weighted orientation error.
    """

    def __init__(self, model: mujoco.MjModel, site: str, joints=ARM_JOINTS, damping: float = 0.05,
                 rot_weight: float = 0.4, null_gain: float = 0.1, max_dq: float = 0.35):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site_id = model.site(site).id
        jids = [model.joint(j).id for j in joints]
        self.qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self.dadr = np.array([model.jnt_dofadr[j] for j in jids])
        self.limited = np.array([bool(model.jnt_limited[j]) for j in jids])
        rng = np.array([model.jnt_range[j] for j in jids])
        margin = np.deg2rad(2.0)
        self.lo = np.where(self.limited, rng[:, 0] + margin, -np.inf)
        self.hi = np.where(self.limited, rng[:, 1] - margin, np.inf)
        self.damping = damping
        self.rot_weight = rot_weight
        self.null_gain = null_gain
        self.max_dq = max_dq
        self.q_home = np.zeros(len(joints))
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site_id].copy(), self.data.site_xmat[self.site_id].reshape(3, 3).copy()

    def solve(self, q0: np.ndarray, p_target: np.ndarray, R_target: np.ndarray, iters: int = 4,
              tol: float = 1e-4) -> tuple[np.ndarray, float]:
        q = np.array(q0, dtype=float)
        m, d, sid = self.model, self.data, self.site_id
        lam2 = self.damping**2
        err = np.inf
        for _ in range(iters):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p = d.site_xpos[sid]
            R = d.site_xmat[sid].reshape(3, 3)
            e = np.concatenate([p_target - p, self.rot_weight * rotation_error(R_target, R)])
            err = float(np.linalg.norm(e[:3]))
            mujoco.mj_jacSite(m, d, self._jp, self._jr, sid)
            J = np.vstack([self._jp[:, self.dadr], self.rot_weight * self._jr[:, self.dadr]])
            JJt = J @ J.T + lam2 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, e)
            null = np.eye(len(q)) - np.linalg.pinv(J, rcond=1e-3) @ J  # exact projector: no task-space leak
            dq += null @ (self.null_gain * wrap_angle(self.q_home - q))
            n = np.linalg.norm(dq)
            if n > self.max_dq:
                dq *= self.max_dq / n
            q = np.clip(q + dq, self.lo, self.hi)
            if err < tol and np.linalg.norm(e[3:]) < 10 * tol:
                break
        p, R = self.fk(q)
        return q, float(np.linalg.norm(p_target - p))
