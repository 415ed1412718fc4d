"""The edits MJX's JAX backend needs in OGBench's manipulation models, made in place on a compiled MjModel.

Imports only MuJoCo and NumPy, so OGBench's own CPU environments can run with the same edits (the CPU reference
backend's `model_edits`). C MuJoCo with and without them tells what the edits change apart from what MJX's
colliders and solver change (docs/parity.md finding 30). The third JAX change, excluding fixture pairs that
never touch, is MJX-only (C MuJoCo's broad phase never pairs them) and lives in envs.manipspace.
"""

from __future__ import annotations

import hashlib
import itertools

import mujoco
import numpy as np

CYLINDERS_TO_BOXES = 'cylinders_to_boxes'
GRIPPER_MESHES_OFF = 'gripper_meshes_off'
GRIPPER_MESHES_TO_BOXES = 'gripper_meshes_to_boxes'
GRIPPER_MESHES_TO_SLAB_BOXES = 'gripper_meshes_to_slab_boxes'
GRIPPER_MESHES_TO_FITTED_SLAB_BOXES = 'gripper_meshes_to_fitted_slab_boxes'
EDITS = (CYLINDERS_TO_BOXES, GRIPPER_MESHES_OFF, GRIPPER_MESHES_TO_BOXES, GRIPPER_MESHES_TO_SLAB_BOXES,
         GRIPPER_MESHES_TO_FITTED_SLAB_BOXES)
GRIPPER_EDITS = (GRIPPER_MESHES_OFF, GRIPPER_MESHES_TO_BOXES, GRIPPER_MESHES_TO_SLAB_BOXES,
                 GRIPPER_MESHES_TO_FITTED_SLAB_BOXES)  # one at most
SLAB_CUTS = 48  # candidate cut planes per axis and part of a link's hull
TIP_CUTS = 24  # candidate cut planes along a fingertip
TIP_TURNS = np.radians(np.arange(-40.0, 41.0, 2.0))  # candidate turns of a fingertip box about the pads' width axis
JAX_EDITS = (CYLINDERS_TO_BOXES, GRIPPER_MESHES_TO_FITTED_SLAB_BOXES)  # impl='jax' (envs.manipspace.MJX_MODEL_CHANGES)
# Not model edits: the MJX-JAX pieces envs.physics replaces by C MuJoCo's rules since docs/parity.md finding 49
# (box-box and plane-box contacts, quaternion normalisation). Recorded with the edits, so that closed loops run
# with MJX's own colliders are not pooled with later ones (envs.parity_record) and show as an earlier model.
JAX_C_RULES = ('c_box_box', 'c_plane_box', 'c_quaternion_normalize')


def recorded(impl: str) -> list[str]:
    """The edits a manipulation port on `impl` uses now, as envs.parity records them (`mjx_model_edits`): the
    JAX model's and envs.physics' C rules (JAX_C_RULES), or none for MuJoCo Warp, which collides OGBench's meshes
    and cylinders with its own pipeline."""
    return list(JAX_EDITS) + list(JAX_C_RULES) if impl == 'jax' else []


