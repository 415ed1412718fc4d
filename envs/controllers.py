"""OGBench's manipulation controller in JAX: damped-least-squares IK on the arm-only UR5e model.

Mirrors `ogbench.manipspace.controllers.DiffIKController.solve`: up to 20 iterations of forward kinematics,
a 6-D world-frame error (position, axis-angle of q_target * q_site^-1), a stop when both error norms are
<= 1e-4, dq = J^T (J J^T + 1e-12 I)^-1 e, dq rescaled so that max |dq_i| <= 45 degrees, q <- q + dq.
The loop has a fixed length; converged solves are frozen, which reproduces the early `break`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx


def quat_mul(a, b):
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def quat_conj(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_to_vel(q):
    """mju_quat2Vel with dt = 1: the rotation vector (axis * angle, angle wrapped into (-pi, pi])."""
    axis = q[..., 1:]
    sin_half = jnp.linalg.norm(axis, axis=-1)
    angle = 2.0 * jnp.arctan2(sin_half, q[..., 0])
    angle = jnp.where(angle > jnp.pi, angle - 2.0 * jnp.pi, angle)
    safe = jnp.where(sin_half > 0, sin_half, 1.0)
    return jnp.where((sin_half > 0)[..., None], axis * (angle / safe)[..., None], 0.0)


def mat_to_quat(mat):
    """Rotation matrix (..., 3, 3) -> unit quaternion wxyz (sign arbitrary; callers are sign-invariant)."""
    m = mat
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = jnp.stack([
        jnp.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        jnp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], axis=-2)  # (..., 4, 4): each row is 4*q_k*q for the k-th largest-component branch
    diag = jnp.stack([1 + tr, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                      1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def yaw_of_mat(mat):
    """OGBench's effector yaw: atan2(2(q0 q3 + q1 q2), 1 - 2(q2^2 + q3^2)) of the matrix's quaternion."""
    q = mat_to_quat(mat)
    return jnp.arctan2(2 * (q[..., 0] * q[..., 3] + q[..., 1] * q[..., 2]), 1 - 2 * (q[..., 2] ** 2 + q[..., 3] ** 2))


class DiffIK:
    """IK on an arm-only MuJoCo model (OGBench's `env._ik._model`), as a pure function of JAX arrays."""

    def __init__(self, arm_model: mujoco.MjModel, site: str = 'attachment_site', max_iters: int = 20,
                 pos_thresh: float = 1e-4, ori_thresh: float = 1e-4, damping: float = 1e-12,
                 max_angle_change: float = np.radians(45)):
        self.model = mjx.put_model(arm_model, impl='jax')
        self.site_id = arm_model.site(site).id
        self.site_body = int(arm_model.site_bodyid[self.site_id])
        self.nq = arm_model.nq
        self.max_iters, self.pos_thresh, self.ori_thresh = max_iters, pos_thresh, ori_thresh
        self.damping, self.max_angle_change = damping, max_angle_change
        self._data = mjx.make_data(self.model)

    def _error_and_jacobian(self, q, target_pos, target_quat):
        d = mjx.kinematics(self.model, self._data.replace(qpos=q))
        d = mjx.com_pos(self.model, d)
        site_pos = d.site_xpos[self.site_id]
        site_quat = mat_to_quat(d.site_xmat[self.site_id])
        err = jnp.concatenate([target_pos - site_pos, quat_to_vel(quat_mul(target_quat, quat_conj(site_quat)))])
        jacp, jacr = mjx.jac(self.model, d, site_pos, self.site_body)
        return err, jnp.concatenate([jacp.T, jacr.T])  # (6,), (6, nv)

    def solve(self, target_pos, target_quat, q0):
        """Joint positions reaching (target_pos, target_quat wxyz) for the site, starting from q0."""

        def body(_, carry):
            q, done = carry
            err, jac = self._error_and_jacobian(q, target_pos, target_quat)
            converged = (jnp.linalg.norm(err[:3]) <= self.pos_thresh) & (jnp.linalg.norm(err[3:]) <= self.ori_thresh)
            done = done | converged
            h = jac @ jac.T + self.damping * jnp.eye(6, dtype=jac.dtype)
            dq = jac.T @ jnp.linalg.solve(h, err)
            dq_max = jnp.max(jnp.abs(dq))
            dq = jnp.where(dq_max > self.max_angle_change, dq * (self.max_angle_change / dq_max), dq)
            return jnp.where(done, q, q + dq), done  # hinge joints: integratePos is q + dq

        q, _ = jax.lax.fori_loop(0, self.max_iters, body, (q0, jnp.zeros((), bool)))
        return q
