"""One-step agreement along the plan oracle's own trajectories: OGBench's env against the MJX port.

    python bench/oracle_one_step.py cube-double-play-singletask-task4-v0 --episodes 2 --seed 0 --json F

`envs.parity`'s one-step agreement copies states reached by uniform random actions, which never press one cube onto
another or hold a cube in the gripper for long. Here OGBench's env runs the plan oracle's episodes (the starts and
noise of bench/paired_closed_loop.py with the same --seed), every state on the way is copied into the port
(`state_from_arrays`) and stepped once with the action OGBench took there, and the port's next observation is
compared with OGBench's. Per step: the largest cube-position error (metres) and the largest error of any observation
entry. The steps where the error peaks say in which phase of the task (grasp, carry, release, one cube pressed on
another) the two physics differ, which the closed-loop parting of paired_closed_loop.py cannot: there every
difference compounds. CPU, float64 (impl='jax') or float32 (impl='warp').

The error splits in two: C MuJoCo on the port's edited model (`port.mj_model`: envs.model_edits), stepped from
the same state with the control OGBench set, against OGBench (what the model edits change), and the port against
that (what MJX changes; with impl='jax' its IK too, which sets the port's control). Both are reported per phase.
`--edits-only --keep-meshes BODY ...` leaves those gripper links' meshes as OGBench has them: which link's boxes
make the difference (docs/parity.md finding 51).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np
from paired_closed_loop import cube_port, cube_positions, episode_arguments, run_ogbench

from envs.manipspace import XYZ_CENTER, XYZ_SCALE


def one_step_errors(port, states: list[dict], actions: list, next_obs: np.ndarray, batch: int,
                    cube: np.ndarray) -> dict:
    """Every state of one OGBench episode copied into the port and stepped once with OGBench's action there,
    `batch` states per program: per step, the largest cube-position error (metres) and the largest error of any
    observation entry against OGBench's next observation."""
    import jax
    import jax.numpy as jnp

    from_arrays, step = jax.jit(jax.vmap(port.state_from_arrays)), jax.jit(jax.vmap(port.step))
    dtype = jnp.zeros(()).dtype
    obs = []
    for g in range(0, len(states), batch):
        chunk = states[g:g + batch]
        pad = batch - len(chunk)  # one program size: the last group is padded with copies of its first state
        arrays = {k: jnp.asarray(np.stack([c[k] for c in chunk] + [chunk[0][k]] * pad)) for k in chunk[0]}
        acts = jnp.asarray(np.stack(actions[g:g + batch] + [actions[g]] * pad), dtype)
        obs.append(np.asarray(step(from_arrays(arrays), acts).obs, np.float64)[:len(chunk)])
    err = np.abs(np.concatenate(obs) - next_obs)
    cube_err = np.linalg.norm(err[:, cube].reshape(len(err), -1, 3), axis=2).max(axis=1) / XYZ_SCALE
    return {'cube_err_m': cube_err, 'obs_err': err.max(axis=1), 'obs': np.concatenate(obs)}