def apply(m: mujoco.MjModel, edits=JAX_EDITS, keep_meshes=()) -> mujoco.MjModel:
    """Edit m in place (and return it). `keep_meshes` names gripper bodies (e.g. 'base', 'left_spring_link') whose
    meshes the gripper edits leave as OGBench has them: a diagnostic model for C MuJoCo only (MJX-JAX cannot
    collide them), to tell which link's boxes move the cubes differently (bench/oracle_one_step.py --keep-meshes).

    cylinders_to_boxes: every colliding cylinder (r, half-length h) becomes a box of half-sizes (r, r, h) (MJX-JAX
    has no cylinder-mesh/cylinder-box collisions).

    gripper_meshes_to_boxes: convex-mesh collisions dominate MJX's cost, so each colliding mesh geom of the
    Robotiq 2F-85 (the pads are boxes already) becomes the bounding box of its vertices in the geom frame (the
    mesh's principal frame). The box contains the mesh's convex hull, the shape C MuJoCo collides. The boxes
    collide only with the geoms outside the robot that collided with the meshes (cubes, floor, scene fixtures):
    boxes overlap where the hulls do not (driver and spring link, for one), and in OGBench's own rollouts the
    meshes touch nothing of the robot (docs/parity.md finding 31). One contype bit that no geom uses does this:
    the boxes take it as their only contype (conaffinity 0), and their partners add it to their conaffinity.

    gripper_meshes_to_slab_boxes (impl='jax' from finding 34 to 49): the same, but each mesh becomes several
    boxes that together contain its hull and follow it more closely (hull_boxes: greedy cuts of the hull). The
    frame is the mesh's principal frame or its body's frame, whichever gives less volume, except for the
    followers (the fingertips), whose boxes are aligned with the pads they carry, so that they cannot reach past
    the pads' grasp faces. A compiled MjModel cannot gain geoms, so the extra boxes take over visual-only geoms
    (MJX renders nothing): each link's own one, and for a follower also its pads' two: two boxes per link, four
    per follower.

    gripper_meshes_to_fitted_slab_boxes (what impl='jax' uses since finding 50): the same, except for the followers.
    Their slab boxes reached up to 4.2 mm past the hull's tapered tip and touched cubes that OGBench's meshes do not
    touch, mostly the lower cube of a stack as the pads slide down the upper one. Now a follower's boxes need to
    cover only the part of its hull outside its pads (solid there anyway), each may turn about the pads' width
    axis to follow the taper, and the cuts along the finger and the turns are chosen to make the largest reach past
    hull and pads, over the pads' span and beyond the tip, smallest (fingertip_boxes). No box reaches past the
    hull's front towards the grasp faces.

    gripper_meshes_off (impl='jax' before finding 31, kept for the ablation): those meshes stop colliding at all,
    which made cube-double task 4 far easier than in OGBench (finding 30)."""
    unknown = set(edits) - set(EDITS)
    if unknown:
        raise ValueError(f'unknown model edits {sorted(unknown)}; known: {list(EDITS)}')
    if len(set(edits) & set(GRIPPER_EDITS)) > 1:
        raise ValueError(f'at most one of {list(GRIPPER_EDITS)}, got {sorted(set(edits) & set(GRIPPER_EDITS))}')
    # the colliding gripper meshes the gripper edits change, by geom, with their bodies' names in the gripper
    gripper_meshes = {g: m.body(m.geom_bodyid[g]).name.split('/')[-1] for g in range(m.ngeom)
                      if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and 'robotiq' in m.body(m.geom_bodyid[g]).name
                      and (m.geom_contype[g] or m.geom_conaffinity[g])}
    unknown_bodies = set(keep_meshes) - set(gripper_meshes.values())
    if unknown_bodies:
        raise ValueError(f'keep_meshes {sorted(unknown_bodies)} are not gripper bodies with meshes; '
                         f'those are {sorted(set(gripper_meshes.values()))}')
    boxed = []
    if GRIPPER_MESHES_TO_SLAB_BOXES in edits or GRIPPER_MESHES_TO_FITTED_SLAB_BOXES in edits:
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)  # body poses, for the pads' frames and boxes on welded bodies (geom edits keep them)
        spare = _spare_geoms(m)
    for g in range(m.ngeom):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER and CYLINDERS_TO_BOXES in edits:
            r, h = m.geom_size[g, 0], m.geom_size[g, 1]
            m.geom_type[g] = mujoco.mjtGeom.mjGEOM_BOX
            m.geom_size[g] = (r, r, h)
            m.geom_rbound[g] = np.sqrt(2 * r * r + h * h)
            m.geom_aabb[g] = (0, 0, 0, r, r, h)
        elif g in gripper_meshes and gripper_meshes[g] not in keep_meshes:
            if GRIPPER_MESHES_OFF in edits:
                m.geom_contype[g] = 0
                m.geom_conaffinity[g] = 0
            elif GRIPPER_MESHES_TO_BOXES in edits:
                vert = mesh_vertices(m, m.geom_dataid[g])
                boxed += _mesh_to_boxes(m, g, [g], [(vert.min(axis=0), vert.max(axis=0))], _geom_rotation(m, g))
            elif GRIPPER_MESHES_TO_SLAB_BOXES in edits or GRIPPER_MESHES_TO_FITTED_SLAB_BOXES in edits:
                body = m.geom_bodyid[g]
                targets = [g] + spare[body]
                vert = hull_vertices(m, m.geom_dataid[g]) @ _geom_rotation(m, g).T + m.geom_pos[g]  # body frame
                pads = _pads(m, d, body)
                if pads and GRIPPER_MESHES_TO_FITTED_SLAB_BOXES in edits:
                    frame = pads[0][0]
                    boxes = fingertip_boxes(vert @ frame, [(frame.T @ c, h) for _, c, h in pads], len(targets))
                else:
                    frames = [pads[0][0]] if pads else [_geom_rotation(m, g), np.eye(3)]
                    boxes, frame = min(((hull_boxes(vert @ r, len(targets)), r) for r in frames),
                                       key=lambda bf: sum(np.prod(hi - lo) for lo, hi in bf[0]))
                spare[body] = targets[len(boxes):]
                boxed += _mesh_to_boxes(m, g, targets[:len(boxes)], boxes, frame, body_poses=d)
    if boxed:
        _collide_outside_robot(m, boxed)
    if any(m.geom_bodyid[g] >= 0 and g not in _bvh_geoms(m, m.geom_bodyid[g]) for g in boxed):
        # C MuJoCo's mid phase collides only the geoms its compile-time BVH lists, which leaves out the visual geoms
        # that became boxes; without it C MuJoCo tries every geom pair of two bodies (the same contacts, more
        # slowly). MJX ignores the flag.
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    return m


