"""Closed loops from the same start states with the same oracle noise: OGBench's env against the MJX port, paired.

    python bench/paired_closed_loop.py cube-single-play-singletask-task4-v0 --episodes 48 --seed 0 --json F

`envs.parity --closed-loop` compares two independent samples: the MJX side draws its own start states. Here every
episode starts from OGBench's reset state (seeds as envs.parity's, `episode_seeds`), copied into the port
(`state_from_arrays`), and both sides' plan oracles draw the same per-episode noise (envs.oracles), so an episode
that one side solves quickly and the other retries or fails points at the physics. Per episode: success, length,
the first control step at which some cube's positions on the two sides differ by more than 0.1 mm, 1 mm and 1 cm
(in metres: observations hold positions times XYZ_SCALE), which cube parts by 1 cm first, and the largest distance.
Summary: the episodes of equal length, the discordant pairs (success; for cube-single also long episodes, where
the first grasp missed: `--long-steps`) and McNemar's exact two-sided p for them. Both sides' oracles read
float32 observations, as they do in envs.parity. cube-single and cube-double; CPU, float64 (impl='jax') or
float32 (impl='warp').

`--against ogbench --perturb EPS` is the yardstick for those figures: OGBench's env against itself, the second copy
started with every cube moved EPS metres sideways (a seeded direction per cube and episode). How soon two OGBench
runs part from a start EPS apart says how much of a parting between OGBench and the port the task's own chaos
explains. `--perturb 0` must give identical episodes (a check of the harness).

    python bench/paired_closed_loop.py cube-double-play-singletask-task4-v0 --against ogbench --perturb 1e-6
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings

import numpy as np

from envs.manipspace import XYZ_SCALE
from vgfm_mjx import compile_cache

LONG_CUBE_SINGLE = 100  # control steps: cube-single's episodes are ~64 steps when the first grasp holds, 150+ when it misses
# what the port's reset leaves zero and OGBench's reset leaves as its goal pass (two random steps) set them
ZERO_AT_PORT_RESET = ('ctrl', 'act', 'qacc_warmstart', 'cfrc_ext')
APART_M = {'0.1mm': 1e-4, '1mm': 1e-3, '1cm': 1e-2}  # cube distances between the sides whose first step is reported


def cube_positions(port) -> np.ndarray:
    """Observation indices of every cube's position (envs.parity.observation_blocks' 'cube{i}_pos')."""
    from envs.parity import observation_blocks

    blocks = observation_blocks(port)
    return np.concatenate([np.arange(blocks[f'cube{i}_pos'].start, blocks[f'cube{i}_pos'].stop)
                           for i in range(port.num_cubes)])


def cube_port(env_id: str, impl: str, batch: int, families: tuple[str, ...] = ('cube',)):
    """The MJX port of a singletask id of one of `families` (cube; replay_port_starts.py also takes scene) and its
    task number (an id without its task, or another family, stops with a message); call it inside the precision
    context the port runs in."""
    from envs import registry

    task = registry.task_number(env_id)
    if not env_id.startswith(tuple(f'{f}-' for f in families)) or task is None:
        raise SystemExit(f"{env_id}: give a {' or '.join(families)} singletask id with its task, "
                         'e.g. cube-double-play-singletask-task4-v0')
    port = registry.make(env_id, impl=impl)
    port.size_for_batch(batch)
    return port, task


def mcnemar_p(b: int, c: int) -> float:
    """Exact two-sided McNemar p: b and c discordant pairs, each 1/2 likely under no difference."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def discordant_counts(name: str, a: np.ndarray, b: np.ndarray, a_name: str, b_name: str) -> dict:
    """The pairs where only one side has the (boolean) property, and McNemar's exact p for them."""
    only_a, only_b = int((a & ~b).sum()), int((b & ~a).sum())
    return {f'{name}_only_{a_name}': only_a, f'{name}_only_{b_name}': only_b, f'{name}_mcnemar_p': mcnemar_p(only_a, only_b)}


