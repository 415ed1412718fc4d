"""How many geom pairs MJX-JAX's box broad phase finds within reach, per collision-function group, in oracle episodes.

    python bench/broadphase_candidates.py scene-play-singletask-task5-v0 --episodes 8 [--seed 7] [--json F]

Drives OGBench's own env (C MuJoCo) with the JAX port's model edits (envs.model_edits) and the plan oracles of
envs.oracles (noise 0.1; scene's sequenced), and in every physics substep (mjcb_control, called after collision
detection) counts with `envs.broadphase.candidate_counts` the pairs of each culled group whose bounding boxes are
within their margin. The port collides `jax_broadphase_pairs` pairs per group (envs.manipspace); a substep with
more is flagged (PhysicsOverflowError). The counts say how much room that leaves. docs/parity.md, finding 65.
"""

from __future__ import annotations

import argparse
import collections
import json
import warnings

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('env_id', help='a cube or scene singletask id')
    p.add_argument('--episodes', type=int, default=8)
    p.add_argument('--noise', type=float, default=0.1)
    p.add_argument('--seed', type=int, default=7)
    p.add_argument('--json')
    args = p.parse_args(argv)
    warnings.filterwarnings('ignore')
    import jax
    import mujoco

    jax.config.update('jax_enable_x64', True)
    from envs import broadphase, model_edits, registry
    from envs.oracles import task_oracle
    from vgfm_mjx.evaluation.cpu_worker import make_ogbench_env

    env_id = args.env_id
    if not env_id.startswith(('cube-', 'scene-')) or registry.task_number(env_id) is None:
        raise SystemExit(f'{env_id}: give a cube or scene singletask id with its task, e.g. scene-play-singletask-task5-v0')
    port = registry.make(env_id, impl='jax')
    d0 = port.blank_data()
    names = broadphase.culled_groups(port.model, d0)
    counts_of = jax.jit(jax.vmap(lambda xpos, xmat: broadphase.candidate_counts(
        port.model, d0.replace(geom_xpos=xpos, geom_xmat=xmat))))

    envs = [make_ogbench_env(env_id) for _ in range(args.episodes)]
    obs = []
    for i, e in enumerate(envs):
        e.reset(seed=0)
        model_edits.apply(e.unwrapped._model)
        obs.append(e.reset(seed=1000 * args.seed + i)[0])
    m = envs[0].unwrapped._model
    if not (np.array_equal(m.geom_type, port.mj_model.geom_type) and np.allclose(m.geom_aabb, port.mj_model.geom_aabb)):
        raise SystemExit('the edited OGBench model and the port\'s model differ in their geoms')
    poses = []  # (geom_xpos, geom_xmat) of every substep of the current control step

    def record(_m, d):
        poses.append((d.geom_xpos.copy(), d.geom_xmat.reshape(-1, 3, 3).copy()))

    hist = [collections.Counter() for _ in names]
    policy = task_oracle(port, registry.task_number(env_id) - 1, args.episodes, noise=args.noise, seed=args.seed)
    active = np.ones(args.episodes, bool)
    success, length = np.zeros(args.episodes, bool), np.zeros(args.episodes, int)
    obs = np.stack(obs)
    mujoco.set_mjcb_control(record)
    try:
        while active.any():
            actions = policy(obs[None])[0]
            for i in np.flatnonzero(active):
                ob, _, terminated, truncated, info = envs[i].step(actions[i])
                obs[i], length[i], success[i] = ob, length[i] + 1, success[i] or info['success']
                active[i] = not (terminated or truncated)
            xpos, xmat = (np.stack(x) for x in zip(*poses))
            poses.clear()
            for row in np.asarray(counts_of(xpos, xmat)):
                for j, c in enumerate(row):
                    hist[j][int(c)] += 1
    finally:
        mujoco.set_mjcb_control(None)
    k = port.jax_broadphase_pairs
    groups = {name: {'max': max(h), 'substeps_over_k': sum(n for c, n in h.items() if c > k),
                     'histogram': {str(c): n for c, n in sorted(h.items())}} for name, h in zip(names, hist)}
    out = {'env_id': env_id, 'episodes': args.episodes, 'noise': args.noise, 'seed': args.seed,
           'success': float(success.mean()), 'mean_length': float(length.mean()), 'substeps': sum(hist[0].values()),
           'jax_broadphase_pairs': k, 'groups': groups}
    for name, g in groups.items():
        print(f"{name:24s} max {g['max']:3d} within reach (K = {k}); substeps over K: {g['substeps_over_k']}")
    print(json.dumps({key: v for key, v in out.items() if key != 'groups'}))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
