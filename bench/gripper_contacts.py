"""Which gripper links touch what outside the robot, in OGBench's cube or scene env with or without model edits.

    python bench/gripper_contacts.py scene-play-singletask-task5-v0 --episodes 30 [--edits EDIT...] --json F

Drives OGBench's own env (C MuJoCo) with the plan oracles of envs.oracles (noise 0.1; scene's sequenced) and counts,
per (gripper link, partner geom), the control steps whose final state has a contact between them (pads left
out: they are meant to touch). docs/parity.md finding 34 compares the counts of OGBench's model and the edits.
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
    p.add_argument('--episodes', type=int, default=30)
    p.add_argument('--edits', nargs='*', default=[], help='envs.model_edits names applied to OGBench\'s model')
    p.add_argument('--noise', type=float, default=0.1)
    p.add_argument('--seed', type=int, default=7)
    p.add_argument('--top', type=int, default=25)
    p.add_argument('--json')
    args = p.parse_args(argv)
    warnings.filterwarnings('ignore')
    from envs import registry
    from envs.oracles import run_oracle_episodes

    env_id = args.env_id
    if not env_id.startswith(('cube-', 'scene-')) or registry.task_number(env_id) is None:
        raise SystemExit(f'{env_id}: give a cube or scene singletask id with its task, e.g. scene-play-singletask-task5-v0')
    port = registry.make(env_id)  # only for the task goals and the oracles' reference env
    m = port.reference.unwrapped._model  # geom ids and names: the edits keep both
    robot = np.array([m.body(b).name.startswith('ur5e/') for b in m.geom_bodyid])
    link = {g: m.body(m.geom_bodyid[g]).name.split('/')[-1] for g in range(m.ngeom)
            if 'robotiq' in m.body(m.geom_bodyid[g]).name and 'pad' not in m.body(m.geom_bodyid[g]).name}
    steps = collections.Counter()

    def count_touching(_, env):
        d = env.unwrapped._data
        touching = set()
        for c in d.contact[:d.ncon]:
            for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if a in link and not robot[b]:
                    touching.add(f'{link[a]} | {m.geom(b).name or f"geom {b}"} ({m.body(m.geom_bodyid[b]).name})')
        steps.update(touching)

    success, length = run_oracle_episodes(port, [1000 + i for i in range(args.episodes)], noise=args.noise,
                                          seed=args.seed, edits=args.edits, after_step=count_touching)
    out = {'env_id': env_id, 'edits': args.edits, 'episodes': args.episodes, 'noise': args.noise,
           'success': float(success.mean()), 'mean_length': float(length.mean()),
           'contact_steps': dict(steps.most_common(args.top))}
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