def cube_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T, cubes) distances in metres between two cube-position traces (T, 3 x cubes, observation units), over
    their common length."""
    n = min(len(a), len(b))
    return np.linalg.norm((a[:n] - b[:n]).reshape(n, -1, 3), axis=2) / XYZ_SCALE


def first_step_over(a: np.ndarray, b: np.ndarray, tol: float) -> int | None:
    """The first step index where two cube-position traces (observation units) put some cube more than tol
    metres apart."""
    over = np.flatnonzero(cube_distances(a, b).max(axis=1) > tol)
    return int(over[0]) if over.size else None


def parting(a: np.ndarray, b: np.ndarray) -> dict:
    """Where and how far two cube-position traces part: the first step over each APART_M distance, the cube
    that passes 1 cm first, the largest distance (metres)."""
    dist = cube_distances(a, b)
    out = {f'cube_apart_{k}_step': first_step_over(a, b, tol) for k, tol in APART_M.items()}
    t = out['cube_apart_1cm_step']
    out['cube_apart_1cm_first'] = None if t is None else int(np.argmax(dist[t]))
    out['max_cube_apart_m'] = float(dist.max())
    return out


def perturbed_start(ref, port, eps: float, rng: np.random.Generator) -> np.ndarray:
    """Move every cube of OGBench's env ref (just reset) eps metres sideways in a random direction, as a start
    a hair from the reset's; returns the observation there."""
    u = ref.unwrapped
    qpos, qvel = u._data.qpos.copy(), u._data.qvel.copy()
    for adr in port.cube_qpos:
        angle = rng.uniform(0, 2 * np.pi)
        qpos[adr:adr + 2] += eps * np.array([np.cos(angle), np.sin(angle)])
    u.set_state(qpos, qvel)  # and mj_forward, as the reset ends
    return u.compute_observation()


def run_ogbench(ref, ob, goals, start_seed: int, noise: float, seed: int, max_steps: int, snapshot=None):
    """One OGBench episode from ref just reset with start_seed (its observation ob), with the oracle's noise
    stream of that episode (goals as envs.oracles.task_goals gives them: cube's array or scene's dict). With
    snapshot (the port's reference_arrays), also the state before every step, with the control OGBench's
    controller set in that step under 'step_ctrl', and the action taken there."""
    from envs.oracles import oracle_policy

    policy = oracle_policy(ref, goals, 1, noise=noise, seed=seed, episode_seeds=[[start_seed]])
    trace, states, actions, success, t = [ob.copy()], [], [], False, 0
    for t in range(1, max_steps + 1):
        action = policy(ob.astype(np.float32)[None, None])[0, 0]
        if snapshot is not None:
            states.append(snapshot(ref))
            actions.append(np.asarray(action, np.float64))
        ob, _, terminated, truncated, info = ref.step(action)
        if snapshot is not None:
            states[-1]['step_ctrl'] = ref.unwrapped._data.ctrl.copy()
        trace.append(ob.copy())
        success = bool(info['success'])
        if terminated or truncated:
            break
    return success, t, np.stack(trace), (states, actions)


def run_port(port, starts: dict, goals, start_seeds, noise: float, seed: int, max_steps: int, batch: int):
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
    traces = [[o.copy()] for o in obs]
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
                    traces[i].append(o[j].copy())
                    success[i], length[i] = bool(s[j]), t
                    running[i] = not (d[j] or t == max_steps)
        if not running.any():
            break
    return success, length, [np.stack(c) for c in traces]


def episode_arguments(p: argparse.ArgumentParser, episodes: int) -> None:
    """The arguments that choose the oracle's episodes and the port (shared with oracle_one_step.py)."""
    p.add_argument('env_id', help='a cube singletask id (replay_port_starts.py: or scene), e.g. '
                   'cube-double-play-singletask-task4-v0')
    p.add_argument('--episodes', type=int, default=episodes)
    p.add_argument('--seed', type=int, default=0, help="as envs.parity's --seed: the episodes' start and noise seeds")
    p.add_argument('--noise', type=float, default=0.1, help="plan-oracle noise (OGBench's data collection: 0.1)")
    p.add_argument('--impl', default='jax', choices=['jax', 'warp'])


