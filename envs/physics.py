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

Box-box contacts are C MuJoCo's (`box_box_c`, mjc_BoxBox's rules in JAX: up to 8 face-clipping points or one
edge-edge point, C's face preference; MJX's own keeps at most 4 and picks edges differently, which gave stacked
cubes another contact set in 328 of 865 states, docs/parity.md finding 49); so are plane-box contacts
(`plane_box_c`: every corner below the centre within the margin, where MJX's kept only corners within 1 mm of the
deepest), and quaternions are normalised by C's rule (`_normalize_quaternions_as_c`), without which a cube resting
exactly on the table touched it in MJX and not in C. MJX's face-clipping manifold,
still used for convex-convex pairs, no longer repeats a point (`_manifold_without_duplicates`).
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

from envs import broadphase  # noqa: F401  (MJX's collision driver with the box broad phase for marked models)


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


def _pair_margin(m, g1, g2):
    """The collision driver's includemargin for geoms without an explicit <pair>: the sum of their margins."""
    return m.geom_margin[g1] + m.geom_margin[g2]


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
        margin = _pair_margin(m, g1, g2)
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


# C MuJoCo's box-box collider (mjc_BoxBox, checked against 4.0.1 in tests/test_envs_physics.py), in JAX.
# Tolerances in float64 / float32, as C's double / single builds.
_BOXBOX_EPS = {'float64': {'sep': 1e-13, 'par': 1e-16, 'sgn': 1e-9, 'dup': 1e-14},
               'float32': {'sep': 1e-6, 'par': 1e-7, 'sgn': 1e-5, 'dup': 1e-10}}
_BOXBOX_EDGEBIAS = 1e-6
BOXBOX_MAXCON = 8  # a box face (4 corners) clipped by the 4 side planes of another face keeps at most 8


def _clip_half_plane(poly, n, coord: int, sign: float, limit):
    """Sutherland-Hodgman: the polygon poly[:n] (cyclic, slots (K, 3), z carried along) cut to
    sign * v[coord] <= limit. Returns the new slots and count; order is C's (each vertex if inside, then the
    crossing of its outgoing edge)."""
    k = poly.shape[0]
    idx = jnp.arange(k)
    valid = idx < n
    nxt = jnp.where(idx + 1 >= n, 0, idx + 1)
    q = poly[nxt]
    dp = sign * poly[:, coord] - limit
    dq = sign * q[:, coord] - limit
    emit_p = valid & (dp <= 0)
    emit_x = valid & (((dp < 0) & (dq > 0)) | ((dp > 0) & (dq < 0)))
    t = dp / jnp.where(emit_x, dp - dq, 1.0)
    cross = poly + t[:, None] * (q - poly)
    cand = jnp.stack([poly, cross], axis=1).reshape(2 * k, 3)  # p_0, x_0, p_1, x_1, ...
    keep = jnp.stack([emit_p, emit_x], axis=1).reshape(2 * k)
    slot = jnp.where(keep, jnp.cumsum(keep) - 1, 2 * k)  # compacted position; dropped ones go past the end
    out = jnp.zeros((2 * k + 1, 3), poly.dtype).at[slot].set(cand)[:k]
    return out, jnp.minimum(keep.sum(), k)


