"""MuJoCo Warp (impl='warp') patch: C MuJoCo's plane-capsule contact frame, as envs/physics.py gives MJX-JAX.

MuJoCo Warp's `plane_capsule` (mujoco-mjx 3.17's copy) aligns the first tangent with the capsule axis projected
on the plane, but falls back to a fixed axis when that projection is shorter than 0.5 (capsules steeper than
60°); C MuJoCo orthogonalises the axis at any slope (docs/parity.md, finding 13). With pyramidal cones the
tangents change the friction forces: on antmaze one control step was 0.5 rad/s off OGBench, and 5e-4 with this
frame (float32; finding 28). Importing this module rebinds the name the collision kernel calls; Warp compiles
its kernels lazily, so it must be imported before the first Warp step (the ports import it when impl='warp').
Needs warp-lang (`pip install -e '.[warp]'`).
"""

import dataclasses
import os
from typing import Tuple

import numpy as np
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


# ---------------------------------------------------------------------------------------------- kernel prebuild
# Warp compiles a kernel module on its first launch, so MJX's first Warp step compiles dozens of modules one after
# another: scene's convex-collision kernels (one module per pair of geom types) take about a minute each with
# NVRTC, and an H100 machine spent more than 8 minutes there (docs/benchmarks.md, session 48). A dry step of
# MuJoCo Warp itself (launches recorded, none run) lists the modules that a step launches; wp.force_load then
# compiles them on a thread pool, or loads them from Warp's kernel cache when they are there.
_PREBUILT: dict = {}


def _launch_size(dim) -> int:
    return int(np.prod(dim)) if isinstance(dim, (tuple, list)) else int(dim)


def kernel_modules(mj_model, model=None, naconmax: int | None = None, njmax: int | None = None) -> set:
    """{(kernel module, block_dim)} for every kernel that MuJoCo Warp's forward and step of
    `mj_model` launch, from a dry run on one world. `model` (the mjx.Model, impl='warp') gives the private
    options the port set on it (e.g. run_rne_postconstraint), which choose kernels."""
    from mujoco.mjx.third_party import mujoco_warp as mjwp

    launched = set()

    def record(kernel, dim=1, *args, block_dim=None, **kwargs):
        if _launch_size(dim) > 0:  # Warp returns before loading a module for an empty launch
            launched.add((kernel.module, block_dim))

    def loop_once(condition, while_body, **kwargs):  # the solver's wp.capture_while: one pass reaches every kernel
        while_body(**kwargs)

    def both_branches(condition, on_true=None, on_false=None, **kwargs):
        for branch in (on_true, on_false):
            if branch is not None:
                branch(**kwargs)

    names = ('launch', 'launch_tiled', 'capture_while', 'capture_if')
    real = {name: getattr(wp, name) for name in names}
    for name, fake in zip(names, (record, record, loop_once, both_branches)):
        setattr(wp, name, fake)
    try:
        mw = mjwp.put_model(mj_model)
        if model is not None:  # MJX's private Warp options (ints and bools choose kernels; arrays do not)
            for field in dataclasses.fields(model.opt._impl):
                value = getattr(model.opt._impl, field.name)
                if hasattr(mw.opt, field.name) and isinstance(value, (bool, int, np.integer, np.bool_)):
                    setattr(mw.opt, field.name, type(getattr(mw.opt, field.name))(value))
        dw = mjwp.make_data(mj_model, nworld=1, naconmax=naconmax, njmax=njmax)
        mjwp.forward(mw, dw)
        mjwp.step(mw, dw)
    finally:
        for name, fn in real.items():
            setattr(wp, name, fn)
    return launched


def prebuild_kernels(mj_model, model=None, naconmax: int | None = None, njmax: int | None = None,
                     max_workers: int | None = None) -> int:
    """Compile (or load from Warp's kernel cache) every kernel module of MuJoCo Warp's step of `mj_model` in
    parallel, `max_workers` threads (default: every core), before MJX's first step would compile them one by one.
    Once per model and buffer sizes in a process; returns the number of modules (0 with VGFM_WARP_PREBUILD=0 in
    the environment, which leaves the modules to Warp's first launches, one by one, as without this function)."""
    if os.environ.get('VGFM_WARP_PREBUILD', '1') == '0':
        return 0
    key = (id(mj_model), naconmax, njmax)
    if key not in _PREBUILT:
        found = kernel_modules(mj_model, model, naconmax, njmax)
        by_block_dim: dict = {}
        for module, block_dim in found:
            by_block_dim.setdefault(block_dim, []).append(module)
        workers = os.cpu_count() if max_workers is None else max_workers
        for block_dim, modules in by_block_dim.items():
            wp.force_load(device=wp.get_device(), modules=list(dict.fromkeys(modules)), block_dim=block_dim,
                          max_workers=workers)
        _PREBUILT[key] = (mj_model, len(found))  # the model is kept so that its id is not reused
    return _PREBUILT[key][1]