def _bvh_geoms(m: mujoco.MjModel, body: int) -> set[int]:
    adr, num = m.body_bvhadr[body], m.body_bvhnum[body]
    return set(m.bvh_nodeid[adr:adr + num].tolist()) if num else set()


def mesh_vertices(m: mujoco.MjModel, mesh: int) -> np.ndarray:
    return m.mesh_vert[m.mesh_vertadr[mesh]:m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]


def hull_vertices(m: mujoco.MjModel, mesh: int) -> np.ndarray:
    """The vertices of MuJoCo's convex hull of a mesh (the shape C MuJoCo collides), in the mesh frame. mesh_graph
    holds numvert, numface, vert_edgeadr[numvert], vert_globalid[numvert], ..."""
    adr = m.mesh_graphadr[mesh]
    if adr < 0:
        return mesh_vertices(m, mesh)  # no hull computed: the vertices contain it
    nv = m.mesh_graph[adr]
    return m.mesh_vert[m.mesh_vertadr[mesh] + m.mesh_graph[adr + 2 + nv:adr + 2 + 2 * nv]]


_BOX_CACHE: dict = {}  # every env of a worker has the same meshes: compute their boxes once (seconds)


def hull_boxes(vert: np.ndarray, n: int, cuts: int = SLAB_CUTS) -> list[tuple[np.ndarray, np.ndarray]]:
    """At most n axis-aligned boxes (lo, hi) that together contain the convex hull of `vert`. Greedy cuts: each
    splits one box's part of the hull by a plane normal to an axis, the box, axis and plane (of cuts + 1 evenly
    spaced across that part) chosen to remove the most box volume. A part is kept exactly, as the vertices of
    its convex hull: the hull's vertices on its side of every cut and the points where segments between vertices
    on opposite sides cross the cut planes."""
    key = (hashlib.sha1(np.ascontiguousarray(vert, np.float64).tobytes()).hexdigest(), n, cuts)
    if key not in _BOX_CACHE:
        _BOX_CACHE[key] = _hull_boxes(np.asarray(vert, np.float64), n, cuts)
    return [(lo.copy(), hi.copy()) for lo, hi in _BOX_CACHE[key]]


def _crossing_coordinates(points: np.ndarray, axis: int, c: float) -> list[np.ndarray] | None:
    """Per coordinate, (below x above) where the segments between the points below and above the plane
    x[axis] = c cross it (None if one side is empty)."""
    below, above = points[points[:, axis] < c], points[points[:, axis] >= c]
    if not len(below) or not len(above):
        return None
    s = (c - below[:, None, axis]) / (above[None, :, axis] - below[:, None, axis])
    return [np.broadcast_to(c, s.shape) if j == axis else below[:, None, j] + s * (above[None, :, j] - below[:, None, j])
            for j in range(3)]


