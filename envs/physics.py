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

Importing this module also replaces MJX-JAX's Newton-solver Hessian update for elliptic cones (OGBench's
manipulation models use Newton + elliptic). MJX 3.17 builds it as J^T C J with C a *dense* nefc x nefc
matrix, filled by one scatter per contact: memory quadratic in the constraint rows (scene: 11,271 rows, 1 GB
per world and solver iteration; 20 worlds ran out of 35 GB) and a trace that grows with the contact slots
(the slow compiles). `_update_gradient_elliptic` computes the same sum, J^T diag(D active) J plus
J_c^T H_c J_c for every cone, with gathers and one einsum per cone size.

Face-clipping contact manifolds (box-box) no longer repeat a point (`_manifold_without_duplicates`).
It runs MJX's line search as a while loop (`_line_search_loop`: the same values, and a batch no longer pays
for all opt.ls_iterations steps). It replaces MJX's plane-capsule collision frame by C MuJoCo's. Both align
the first tangent with the capsule axis, but MJX falls back to a fixed axis whenever the axis' projection on
the plane is shorter than 0.5 (a capsule steeper than 60 degrees), while C (mjc_PlaneCapsule, then
mju_makeFrame) orthogonalises the axis whatever its slope. Pyramidal friction cones depend on the tangents, so the ant's steep lower legs on
the floor got different contact forces (0.2 m/s in one 0.02 s step, docs/parity.md).

It also keeps XLA from fusing forward kinematics across levels of the body tree (`_body_tree_with_barriers`):
for the UR5e + Robotiq chain (16 levels) XLA's loop fusion recomputed every parent pose in every child,
and kinematics took 90% of a physics substep (docs/parity.md, finding 24). And batched, the line search runs
only for worlds whose Newton solve is still going (`_linesearch_of_active_worlds`, finding 25).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_convex as _mjx_collision_convex
from mujoco.mjx._src import collision_driver as _mjx_collision_driver
from mujoco.mjx._src import collision_primitive as _mjx_collision_primitive
from mujoco.mjx._src import forward as _mjx_forward
from mujoco.mjx._src import math as _mjx_math
from mujoco.mjx._src import mesh as _mjx_mesh
from mujoco.mjx._src import scan as _mjx_scan
from mujoco.mjx._src import solver as _mjx_solver
from mujoco.mjx._src import support as _mjx_support
from mujoco.mjx._src.collision_types import GeomInfo as _GeomInfo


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


_mjx_update_gradient = _mjx_solver._update_gradient


def _update_gradient_elliptic(m, d, ctx):
    """MJX's `_update_gradient` (Newton step M^-1 grad with the constraint Hessian) without the dense matrix."""
    if not (m.opt.solver == mjx.SolverType.NEWTON and m.opt.cone == mjx.ConeType.ELLIPTIC):
        return _mjx_update_gradient(m, d, ctx)
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
    jac = d._impl.efc_J
    h = (jac.T * (d._impl.efc_D * ctx.active)) @ jac
    contact = d._impl.contact
    cones = np.asarray(contact.dim) > 1  # static: the contact slots are fixed at make_data
    addr, dim = np.asarray(contact.efc_address)[cones], np.asarray(contact.dim)[cones]
    for c in np.unique(dim):
        idx = np.flatnonzero(dim == c)  # ctx.h is indexed like the cones
        jc = jac[addr[idx][:, None] + np.arange(c)]  # (k, c, nv)
        h = h + jnp.einsum('kia,kib->ab', jc, jnp.einsum('kij,kjb->kib', ctx.h[idx, :c, :c], jc))
    h = _mjx_support.full_m(m, d) + h
    h = (h + h.T) * 0.5  # as MJX: symmetrise before Cholesky
    mgrad = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(h), grad)
    return ctx.replace(grad=grad, Mgrad=mgrad)


_mjx_solver._update_gradient = _update_gradient_elliptic


@_mjx_collision_primitive.collider(ncon=2)
def _plane_capsule(plane, cap):
    """Two plane-capsule contacts (the end spheres) with C MuJoCo's frame: normal, then the capsule axis
    made orthogonal to it."""
    n, axis = plane.mat[:, 2], cap.mat[:, 2]
    b = axis - n * jnp.dot(n, axis)
    b_norm = jnp.linalg.norm(b)
    b = jnp.where(b_norm < mujoco.mjMINVAL, jnp.array([1.0, 0.0, 0.0], b.dtype), b / jnp.maximum(b_norm, mujoco.mjMINVAL))
    frame = jnp.stack([n, b, jnp.cross(n, b)])[None]
    segment = axis * cap.size[1]
    out = []
    for offset in (segment, -segment):
        dist, pos = _mjx_collision_primitive._plane_sphere(n, plane.pos, cap.pos + offset, cap.size[0])
        out.append((dist[None], pos[None], frame))
    return jax.tree.map(lambda *x: jnp.concatenate(x), *out)