def _box_box_face(code, rot, pos21, pos12, mat1, pos1, size1, mat2, pos2, size2, margin, dup_eps):
    """Contacts of the face case with face `code` (0-2: a face of box 1, 3-5: of box 2; traced, so only the
    winning face is computed) as the reference: the incident box's most opposed face clipped to the reference
    face, corners within the margin kept."""
    ref1 = code < 3
    a = code % 3
    sizeref, sizeinc = jnp.where(ref1, size1, size2), jnp.where(ref1, size2, size1)
    posref, matref = jnp.where(ref1, pos1, pos2), jnp.where(ref1, mat1, mat2)
    posoi = jnp.where(ref1, pos21, pos12)
    rinc = jnp.where(ref1, rot, rot.T)  # rinc[r, c]: component r of incident axis c, in the reference frame
    sgn = jnp.where(posoi[a] >= 0, 1.0, -1.0)
    binc = jnp.argmax(jnp.abs(rinc[a]))  # the first of equal ones, as C's strict comparison
    tinc = jnp.where(sgn * rinc[a, binc] > 0, -1.0, 1.0)
    bu, bv = (binc + 1) % 3, (binc + 2) % 3
    ax, ay = (a + 1) % 3, (a + 2) % 3
    rows = jnp.stack([ax, ay, a])
    cx = posoi[rows] + tinc * sizeinc[binc] * rinc[rows, binc]
    du, dv = sizeinc[bu] * rinc[rows, bu], sizeinc[bv] * rinc[rows, bv]
    cx = cx.at[2].set(sgn * cx[2] - sizeref[a])
    du, dv = du.at[2].multiply(sgn), dv.at[2].multiply(sgn)
    signs = jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    poly = jnp.zeros((BOXBOX_MAXCON, 3), rot.dtype).at[:4].set(
        cx + signs[:, :1] * du + signs[:, 1:] * dv)
    n = jnp.asarray(4)
    for coord, sign, limit in ((0, 1.0, sizeref[ax]), (0, -1.0, sizeref[ax]), (1, 1.0, sizeref[ay]),
                               (1, -1.0, sizeref[ay])):
        poly, n = _clip_half_plane(poly, n, coord, sign, limit)
    # accept vertices in the margin band, skipping near-repeats of an accepted one (clipping at corners)
    dupe2 = dup_eps * (sizeref[ax] ** 2 + sizeref[ay] ** 2)
    accepted = jnp.zeros(BOXBOX_MAXCON, bool)
    for k in range(BOXBOX_MAXCON):
        near = jnp.sum((poly[:k, :2] - poly[k, :2]) ** 2, axis=1) < dupe2
        ok = (k < n) & (poly[k, 2] <= margin) & ~jnp.any(near & accepted[:k])
        accepted = accepted.at[k].set(ok)
    order = jnp.argsort(~accepted, stable=True)  # accepted first, in their order
    poly, accepted = poly[order], accepted[order]
    nsign = jnp.where(ref1, sgn, -sgn)
    normal = nsign * matref[:, a]
    posc = jnp.zeros((BOXBOX_MAXCON, 3), rot.dtype)
    posc = posc.at[:, ax].set(poly[:, 0]).at[:, ay].set(poly[:, 1]).at[:, a].set(sgn * (sizeref[a] + 0.5 * poly[:, 2]))
    pos = posc @ matref.T + posref
    dist = jnp.where(accepted, poly[:, 2], 1.0)
    return dist, pos, jnp.broadcast_to(normal, (BOXBOX_MAXCON, 3))


def _box_box_edge(i, j, axis, rot, pos21, mat1, pos1, size1, size2, sgn_eps):
    """The contact of the edge case with box 1's axis i crossed with box 2's axis j (traced, so only the
    winning pair is computed; `axis` is their unit cross product in box 1's frame): the midpoint of the
    closest points of the two supporting edges, its depth along the axis."""
    i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
    axis = jnp.where(axis @ pos21 < 0, -axis, axis)  # from box 1 towards box 2
    a2 = rot.T @ axis
    # a near-zero component leaves the supporting edge ambiguous: try both signs (one per box at most)
    amb1 = jnp.where(jnp.abs(axis[i1]) < sgn_eps, i1, jnp.where(jnp.abs(axis[i2]) < sgn_eps, i2, -1))
    amb2 = jnp.where(jnp.abs(a2[j1]) < sgn_eps, j1, jnp.where(jnp.abs(a2[j2]) < sgn_eps, j2, -1))
    d2 = rot[:, j]
    b = d2[i]
    denom = 1 - b * b
    best = []
    for v1 in (0, 1):
        for v2 in (0, 1):
            c1 = jnp.zeros(3, rot.dtype).at[i1].set(jnp.where(axis[i1] >= 0, size1[i1], -size1[i1]))
            c1 = c1.at[i2].set(jnp.where(axis[i2] >= 0, size1[i2], -size1[i2]))
            if v1:
                c1 = jnp.where(jnp.arange(3) == amb1, -c1, c1)
            cc = jnp.zeros(3, rot.dtype).at[j1].set(jnp.where(a2[j1] >= 0, -size2[j1], size2[j1]))
            cc = cc.at[j2].set(jnp.where(a2[j2] >= 0, -size2[j2], size2[j2]))
            if v2:
                cc = jnp.where(jnp.arange(3) == amb2, -cc, cc)
            c2 = rot @ cc + pos21
            e = c2 - c1
            d1e, d2e = e[i], d2 @ e
            s = jnp.where(denom < mujoco.mjMINVAL, 0.0, (d1e - b * d2e) / jnp.where(denom < mujoco.mjMINVAL, 1.0, denom))
            s = jnp.clip(s, -size1[i], size1[i])
            t = jnp.clip(b * s - d2e, -size2[j], size2[j])
            s = jnp.clip(d1e + b * t, -size1[i], size1[i])
            p1 = c1.at[i].add(s)
            p2 = c2 + t * d2
            tried = ((amb1 >= 0) | (v1 == 0)) & ((amb2 >= 0) | (v2 == 0))
            best.append((jnp.where(tried, jnp.sum((p2 - p1) ** 2), jnp.inf), p1, p2))
    k = jnp.argmin(jnp.stack([g for g, _, _ in best]))  # the first of equal ones, as C's strict comparison
    w1, w2 = jnp.stack([p for _, p, _ in best])[k], jnp.stack([p for _, _, p in best])[k]
    dist = (w2 - w1) @ axis
    return dist, mat1 @ (0.5 * (w1 + w2)) + pos1, mat1 @ axis