def _crossings(points: np.ndarray, axis: int, c: float) -> np.ndarray:
    """Where the segments between the points below and above the plane x[axis] = c cross it."""
    coords = _crossing_coordinates(points, axis, c)
    return points[:0] if coords is None else np.stack(coords, axis=-1).reshape(-1, 3)


def _crossing_corners(points: np.ndarray, axis: int, c: float) -> np.ndarray:
    """The two corners of the crossings' bounding box (none if there are no crossings): the same bounds as
    `_crossings`' points, without building below x above of them for every candidate plane."""
    coords = _crossing_coordinates(points, axis, c)
    return points[:0] if coords is None else np.array([[v.min() for v in coords], [v.max() for v in coords]])


def _volume(points: np.ndarray) -> float:
    return float(np.prod(points.max(axis=0) - points.min(axis=0))) if len(points) else 0.0


def _best_cut(points: np.ndarray, cuts: int):
    """(volume of the two parts' boxes, axis, plane) of the best cut of one part, or None if it is flat."""
    best = None
    for axis in range(3):
        x = points[:, axis]
        for c in np.linspace(x.min(), x.max(), cuts + 1)[1:-1]:
            corners = _crossing_corners(points, axis, c)  # bound each part as its crossings would
            vol = _volume(np.concatenate([points[x <= c], corners])) + _volume(np.concatenate([points[x >= c], corners]))
            if best is None or vol < best[0]:
                best = (vol, axis, c)
    return best


def _hull_points(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull, QhullError  # scipy comes with jax

    try:
        return points[ConvexHull(points).vertices]
    except QhullError:  # a flat part: its points as they are
        return points


def _hull_boxes(vert: np.ndarray, n: int, cuts: int) -> list[tuple[np.ndarray, np.ndarray]]:
    parts = [vert]
    best = [_best_cut(vert, cuts)]  # per part; a part keeps its best cut until it is split
    for _ in range(n - 1):
        options = [(_volume(p) - cut[0], k, cut) for k, (p, cut) in enumerate(zip(parts, best)) if cut]
        if not options:
            break
        gain, k, (_, axis, c) = max(options, key=lambda o: o[0])
        if gain <= 0:
            break
        p = parts.pop(k)
        best.pop(k)
        cross = _crossings(p, axis, c)
        new = [_hull_points(np.concatenate([p[p[:, axis] <= c], cross])),
               _hull_points(np.concatenate([p[p[:, axis] >= c], cross]))]
        parts += new
        best += [_best_cut(q, cuts) for q in new]
    return [(p.min(axis=0), p.max(axis=0)) for p in parts]


def _spare_geoms(m: mujoco.MjModel) -> dict[int, list[int]]:
    """Per body, the visual-only geoms that may become boxes of its mesh. A Robotiq body without a mesh to box
    (the pads) lends its visual geoms to the one link welded to it."""
    spare = {b: [g for g in range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])
                 if not (m.geom_contype[g] or m.geom_conaffinity[g])] for b in range(m.nbody)}
    meshes = {m.geom_bodyid[g] for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
              and (m.geom_contype[g] or m.geom_conaffinity[g])}
    for b in range(m.nbody):
        if b not in meshes and spare[b] and 'robotiq' in m.body(b).name:
            link = [a for a in meshes if m.body_weldid[a] == m.body_weldid[b]]
            if len(link) == 1:
                spare[link[0]] = spare[link[0]] + spare.pop(b)
    return spare


def _geom_rotation(m: mujoco.MjModel, g: int) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, m.geom_quat[g])
    return r.reshape(3, 3)


