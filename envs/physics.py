"""MJX physics step that matches C MuJoCo's `implicitfast` for force-limited actuators.

C MuJoCo (checked: 4.0.1) leaves out the velocity derivative of an actuator whose force is clamped at its
forcerange when it builds the implicit damping matrix; MJX-JAX 3.17 keeps it. With OGBench's stiff arm
servos (kp 4500, kd 400, forcerange +-150 / +-28), which saturate on most steps, this alone moved one 2 ms
substep by up to 0.6 rad/s. `step` below runs `mjx.forward`, then the implicit velocity update with the
clamp-aware derivative. From identical states it matches `mj_step` to 1e-13 (float64) while the gripper's
tendon actuator is saturated; with that actuator unsaturated, the driver joints still differ by up to
0.05 rad/s per substep, a cause not yet found (docs/parity.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx
from mujoco.mjx._src import forward as _mjx_forward  # _advance: MJX's own position/velocity/time update


def implicit_damping(m, d):
    """d qfrc / d qvel as C MuJoCo's implicitfast builds it: affine-bias and affine-gain actuator terms of
    unclamped actuators, joint damping and tendon damping (no Coriolis terms)."""
    lo, hi = m.actuator_forcerange[:, 0], m.actuator_forcerange[:, 1]
    clamped = m.actuator_forcelimited & ((d.actuator_force <= lo) | (d.actuator_force >= hi))
    bias_vel = m.actuator_biasprm[:, 2] * (m.actuator_biastype == mjx.BiasType.AFFINE)
    gain_vel = m.actuator_gainprm[:, 2] * (m.actuator_gaintype == mjx.GainType.AFFINE)
    ctrl = jnp.where(m.actuator_dyntype != mjx.DynType.NONE, d.act[m.actuator_actadr] if m.na else d.ctrl, d.ctrl)
    vel = jnp.where(clamped, 0.0, bias_vel + gain_vel * ctrl)
    moment = d._impl.actuator_moment
    qderiv = moment.T @ (vel[:, None] * moment) - jnp.diag(m.dof_damping)
    if m.ntendon:
        ten_j = d._impl.ten_J
        qderiv = qderiv - ten_j.T @ (m.tendon_damping[:, None] * ten_j)
    return qderiv


def step(m, d):
    """One physics step: forward dynamics, then C MuJoCo's implicitfast update."""
    d = mjx.forward(m, d)
    qm = d._impl.M - m.opt.timestep * implicit_damping(m, d)
    factor = jax.scipy.linalg.cho_factor(qm)
    qacc = jax.scipy.linalg.cho_solve(factor, d.qfrc_smooth + d.qfrc_constraint)
    return _mjx_forward._advance(m, d, d.act_dot, qacc)
