"""MuJoCo Warp (impl='warp') patch: C MuJoCo's plane-capsule contact frame, as envs/physics.py gives MJX-JAX.

MuJoCo Warp's `plane_capsule` (mujoco-mjx 3.17's copy) aligns the first tangent with the capsule axis projected
on the plane, but falls back to a fixed axis when that projection is shorter than 0.5 (capsules steeper than
60°); C MuJoCo orthogonalises the axis at any slope (docs/parity.md, finding 13). With pyramidal cones the
tangents change the friction forces: on antmaze one control step was 0.5 rad/s off OGBench, and 5e-4 with this
frame (float32; finding 28). Importing this module rebinds the name the collision kernel calls; Warp compiles
its kernels lazily, so it must be imported before the first Warp step (the ports import it when impl='warp').
Needs warp-lang (`pip install -e '.[warp]'`).
"""

from typing import Tuple

import warp as wp
from mujoco.mjx.third_party.mujoco_warp._src import collision_primitive as _primitive
from mujoco.mjx.third_party.mujoco_warp._src.collision_primitive_core import (
    mat23f,
    plane_sphere,
)
from mujoco.mjx.third_party.mujoco_warp._src.math import normalize_with_norm
from mujoco.mjx.third_party.mujoco_warp._src.types import MJ_MINVAL

wp.config.log_level = wp.LOG_WARNING  # else Warp logs one line per kernel module it loads (dozens per run)


@wp.func
def plane_capsule_c_frame(
    plane_normal: wp.vec3,
    plane_pos: wp.vec3,
    capsule_pos: wp.vec3,
    capsule_axis: wp.vec3,
    capsule_radius: float,
    capsule_half_length: float,
) -> Tuple[wp.vec2, mat23f, wp.mat33]:
    """Two contacts (the end spheres) with the frame: normal, the capsule axis made orthogonal to it, cross."""
    n = plane_normal
    axis = capsule_axis
    b, b_norm = normalize_with_norm(axis - n * wp.dot(n, axis))
    if b_norm < MJ_MINVAL:
        b = wp.vec3(1.0, 0.0, 0.0)
    c = wp.cross(n, b)
    frame = wp.mat33(n[0], n[1], n[2], b[0], b[1], b[2], c[0], c[1], c[2])
    segment = axis * capsule_half_length
    dist1, pos1 = plane_sphere(n, plane_pos, capsule_pos + segment, capsule_radius)
    dist2, pos2 = plane_sphere(n, plane_pos, capsule_pos - segment, capsule_radius)
    return wp.vec2(dist1, dist2), mat23f(pos1[0], pos1[1], pos1[2], pos2[0], pos2[1], pos2[2]), frame


if not hasattr(_primitive, 'plane_capsule'):  # a private name: fail loudly if a mujoco-mjx update moves it
    raise ImportError('mujoco_warp collision_primitive has no plane_capsule to patch; the patch was written for '
                      'mujoco-mjx 3.17.0; install that version or port the patch (docs/parity.md, finding 28)')
_primitive.plane_capsule = plane_capsule_c_frame