def _pads(m: mujoco.MjModel, d: mujoco.MjData, body: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The pad boxes rigidly attached to `body` (the followers carry the pads), as (rotation, centre, half-sizes)
    in body's frame; none for other links. A follower boxed in its mesh's principal frame reaches about 5 mm past
    the pads' grasp faces and takes the cube's contacts from them; aligned with the pads (the first one's
    rotation), its boxes reach no further than its hull (finding 34). d holds the body poses (mj_kinematics)."""
    out = []
    rot_body = d.xmat[body].reshape(3, 3)
    for h in range(m.ngeom):
        b = m.geom_bodyid[h]
        if (b != body and m.body_weldid[b] == m.body_weldid[body] and 'pad' in m.body(b).name
                and m.geom_type[h] == mujoco.mjtGeom.mjGEOM_BOX and (m.geom_contype[h] or m.geom_conaffinity[h])):
            out.append((rot_body.T @ d.geom_xmat[h].reshape(3, 3), rot_body.T @ (d.geom_xpos[h] - d.xpos[body]),
                        m.geom_size[h].copy()))
    return out


def fingertip_boxes(vert: np.ndarray, pads, n: int, cuts: int = TIP_CUTS, turns=TIP_TURNS):
    """At most n boxes (lo, hi, rot) that together contain the convex hull of `vert` wherever the pads (centre,
    half-sizes: boxes aligned with vert's axes) do not, each box given in coordinates x_r with x = rot @ x_r.

    The pads' thinnest axis is their grasp normal, the hull's longer other axis the finger, the third the width.
    The boxes are slabs along the finger; where the pads cover the hull's width, a slab keeps only the hull behind
    the pads' back face, and every slab may turn about the width axis (`turns`). Of the cut planes along the finger
    (`cuts` + 1 evenly spaced, and the pads' end) and turns, the ones chosen make the largest reach of a box corner
    past hull and pads smallest, counting the corners level with the pads or beyond them towards the tip (where
    the cubes touch a finger); then the least volume. No box reaches past the hull's front towards the grasp face.
    Without pads that cover the hull's width along one span, plain slab boxes (hull_boxes)."""
    vert = np.asarray(vert, np.float64)
    pads = [(np.asarray(c, np.float64), np.asarray(h, np.float64)) for c, h in pads]
    key = ('tip', hashlib.sha1(np.ascontiguousarray(vert).tobytes()).hexdigest(),
           tuple(np.concatenate([np.r_[c, h] for c, h in pads]).round(12)), n, cuts, tuple(np.round(turns, 12)))
    if key not in _BOX_CACHE:
        _BOX_CACHE[key] = _fingertip_boxes(vert, pads, n, cuts, np.asarray(turns, np.float64))
    return [(lo.copy(), hi.copy(), r.copy()) for lo, hi, r in _BOX_CACHE[key]]


def _hull_edges(points: np.ndarray) -> np.ndarray:
    """The edges (pairs of point indices) of the triangulated convex hull of `points` (every pair if flat)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        tri = ConvexHull(points).simplices
        pairs = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [0, 2]]])
    except QhullError:
        pairs = np.array(list(itertools.combinations(range(len(points)), 2)))
    return np.unique(np.sort(pairs, axis=1), axis=0)


def _clip_hull(points: np.ndarray, axis: int, planes, edges=None) -> np.ndarray:
    """The vertices of the convex hull of `points` cut to the half-spaces sign * (x[axis] - c) >= 0 for (c, sign)
    in planes, all normal to one axis (a half-space or a slab): the points inside and the points where the hull's
    edges (`edges`, else computed) cross the planes."""
    edges = _hull_edges(points) if edges is None else edges
    x = points[:, axis]
    inside = np.all([sign * (x - c) >= 0 for c, sign in planes], axis=0)
    out = [points[inside]]
    for c, _ in planes:
        i, j = edges[(x[edges[:, 0]] < c) != (x[edges[:, 1]] < c)].T
        cross = points[i] + ((c - x[i]) / (x[j] - x[i]))[:, None] * (points[j] - points[i])
        cross[:, axis] = c
        keep = np.all([sign * (cross[:, axis] - c2) >= -1e-12 for c2, sign in planes], axis=0)
        out.append(cross[keep])
    return np.concatenate(out)


def _fingertip_boxes(vert, pads, n, cuts, turns):
    from scipy.spatial import ConvexHull

    normal = int(np.argmin(pads[0][1]))  # the pads' grasp normal
    finger = max((a for a in range(3) if a != normal), key=lambda a: np.ptp(vert[:, a]))
    width = 3 - normal - finger
    lo_p = np.array([c - h for c, h in pads])
    hi_p = np.array([c + h for c, h in pads])
    span = np.sort(np.stack([lo_p[:, finger], hi_p[:, finger]], axis=1), axis=0)
    contiguous = all(span[k + 1, 0] <= span[k, 1] + 1e-9 for k in range(len(span) - 1))
    covers = (lo_p[:, width].max() <= vert[:, width].min() and hi_p[:, width].min() >= vert[:, width].max()
              and np.ptp(lo_p[:, normal]) < 1e-9 and np.ptp(hi_p[:, normal]) < 1e-9)
    if n < 1 or not (contiguous and covers):
        return [(lo, hi, np.eye(3)) for lo, hi in hull_boxes(vert, n)]
    pad_lo, pad_hi = lo_p.min(axis=0), hi_p.max(axis=0)  # with the checks above, the pads' union is this box
    side = 1.0 if vert[:, normal].mean() > (pad_lo[normal] + pad_hi[normal]) / 2 else -1.0  # the hull's side
    back = pad_hi[normal] if side > 0 else pad_lo[normal]  # the pads' face towards the hull
    front = (side * vert[:, normal]).min()  # the hull's front, towards the grasp face: no box goes past it
    tip = 1.0 if (pad_lo[finger] + pad_hi[finger]) / 2 > vert[:, finger].mean() else -1.0  # the pads' end
    start = pad_lo[finger] if tip > 0 else pad_hi[finger]  # where the pads' span begins, seen from the hull's other end
    eq = ConvexHull(vert).equations  # n.x + b <= 0 inside
    corners01 = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], np.float64)
    z = vert[:, finger]
    planes = np.linspace(z.min(), z.max(), cuts + 1)[1:-1]
    if z.min() < start < z.max():
        planes = np.unique(np.r_[planes, start])
    rots = np.tile(np.eye(3), (len(turns), 1, 1))
    for r, a in zip(rots, turns):
        r[np.ix_([finger, normal], [finger, normal])] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]

    hull_edges = _hull_edges(vert)

    def part(a, b):
        p = _clip_hull(vert, finger, [(a, 1.0), (b, -1.0)], hull_edges)
        if pad_lo[finger] - 1e-9 <= a and b <= pad_hi[finger] + 1e-9:  # level with the pads: only behind them
            p = _clip_hull(p, normal, [(back, side)])
        return p

    def reach(corners):
        past_hull = np.maximum((corners @ eq[:, :3].T + eq[:, 3]).max(axis=1), 0.0)  # a lower bound of the distance
        past_pads = np.linalg.norm(np.maximum(0.0, np.maximum(pad_lo - corners, corners - pad_hi)), axis=1)
        return np.minimum(past_hull, past_pads)

    def best_box(a, b):
        p = part(a, b)
        q = np.einsum('nd,rde->rne', p, rots)  # the part in every turned frame: x_r = rot.T @ x
        lo, hi = q.min(axis=1), q.max(axis=1)
        corners = np.einsum('rkd,red->rke', lo[:, None] + corners01 * (hi - lo)[:, None], rots)  # back to x
        allowed = (side * corners[..., normal]).min(axis=1) >= front - 1e-9
        counted = tip * (corners[..., finger] - start) >= -1e-9
        far = np.where(counted, reach(corners.reshape(-1, 3)).reshape(len(rots), 8), 0.0).max(axis=1)
        volume = np.prod(hi - lo, axis=1)
        k = min(np.flatnonzero(allowed), key=lambda i: (far[i], volume[i]))  # the unturned box is always allowed
        return (float(far[k]), float(volume[k])), lo[k], hi[k], rots[k]

    edges = np.r_[z.min(), planes, z.max()]
    slabs = {}
    best = None
    for chosen in itertools.combinations(range(1, len(edges) - 1), min(n - 1, len(edges) - 2)):
        idx = (0, *chosen, len(edges) - 1)
        parts = []
        for i, j in zip(idx[:-1], idx[1:]):
            if (i, j) not in slabs:
                slabs[i, j] = best_box(edges[i], edges[j])
            parts.append(slabs[i, j])
        score = (max(p[0][0] for p in parts), sum(p[0][1] for p in parts))
        if best is None or score < best[0]:
            best = (score, [(lo, hi, r) for _, lo, hi, r in parts])
    return best[1]


def _mesh_to_boxes(m: mujoco.MjModel, mesh_geom: int, targets: list[int], boxes, frame: np.ndarray,
                   body_poses: mujoco.MjData | None = None) -> list[int]:
    """Turn the geoms `targets` (the mesh geom first, then visual-only geoms of bodies welded to its own) into the
    boxes (lo, hi) or (lo, hi, rot), with the mesh geom's contact parameters. A box is given in coordinates x_r
    with x = frame @ rot @ x_r (rot = I for (lo, hi)): x in the mesh's body frame when `body_poses` (mj_kinematics
    data, to place targets on other bodies) is given, else in the mesh geom's frame, whose rotation `frame` then is."""
    home = m.geom_bodyid[mesh_geom]
    for g, box in zip(targets, boxes):
        lo, hi = box[0], box[1]
        rot = frame @ (box[2] if len(box) > 2 else np.eye(3))
        if body_poses is None:
            pos, quat = m.geom_pos[mesh_geom].copy(), m.geom_quat[mesh_geom].copy()  # the frame itself, exactly
        else:
            pos, quat = np.zeros(3), np.zeros(4)
            mujoco.mju_mat2Quat(quat, np.asarray(rot, np.float64).ravel())
        center, half = pos + rot @ ((lo + hi) / 2), (hi - lo) / 2  # box centre in the mesh body's frame
        if g != mesh_geom:
            for field in ('condim', 'priority', 'friction', 'solmix', 'solref', 'solimp', 'margin', 'gap', 'group'):
                getattr(m, f'geom_{field}')[g] = getattr(m, f'geom_{field}')[mesh_geom]
        m.geom_type[g] = mujoco.mjtGeom.mjGEOM_BOX
        m.geom_dataid[g] = -1
        if m.geom_bodyid[g] == home:
            m.geom_pos[g] = center
            m.geom_quat[g] = quat
        else:  # a body welded to the mesh's: place the box through the world poses
            d, own = body_poses, m.geom_bodyid[g]
            r_home, r_own = d.xmat[home].reshape(3, 3), d.xmat[own].reshape(3, 3)
            m.geom_pos[g] = r_own.T @ (d.xpos[home] + r_home @ center - d.xpos[own])
            mujoco.mju_mat2Quat(m.geom_quat[g], (r_own.T @ r_home @ rot).ravel())
        m.geom_sameframe[g] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE  # else kinematics ignores geom_pos
        m.geom_size[g] = half
        m.geom_rbound[g] = np.linalg.norm(half)
        m.geom_aabb[g] = (0, 0, 0, *half)
    return list(targets[:len(boxes)])


def _collide_outside_robot(m: mujoco.MjModel, boxed: list[int]) -> None:
    used = int(np.bitwise_or.reduce(np.concatenate([m.geom_contype, m.geom_conaffinity])))
    free = next((1 << b for b in range(31) if not used & (1 << b)), None)
    if free is None:
        raise ValueError('no free contype bit left for the gripper boxes')
    ct, ca = m.geom_contype.copy(), m.geom_conaffinity.copy()
    robot = np.array([m.body(b).name.startswith('ur5e/') for b in m.geom_bodyid])
    for g in np.flatnonzero(~robot & ((ct | ca) > 0)):
        if any((ct[b] & ca[g]) or (ct[g] & ca[b]) for b in boxed):
            m.geom_conaffinity[g] |= free
    m.geom_contype[boxed] = free
    m.geom_conaffinity[boxed] = 0
    for b in range(m.nbody):  # C MuJoCo's broad phase filters bodies by these ORs of their geoms' bits
        geoms = slice(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])
        if m.body_geomnum[b]:
            m.body_contype[b] = np.bitwise_or.reduce(m.geom_contype[geoms])
            m.body_conaffinity[b] = np.bitwise_or.reduce(m.geom_conaffinity[geoms])
