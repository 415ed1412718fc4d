"""Closed loops from the same start states with the same oracle noise: OGBench's env against the MJX port, paired.

    python bench/paired_closed_loop.py cube-single-play-singletask-task4-v0 --episodes 48 --seed 0 --json F

`envs.parity --closed-loop` compares two independent samples: the MJX side draws its own start states. Here every
episode starts from OGBench's reset state (seeds as envs.parity's, `episode_seeds`), copied into the port
(`state_from_arrays`), and both sides' plan oracles draw the same per-episode noise (envs.oracles), so an episode
that one side solves quickly and the other retries or fails points at the physics. Per episode: success, length,
and the first control step at which some cube's positions on the two sides differ by more than 1 mm and 1 cm.
Summary: the episodes of equal length, the discordant pairs (success; for cube-single also long episodes, where
the first grasp missed: `--long-steps`) and McNemar's exact two-sided p for them. Both sides' oracles read
float32 observations, as they do in envs.parity. cube-single and cube-double; CPU, float64 (impl='jax') or
float32 (impl='warp').
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings

import numpy as np

LONG_CUBE_SINGLE = 100  # control steps: cube-single's episodes are ~64 steps when the first grasp holds, 150+ when it misses


def cube_positions(port) -> np.ndarray:
    """Observation indices of every cube's position (envs.parity.observation_blocks' 'cube{i}_pos')."""
    from envs.parity import observation_blocks

    blocks = observation_blocks(port)
    return np.concatenate([np.arange(blocks[f'cube{i}_pos'].start, blocks[f'cube{i}_pos'].stop)
                           for i in range(port.num_cubes)])


def mcnemar_p(b: int, c: int) -> float:
    """Exact two-sided McNemar p: b and c discordant pairs, each 1/2 likely under no difference."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def first_step_over(a: np.ndarray, b: np.ndarray, tol: float) -> int | None:
    """The first step index where two cube-position traces (T, 3 x cubes), compared over their common length,
    put some cube more than tol apart."""
    n = min(len(a), len(b))
    apart = np.linalg.norm((a[:n] - b[:n]).reshape(n, -1, 3), axis=2).max(axis=1)
    over = np.flatnonzero(apart > tol)
    return int(over[0]) if over.size else None


def run_ogbench(ref, ob, goals, start_seed: int, noise: float, seed: int, max_steps: int, cube: np.ndarray):
    """One OGBench episode from ref just reset with start_seed (its observation ob), with the oracle's noise
    stream of that episode."""
    from envs.oracles import CubeOraclePolicy

    policy = CubeOraclePolicy(ref, goals, 1, noise=noise, seed=seed, episode_seeds=[[start_seed]])
    cubes, success, t = [ob[cube].copy()], False, 0
    for t in range(1, max_steps + 1):
        ob, _, terminated, truncated, info = ref.step(policy(ob.astype(np.float32)[None, None])[0, 0])
        cubes.append(ob[cube].copy())
        success = bool(info['success'])
        if terminated or truncated:
            break
    return success, t, np.stack(cubes)


