"""A/B of MJX's line search: MJX's scan-with-cond against envs.physics' while loop, in one process.

  python bench/line_search_ab.py antmaze-large-navigate-singletask-task1-v0 --worlds 16 --steps 3

Both variants step the same vmapped batch of resets with the same random actions (float64); the script
prints the compile time, the time per control step and the largest observation difference (0 expected).
--trace DIR also records a profiler trace of one more control step with the while loop (summarise it with
bench/trace_summary.py DIR).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import numpy as np
from mujoco.mjx._src import solver

from envs import physics, registry


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('env_id')
    p.add_argument('--worlds', type=int, default=16)
    p.add_argument('--steps', type=int, default=3, help='timed control steps after the first (compiling) one')
    p.add_argument('--trace', metavar='DIR', help='profile one control step of the while-loop variant into DIR')
    args = p.parse_args(argv)
    jax.config.update('jax_enable_x64', True)
    env = registry.make(args.env_id)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), args.worlds))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (args.steps + 1, args.worlds, env.action_size),
                                 minval=-1.0, maxval=1.0)
    print(f'{args.env_id}, {args.worlds} worlds, {jax.devices()[0].device_kind}', flush=True)
    obs, rows = {}, []
    for name, loop in (('mjx scan', physics._mjx_while_loop_scan), ('while loop', physics._line_search_loop)):
        solver._while_loop_scan = loop
        step = jax.jit(jax.vmap(env.step))  # a fresh jit: the loop is picked at trace time
        t0 = time.perf_counter()
        s = jax.block_until_ready(step(state, actions[0]))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for a in actions[1:]:
            s = step(s, a)
        jax.block_until_ready(s)
        per_step = (time.perf_counter() - t0) / args.steps
        obs[name] = np.asarray(s.obs)
        rows.append((name, first, per_step))
        print(f'{name:<11} compile+first step {first:7.1f} s   per control step {per_step:8.4f} s', flush=True)
    solver._while_loop_scan = physics._line_search_loop
    if args.trace:
        with jax.profiler.trace(args.trace):
            jax.block_until_ready(step(s, actions[0]))
    print(f'speed-up {rows[0][2] / rows[1][2]:.2f}x, max obs difference {np.abs(obs["mjx scan"] - obs["while loop"]).max():.1e}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
