"""python -m vgfm_mjx.data generate NAME [--episodes N] [--workers W] [--seed S] [--dataset-dir D] [--force]"""

from __future__ import annotations

import argparse
import sys

from vgfm_mjx.cli import fail
from vgfm_mjx.data.generate import PLAY_DATASETS, generate


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog='python -m vgfm_mjx.data', description='OGBench datasets without internet')
    sub = p.add_subparsers(dest='command', required=True)
    g = sub.add_parser('generate', help="regenerate a dataset with OGBench's oracles")
    g.add_argument('name', help=f'dataset name: {", ".join(PLAY_DATASETS)}')
    g.add_argument('--episodes', type=int, default=1000, help='training episodes (default 1000; +10%% validation)')
    g.add_argument('--steps', type=int, default=1001, help='steps per episode (default 1001)')
    g.add_argument('--seed', type=int, default=0)
    g.add_argument('--workers', type=int, help='processes (default: all cores)')
    g.add_argument('--dataset-dir', help='output folder (default ~/.ogbench/data, where OGBench looks)')
    g.add_argument('--force', action='store_true', help='overwrite existing files')
    g.add_argument('--no-progress', action='store_true')
    sub.add_parser('list', help='datasets that can be generated')
    args = p.parse_args(argv)
    if args.command == 'list':
        print('\n'.join(PLAY_DATASETS))
        return 0
    try:
        summary = generate(args.name, args.episodes, args.steps, args.seed, args.workers, args.dataset_dir,
                           args.force, progress=not args.no_progress)
    except (ValueError, FileExistsError) as e:
        return fail(e)
    print(f"{summary['dataset']}: {summary['train_transitions']} training + {summary['val_transitions']} validation "
          f"transitions in {summary['seconds']} s with {summary['workers']} workers")
    print(f"oracle: {summary['oracle_plans_per_episode']:.1f} plans per episode, "
          f"{100 * summary['oracle_plans_reaching_target']:.1f}% reached their target")
    print('wrote', ' and '.join(summary['files']))
    return 0


if __name__ == '__main__':
    sys.exit(main())
