"""A box broad phase for MJX-JAX's collision driver, exact unless it reports an overflow.

MJX-JAX has no broad phase: every geom pair that passes MuJoCo's filters is collided in every substep. With the
edited manipulation models (gripper meshes and cylinders as boxes, C MuJoCo's 8-point box-box contacts) scene
collides 2,206 pairs into 13,243 contact slots and 39,756 constraint rows per world, where C MuJoCo finds a
handful of contacts; one substep of 4 worlds took 377 ms on a 2-core CPU (docs/parity.md, finding 65). MJX's own
culling (numeric `max_geom_pairs` = K) keeps, per collision-function group, the K pairs whose bounding spheres
are nearest. Around the long boxes of the manipulation models (table, walls, drawer, window) the spheres are
loose: in oracle episodes of scene 341-344 box pairs have overlapping spheres in every substep.

A model marked by `with_box_broadphase(model, K)` is culled by a tighter bound instead: each geom's bounding box
(MuJoCo's geom_aabb, in the geom's frame) and, per pair, the largest separation of the two boxes along their six
face normals. By the separating-axis theorem that is a lower bound on the geoms' distance, so a pair whose bound
exceeds its margin cannot touch. Such pairs are *candidates* otherwise; per group the K pairs with the smallest
bound are collided. When every group has at most K candidates, every pair that can touch is collided as
without culling, and only the order of the contact slots changes. When a group has more, a pair that might touch
was left out: `broadphase_overflow` reports it, the ports carry it in their state, and evaluation and parity stop
with PhysicsOverflowError instead of reporting that physics (as for MuJoCo Warp's buffers).

MJX's own make_condim sizes the groups (min(pairs, K) each) from the `max_geom_pairs` numeric this marker sets.
Planes and height fields are not culled, as in MJX. Models without the marker collide as MJX does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco.mjx._src import collision_driver as _mjx_collision_driver

MARKER = 'vgfm_box_broadphase'  # a numeric whose presence switches the ranking from spheres to boxes
_MJX_PAIRS = 'max_geom_pairs'  # MJX's own numeric: pairs kept per group (make_condim and collision read it)
_mjx_collision = _mjx_collision_driver.collision


def with_box_broadphase(model, pairs: int):
    """The MJX-JAX `model` with MJX's `max_geom_pairs` = `pairs` and the marker of this module, so that each
    collision-function group gets min(its pairs, `pairs`) contact slots culled by the box bound. A model that
    already carries `max_geom_pairs` (locomotion) keeps it and is refused."""
    if pairs < 1:
        raise ValueError(f'box broad phase: pairs per group must be at least 1, got {pairs}')
    if _mjx_collision_driver._numeric(model, _MJX_PAIRS) >= 0:
        raise ValueError(f'the model already has a {_MJX_PAIRS} numeric')
    names, adr, data, name_adr = model.names, list(model.numeric_adr), list(model.numeric_data), list(model.name_numericadr)
    for name, value in ((_MJX_PAIRS, pairs), (MARKER, 1)):
        adr.append(len(data))
        data.append(float(value))
        name_adr.append(len(names))
        names += name.encode() + b'\x00'
    return model.replace(nnumeric=model.nnumeric + 2, numeric_adr=np.asarray(adr, np.int32),
                         numeric_data=np.asarray(data, np.float64), name_numericadr=np.asarray(name_adr, np.int32),
                         names=names)


def pairs_per_group(m) -> int | None:
    """K of a marked model, None for a model culled as MJX does (or not at all)."""
    if _mjx_collision_driver._numeric(m, MARKER) < 0:
        return None
    return _mjx_collision_driver._numeric(m, _MJX_PAIRS)


def box_gap(m, d, g1, g2):
    """Per pair (geom index arrays), a lower bound on the distance of the two geoms: the largest gap between
    their bounding boxes along the boxes' six face normals (negative where the boxes overlap on every one)."""
    aabb = m.geom_aabb
    r1, r2 = d.geom_xmat[g1], d.geom_xmat[g2]  # (k, 3, 3): columns are the box axes in the world
    c1 = d.geom_xpos[g1] + jnp.einsum('kij,kj->ki', r1, aabb[g1, :3])
    c2 = d.geom_xpos[g2] + jnp.einsum('kij,kj->ki', r2, aabb[g2, :3])
    axes = jnp.concatenate([r1, r2], axis=2)  # (k, 3, 6)
    centre = jnp.abs(jnp.einsum('ki,kia->ka', c2 - c1, axes))
    reach1 = jnp.einsum('kj,kja->ka', aabb[g1, 3:], jnp.abs(jnp.einsum('kij,kia->kja', r1, axes)))
    reach2 = jnp.einsum('kj,kja->ka', aabb[g2, 3:], jnp.abs(jnp.einsum('kij,kia->kja', r2, axes)))
    return jnp.max(centre - reach1 - reach2, axis=1)