def long_steps_argument(p: argparse.ArgumentParser) -> None:
    """--long-steps: the episode length from which an episode counts as long (read it with `long_steps_of`)."""
    p.add_argument('--long-steps', type=int, default=None,
                   help=f'episodes this long or longer count as long (the first grasp missed); default '
                        f'{LONG_CUBE_SINGLE} for cube-single, 0 (none counted) elsewhere')


def long_steps_of(p: argparse.ArgumentParser, args) -> int:
    """--long-steps as given (0: count none; a negative number stops with a message), else the env's default."""
    if args.long_steps is not None and args.long_steps < 0:
        p.error(f'--long-steps must be 0 (count none) or a number of control steps, got {args.long_steps}')
    if args.long_steps is not None:
        return args.long_steps
    return LONG_CUBE_SINGLE if args.env_id.startswith('cube-single-') else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    episode_arguments(p, 48)
    compile_cache.add_argument(p)
    p.add_argument('--against', default='mjx', choices=['mjx', 'ogbench'],
                   help="the second side: the MJX port, or OGBench's env again from a perturbed start (--perturb)")
    p.add_argument('--perturb', type=float, metavar='EPS',
                   help='--against ogbench: metres each cube of the second side starts moved sideways')
    p.add_argument('--zero-reset-leftovers', action='store_true',
                   help="start the port from OGBench's reset with ctrl, act, the solver's warm start and the contact "
                        "forces zeroed, as the port's own reset leaves them (OGBench's reset leaves its goal pass's "
                        "there): whether that hidden state changes the episodes")
    p.add_argument('--batch', type=int, default=16, help='MJX worlds per program (16: see envs.parity --rollout-batch)')
    long_steps_argument(p)
    p.add_argument('--json')
    p.add_argument('--traces', metavar='NPZ', help="save both sides' observations of every step: cpu_E and "
                   f"<other>_E for episode E (float64; cube positions are x{XYZ_SCALE:g} metres)")
    args = p.parse_args(argv)
    long_steps = long_steps_of(p, args)
    if (args.against == 'ogbench') != (args.perturb is not None):
        p.error('--perturb EPS goes with --against ogbench, and --against ogbench needs it (0: identical starts)')
    if args.zero_reset_leftovers and args.against != 'mjx':
        p.error("--zero-reset-leftovers changes the port's start; it goes with --against mjx")
    if args.perturb is not None and args.perturb < 0:
        p.error(f'--perturb is a distance in metres, got {args.perturb}')
    other = 'mjx' if args.against == 'mjx' else 'perturbed'  # the second side's name in the output
    warnings.filterwarnings('ignore')
    import jax

    from envs import model_edits
    from vgfm_mjx.evaluation import episode_seeds

    compile_cache.enable_for_impl(args.compile_cache, args.impl)

    with jax.enable_x64(args.impl == 'jax'):
        port, task = cube_port(args.env_id, args.impl, args.batch)
        ref = port.reference
        goals = port.task_goal_xyzs[task - 1:task]
        seeds = episode_seeds([task - 1], args.episodes, eval_round=args.seed)[0]
        max_steps = int(port.max_episode_steps)
        cube = cube_positions(port)
        t0 = time.perf_counter()
        cpu, arrays = [], []
        for s in seeds:
            ob, _ = ref.reset(seed=int(s))
            arrays.append(port.reference_arrays(ref))  # the start state, before the episode moves it
            cpu.append(run_ogbench(ref, ob, goals, int(s), args.noise, args.seed, max_steps))
        t_cpu = time.perf_counter() - t0
        t0 = time.perf_counter()
        if args.against == 'mjx':
            starts = {k: np.stack([a[k] for a in arrays]) for k in arrays[0]}
            if args.zero_reset_leftovers:
                starts.update({k: np.zeros_like(starts[k]) for k in ZERO_AT_PORT_RESET})
            o_success, o_length, o_obs = run_port(port, starts, goals, seeds, args.noise, args.seed, max_steps,
                                                  args.batch)
        else:
            perturbed = []
            for s in seeds:
                ref.reset(seed=int(s))
                ob = perturbed_start(ref, port, args.perturb, np.random.default_rng([args.seed, int(s)]))
                perturbed.append(run_ogbench(ref, ob, goals, int(s), args.noise, args.seed, max_steps))
            o_success, o_length, o_obs, _ = zip(*perturbed)
        t_other = time.perf_counter() - t0

    rows = []
    for e, s in enumerate(seeds):
        c_success, c_length, c_obs, _ = cpu[e]
        c_cubes, o_cubes = c_obs[:, cube], o_obs[e][:, cube]
        start_err = float(cube_distances(c_cubes[:1], o_cubes[:1]).max())  # metres, the farthest cube
        rows.append({'start_seed': int(s), 'cpu_success': c_success, 'cpu_length': c_length,
                     f'{other}_success': bool(o_success[e]), f'{other}_length': int(o_length[e]),
                     'start_cube_err_m': start_err, **parting(c_cubes, o_cubes)})
    cs, ms = np.array([r['cpu_success'] for r in rows]), np.array([r[f'{other}_success'] for r in rows])
    c_len, m_len = (np.array([r[k] for r in rows]) for k in ('cpu_length', f'{other}_length'))

    summary = {'episodes': len(rows), 'cpu_success': float(cs.mean()), f'{other}_success': float(ms.mean()),
               **discordant_counts('success', cs, ms, 'cpu', other), 'equal_lengths': int((c_len == m_len).sum())}
    if long_steps:
        cl, ml = c_len >= long_steps, m_len >= long_steps
        summary.update(discordant_counts('long', cl, ml, 'cpu', other), long_both=int((cl & ml).sum()), long_steps=long_steps)
    for k in APART_M:  # episodes whose cubes never part that far, and the median first step of the others
        steps = [r[f'cube_apart_{k}_step'] for r in rows if r[f'cube_apart_{k}_step'] is not None]
        summary[f'never_apart_{k}'] = len(rows) - len(steps)
        summary[f'median_apart_{k}_step'] = float(np.median(steps)) if steps else None
    summary.update({'max_start_cube_err_m': max(r['start_cube_err_m'] for r in rows),
                    'seconds': {'cpu': round(t_cpu, 1), other: round(t_other, 1)}})
    out = {'env_id': args.env_id, 'against': args.against, 'seed': args.seed, 'noise': args.noise,
           'summary': summary, 'episodes': rows}
    if args.against == 'mjx':
        out.update(impl=args.impl, device=str(jax.devices()[0].device_kind), mjx_model_edits=model_edits.recorded(args.impl),
                   zero_reset_leftovers=args.zero_reset_leftovers)
    else:
        out.update(perturb_m=args.perturb)
    print(f"{'start seed':>11} {'cpu':>9} {other:>9} {'apart 0.1mm':>11} {'1mm':>5} {'1cm':>5}")
    for r in rows:
        if r['cpu_length'] != r[f'{other}_length'] or r['cpu_success'] != r[f'{other}_success'] or \
                (long_steps and max(r['cpu_length'], r[f'{other}_length']) >= long_steps):
            print(f"{r['start_seed']:>11} {int(r['cpu_success'])}/{r['cpu_length']:>3}{'':>4} "
                  f"{int(r[f'{other}_success'])}/{r[f'{other}_length']:>3}{'':>4} "
                  f"{str(r['cube_apart_0.1mm_step']):>11} {str(r['cube_apart_1mm_step']):>5} "
                  f"{str(r['cube_apart_1cm_step']):>5}")
    print(json.dumps(summary))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    if args.traces:
        np.savez_compressed(args.traces, **{f'cpu_{e}': cpu[e][2] for e in range(len(rows))},
                            **{f'{other}_{e}': np.asarray(o_obs[e]) for e in range(len(rows))})
    return 0


if __name__ == '__main__':
    sys.exit(main())
