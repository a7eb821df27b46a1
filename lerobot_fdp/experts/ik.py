"""Inverse kinematics for a site on a MuJoCo arm (damped least squares on a scratch ``MjData``).

``SiteIK(model, site, joints).solve(qpos, target_pos, target_mat)`` returns the joint positions
``(n_joints,)`` that put the site at ``target_pos`` (and, if given, orientation ``target_mat`` (3, 3)),
within joint limits. The simulation's own ``MjData`` is never touched.
"""

from __future__ import annotations

import mujoco
import numpy as np


def rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Axis-angle 3-vector ``w`` (world frame) with ``exp([w]) @ current = target``."""
    r = target @ current.T
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, r.ravel())
    if quat[0] < 0:
        quat = -quat
    vec = np.zeros(3)
    mujoco.mju_quat2Vel(vec, quat, 1.0)
    return vec


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) of ``angle`` radians about the unit ``axis``."""
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=np.float64), float(angle))
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


class SiteIK:
    def __init__(self, model: mujoco.MjModel, site: str, joints: list[str], rot_weight: float = 0.3):
        self.model = model
        self.site = model.site(site).id
        jids = [model.joint(j).id for j in joints]
        self.qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self.dadr = np.array([model.jnt_dofadr[j] for j in jids])
        self.low = model.jnt_range[jids, 0]
        self.high = model.jnt_range[jids, 1]
        self.rot_weight = rot_weight
        self.scratch = mujoco.MjData(model)

    def site_pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self.scratch
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.site].copy(), d.site_xmat[self.site].reshape(3, 3).copy()

    def gravity_torque(self, qpos: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Gravity torques ``(n_joints,)`` on the IK joints at ``qpos`` with those joints set to ``q``."""
        m, d = self.model, self.scratch
        d.qpos[:] = qpos
        d.qpos[self.qadr] = q
        d.qvel[:] = 0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        out = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 0, out)
        return out[self.dadr]

    def solve(self, qpos, target_pos, target_mat=None, iters: int = 30, damping: float = 1e-2) -> np.ndarray:
        m, d = self.model, self.scratch
        d.qpos[:] = qpos
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        q = d.qpos[self.qadr].copy()
        for _ in range(iters):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err = target_pos - d.site_xpos[self.site]
            mujoco.mj_jacSite(m, d, jacp, jacr, self.site)
            jac = jacp[:, self.dadr]
            if target_mat is not None:
                rerr = rotation_error(d.site_xmat[self.site].reshape(3, 3), target_mat)
                err = np.concatenate([err, self.rot_weight * rerr])
                jac = np.vstack([jac, self.rot_weight * jacr[:, self.dadr]])
            if np.linalg.norm(err) < 1e-4:
                break
            dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(len(err)), err)
            q = np.clip(q + dq, self.low, self.high)
        return q
