"""Summarise a JAX perfetto trace: device time per kernel name (top N), kernel count, busy fraction.

  python bench/trace_summary.py DIR [--top 25]
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument('trace_dir')
    p.add_argument('--top', type=int, default=25)
    args = p.parse_args()
    found = sorted(glob.glob(os.path.join(args.trace_dir, '**', 'perfetto_trace.json.gz'), recursive=True))
    if not found:
        raise SystemExit(f'no perfetto_trace.json.gz under {args.trace_dir}: record it with '
                         'jax.profiler.trace(dir, create_perfetto_trace=True)')
    path = found[-1]
    with gzip.open(path) as f:
        trace = json.load(f)
    events = trace['traceEvents'] if isinstance(trace, dict) else trace
    names = {e['pid']: e['args']['name'] for e in events if e.get('ph') == 'M' and e.get('name') == 'process_name'}
    device_pids = {pid for pid, n in names.items() if 'GPU' in n or 'TPU' in n or '/device:' in n}
    kernels = [e for e in events if e.get('ph') == 'X' and e.get('pid') in device_pids]
    if not kernels:
        print('no device events in', path, '; processes:', sorted(set(names.values()))[:10])
        return
    per_name = collections.defaultdict(lambda: [0.0, 0])
    for e in kernels:
        per_name[e['name']][0] += e.get('dur', 0.0)
        per_name[e['name']][1] += 1
    total = sum(v[0] for v in per_name.values())
    span = max(e['ts'] + e.get('dur', 0) for e in kernels) - min(e['ts'] for e in kernels)
    print(f'{len(kernels)} device events, {len(per_name)} names, busy {total / 1e3:.1f} ms over a span of {span / 1e3:.1f} ms')
    for name, (dur, n) in sorted(per_name.items(), key=lambda kv: -kv[1][0])[: args.top]:
        print(f'{100 * dur / total:6.2f}%  {dur / 1e3:9.2f} ms  {n:7d}x  {name[:110]}')


if __name__ == '__main__':
    main()
