"""A/B of one of envs.physics' replacements of MJX pieces against MJX's own, in one process or, with --only,
one variant per process (compare their --obs-out files with --compare).

  python bench/physics_ab.py cube-single-play-singletask-task2-v0 --patch kinematics --worlds 16 --steps 3

--patch line-search: MJX's line search (a scan of lax.cond) against envs.physics' while loop;
--patch active-line-search: the line search run for every world of the batch against only for the worlds whose
Newton solve is still going;
--patch kinematics: MJX's body-tree scan in forward kinematics against the one with optimization barriers
between tree levels (docs/parity.md, findings 21, 25 and 24);
--patch box-box: MJX's box-box collider (at most 4 contacts a pair) against C MuJoCo's rules (envs.physics.box_box_c,
up to 8; finding 49): more contact slots, so this one is about cost, and the observations differ wherever boxes touch.
Both variants step the same vmapped batch of resets with the same random actions (float64); the script
prints the compile time, the time per control step and the largest observation difference (0 or rounding
expected, except for box-box). --trace DIR also records a profiler trace of one more control step of the variant run last
(summarise it with bench/trace_summary.py DIR).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_convex, collision_driver, scan, solver

from envs import physics, registry

PATCHES = {  # name: (module, attribute, [(label, MJX's own), (label, envs.physics')])
    'line-search': (solver, '_while_loop_scan',
                    [('mjx scan', physics._mjx_while_loop_scan), ('while loop', physics._line_search_loop)]),
    'active-line-search': (solver, '_linesearch', [('all worlds', physics._mjx_linesearch),
                                                   ('active', physics._linesearch_of_active_worlds)]),
    'kinematics': (scan, 'body_tree',
                   [('mjx fused', physics._mjx_body_tree), ('barriers', physics._body_tree_with_barriers)]),
    'box-box': (collision_driver._COLLISION_FUNC, (mjx.GeomType.BOX, mjx.GeomType.BOX),
                [('mjx box_box', collision_convex.box_box), ('c rules', physics._box_box_collider)]),
}


def install(module, attr, fn) -> None:
    """Put fn in place: an attribute of a module, or an entry of a table (the collision driver's)."""
    if isinstance(module, dict):
        module[attr] = fn
    else:
        setattr(module, attr, fn)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('env_id', nargs='?')
    p.add_argument('--patch', choices=sorted(PATCHES), default='line-search')
    p.add_argument('--worlds', type=int, default=16)
    p.add_argument('--steps', type=int, default=3, help='timed control steps after the first (compiling) one')
    p.add_argument('--warmup', type=int, default=0, metavar='N',
                   help='control steps of random actions (held 10 steps each) before the timed ones, to time '
                        'contact-rich states later in an episode (the cube step slows down as the arm presses on things)')
    p.add_argument('--only', choices=['mjx', 'ours'],
                   help="run one variant only (MJX's own or envs.physics'), e.g. one per process; --obs-out keeps "
                        'its final observations so that two runs can be compared (--compare)')
    p.add_argument('--obs-out', metavar='NPY')
    p.add_argument('--compare', nargs=2, metavar='NPY', help='print the max difference of two --obs-out files and exit')
    p.add_argument('--trace', metavar='DIR', help='profile one more control step of the variant run last (envs.physics\' unless --only mjx) into DIR')
    args = p.parse_args(argv)
    if args.compare:
        a, b = (np.load(f) for f in args.compare)
        print(f'max obs difference {np.abs(a - b).max():.1e} ({args.compare[0]} vs {args.compare[1]})')
        return 0
    if args.env_id is None:
        p.error('env_id is required (except with --compare)')
    jax.config.update('jax_enable_x64', True)
    env = registry.make(args.env_id)
    keys = jax.random.split(jax.random.PRNGKey(3), args.worlds)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (args.steps + 1, args.worlds, env.action_size),
                                 minval=-1.0, maxval=1.0)
    held = jax.random.uniform(jax.random.PRNGKey(2), (args.warmup // 10 + 1, args.worlds, env.action_size),
                              minval=-1.0, maxval=1.0)
    print(f'{args.env_id}, {args.worlds} worlds, {jax.devices()[0].device_kind}', flush=True)
    obs, rows = {}, []
    module, attr, (theirs, ours) = PATCHES[args.patch]
    variants = {None: [theirs, ours], 'mjx': [theirs], 'ours': [ours]}[args.only]
    for name, fn in variants:
        install(module, attr, fn)
        state = jax.jit(jax.vmap(env.reset))(keys)  # per variant: a collider sizes the state's contact slots
        step = jax.jit(jax.vmap(env.step))  # a fresh jit: the variant is picked at trace time
        t0 = time.perf_counter()
        s = jax.block_until_ready(step(state, actions[0]))
        first = time.perf_counter() - t0
        if args.warmup:
            t0 = time.perf_counter()
            for i in range(args.warmup):
                s = step(s, held[i // 10])
            jax.block_until_ready(s)
            print(f'{name:<11} {args.warmup} warm-up steps in {time.perf_counter() - t0:.1f} s', flush=True)
        t0 = time.perf_counter()
        for a in actions[1:]:
            s = step(s, a)
        jax.block_until_ready(s)
        per_step = (time.perf_counter() - t0) / args.steps
        obs[name] = np.asarray(s.obs)
        rows.append((name, first, per_step))
        slots = state.data._impl.contact.dist.shape[-1]  # contact slots per world (MJX-JAX)
        print(f'{name:<11} compile+first step {first:7.1f} s   per control step {per_step:8.4f} s   '
              f'{slots} contact slots', flush=True)
    install(module, attr, ours[1])  # envs.physics' version stays installed, as on import
    if args.obs_out:
        np.save(args.obs_out, obs[variants[-1][0]])
    if args.trace:
        with jax.profiler.trace(args.trace, create_perfetto_trace=True):  # what trace_summary.py reads
            jax.block_until_ready(step(s, actions[0]))
    if len(variants) == 1:
        return 0
    print(f'{args.patch}: speed-up {rows[0][2] / rows[1][2]:.2f}x, '
          f'max obs difference {np.abs(obs[theirs[0]] - obs[ours[0]]).max():.1e}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
