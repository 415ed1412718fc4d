"""MJX physics step that matches C MuJoCo's `implicitfast` for OGBench's actuators.

MJX-JAX 3.17's implicitfast builds the actuator part of the implicit damping matrix as
moment^T diag(dforce/dvel) moment. C MuJoCo (checked: 4.0.1) builds it differently in two ways, both found
by matching single steps from identical states:
- it leaves out actuators whose force is clamped at its forcerange. OGBench's stiff arm servos (kp 4500,
  kd 400, forcerange +-150 / +-28) saturate on most steps, and this alone moved one 2 ms substep by up to
  0.6 rad/s;
- it keeps only the diagonal, sum_a dforce_a/dvel * moment_a,i^2. The gripper's tendon actuator acts on two
  driver joints with moment 0.5 each, and its cross terms moved them by 0.05 rad/s per substep.
`step` runs `mjx.forward`, then the implicit velocity update with that damping. From identical states it
matches `mj_step` to 1e-13 in float64, for saturated and unsaturated servos and gripper (tests/test_envs_physics.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx
from mujoco.mjx._src import forward as _mjx_forward  # _advance: MJX's own position/velocity/time update


def implicit_damping(m, d):
    """d qfrc / d qvel as C MuJoCo's implicitfast builds it: the diagonal of the affine-bias and affine-gain
    terms of unclamped actuators, joint damping, and tendon damping as MJX has it (no Coriolis terms; tendon
    damping is 0 in OGBench's manipulation models, so its form is unchecked)."""
    lo, hi = m.actuator_forcerange[:, 0], m.actuator_forcerange[:, 1]
    clamped = m.actuator_forcelimited & ((d.actuator_force <= lo) | (d.actuator_force >= hi))
    bias_vel = m.actuator_biasprm[:, 2] * (m.actuator_biastype == mjx.BiasType.AFFINE)
    gain_vel = m.actuator_gainprm[:, 2] * (m.actuator_gaintype == mjx.GainType.AFFINE)
    ctrl = jnp.where(m.actuator_dyntype != mjx.DynType.NONE, d.act[m.actuator_actadr] if m.na else d.ctrl, d.ctrl)
    vel = jnp.where(clamped, 0.0, bias_vel + gain_vel * ctrl)
    moment = d._impl.actuator_moment
    qderiv = jnp.diag(jnp.sum(vel[:, None] * moment**2, axis=0) - m.dof_damping)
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