def _culled(key, contact, k: int) -> bool:
    return contact.geom.shape[0] > k and not set(key.types) & _mjx_collision_driver._GEOM_NO_BROADPHASE


def culled_groups(m, d) -> list[str]:
    """Names ('BOX-BOX condim 3', ...) of the collision-function groups a marked model culls, in the order of
    `candidate_counts`."""
    k = pairs_per_group(m)
    if k is None:
        return []
    return [f"{'-'.join(t.name.removeprefix('mjGEOM_') for t in map(mujoco.mjtGeom, key.types))} condim {key.condim}"
            for key, contact in _mjx_collision_driver._contact_groups(m, d).items() if _culled(key, contact, k)]


def candidate_counts(m, d):
    """Per culled group of a marked model (`culled_groups`), the pairs within their margin by the box bound:
    the pairs that may touch in a substep that collides the state `d`."""
    k = pairs_per_group(m)
    counts = []
    for key, contact in _mjx_collision_driver._contact_groups(m, d).items() if k is not None else ():
        if _culled(key, contact, k):
            gap = box_gap(m, d, contact.geom[:, 0], contact.geom[:, 1])
            counts.append(jnp.sum(gap <= contact.includemargin))
    return jnp.stack(counts) if counts else jnp.zeros((0,), jnp.int32)


def broadphase_overflow(m, d):
    """True where some culled group of a marked model has more than K pairs within reach by the box bound (the
    pairs `collision` collides were then not all that may touch); False for unmarked models."""
    k = pairs_per_group(m)
    return jnp.zeros((), bool) if k is None else jnp.any(candidate_counts(m, d) > k)


def collision(m, d):
    """MJX's collision driver; for a marked model its culling ranks pairs by `box_gap` instead of spheres.
    The rest (groups, repeats, concatenation by condim, max_contact_points) is MJX 3.17's."""
    k = pairs_per_group(m)
    if k is None or d._impl.ncon == 0:
        return _mjx_collision(m, d)
    max_contact_points = _mjx_collision_driver._numeric(m, 'max_contact_points')
    groups = _mjx_collision_driver._contact_groups(m, d)
    for key, contact in groups.items():
        if _culled(key, contact, k):
            gap = box_gap(m, d, contact.geom[:, 0], contact.geom[:, 1])
            _, idx = jax.lax.top_k(-gap, k=k)
            contact = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], contact)
        func = _mjx_collision_driver._COLLISION_FUNC[key.types]
        dist, pos, frame = func(m, d, key, contact.geom)
        if func.ncon > 1:
            contact = jax.tree_util.tree_map(lambda x, r=func.ncon: jnp.repeat(x, r, axis=0), contact)
        groups[key] = contact.replace(dist=dist, pos=pos, frame=frame)
    condim_groups = {}
    for key, contact in groups.items():
        condim_groups.setdefault(key.condim, []).append(contact)
    if max_contact_points > -1:
        for key, contacts in condim_groups.items():
            contact = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *contacts)
            if contact.geom.shape[0] > max_contact_points:
                _, idx = jax.lax.top_k(-contact.dist, k=max_contact_points)
                contact = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], contact)
            condim_groups[key] = [contact]
    contacts = sum([condim_groups[c] for c in sorted(condim_groups)], [])
    contact = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *contacts)
    return d.tree_replace({'_impl.contact': contact})


_mjx_collision_driver.collision = collision
