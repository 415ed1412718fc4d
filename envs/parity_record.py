"""Closed-loop success parity on record: every `envs.parity --closed-loop --json` file under docs/runs/, pooled.

  python -m envs.parity_record [DIR ...]     # default: docs/runs/closed_loop*/
  python -m envs.parity_record --markdown    # the table of docs/parity.md

Runs of one task with the same MJX impl, model edits and oracle policy are pooled when their `--seed`s differ:
a seed draws its own reset states (`vgfm_mjx.evaluation.episode_seeds`) and oracle noise, so such runs are
independent samples, and 32 episodes from each of several sessions add up to one 200-episode measurement. Runs
with the same seed start from the same states (a 100-episode run's states are the first 100 of the 200-episode
run's), so of those only the one with the most episodes counts. Pooled success rates are compared as one run's
are (`success_gap`, which `envs.parity` uses too): their difference in standard errors of the difference.
Files written before the seed was recorded in them all ran with `--seed 0`, except the one whose name says
`seed1`; their `seed` field was added afterwards from the command lines that made them.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from dataclasses import dataclass, field

import numpy as np

RUNS = pathlib.Path(__file__).resolve().parents[1] / 'docs' / 'runs'


def success_gap(cpu_rate: float, mjx_rate: float, n: int) -> tuple[float, float, bool]:
    """Two success rates over n episodes each: the standard error of their difference, the difference (MJX -
    OGBench) in those errors, and whether it is within 2 of them (issue 4's bar; equal rates when both are 0 or 1)."""
    se = float(np.sqrt(cpu_rate * (1 - cpu_rate) / n + mjx_rate * (1 - mjx_rate) / n))
    if se == 0:
        return se, 0.0, cpu_rate == mjx_rate
    return se, (mjx_rate - cpu_rate) / se, bool(abs(mjx_rate - cpu_rate) <= 2 * se)


def mean_gap_z(cpu_values, mjx_values) -> float:
    """The difference of two means (MJX - OGBench) in standard errors of the difference (unequal variances)."""
    a, b = np.asarray(cpu_values, float), np.asarray(mjx_values, float)
    se = float(np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b)))
    return float((b.mean() - a.mean()) / se) if se > 0 else 0.0


@dataclass
class Pooled:
    """One task's pooled closed loop under one (impl, model edits, policy)."""
    env_id: str
    impl: str
    model_edits: tuple[str, ...]
    policy: str
    seeds: list[int] = field(default_factory=list)
    episodes: int = 0
    cpu_successes: int = 0
    mjx_successes: int = 0
    lengths: dict | None = field(default_factory=lambda: {'cpu': [], 'mjx': []})  # None: a run without them

    @property
    def length_z(self) -> float | None:
        """The difference of mean episode lengths (MJX - OGBench) in standard errors, over the pooled episodes;
        None when a pooled run predates per-episode records (session 19)."""
        return None if self.lengths is None else mean_gap_z(self.lengths['cpu'], self.lengths['mjx'])

    @property
    def cpu_success(self) -> float:
        return self.cpu_successes / self.episodes

    @property
    def mjx_success(self) -> float:
        return self.mjx_successes / self.episodes

    @property
    def z(self) -> float:
        return success_gap(self.cpu_success, self.mjx_success, self.episodes)[1]

    @property
    def within_2se(self) -> bool:
        return success_gap(self.cpu_success, self.mjx_success, self.episodes)[2]


def task_runs(paths) -> list[dict]:
    """One record per (file, noise level, task) of MJX-vs-OGBench closed loops (ablations of OGBench's CPU env
    against itself, `--cpu-model-edits`, are left out: they measure no MJX impl)."""
    out = []
    for path in paths:
        result = json.loads(pathlib.Path(path).read_text())
        if 'seed' not in result:
            raise ValueError(f'{path}: no "seed" field; envs.parity records it since session 19: add the --seed '
                             'the file was made with (0 by default) before pooling it')
        for run in result.get('closed_loop', []):
            side = run.get('sides', ['cpu', 'mjx'])[1]
            if side != 'mjx':
                continue
            n = int(run['episodes_per_task'])
            for t in run['tasks']:
                out.append({'env_id': t['env_id'], 'impl': result['impl'], 'policy': run['policy'],
                            'model_edits': tuple(result['mjx_model_edits']) if 'mjx_model_edits' in result else None,
                            'seed': int(result['seed']), 'episodes': n,
                            'cpu_successes': int(round(t['cpu_success'] * n)),
                            'mjx_successes': int(round(t['mjx_success'] * n)),
                            'lengths': {k: v['length'] for k, v in t['per_episode'].items()} if 'per_episode' in t else None})
    return out