def box_box_c(pos1, mat1, size1, pos2, mat2, size2, margin):
    """Contacts between two boxes as C MuJoCo's mjc_BoxBox makes them: (BOXBOX_MAXCON,) dist (1 where
    unused), (.., 3) pos and normal (from box 1 to box 2).

    Stage 1 is the separating-axis test over the 6 face normals and the 9 edge crossings. An edge axis
    wins only if it beats the best face by a small relative bias, and it is replaced by the face when they
    are within 8 degrees and 5% of depth. An edge win gives one contact (closest points of the two edges);
    a face win clips the other box's most opposed face to the reference face and keeps every corner within
    the margin: up to 8 contacts where MJX's own box_box keeps 4 (or 1 for edges), so stacked cubes got a
    different contact set in 328 of 865 states (docs/parity.md, finding 49)."""
    eps = _BOXBOX_EPS['float64' if pos1.dtype == jnp.float64 else 'float32']
    rot = mat1.T @ mat2  # columns: box 2's axes in box 1's frame
    rotabs = jnp.abs(rot)
    pos21, pos12 = mat1.T @ (pos2 - pos1), mat2.T @ (pos1 - pos2)
    septol = margin + eps['sep'] * (size1.sum() + size2.sum())
    face_sep = jnp.concatenate([jnp.abs(pos21) - size1 - rotabs @ size2, jnp.abs(pos12) - size2 - rotabs.T @ size1])
    separated = jnp.any(face_sep > septol)
    code_face = jnp.argmax(face_sep)
    sep_face = face_sep[code_face]
    code, sep_best = code_face, sep_face
    for i in range(3):  # edge axes in C's order, each against the best so far
        for j in range(3):
            i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
            ax1, ax2 = -rot[i2, j], rot[i1, j]
            norm2 = ax1 * ax1 + ax2 * ax2
            usable = norm2 >= eps['par']
            inv = 1 / jnp.sqrt(jnp.where(usable, norm2, 1.0))
            ax1, ax2 = ax1 * inv, ax2 * inv
            radius1 = size1[i1] * jnp.abs(ax1) + size1[i2] * jnp.abs(ax2)
            radius2 = (size2[j1] * jnp.abs(ax1 * rot[i1, j1] + ax2 * rot[i2, j1])
                       + size2[j2] * jnp.abs(ax1 * rot[i1, j2] + ax2 * rot[i2, j2]))
            sep = jnp.abs(ax1 * pos21[i1] + ax2 * pos21[i2]) - radius1 - radius2
            separated |= usable & (sep > septol)
            wins = usable & (sep - _BOXBOX_EDGEBIAS * jnp.abs(sep) > sep_best) & (sep > sep_face)
            code, sep_best = jnp.where(wins, 6 + 3 * i + j, code), jnp.where(wins, sep, sep_best)
    # an edge axis within ~8 degrees of the best face axis and not 5% deeper gives way to the face
    ei, ej = (code - 6) // 3, (code - 6) % 3
    e_axis = jnp.zeros(3, rot.dtype)
    e_axis = e_axis.at[(ei + 1) % 3].set(-rot[(ei + 2) % 3, ej]).at[(ei + 2) % 3].set(rot[(ei + 1) % 3, ej])
    e_axis = e_axis / jnp.maximum(jnp.linalg.norm(e_axis), mujoco.mjMINVAL)
    face_axis = jnp.where(code_face < 3, jnp.eye(3, dtype=rot.dtype)[code_face % 3], rot[:, code_face % 3])
    face_dot = jnp.abs(e_axis @ face_axis)
    to_face = (code >= 6) & (face_dot > 0.99) & (sep_best < sep_face + 0.05 * jnp.abs(sep_face) + mujoco.mjMINVAL)
    code = jnp.where(to_face, code_face, code)

    face = _box_box_face(jnp.minimum(code, 5), rot, pos21, pos12, mat1, pos1, size1, mat2, pos2, size2, margin,
                         eps['dup'])
    edge_dist, edge_pos, edge_normal = _box_box_edge(jnp.maximum(ei, 0), ej, e_axis, rot, pos21, mat1, pos1, size1,
                                                     size2, eps['sgn'])
    edge = (jnp.full(BOXBOX_MAXCON, 1.0, rot.dtype).at[0].set(jnp.where(edge_dist > septol, 1.0, edge_dist)),
            jnp.broadcast_to(edge_pos, (BOXBOX_MAXCON, 3)), jnp.broadcast_to(edge_normal, (BOXBOX_MAXCON, 3)))
    dist, pos, normal = (jnp.where(code >= 6, e, f) for e, f in zip(edge, face))
    return jnp.where(separated, 1.0, dist), pos, normal