def run_port(port, starts: dict, goals, start_seeds, noise: float, seed: int, max_steps: int, batch: int,
             cube: np.ndarray):
    """The port's episodes from the copied starts, `batch` worlds per program, finished worlds skipped."""
    import jax
    import jax.numpy as jnp

    from envs.oracles import CubeOraclePolicy

    n = len(start_seeds)
    states = jax.jit(jax.vmap(port.state_from_arrays))(jax.tree.map(jnp.asarray, starts))
    step = jax.jit(jax.vmap(port.step))
    policy = CubeOraclePolicy(port.reference, goals, n, noise=noise, seed=seed, episode_seeds=np.asarray(start_seeds)[None])
    groups = [jax.tree.map(lambda x, g=g: x[g:g + batch], states) for g in range(0, n, batch)]
    obs = np.array(states.obs)  # a writable copy
    start_obs = obs.copy()
    cubes = [[o[cube].copy()] for o in obs]
    running, success, length = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, int)
    for t in range(1, max_steps + 1):
        actions = np.asarray(policy(obs.astype(np.float32)[None]))[0]
        for gi, g0 in enumerate(range(0, n, batch)):
            idx = np.arange(g0, min(g0 + batch, n))
            if not running[idx].any():
                continue
            groups[gi] = step(groups[gi], jnp.asarray(actions[idx], groups[gi].obs.dtype))
            o, s, d = (np.asarray(x) for x in (groups[gi].obs, groups[gi].success, groups[gi].done))
            for j, i in enumerate(idx):
                if running[i]:
                    obs[i] = o[j]
                    cubes[i].append(o[j, cube].copy())
                    success[i], length[i] = bool(s[j]), t
                    running[i] = not (d[j] or t == max_steps)
        if not running.any():
            break
    return success, length, [np.stack(c) for c in cubes], start_obs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('env_id', help='a cube singletask id, e.g. cube-single-play-singletask-task4-v0')
    p.add_argument('--episodes', type=int, default=48)
    p.add_argument('--seed', type=int, default=0, help="as envs.parity's --seed: the episodes' start and noise seeds")
    p.add_argument('--noise', type=float, default=0.1, help="plan-oracle noise (OGBench's data collection: 0.1)")
    p.add_argument('--impl', default='jax', choices=['jax', 'warp'])
    p.add_argument('--batch', type=int, default=16, help='MJX worlds per program (16: see envs.parity --rollout-batch)')
    p.add_argument('--long-steps', type=int, default=None,
                   help=f'episodes this long or longer count as long (the first grasp missed); default '
                        f'{LONG_CUBE_SINGLE} for cube-single, 0 (none counted) elsewhere')
    p.add_argument('--json')
    args = p.parse_args(argv)
    if args.long_steps is not None and args.long_steps < 0:
        p.error(f'--long-steps must be 0 (count none) or a number of control steps, got {args.long_steps}')
    warnings.filterwarnings('ignore')
    import jax

    from envs import model_edits, registry
    from vgfm_mjx.evaluation import episode_seeds

    task = registry.task_number(args.env_id)
    if not args.env_id.startswith('cube-') or task is None:
        raise SystemExit(f'{args.env_id}: give a cube singletask id with its task, e.g. cube-single-play-singletask-task4-v0')
    with jax.enable_x64(args.impl == 'jax'):
        port = registry.make(args.env_id, impl=args.impl)
        port.size_for_batch(args.batch)
        ref = port.reference
        goals = port.task_goal_xyzs[task - 1:task]
        seeds = episode_seeds([task - 1], args.episodes, eval_round=args.seed)[0]
        max_steps = int(port.max_episode_steps)
        cube = cube_positions(port)
        long_steps = args.long_steps if args.long_steps is not None else \
            (LONG_CUBE_SINGLE if args.env_id.startswith('cube-single-') else 0)
        t0 = time.perf_counter()
        cpu, arrays = [], []
        for s in seeds:
            ob, _ = ref.reset(seed=int(s))
            arrays.append(port.reference_arrays(ref))  # the start state, before the episode moves it
            cpu.append(run_ogbench(ref, ob, goals, int(s), args.noise, args.seed, max_steps, cube))
        t_cpu = time.perf_counter() - t0
        starts = {k: np.stack([a[k] for a in arrays]) for k in arrays[0]}
        t0 = time.perf_counter()
        m_success, m_length, m_cubes, start_obs = run_port(port, starts, goals, seeds, args.noise, args.seed,
                                                           max_steps, args.batch, cube)
        t_mjx = time.perf_counter() - t0

    rows = []
    for e, s in enumerate(seeds):
        c_success, c_length, c_cubes = cpu[e]
        rows.append({'start_seed': int(s), 'cpu_success': c_success, 'cpu_length': c_length,
                     'mjx_success': bool(m_success[e]), 'mjx_length': int(m_length[e]),
                     'start_cube_err': float(np.abs(start_obs[e, cube] - c_cubes[0]).max()),
                     'cube_apart_1mm_step': first_step_over(c_cubes, m_cubes[e], 1e-3),
                     'cube_apart_1cm_step': first_step_over(c_cubes, m_cubes[e], 1e-2)})
    cs, ms = np.array([r['cpu_success'] for r in rows]), np.array([r['mjx_success'] for r in rows])
    c_len, m_len = (np.array([r[k] for r in rows]) for k in ('cpu_length', 'mjx_length'))

    def discordant(name, c, m):  # pairs where only one side has the property, and McNemar's p for them
        b, d = int((c & ~m).sum()), int((m & ~c).sum())
        return {f'{name}_only_cpu': b, f'{name}_only_mjx': d, f'{name}_mcnemar_p': mcnemar_p(b, d)}

    summary = {'episodes': len(rows), 'cpu_success': float(cs.mean()), 'mjx_success': float(ms.mean()),
               **discordant('success', cs, ms), 'equal_lengths': int((c_len == m_len).sum())}
    if long_steps:
        cl, ml = c_len >= long_steps, m_len >= long_steps
        summary.update(discordant('long', cl, ml), long_both=int((cl & ml).sum()), long_steps=long_steps)
    summary.update({'max_start_cube_err': max(r['start_cube_err'] for r in rows),
                    'seconds': {'cpu': round(t_cpu, 1), 'mjx': round(t_mjx, 1)}})
    out = {'env_id': args.env_id, 'impl': args.impl, 'seed': args.seed, 'noise': args.noise,
           'device': str(jax.devices()[0].device_kind), 'mjx_model_edits': model_edits.recorded(args.impl),
           'summary': summary, 'episodes': rows}
    print(f"{'start seed':>11} {'cpu':>9} {'mjx':>9} {'apart 1mm':>9} {'1cm':>5}")
    for r in rows:
        if r['cpu_length'] != r['mjx_length'] or r['cpu_success'] != r['mjx_success'] or \
                (long_steps and max(r['cpu_length'], r['mjx_length']) >= long_steps):
            print(f"{r['start_seed']:>11} {int(r['cpu_success'])}/{r['cpu_length']:>3}{'':>4} "
                  f"{int(r['mjx_success'])}/{r['mjx_length']:>3}{'':>4} {str(r['cube_apart_1mm_step']):>9} "
                  f"{str(r['cube_apart_1cm_step']):>5}")
    print(json.dumps(summary))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
