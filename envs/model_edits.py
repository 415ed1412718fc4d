"""The edits MJX's JAX backend needs in OGBench's manipulation models, made in place on a compiled MjModel.

Imports only MuJoCo and NumPy, so OGBench's own CPU environments can run with the same edits (the CPU reference
backend's `model_edits`). C MuJoCo with and without them tells what the edits change apart from what MJX's
colliders and solver change (docs/parity.md finding 30). The third JAX change, excluding fixture pairs that
never touch, is MJX-only (C MuJoCo's broad phase never pairs them) and lives in envs.manipspace.
"""

from __future__ import annotations

import mujoco
import numpy as np

CYLINDERS_TO_BOXES = 'cylinders_to_boxes'
GRIPPER_MESHES_OFF = 'gripper_meshes_off'
GRIPPER_MESHES_TO_BOXES = 'gripper_meshes_to_boxes'
EDITS = (CYLINDERS_TO_BOXES, GRIPPER_MESHES_OFF, GRIPPER_MESHES_TO_BOXES)
JAX_EDITS = (CYLINDERS_TO_BOXES, GRIPPER_MESHES_TO_BOXES)  # what impl='jax' uses (envs.manipspace.MJX_MODEL_CHANGES)


def apply(m: mujoco.MjModel, edits=JAX_EDITS) -> mujoco.MjModel:
    """Edit m in place (and return it).

    cylinders_to_boxes: every colliding cylinder (r, half-length h) becomes a box of half-sizes (r, r, h) (MJX-JAX
    has no cylinder-mesh/cylinder-box collisions).

    gripper_meshes_to_boxes: convex-mesh collisions dominate MJX's cost, so each colliding mesh geom of the
    Robotiq 2F-85 (the pads are boxes already) becomes the bounding box of its vertices in the geom frame (the
    mesh's principal frame). The box contains the mesh's convex hull, the shape C MuJoCo collides. The boxes
    collide only with the geoms outside the robot that collided with the meshes (cubes, floor, scene fixtures):
    boxes overlap where the hulls do not (driver and spring link, for one), and in OGBench's own rollouts the
    meshes touch nothing of the robot (docs/parity.md finding 31). One contype bit that no geom uses does this:
    the boxes take it as their only contype (conaffinity 0), and their partners add it to their conaffinity.

    gripper_meshes_off (impl='jax' before finding 31, kept for the ablation): those meshes stop colliding at all,
    which made cube-double task 4 far easier than in OGBench (finding 30)."""
    unknown = set(edits) - set(EDITS)
    if unknown:
        raise ValueError(f'unknown model edits {sorted(unknown)}; known: {list(EDITS)}')
    if GRIPPER_MESHES_OFF in edits and GRIPPER_MESHES_TO_BOXES in edits:
        raise ValueError(f'{GRIPPER_MESHES_OFF} and {GRIPPER_MESHES_TO_BOXES} exclude each other')
    boxed = []
    for g in range(m.ngeom):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER and CYLINDERS_TO_BOXES in edits:
            r, h = m.geom_size[g, 0], m.geom_size[g, 1]
            m.geom_type[g] = mujoco.mjtGeom.mjGEOM_BOX
            m.geom_size[g] = (r, r, h)
            m.geom_rbound[g] = np.sqrt(2 * r * r + h * h)
            m.geom_aabb[g] = (0, 0, 0, r, r, h)
        elif m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and 'robotiq' in m.body(m.geom_bodyid[g]).name:
            if GRIPPER_MESHES_OFF in edits:
                m.geom_contype[g] = 0
                m.geom_conaffinity[g] = 0
            elif GRIPPER_MESHES_TO_BOXES in edits:
                mesh = m.geom_dataid[g]
                vert = m.mesh_vert[m.mesh_vertadr[mesh]:m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
                lo, hi = vert.min(axis=0), vert.max(axis=0)
                center, half = (lo + hi) / 2, (hi - lo) / 2
                m.geom_type[g] = mujoco.mjtGeom.mjGEOM_BOX
                m.geom_dataid[g] = -1
                offset = np.zeros(3)
                mujoco.mju_rotVecQuat(offset, center, m.geom_quat[g])
                m.geom_pos[g] += offset
                m.geom_sameframe[g] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE  # else kinematics ignores geom_pos
                m.geom_size[g] = half
                m.geom_rbound[g] = np.linalg.norm(half)
                m.geom_aabb[g] = (0, 0, 0, *half)
                boxed.append(g)
    if boxed:
        _collide_outside_robot(m, boxed)
    return m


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