_mjx_collision_driver._COLLISION_FUNC[(mjx.GeomType.PLANE, mjx.GeomType.CAPSULE)] = _plane_capsule


def _within_margin(inner, ncon: int):
    """A sphere/capsule-box collider that also reports contacts within the pair's margin, as C MuJoCo does.

    MJX-JAX's convex colliders (`_sphere_convex`, `_capsule_convex`) return dist = 1 (no contact) unless the
    geoms overlap, so a contact with 0 < dist < margin, which C MuJoCo creates and the constraint solver acts
    on, is lost (the ant has margin 0.01 and so do the walls it inherits its defaults to: a leg 6 mm from a
    wall pushed back in C but not in MJX). Colliding the primitive with its radius grown by the margin finds
    exactly the pairs with dist < margin; the true dist is then dist + margin and the contact point, the
    midpoint between the surfaces, moves back by margin / 2 along the normal. The margin is the sum of the
    geoms' margins, as the driver's for geoms without an explicit <pair>; <pair> margins are not handled
    (none of the eight task groups' models has one; in cube and scene every colliding margin is 0, so nothing
    changes there)."""

    def collide(m, d, key, geom):
        g1, g2 = geom.T
        margin = m.geom_margin[g1] + m.geom_margin[g2]  # the driver's includemargin for non-<pair> geoms
        prim = _GeomInfo(d.geom_xpos[g1], d.geom_xmat[g1], m.geom_size[g1].at[:, 0].add(margin))
        box = _mjx_mesh.box(_GeomInfo(d.geom_xpos[g2], d.geom_xmat[g2], m.geom_size[g2]))
        box_axes = jax.tree_util.tree_map(lambda x: None, box).replace(pos=0, mat=0, size=0, face=0, vert=0)
        dist, pos, n = jax.vmap(inner, in_axes=[0, box_axes])(prim, box)
        dist, pos, n = dist.reshape(-1, ncon), pos.reshape(-1, ncon, 3), n.reshape(-1, ncon, 3)
        dist = dist + margin[:, None]
        pos = pos - 0.5 * margin[:, None, None] * n
        frame = jax.vmap(jax.vmap(_mjx_math.make_frame))(n)
        return dist.reshape(-1), pos.reshape(-1, 3), frame.reshape(-1, 3, 3)

    collide.ncon = ncon
    return collide


_mjx_collision_driver._COLLISION_FUNC[(mjx.GeomType.SPHERE, mjx.GeomType.BOX)] = _within_margin(
    _mjx_collision_convex._sphere_convex, 1)
_mjx_collision_driver._COLLISION_FUNC[(mjx.GeomType.CAPSULE, mjx.GeomType.BOX)] = _within_margin(
    _mjx_collision_convex._capsule_convex, 2)


_mjx_create_contact_manifold = _mjx_collision_convex._create_contact_manifold


def _manifold_without_duplicates(*args):
    """MJX's face-clipping contact manifold (box-box and convex-convex face contacts) with repeated points
    made inactive.

    `_create_contact_manifold` picks four points of the clipped polygon with `_manifold_points`, which
    returns the same index more than once when fewer than four points are valid. A pad corner pressing on a
    cube face then gives four identical contacts where C MuJoCo's box-box collider gives one, and four equal
    constraint rows make the soft contact about four times stiffer (docs/parity.md, finding 23). MJX's own
    plane-convex and height-field colliders already zero out such repeats; this does the same here, with
    dist = 1 as MJX marks unused points. It also moves the points from the reference face to the midpoint
    between the surfaces, where C MuJoCo (and MJX's plane-convex collider) put contact points."""
    dist, pos, normal = _mjx_create_contact_manifold(*args)
    same = jnp.all(pos[:, None, :] == pos[None, :, :], axis=-1)
    repeated = jnp.tril(same, k=-1).any(axis=1)  # equal to an earlier point
    clipping_norm = args[2]  # the reference face's normal; the points lie on that face
    n = normal * jnp.sign(normal @ clipping_norm)[:, None]  # the contact normal, turned to the reference side
    pos = pos + 0.5 * dist[:, None] * n  # half the depth along the contact normal: the midpoint, as in C
    return jnp.where(repeated, jnp.ones_like(dist), dist), pos, normal


