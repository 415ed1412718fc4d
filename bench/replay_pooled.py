"""Pool bench/replay_port_starts.py --record JSONs: OGBench from the port's starts against the port, over seeds.

    python bench/replay_pooled.py docs/runs/replay/cube-double-task4-noise0.1-jax-float64-fittedtips-*.json

Files are grouped by (env, impl, oracle noise, model edits); within a group, per seed only the file with the most
episodes counts (same seed, same starts, as in envs.parity_record). Per group: episodes, successes of each side from
the same starts, the discordant pairs with McNemar's exact p, and how many episodes have equal lengths.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from paired_closed_loop import discordant_counts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('files', nargs='+', help='replay_port_starts.py --json files made with --record')
    args = p.parse_args(argv)
    best: dict[tuple, dict] = {}
    for path in args.files:
        with open(path) as f:
            d = json.load(f)
        if not d.get('record'):
            p.error(f'{path} was made without --record: it has no port side to pair with')
        key = (d['env_id'], d['impl'], d['noise'], tuple(d['mjx_model_edits']), d['seed'])
        if key not in best or len(d['episodes']) > len(best[key]['episodes']):
            best[key] = d
    groups: dict[tuple, list[dict]] = {}
    for key, d in sorted(best.items(), key=lambda kv: (str(kv[0][:4]), kv[0][4])):
        groups.setdefault(key[:4], []).append(d)
    for (env_id, impl, noise, edits), runs in groups.items():
        rows = [r for d in runs for r in d['episodes']]
        og = np.array([r['ogbench_success'] for r in rows], bool)
        port = np.array([r['recorded_mjx_success'] for r in rows], bool)
        equal = sum(r['ogbench_length'] == r['recorded_mjx_length'] for r in rows)
        pairs = discordant_counts('success', og, port, 'ogbench', 'mjx')
        print(json.dumps({'env_id': env_id, 'impl': impl, 'noise': noise, 'model_edits': list(edits),
                          'seeds': [d['seed'] for d in runs], 'episodes': len(rows),
                          'ogbench_from_port_starts_successes': int(og.sum()), 'port_successes': int(port.sum()),
                          **pairs, 'equal_lengths_with_mjx': int(equal)}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
