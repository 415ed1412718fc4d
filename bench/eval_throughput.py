"""Evaluation throughput: one sweep of members x episodes x T values with each backend.

  python bench/eval_throughput.py --env cube-single-play-singletask-task2-v0 --seeds 8 --episodes 50 \
      --flow-steps 1 2 5 10 --backends mjx cpu sequential

- mjx: the MJX backend, all T values, members and episodes in one jitted rollout (compiled ahead of time;
  compile reported apart). Physics in float64 unless --mjx-precision float32.
- cpu: the CPU reference backend, OGBench's envs in lockstep in worker processes, one policy call per step;
  one T value after another, each timed and printed as it ends (a time limit keeps the finished ones).
- sequential: the reference implementations' way: one OGBench env, one episode after another, one jitted
  policy call per step. It runs `--sequential-episodes` episodes and scales the time to the full sweep
  (every episode runs to the time limit with the untrained policy used here, so the work per episode is
  the same).
The policy is the paper-size actor (4x512) with random weights: every episode runs to the time limit,
the worst case for evaluation time. Prints a table last; --json appends the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from vgfm_mjx.agents.vgfm import VGFM, VGFMConfig  # noqa: E402
from vgfm_mjx.evaluation import episode_seeds, evaluate, make_backend  # noqa: E402


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def bench_backend(name, env_ids, episodes, agent, params, flow_steps, seeds, workers, precision, impl='jax',
                  repeats=1):
    if name == 'mjx':
        from vgfm_mjx.evaluation.mjx import MJXBackend

        # a benchmark keeps what overflowed and counts it in the row, where an evaluation raises on overflowed
        # buffers (it counts only MuJoCo Warp's EPA horizon, a fixed size: once in 1,600 scene episodes, H100)
        backend, build_s = timed(lambda: MJXBackend(env_ids, episodes, impl=impl, precision=precision,
                                                    on_overflow='record'))
    else:
        backend, build_s = timed(lambda: make_backend(name, env_ids, episodes, workers))
    try:
        key = jax.random.PRNGKey(0)
        if name != 'mjx':  # one T value at a time, each printed as it ends: a time limit keeps what finished
            res, per_t = {}, []
            for t in flow_steps:
                out, t_s = timed(lambda: evaluate(backend, agent, params, [t], key, seeds))
                res.update(out)
                per_t.append(t_s)
                print(f'{name} T={t}: {t_s:.1f} s ({out[t]["length"].size} episodes)', flush=True)
            first_s = sum(per_t)
        else:
            res, first_s = timed(lambda: evaluate(backend, agent, params, flow_steps, key, seeds))
            print(f'mjx run 1: {first_s:.1f} s with {backend.last_compile_s:.1f} s of compile', flush=True)
        compile_s = getattr(backend, 'last_compile_s', 0.0)  # mjx compiles ahead of time inside the call
        overflows = [getattr(backend, 'last_overflow_episodes', 0)]
        row = {'backend': name, 'build_s': build_s, 'compile_s': compile_s, 'run_s': first_s - compile_s}
        if name != 'mjx':
            row['per_t_s'] = per_t
        if repeats > 1:  # the same sweep again (MuJoCo Warp builds its kernels at their first launch, in run 1)
            runs = [first_s - compile_s]
            for i in range(repeats - 1):
                runs.append(timed(lambda: evaluate(backend, agent, params, flow_steps, key, seeds))[1])
                overflows.append(backend.last_overflow_episodes)
                print(f'mjx run {i + 2}: {runs[-1]:.1f} s', flush=True)
            row.update(run_s=runs[-1], first_run_s=runs[0], runs_s=runs)
        if name == 'mjx':  # episodes per run whose physics overflowed a buffer (kept; see MJXBackend.on_overflow)
            row['overflow_episodes'] = overflows
        row['env_steps'] = int(sum(r['length'].sum() for r in res.values()))
        row['mean_success'] = float(np.mean([r['success'].mean() for r in res.values()]))
        return row
    finally:
        backend.close()


def bench_sequential(env_id, agent, params, flow_steps, episodes_to_run, total_episodes):
    """One env, one episode at a time, one jitted single-observation policy call per step (FQL's evaluate)."""
    from vgfm_mjx.evaluation.cpu_worker import make_ogbench_env

    env = make_ogbench_env(env_id)
    first = jax.tree.map(lambda x: x[0], params)
    steps, t_total = 0, 0.0
    per_t = max(1, episodes_to_run // len(flow_steps))
    for t in flow_steps:
        pol = jax.jit(lambda p, o, k, t=t: agent.sample_actions(p, o, k, t))
        pol(first, np.zeros(env.observation_space.shape, np.float32), jax.random.PRNGKey(0)).block_until_ready()
        key = jax.random.PRNGKey(t)
        t0 = time.perf_counter()
        for ep in range(per_t):
            ob, _ = env.reset(seed=ep)
            done = False
            while not done:
                key, k = jax.random.split(key)
                a = np.asarray(pol(first, ob, k))
                ob, _, term, trunc, _ = env.step(np.clip(a, -1, 1))
                done = term or trunc
                steps += 1
        t_total += time.perf_counter() - t0
    ran = per_t * len(flow_steps)
    return {'backend': 'sequential', 'build_s': 0.0, 'compile_s': 0.0, 'episodes_run': ran,
            'run_s': t_total * total_episodes / ran, 'measured_s': t_total, 'env_steps': steps * total_episodes // ran,
            'mean_success': float('nan')}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--env', default='cube-single-play-singletask-task2-v0')
    p.add_argument('--seeds', type=int, default=8)
    p.add_argument('--episodes', type=int, default=50)
    p.add_argument('--flow-steps', type=int, nargs='+', default=[1, 2, 5, 10])
    p.add_argument('--backends', nargs='+', default=['mjx', 'cpu', 'sequential'])
    p.add_argument('--sequential-episodes', type=int, default=8)
    p.add_argument('--workers', type=int)
    p.add_argument('--mjx-precision', default='float64', choices=['float32', 'float64'])
    p.add_argument('--mjx-impl', default='jax', choices=['jax', 'warp'],
                   help="MJX's backend; warp (MuJoCo Warp) needs --mjx-precision float32")
    p.add_argument('--mjx-repeats', type=int, default=1,
                   help='run the mjx sweep this many times and report the last (the first includes Warp kernel builds)')
    p.add_argument('--json')
    args = p.parse_args(argv)

    env_ids = [args.env] * args.seeds
    from vgfm_mjx.evaluation.cpu_worker import make_ogbench_env

    ref = make_ogbench_env(args.env)
    obs_dim, action_dim = ref.observation_space.shape[0], ref.action_space.shape[0]
    ref.close()
    agent = VGFM(VGFMConfig(), obs_dim, action_dim)
    keys = jax.random.split(jax.random.PRNGKey(0), args.seeds)
    params = jax.vmap(lambda k: agent.init(k, 1.0, 1).actor_params)(keys)
    seeds = episode_seeds(list(range(args.seeds)), args.episodes, eval_round=0)
    total = args.seeds * args.episodes * len(args.flow_steps)
    device = f'{jax.devices()[0].device_kind} ({jax.default_backend()}), {os.cpu_count()} CPU cores'
    rows = []
    for name in args.backends:
        if name == 'sequential':
            row = bench_sequential(args.env, agent, params, args.flow_steps, args.sequential_episodes, total)
        else:
            row = bench_backend(name, env_ids, args.episodes, agent, params, args.flow_steps, seeds, args.workers,
                                args.mjx_precision, args.mjx_impl, args.mjx_repeats if name == 'mjx' else 1)
            if name == 'mjx':
                row['precision'], row['impl'] = args.mjx_precision, args.mjx_impl
        row.update(env=args.env, episodes_total=total, flow_steps=args.flow_steps, device=device)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if args.json:
            with open(args.json, 'a') as f:
                f.write(json.dumps(row) + '\n')
    seq = next((r['run_s'] for r in rows if r['backend'] == 'sequential'), None)
    print(f'\n{args.env}: {total} episodes ({args.seeds} seeds x {args.episodes} x T={args.flow_steps}) on {device}')
    print(f"{'backend':<11} {'run (s)':>9} {'compile (s)':>11} {'env steps/s':>12} {'vs sequential':>14}")
    for r in rows:
        vs = f"{seq / r['run_s']:.1f}x" if seq else '-'
        print(f"{r['backend']:<11} {r['run_s']:>9.1f} {r['compile_s']:>11.1f} {r['env_steps'] / r['run_s']:>12,.0f} {vs:>14}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
