"""OGBench's env from the MJX port's own start states: the reverse of paired_closed_loop.py.

    python bench/replay_port_starts.py cube-single-play-singletask-task4-v0 --episodes 72 --seed 2 \
        --record docs/runs/closed_loop/cube-single-task4-noise0.1-cpu-float64-fittedtips-72ep-seed2.json

`envs.parity --closed-loop` compares two independent samples: OGBench's side starts from its resets, the MJX side
from the port's resets of the same episode seeds (PRNGKey(seed), another draw from the same distribution). When
the MJX side has more long episodes (first grasp missed) than OGBench's, either the port's physics misses more
often or its starts happened to be harder. paired_closed_loop.py copies OGBench's starts into the port; this
copies the port's starts into OGBench: every episode resets the port exactly as MJXBackend.run does, sets
OGBench's env to that state (qpos, qvel, ctrl and the solver's warm start as the port's reset leaves them) and
runs OGBench's plan oracle with the episode's noise stream. With `--record` (that run's envs.parity JSON) each
episode is paired with the MJX side's recorded result from the same start and noise: equal lengths and
discordant long episodes say whether the port's misses are the starts' or the physics'. No MJX rollout runs, so
a 200-episode replay takes minutes on one CPU core. cube-single, cube-double and scene (its four plan oracles
sequenced as in envs.parity; OGBench's set_state also takes the port's button states, which set its locks); the
port's reset in float64 (impl='jax') or float32 (impl='warp') as the record's side ran it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np
from paired_closed_loop import (cube_port, discordant_counts, episode_arguments, long_steps_argument, long_steps_of,
                                run_ogbench)


def port_start(reset, task: int, seed: int):
    """The port's reset (`reset`: its jitted reset_task) of one episode as MJXBackend.run draws it (PRNGKey of
    the uint32 episode seed)."""
    import jax

    state = reset(jax.random.PRNGKey(np.uint32(seed)), task - 1)
    start = {'qpos': np.asarray(state.data.qpos, np.float64), 'qvel': np.asarray(state.data.qvel, np.float64),
             'ctrl': np.asarray(state.data.ctrl, np.float64), 'qacc_warmstart': np.asarray(state.data.qacc_warmstart, np.float64),
             'cfrc_ext': np.asarray(state.data.cfrc_ext, np.float64), 'obs': np.asarray(state.obs, np.float64)}
    if 'button_states' in state.extras:  # scene
        start['button_states'] = np.asarray(state.extras['button_states'], np.int64)
    return start


def ogbench_at(ref, start: dict, seed: int) -> np.ndarray:
    """OGBench's env reset with the episode's seed (task, goal and success flag as its reset sets them), then moved
    to the port's start; returns its observation there."""
    ref.reset(seed=int(seed))
    d = ref.unwrapped._data
    d.ctrl[:] = start['ctrl']
    d.qacc_warmstart[:] = start['qacc_warmstart']
    buttons = (start['button_states'],) if 'button_states' in start else ()  # scene: its locks follow them
    ref.unwrapped.set_state(start['qpos'], start['qvel'], *buttons)  # and mj_forward
    # The gripper-contact feature reads cfrc_ext, which mj_forward leaves alone: a reset's value is the one its goal
    # pass left (OGBench's from its own draw for this seed, the port's from its own), so it comes from the port too.
    d.cfrc_ext[:] = start['cfrc_ext']
    return ref.unwrapped.compute_observation()


