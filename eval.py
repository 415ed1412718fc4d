"""Evaluate a run's Orbax checkpoints over Euler step counts T without retraining.

  python eval.py --run-dir runs/NAME --flow-steps 1 2 5 10                   # latest checkpoint
  python eval.py --run-dir runs/NAME --flow-steps 1 2 5 10 --checkpoint all  # every checkpoint; score = last 3

Writes results.json, success_vs_T.png and learning_curves.png to a new folder runs/NAME/eval/<time>/.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault('MUJOCO_GL', 'egl')

from vgfm_mjx import compile_cache  # noqa: E402
from vgfm_mjx.cli import fail  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--run-dir', required=True)
    p.add_argument('--flow-steps', type=int, nargs='+', default=[1, 2, 5, 10], help='values of T (default 1 2 5 10)')
    p.add_argument('--checkpoint', default='latest', help="a step, 'latest' (default), 'last3' or 'all'")
    p.add_argument('--episodes', type=int, help="episodes per member (default: the run's --eval-episodes)")
    p.add_argument('--eval-backend', choices=['auto', 'cpu', 'mjx'], help="default: the run's backend")
    p.add_argument('--eval-workers', type=int, help='processes for the cpu backend (default: all cores)')
    p.add_argument('--eval-max-envs', type=int,
                   help="cpu backend: OGBench envs alive at once (default: the run's setting, else half the free memory)")
    p.add_argument('--eval-mjx-impl', choices=['auto', 'jax', 'warp'],
                   help="mjx backend: MJX-JAX in float64 or MuJoCo Warp in float32 (pip install -e '.[warp]'; "
                        "docs/parity.md); auto: Warp on a GPU where warp-lang is installed; default: the run's setting")
    p.add_argument('--out-dir', help='where to write results (default: a new folder under RUN_DIR/eval/)')
    compile_cache.add_argument(p)
    args = p.parse_args(argv)

    from vgfm_mjx.checkpointing import CheckpointError
    from envs.interface import PhysicsOverflowError
    from vgfm_mjx.sweep import format_table, sweep

    try:
        if not os.path.isdir(args.run_dir):
            raise CheckpointError(f'--run-dir {args.run_dir!r} does not exist')
        if any(t < 1 for t in args.flow_steps):
            raise ValueError('--flow-steps values must be >= 1')
        if args.out_dir and os.path.exists(args.out_dir):
            raise ValueError(f'--out-dir {args.out_dir!r} exists; choose a new folder (nothing is overwritten)')
        _enable_compile_cache(args)
        result = sweep(args.run_dir, args.flow_steps, args.checkpoint, args.episodes, args.eval_backend,
                       args.eval_workers, args.out_dir, args.eval_max_envs, args.eval_mjx_impl)
    except (ValueError, CheckpointError, PhysicsOverflowError) as e:
        return fail(e)
    print(format_table(result))
    print(f"results and plots: {result['out_dir']}")
    return 0


def _enable_compile_cache(args) -> None:
    """The cache for this process, decided from the run's saved config and the options given (before anything
    compiles: JAX decides once, at the first compile)."""
    import json

    from vgfm_mjx.runner import CONFIG_FILE
    from vgfm_mjx.training import RunConfig

    path = os.path.join(args.run_dir, CONFIG_FILE)
    if not os.path.exists(path):
        return  # sweep() says what is missing
    with open(path) as f:
        cfg = RunConfig.from_json(json.load(f))  # as sweep() reads it: fields an older run lacks take their defaults
    compile_cache.enable_unless_warp(args.compile_cache, args.eval_backend or cfg.eval_backend, cfg.env_id,
                                     args.eval_mjx_impl or cfg.eval_mjx_impl)


if __name__ == '__main__':
    sys.exit(main())