def _box_box_collider(m, d, key, geom):
    """box_box_c for every box pair of one collision-driver group, with the driver's margin."""
    g1, g2 = geom.T
    margin = _pair_margin(m, g1, g2)
    dist, pos, n = jax.vmap(box_box_c)(d.geom_xpos[g1], d.geom_xmat[g1], m.geom_size[g1],
                                       d.geom_xpos[g2], d.geom_xmat[g2], m.geom_size[g2], margin)
    frame = jax.vmap(jax.vmap(_mjx_math.make_frame))(n)
    return dist.reshape(-1), pos.reshape(-1, 3), frame.reshape(-1, 3, 3)


_box_box_collider.ncon = BOXBOX_MAXCON
_mjx_collision_driver._COLLISION_FUNC[(mjx.GeomType.BOX, mjx.GeomType.BOX)] = _box_box_collider


def plane_box_c(plane_pos, plane_mat, pos, mat, size, margin):
    """Plane-box contacts as C MuJoCo's mjc_PlaneBox makes them: the box's corners on the plane's side of
    its centre and within the margin, the first 4 in corner order, each at the midpoint between corner and
    plane. MJX's plane_convex keeps only corners within 1 mm of the deepest, so a cube pressed tilted into
    the table lost its shallower corners (docs/parity.md, finding 49). Returns (4,) dist (1 where unused),
    (4, 3) pos."""
    norm = plane_mat[:, 2]
    dist = (pos - plane_pos) @ norm
    signs = jnp.array([[1.0 if i & 1 else -1.0, 1.0 if i & 2 else -1.0, 1.0 if i & 4 else -1.0] for i in range(8)])
    corners = (signs * size) @ mat.T  # relative to the box centre
    ldist = corners @ norm
    keep = (dist + ldist <= margin) & (ldist <= 0)
    slot = jnp.where(keep, jnp.cumsum(keep) - 1, 8)
    first = [jnp.argmax(slot == k) for k in range(4)]  # the corner filling contact slot k
    used = jnp.array([jnp.any(slot == k) for k in range(4)])
    depth = jnp.where(used, dist + ldist[jnp.stack(first)], 1.0)
    points = pos + corners[jnp.stack(first)] - 0.5 * depth[:, None] * norm
    return depth, points


def _plane_box_collider(m, d, key, geom):
    """plane_box_c for every plane-box pair of one collision-driver group, with the driver's margin."""
    g1, g2 = geom.T
    margin = _pair_margin(m, g1, g2)
    dist, pos = jax.vmap(plane_box_c)(d.geom_xpos[g1], d.geom_xmat[g1], d.geom_xpos[g2], d.geom_xmat[g2],
                                      m.geom_size[g2], margin)
    frame = jax.vmap(_mjx_math.make_frame)(d.geom_xmat[g1][:, :, 2])
    frame = jnp.repeat(frame, 4, axis=0)
    return dist.reshape(-1), pos.reshape(-1, 3), frame


_plane_box_collider.ncon = 4
_mjx_collision_driver._COLLISION_FUNC[(mjx.GeomType.PLANE, mjx.GeomType.BOX)] = _plane_box_collider


_mjx_normalize = _mjx_math.normalize


def _normalize_quaternions_as_c(x, axis=None):
    """MJX's normalize, except for a single quaternion, which gets C MuJoCo's mju_normalize4: left as it is
    when its norm is within mjMINVAL of 1, else multiplied by 1 / norm. MJX always divided, so a free body's
    rotation matrix differed from C's in the last bit (a cube's zz entry 1 + 2e-16 where C has 1 - 1e-16), and
    a cube resting exactly on the table at a reset touched it in MJX (dist -3e-18) but not in C. Used by
    forward kinematics (free and ball joints) and quaternion integration, as mju_normalize4 is in C."""
    if axis is not None or x.ndim != 1 or x.shape[0] != 4:
        return _mjx_normalize(x, axis=axis)
    norm = jnp.sqrt((x[0] * x[0] + x[1] * x[1]) + (x[2] * x[2] + x[3] * x[3]))
    unit = jnp.array([1.0, 0.0, 0.0, 0.0], x.dtype)
    scaled = x * (1 / jnp.where(norm < mujoco.mjMINVAL, 1.0, norm))
    return jnp.where(norm < mujoco.mjMINVAL, unit, jnp.where(jnp.abs(norm - 1) > mujoco.mjMINVAL, scaled, x))


_mjx_math.normalize = _normalize_quaternions_as_c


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