def edited_c_cube_errors(port, states: list[dict], next_qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """C MuJoCo on the port's edited model, from every state of an OGBench episode with the control OGBench set
    there, one control step: per step, the largest cube-position error (metres) against OGBench's next state, and
    the cube positions it reached."""
    import mujoco

    m = port.mj_model
    d = mujoco.MjData(m)
    adr = np.concatenate([np.arange(a, a + 3) for a in port.cube_qpos])
    reached = []
    for s in states:
        for k in ('qpos', 'qvel', 'act', 'qacc_warmstart'):
            getattr(d, k)[:] = s[k]
        d.ctrl[:] = s['step_ctrl']
        d.mocap_pos[port.target_mocap] = s['goal_xyzs']
        mujoco.mj_step(m, d, nstep=int(port.n_substeps))
        reached.append(d.qpos[adr].copy())
    reached = np.stack(reached)
    err = np.linalg.norm((reached - next_qpos[:, adr]).reshape(len(reached), -1, 3), axis=2).max(axis=1)
    return err, reached


def phase_of(ob: np.ndarray, num_cubes: int) -> str:
    """A coarse label of what the arm does to the cubes at an observation (OGBench's manipulation layout):
    'stacked' when a cube rests on or is pressed onto another, else 'held' when the gripper is closed on
    something, else 'free'."""
    z = np.array([ob[19 + 9 * i + 2] / XYZ_SCALE + XYZ_CENTER[2] for i in range(num_cubes)])
    xy = np.stack([ob[19 + 9 * i:21 + 9 * i] / XYZ_SCALE for i in range(num_cubes)])
    for i in range(num_cubes):
        for j in range(num_cubes):
            if i != j and 0.03 < z[i] - z[j] < 0.05 and np.linalg.norm(xy[i] - xy[j]) < 0.04:  # 4-cm cubes
                return 'stacked'
    return 'held' if ob[18] > 0.5 else 'free'  # ob[18]: OGBench's gripper-contact feature


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    episode_arguments(p, 4)
    p.add_argument('--batch', type=int, default=16, help='copied states per program')
    p.add_argument('--edits-only', action='store_true',
                   help="only C MuJoCo on the port's edited model against OGBench (what the model edits change; "
                        'no MJX, minutes instead of hours on a CPU)')
    p.add_argument('--model-edits', nargs='+', metavar='EDIT',
                   help='--edits-only: C MuJoCo on OGBench\'s model with these envs.model_edits instead of the port\'s '
                        '(e.g. cylinders_to_boxes gripper_meshes_to_slab_boxes, the JAX model before finding 50)')
    p.add_argument('--keep-meshes', nargs='+', metavar='BODY', default=[],
                   help="--edits-only: leave these gripper bodies' meshes as OGBench has them (e.g. base "
                        "left_spring_link right_spring_link): which link's boxes make the difference")
    p.add_argument('--json')
    args = p.parse_args(argv)
    if (args.model_edits or args.keep_meshes) and not args.edits_only:
        p.error('--model-edits and --keep-meshes go with --edits-only (the port itself keeps its own model)')
    warnings.filterwarnings('ignore')
    import jax

    from envs import model_edits
    from vgfm_mjx.evaluation import episode_seeds

    with jax.enable_x64(args.impl == 'jax'):
        port, task = cube_port(args.env_id, args.impl, args.batch)
        ref, cube = port.reference, cube_positions(port)
        if args.model_edits or args.keep_meshes:
            import copy

            port.mj_model = model_edits.apply(copy.deepcopy(ref.unwrapped._model),
                                              args.model_edits or model_edits.JAX_EDITS, args.keep_meshes)
        goals = port.task_goal_xyzs[task - 1:task]
        seeds = episode_seeds([task - 1], args.episodes, eval_round=args.seed)[0]
        rows, per_phase, t_cpu, t_mjx = [], {}, 0.0, 0.0
        for s in seeds:
            t0 = time.perf_counter()
            ob, _ = ref.reset(seed=int(s))
            success, length, trace, (states, actions) = run_ogbench(
                ref, ob, goals, int(s), args.noise, args.seed, int(port.max_episode_steps), port.reference_arrays)
            next_qpos = np.stack([st['qpos'] for st in states[1:]] + [ref.unwrapped._data.qpos.copy()])
            edit_err, edit_cubes = edited_c_cube_errors(port, states, next_qpos)
            t1 = time.perf_counter()
            phases = [phase_of(o, port.num_cubes) for o in trace[:-1]]
            row = {'start_seed': int(s), 'cpu_success': success, 'cpu_length': length,
                   'edited_c_cube_err_m': [float(x) for x in edit_err], 'phase': phases}
            if args.edits_only:
                t_cpu += t1 - t0
                for ph, ee in zip(phases, edit_err):
                    per_phase.setdefault('edits', {}).setdefault(ph, []).append(ee)
                rows.append(row | {'max_cube_err_m': float(edit_err.max()), 'max_cube_err_step': int(edit_err.argmax())})
                continue
            err = one_step_errors(port, states, actions, trace[1:], args.batch, cube)
            t_cpu, t_mjx = t_cpu + t1 - t0, t_mjx + time.perf_counter() - t1
            port_cubes = err['obs'][:, cube] / XYZ_SCALE + np.tile(XYZ_CENTER, port.num_cubes)
            port_err = np.linalg.norm((port_cubes - edit_cubes).reshape(len(edit_cubes), -1, 3), axis=2).max(axis=1)
            for ph, e, ee, pe in zip(phases, err['cube_err_m'], edit_err, port_err):
                for name, v in (('total', e), ('edits', ee), ('port', pe)):
                    per_phase.setdefault(name, {}).setdefault(ph, []).append(v)
            ce = err['cube_err_m']
            rows.append(row | {'max_cube_err_m': float(ce.max()), 'max_cube_err_step': int(ce.argmax()),
                               'max_cube_err_phase': phases[int(ce.argmax())],
                               'cube_err_m': [float(x) for x in ce], 'obs_err': [float(x) for x in err['obs_err']],
                               'port_vs_edited_c_cube_err_m': [float(x) for x in port_err]})
    every = np.concatenate([r['edited_c_cube_err_m' if args.edits_only else 'cube_err_m'] for r in rows])

    def stats(v):
        return {'steps': len(v), 'median_cube_err_m': float(np.median(v)), 'p99_cube_err_m': float(np.quantile(v, 0.99)),
                'max_cube_err_m': float(np.max(v))}
    # total: the port against OGBench; edits: C on the edited model against OGBench; port: the port against that
    summary = {'episodes': len(rows), **stats(every),
               'by_phase': {name: {ph: stats(v) for ph, v in sorted(d.items())} for name, d in per_phase.items()},
               'seconds': {'cpu': round(t_cpu, 1), 'mjx': round(t_mjx, 1)}}
    print(f"{'phase':>8} {'steps':>6}   median / p99 / max (m): " + (f"{'C edited vs OGBench'}" if args.edits_only else
          f"{'port vs OGBench':<28} {'C edited vs OGBench':<28} {'port vs C edited'}"))
    names = ('edits',) if args.edits_only else ('total', 'edits', 'port')
    for ph in summary['by_phase']['edits']:
        cells = [summary['by_phase'][name][ph] for name in names]
        print(f"{ph:>8} {cells[0]['steps']:>6}   " + ' '.join(
            f"{c['median_cube_err_m']:.1e} / {c['p99_cube_err_m']:.1e} / {c['max_cube_err_m']:.1e}  " for c in cells))
    print(json.dumps({k: v for k, v in summary.items() if k != 'by_phase'}))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump({'env_id': args.env_id, 'impl': args.impl, 'seed': args.seed, 'noise': args.noise,
                       'device': str(jax.devices()[0].device_kind), 'mjx_model_edits': model_edits.recorded(args.impl),
                       'c_model_edits': args.model_edits or model_edits.recorded(args.impl),
                       'c_kept_meshes': args.keep_meshes,
                       'summary': summary, 'episodes': rows}, f, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