def recorded_episodes(path: str, env_id: str, episodes: int) -> dict:
    """The per-episode success and length of both sides of an envs.parity closed-loop JSON for env_id."""
    with open(path) as f:
        rec = json.load(f)
    for block in rec.get('closed_loop', []):
        for row in block['tasks']:
            if row['env_id'] == env_id:
                got = len(row['per_episode']['mjx']['length'])
                if got != episodes:
                    raise SystemExit(f'{path}: {env_id} has {got} episodes per side; pass --episodes {got}')
                return {'seed': rec.get('seed'), 'policy': block['policy'], **row['per_episode']}
    raise SystemExit(f'{path}: no closed-loop row for {env_id} (give the envs.parity --json of that run)')


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    episode_arguments(p, 48)
    p.add_argument('--record', metavar='JSON', help="the envs.parity --closed-loop JSON of the run whose MJX side "
                   "started from these states (same env, --seed and --episodes): pairs each episode with its result")
    long_steps_argument(p)
    p.add_argument('--json')
    args = p.parse_args(argv)
    long_steps = long_steps_of(p, args)
    record = recorded_episodes(args.record, args.env_id, args.episodes) if args.record else None
    if record is not None and record['seed'] not in (None, args.seed):
        p.error(f"{args.record} ran with --seed {record['seed']}, not {args.seed}")
    warnings.filterwarnings('ignore')
    import jax

    from envs.oracles import task_goals
    from vgfm_mjx.evaluation import episode_seeds

    with jax.enable_x64(args.impl == 'jax'):
        port, task = cube_port(args.env_id, args.impl, 1, families=('cube', 'scene'))
        ref = port.reference
        reset = jax.jit(port.reset_task)
        goals = task_goals(port, task - 1)
        seeds = episode_seeds([task - 1], args.episodes, eval_round=args.seed)[0]
        max_steps = int(port.max_episode_steps)
        t0 = time.perf_counter()
        rows = []
        for e, s in enumerate(seeds):
            start = port_start(reset, task, int(s))
            ob = ogbench_at(ref, start, int(s))
            success, length, _, _ = run_ogbench(ref, ob, goals, int(s), args.noise, args.seed, max_steps)
            row = {'start_seed': int(s), 'start_obs_err': float(np.abs(ob - start['obs']).max()),
                   'ogbench_success': success, 'ogbench_length': length}
            if record is not None:
                for side in ('mjx', 'cpu'):  # the port from the same start; OGBench from its own start
                    row[f'recorded_{side}_success'] = bool(record[side]['success'][e])
                    row[f'recorded_{side}_length'] = int(record[side]['length'][e])
            rows.append(row)
        seconds = time.perf_counter() - t0

    og_s = np.array([r['ogbench_success'] for r in rows])
    og_l = np.array([r['ogbench_length'] for r in rows])
    summary = {'episodes': len(rows), 'ogbench_from_port_starts_success': float(og_s.mean()),
               'max_start_obs_err': max(r['start_obs_err'] for r in rows), 'seconds': round(seconds, 1)}
    if long_steps:
        summary.update(long_steps=long_steps, long_ogbench_from_port_starts=int((og_l >= long_steps).sum()))
    if record is not None:
        m_s = np.array([r['recorded_mjx_success'] for r in rows])
        m_l = np.array([r['recorded_mjx_length'] for r in rows])
        c_l = np.array([r['recorded_cpu_length'] for r in rows])
        summary.update({'recorded_mjx_success': float(m_s.mean()),
                        'recorded_cpu_success': float(np.mean([r['recorded_cpu_success'] for r in rows])),
                        'equal_lengths_with_mjx': int((og_l == m_l).sum()),
                        **discordant_counts('success', og_s, m_s, 'ogbench', 'mjx')})
        if long_steps:
            summary.update({'long_recorded_mjx': int((m_l >= long_steps).sum()),
                            'long_recorded_cpu_own_starts': int((c_l >= long_steps).sum()),
                            'long_both': int(((og_l >= long_steps) & (m_l >= long_steps)).sum()),
                            **discordant_counts('long', og_l >= long_steps, m_l >= long_steps, 'ogbench', 'mjx')})
    print(f"{'start seed':>11} {'ogbench':>9} {'mjx (rec.)':>10}")
    for r in rows:
        m = (r.get('recorded_mjx_success'), r.get('recorded_mjx_length'))
        if (m[1] is not None and m[1] != r['ogbench_length']) or (long_steps and r['ogbench_length'] >= long_steps):
            print(f"{r['start_seed']:>11} {int(r['ogbench_success'])}/{r['ogbench_length']:>3}{'':>4} "
                  f"{'-' if m[0] is None else f'{int(m[0])}/{m[1]:>3}':>10}")
    print(json.dumps(summary))
    if args.json:
        from envs import model_edits

        out = {'env_id': args.env_id, 'seed': args.seed, 'noise': args.noise, 'impl': args.impl, 'record': args.record,
               'mjx_model_edits': model_edits.recorded(args.impl), 'summary': summary, 'episodes': rows}
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