_mjx_collision_convex._create_contact_manifold = _manifold_without_duplicates


_active_worlds = []  # while _linesearch_of_active_worlds traces MJX's line search: whether the world is still solving


def _line_search_loop(cond_fun, body_fun, init_val, max_iter):
    """MJX's `_while_loop_scan` (the Newton/CG line search, up to opt.ls_iterations steps) as a while loop.

    MJX runs the line search as a `lax.scan` of ls_iterations steps whose body is `lax.cond(not done, step,
    no-op)`, so that it stays reverse-differentiable. Under `vmap` the batched `cond` becomes a `select` that
    evaluates the step every time: every Newton iteration of every world costs all 50 line-search steps of
    OGBench's models, where C MuJoCo needs one to a few. A `while_loop` returns the same values (it stops where
    the scan turns into no-ops), and a batched one runs until the slowest world of the batch is done. Nothing
    here differentiates through the physics. Inside `_linesearch_of_active_worlds` it also stops at once for
    worlds whose Newton solve has already ended."""
    active = _active_worlds[-1] if _active_worlds else True

    def cond(carry):
        it, val = carry
        return active & (it < max_iter) & cond_fun(val)

    def body(carry):
        it, val = carry
        return it + 1, body_fun(val)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), init_val))[1]


_mjx_linesearch = _mjx_solver._linesearch


def _linesearch_of_active_worlds(m, d, ctx):
    """MJX's Newton line search, run only for worlds whose Newton solve is still going.

    Batched, MJX's solver `while_loop` keeps applying its body to the worlds that have converged, until the
    slowest world of the batch is done, and throws those results away. In the body, the line search of a
    converged world works on a search direction of rounding noise, never meets its acceptance test and runs
    all 50 ls_iterations; one such world makes the whole batch's line-search loop run 50 times. In
    cube-single with 16 worlds the line search ran 4.5-10 iterations on average and 50 at most, against
    0.1-0.6 and at most 4 for the same env stepped alone (docs/parity.md, finding 25). `active` is the
    negation of MJX's own stopping test in `solver.solve` (iterations, improvement, gradient), evaluated on
    the state the body receives, so the worlds that are still solving get exactly the values as before."""
    if m.opt.iterations == 1:  # MJX then calls the body once, without its stopping test
        return _mjx_linesearch(m, d, ctx)
    improvement = _mjx_solver._rescale(m, d, ctx.prev_cost - ctx.cost)
    gradient = _mjx_solver._rescale(m, d, _mjx_math.norm(ctx.grad))
    done = ctx.solver_niter >= m.opt.iterations
    done |= improvement < m.opt.tolerance
    done |= gradient < m.opt.tolerance
    _active_worlds.append(~done)
    try:
        return _mjx_linesearch(m, d, ctx)
    finally:
        _active_worlds.pop()


_mjx_solver._linesearch = _linesearch_of_active_worlds
_mjx_while_loop_scan = _mjx_solver._while_loop_scan  # MJX's own, for the equality test and bench/physics_ab.py
_mjx_solver._while_loop_scan = _line_search_loop


_mjx_body_tree = _mjx_scan.body_tree  # MJX's own, for the test and bench/physics_ab.py


def _body_tree_with_barriers(m, f, in_types, out_types, *args, reverse=False):
    """MJX's `scan.body_tree`, with an optimization barrier on the carry of forward kinematics.

    `smooth.kinematics` passes each body's world position and orientation to its children through the body
    tree, one group of bodies per level. XLA fuses these levels into loop fusions that recompute a parent's pose
    in each of its consumers, so the work grows steeply with the depth of the tree. For the manipulation arm
    (16 levels) this made one vmapped `kinematics` of 32 worlds take 294 ms on the CPU, against 1.9 ms with a
    barrier between levels, and it was 90% of a physics substep (279 ms -> 27 ms); results agree to 1e-15.
    Only kinematics gets the barrier: on the ant (4 levels) barriers in every body-tree scan were slower."""
    if getattr(f, '__qualname__', '') == 'kinematics.<locals>.fn':
        inner = f

        def f(carry, *xs):
            return inner(None if carry is None else jax.lax.optimization_barrier(carry), *xs)

    return _mjx_body_tree(m, f, in_types, out_types, *args, reverse=reverse)


_mjx_scan.body_tree = _body_tree_with_barriers