def pool(records) -> list[Pooled]:
    """Pool records by (task, impl, model edits, policy); per seed only the run with the most episodes."""
    best: dict[tuple, dict] = {}
    for r in records:
        key = (r['env_id'], r['impl'], r['model_edits'], r['policy'], r['seed'])
        if key not in best or r['episodes'] > best[key]['episodes']:
            best[key] = r
    pooled: dict[tuple, Pooled] = {}
    for (env_id, impl, edits, policy, seed), r in sorted(best.items(), key=lambda kv: (str(kv[0][:4]), kv[0][4])):
        p = pooled.setdefault((env_id, impl, edits, policy), Pooled(env_id, impl, edits, policy))
        p.seeds.append(seed)
        p.episodes += r['episodes']
        p.cpu_successes += r['cpu_successes']
        p.mjx_successes += r['mjx_successes']
        if p.lengths is not None and r['lengths'] is not None:
            for k in ('cpu', 'mjx'):
                p.lengths[k] += r['lengths'][k]
        else:
            p.lengths = None
    return list(pooled.values())


def on_record(dirs=None) -> list[Pooled]:
    """Pooled closed loops of every JSON in `dirs` (default: docs/runs/closed_loop*/)."""
    dirs = [pathlib.Path(d) for d in dirs] if dirs else sorted(RUNS.glob('closed_loop*'))
    return pool(task_runs(sorted(p for d in dirs for p in d.glob('*.json'))))


def markdown_table(rows: list[Pooled], with_edits: bool = False) -> str:
    """The pooled closed loops as a Markdown table, one row per task, impl (and model, `with_edits`) and policy."""
    head = ['task', 'impl', 'policy', 'episodes', 'seeds', 'OGBench', 'MJX', 'z', 'within 2 SE', 'length z']
    head += ['model edits'] if with_edits else []
    numbers = {'episodes', 'OGBench', 'MJX', 'z', 'length z'}  # right-aligned
    lines = ['| ' + ' | '.join(head) + ' |', '|' + ''.join('---:|' if h in numbers else '---|' for h in head)]
    for r in rows:
        cells = [r.env_id.replace('-singletask', '').removesuffix('-v0'), r.impl, r.policy, str(r.episodes),
                 ','.join(map(str, r.seeds)), f'{r.cpu_success:.3f}', f'{r.mjx_success:.3f}', f'{r.z:+.2f}',
                 'yes' if r.within_2se else '**no**', '–' if r.length_z is None else f'{r.length_z:+.2f}']
        if with_edits:
            cells.append('(before finding 31)' if r.model_edits is None else ', '.join(r.model_edits) or 'none')
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def main(argv=None) -> int:
    from envs import model_edits

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('dirs', nargs='*', help='folders of envs.parity --closed-loop JSON files')
    p.add_argument('--all-models', action='store_true',
                   help='also runs made with model edits other than those the impl uses now')
    p.add_argument('--markdown', action='store_true', help="a Markdown table (docs/parity.md's pooled table)")
    args = p.parse_args(argv)
    rows = [r for r in on_record(args.dirs or None)
            if args.all_models or (r.model_edits is not None and list(r.model_edits) == model_edits.recorded(r.impl))]
    if args.markdown:
        print(markdown_table(sorted(rows, key=lambda r: (r.impl, r.env_id)), args.all_models))
        return 0
    print(f"{'task':<40} {'impl':<5} {'episodes':>8} {'seeds':<8} {'cpu':>6} {'mjx':>6} {'z':>6}  within 2 SE  length z")
    for r in sorted(rows, key=lambda r: (r.impl, r.env_id)):
        print(f"{r.env_id:<40} {r.impl:<5} {r.episodes:>8} {','.join(map(str, r.seeds)):<8} {r.cpu_success:>6.3f} "
              f"{r.mjx_success:>6.3f} {r.z:>+6.2f}  {'yes' if r.within_2se else 'NO':<11}  "
              f"{'–' if r.length_z is None else format(r.length_z, '+.2f')}"
              + (f"  edits {'(before finding 31)' if r.model_edits is None else list(r.model_edits)}"
                 if args.all_models else ''))
    return 0


if __name__ == '__main__':
    sys.exit(main())
