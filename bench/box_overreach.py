"""Where the JAX model's gripper boxes reach past OGBench's meshes: the robot parts that touch the cubes along the
plan oracle's episodes, in OGBench's model and in the port's edited one (envs.model_edits), both in C MuJoCo from
the same states.

    python bench/box_overreach.py cube-double-play-singletask-task4-v0 --episodes 4 --seed 0 --json F

OGBench's env runs the oracle's episodes (the starts and noise of bench/paired_closed_loop.py with the same --seed).
Every state on the way is copied into OGBench's model and into the port's `mj_model` (the JAX model: the gripper
meshes as boxes), and C MuJoCo's collision (mj_forward) lists the contacts in each. Per phase of the task (free,
held, stacked: oracle_one_step.phase_of), the number of states in which each robot body touches a cube, in each
model. Where a box touches a cube in a state in which no mesh of the same rigid link touches that cube in OGBench,
the box's depth and the gap between OGBench's mesh and that cube (mj_geomDistance) say by how much the box reaches
past the mesh (the pads, boxes in both models, are left out of this comparison).
The edits change only geoms (the gripper meshes, and the wrist's cylinder, which is compared the same way), so
these states are where C MuJoCo on the edited model can move the cubes differently from OGBench (docs/parity.md,
finding 50). CPU only, no MJX.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import warnings

import numpy as np
from oracle_one_step import phase_of
from paired_closed_loop import cube_port, episode_arguments, run_ogbench


def robot_cube_contacts(m, d, cube_bodies: set[int]) -> list[tuple[int, int, float]]:
    """(robot geom, cube geom, depth) of every contact between a robot geom and a cube in d (after mj_forward)."""
    out = []
    for c in d.contact[:d.ncon]:
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        if (b1 in cube_bodies) != (b2 in cube_bodies):
            robot, cube = (c.geom2, c.geom1) if b1 in cube_bodies else (c.geom1, c.geom2)
            if m.body(m.geom_bodyid[robot]).name.startswith('ur5e/'):
                out.append((int(robot), int(cube), float(c.dist)))
    return out


def body_name(m, g: int) -> str:
    return m.body(m.geom_bodyid[g]).name.split('/')[-1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    episode_arguments(p, 4)
    p.add_argument('--json')
    args = p.parse_args(argv)
    if args.impl != 'jax':
        p.error('--impl warp collides OGBench\'s own meshes: there is no edited model to compare')
    warnings.filterwarnings('ignore')
    import mujoco

    from vgfm_mjx.evaluation import episode_seeds

    port, task = cube_port(args.env_id, 'jax', 1)
    ref = port.reference
    goals = port.task_goal_xyzs[task - 1:task]
    seeds = episode_seeds([task - 1], args.episodes, eval_round=args.seed)[0]
    mo, me = ref.unwrapped._model, port.mj_model
    models = {'ogbench': mo, 'edited': me}
    data = {k: mujoco.MjData(m) for k, m in models.items()}
    cube_bodies = {b for b in range(mo.nbody) if mo.body(b).name.startswith('object_')}
    # the geoms the edits changed (meshes and visual geoms that became boxes), grouped by the rigid link they move with
    changed = {g for g in range(mo.ngeom) if (mo.geom_type[g], mo.geom_contype[g], mo.geom_conaffinity[g])
               != (me.geom_type[g], me.geom_contype[g], me.geom_conaffinity[g]) or not np.array_equal(
                   mo.geom_size[g], me.geom_size[g])}
    meshes_of = {}  # link -> OGBench's colliding meshes on it (what the boxes there stand in for)
    for g in changed:
        if mo.geom_contype[g] or mo.geom_conaffinity[g]:
            meshes_of.setdefault(int(mo.body_weldid[mo.geom_bodyid[g]]), []).append(g)
    touching = {ph: {k: collections.Counter() for k in models} for ph in ('free', 'held', 'stacked')}
    states_per_phase = collections.Counter()
    extra, episodes = [], []
    for s in seeds:
        ob, _ = ref.reset(seed=int(s))
        success, length, trace, (states, _) = run_ogbench(ref, ob, goals, int(s), args.noise, args.seed,
                                                          int(port.max_episode_steps), port.reference_arrays)
        episodes.append({'start_seed': int(s), 'success': success, 'length': length})
        for t, (st, o) in enumerate(zip(states, trace[:-1])):
            ph = phase_of(o, port.num_cubes)
            states_per_phase[ph] += 1
            found = {}
            for k, m in models.items():
                d = data[k]
                d.qpos[:], d.qvel[:] = st['qpos'], st['qvel']
                d.mocap_pos[port.target_mocap] = st['goal_xyzs']
                mujoco.mj_forward(m, d)
                found[k] = robot_cube_contacts(m, d, cube_bodies)
                for body in {body_name(m, g) for g, _, _ in found[k]}:
                    touching[ph][k][body] += 1
            og_pairs = {(int(mo.body_weldid[mo.geom_bodyid[g]]), c) for g, c, _ in found['ogbench'] if g in changed}
            for g, c, depth in found['edited']:
                weld = int(me.body_weldid[me.geom_bodyid[g]])
                if g not in changed or (weld, c) in og_pairs:
                    continue  # a pad (no edit), or a box of a link whose mesh touches that cube in OGBench too
                gaps = [mujoco.mj_geomDistance(mo, data['ogbench'], h, c, 0.05, None) for h in meshes_of.get(weld, [])]
                extra.append({'start_seed': int(s), 'step': t, 'phase': ph, 'box': me.geom(g).name or f'geom {g}',
                              'box_body': body_name(me, g), 'link': me.body(weld).name.split('/')[-1],
                              'cube': mo.body(mo.geom_bodyid[c]).name, 'box_depth_m': depth,
                              'ogbench_gap_m': float(min(gaps)) if gaps else None})
        print(f'episode {s}: success {success}, {length} steps', flush=True)
    print(f'\n{args.env_id}, {len(seeds)} episodes (seed {args.seed}): states in which a robot body touches a cube, '
          'OGBench / edited model')
    for ph, by_model in touching.items():
        print(f'  {ph} ({states_per_phase[ph]} states)')
        for body in sorted(set(by_model['ogbench']) | set(by_model['edited'])):
            print(f'    {body:<22} {by_model["ogbench"][body]:5d} {by_model["edited"][body]:5d}')
    if extra:
        depth = np.array([e['box_depth_m'] for e in extra])
        gap = np.array([e['ogbench_gap_m'] for e in extra if e['ogbench_gap_m'] is not None])
        print(f'contacts of a box whose link does not touch that cube in OGBench: {len(extra)} in '
              f'{len({(e["start_seed"], e["step"]) for e in extra})} states, links '
              f'{dict(collections.Counter(e["link"] for e in extra))}; box depth median {np.median(depth):.1e} m '
              f'(deepest {depth.min():.1e}); OGBench mesh-cube gap median {np.median(gap):.1e} m, '
              f'range {gap.min():.1e} to {gap.max():.1e}')
    if args.json:
        out = {'env_id': args.env_id, 'seed': args.seed, 'noise': args.noise, 'episodes': episodes,
               'states_per_phase': dict(states_per_phase),
               'touching': {ph: {k: dict(c) for k, c in v.items()} for ph, v in touching.items()},
               'edited_only_contacts': extra}
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
