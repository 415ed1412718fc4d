"""Where MuJoCo Warp's time goes in one port: W worlds stepped together with random actions, timed per control
step, with the Newton iterations and contacts the solver saw, and optionally a profiler trace of its kernels.

  python bench/warp_profile.py antmaze-large-navigate-singletask-task1-v0 --worlds 1600 --steps 50 \
      [--iterations K] [--ls-iterations K] [--contacts-per-world N] [--constraints-per-world N] [--trace DIR]

The first run compiles the XLA program and builds Warp's kernels for the model (cached on disk afterwards); the
second is timed; `--trace DIR` records a third under jax.profiler (summarise it with bench/trace_summary.py
DIR). `--iterations` / `--ls-iterations` change the model's solver options (MuJoCo's defaults are 100 / 50)
to see what they cost; a changed model needs its own parity figures before it is used for evaluation.
`--contacts-per-world` / `--constraints-per-world` resize Warp's contact buffer and constraint rows (the
ports' defaults: envs.interface.MjxEnv); the JSON line reports how many of each the worlds used.
Actions are uniform in [-1, 1], drawn anew every control step. Prints a JSON line last.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np
from mujoco import mjx

from envs import registry


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('env_id')
    p.add_argument('--worlds', type=int, default=1600)
    p.add_argument('--steps', type=int, default=50, help='control steps per run')
    p.add_argument('--iterations', type=int, help="the model's opt.iterations (Newton iterations at most)")
    p.add_argument('--ls-iterations', type=int, help="the model's opt.ls_iterations")
    p.add_argument('--contacts-per-world', type=int, help="Warp's contact buffer per world (naconmax / worlds)")
    p.add_argument('--constraints-per-world', type=int, help="Warp's constraint rows per world (njmax)")
    p.add_argument('--trace', metavar='DIR', help='profile a third run into DIR')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--json', help='append the result line to this file')
    args = p.parse_args()
    if args.worlds < 1 or args.steps < 1:
        p.error('--worlds and --steps must be >= 1')

    env = registry.make(args.env_id, impl='warp')
    opt = env.mj_model.opt
    if args.iterations is not None:
        opt.iterations = args.iterations
    if args.ls_iterations is not None:
        opt.ls_iterations = args.ls_iterations
    if args.iterations is not None or args.ls_iterations is not None:
        env.model = mjx.put_model(env.mj_model, impl='warp')  # step() reads env.model when it is traced
    if args.contacts_per_world is not None:
        env.warp_contacts_per_world = args.contacts_per_world
    if args.constraints_per_world is not None:
        env.warp_constraints_per_world = args.constraints_per_world
    env.size_for_batch(args.worlds)
    worlds, steps = args.worlds, args.steps

    def rollout(state, key):
        def body(s, k):
            actions = jax.random.uniform(k, (worlds, env.action_size), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, actions)
            impl = s.data._impl  # MuJoCo Warp's own fields: what its solver and collision saw this step
            return s, (impl.solver_niter.reshape(worlds, -1).max(axis=1), impl.nefc.reshape(worlds, -1)[:, 0],
                       impl.nacon.reshape(-1)[0])
        return jax.lax.scan(body, state, jax.random.split(key, steps))

    run = jax.jit(rollout)
    reset = jax.jit(jax.vmap(env.reset))
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(jax.random.split(key, worlds)))
    reset_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    jax.block_until_ready(run(state, key))
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, (niter, nefc, nacon) = jax.block_until_ready(run(state, jax.random.fold_in(key, 1)))
    run_s = time.perf_counter() - t0
    if args.trace:
        with jax.profiler.trace(args.trace, create_perfetto_trace=True):  # what trace_summary.py reads
            jax.block_until_ready(run(state, jax.random.fold_in(key, 2)))

    niter, nefc, nacon = np.asarray(niter), np.asarray(nefc), np.asarray(nacon)
    substeps = int(env.n_substeps)
    row = {'env': args.env_id, 'device': str(jax.devices()[0].device_kind), 'worlds': worlds, 'control_steps': steps,
           'substeps_per_control_step': substeps, 'iterations': int(opt.iterations),
           'ls_iterations': int(opt.ls_iterations), 'reset_s': round(reset_s, 2), 'first_run_s': round(first_s, 2),
           'run_s': round(run_s, 3), 'ms_per_control_step': round(1e3 * run_s / steps, 3),
           'ms_per_substep': round(1e3 * run_s / (steps * substeps), 4),
           'env_steps_per_s': round(worlds * steps / run_s),
           # of the last substep of each control step, over worlds and control steps
           'newton_iterations': {'mean': round(float(niter.mean()), 2), 'p99': float(np.percentile(niter, 99)),
                                 'max': int(niter.max())},
           'constraint_rows_per_world': {'mean': round(float(nefc.mean()), 1), 'max': int(nefc.max()),
                                         'njmax': int(env.warp_constraints_per_world)},
           'contacts_all_worlds': {'mean': round(float(nacon.mean()), 1), 'max': int(nacon.max()),
                                   'naconmax': int(env.warp_contacts_per_world * worlds)}}
    print(f"{args.env_id}: {worlds} worlds x {steps} control steps ({substeps} substeps each) on {row['device']}: "
          f"{row['ms_per_control_step']} ms per control step, {row['ms_per_substep']} ms per substep; first run "
          f"(compile, Warp kernel builds) {row['first_run_s']} s; Newton iterations mean {row['newton_iterations']['mean']}"
          f" max {row['newton_iterations']['max']} (limit {row['iterations']}); constraint rows per world max "
          f"{row['constraint_rows_per_world']['max']} of {row['constraint_rows_per_world']['njmax']}; contacts max "
          f"{row['contacts_all_worlds']['max']} of {row['contacts_all_worlds']['naconmax']}")
    line = json.dumps(row)
    print(line)
    if args.json:
        with open(args.json, 'a') as f:
            f.write(line + '\n')


if __name__ == '__main__':
    main()
