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

    jax.config.update('jax_enable_x64', True)
    from envs import broadphase, model_edits, registry
    from envs.oracles import run_oracle_episodes

    env_id = args.env_id
    if not env_id.startswith(('cube-', 'scene-')) or registry.task_number(env_id) is None:
        raise SystemExit(f'{env_id}: give a cube or scene singletask id with its task, e.g. scene-play-singletask-task5-v0')
    port = registry.make(env_id, impl='jax')
    d0 = port.blank_data()
    names = broadphase.culled_groups(port.model, d0)
    counts_of = jax.jit(jax.vmap(lambda xpos, xmat: broadphase.candidate_counts(
        port.model, d0.replace(geom_xpos=xpos, geom_xmat=xmat))))
    poses = []  # (geom_xpos, geom_xmat) of every substep of the current control step
    hist = [collections.Counter() for _ in names]

    def record(m, d):
        if not poses and not (np.array_equal(m.geom_type, port.mj_model.geom_type)
                              and np.allclose(m.geom_aabb, port.mj_model.geom_aabb)):
            raise SystemExit("the edited OGBench model and the port's model differ in their geoms")
        poses.append((d.geom_xpos.copy(), d.geom_xmat.reshape(-1, 3, 3).copy()))

    def count(_, env):
        xpos, xmat = (np.stack(x) for x in zip(*poses))
        poses.clear()
        for row in np.asarray(counts_of(xpos, xmat)):
            for j, c in enumerate(row):
                hist[j][int(c)] += 1

    success, length = run_oracle_episodes(port, [1000 * args.seed + i for i in range(args.episodes)], noise=args.noise,
                                          seed=args.seed, edits=model_edits.JAX_EDITS, after_step=count,
                                          substep_callback=record)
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
