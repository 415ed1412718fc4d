"""Train VGFM on an OGBench singletask dataset: all members (seeds x alphas x tasks) in one jit.

  python train.py --seeds 8                                   # default task, paper hyperparameters
  python train.py --env scene-play-singletask-task2-v0 --seeds 8 --alpha 50 500
  python train.py --run-dir runs/NAME --resume                # continue from the latest checkpoint
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

os.environ.setdefault('MUJOCO_GL', 'egl')

from vgfm_mjx import compile_cache  # noqa: E402
from vgfm_mjx.cli import fail, parse_bool  # noqa: E402
from vgfm_mjx.presets import check_known_to_ogbench, group_preset, parse_env_id  # noqa: E402

DEFAULT_ENV = 'cube-single-play-singletask-task2-v0'


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    # Every option defaults to None so that --resume can tell what the user set explicitly.
    p.add_argument('--env', help=f'OGBench singletask id (default {DEFAULT_ENV})')
    p.add_argument('--seeds', type=int, help='number of seeds, 0..N-1 (default 1)')
    p.add_argument('--seed-offset', type=int, help='first seed (default 0)')
    p.add_argument('--alpha', type=float, nargs='+', help="alpha values, one member per value and seed (default: the group's preset)")
    p.add_argument('--tasks', type=int, nargs='+', help='tasks of the dataset to train together (default: the task of --env)')
    p.add_argument('--steps', type=int, help='gradient steps (default 1_000_000)')
    p.add_argument('--eval-interval', type=int, help='steps between evaluations and checkpoints (default 100_000)')
    p.add_argument('--eval-episodes', type=int, help='episodes per member per evaluation (default 50; 0 skips evaluation)')
    p.add_argument('--eval-backend', choices=['auto', 'cpu', 'mjx'],
                   help="evaluation environments (default auto: the MJX port on a GPU once its parity is measured, else OGBench's CPU envs)")
    p.add_argument('--eval-workers', type=int, help='processes for the cpu backend (default: all cores)')
    p.add_argument('--eval-max-envs', type=int,
                   help='cpu backend: OGBench envs alive at once, reused for further episodes (default: what half the free memory holds)')
    p.add_argument('--eval-overlap', choices=('auto', 'on', 'off'), default='auto',
                   help='evaluate each checkpoint in a thread while training goes on (same results; default auto: '
                        'on where training runs on an accelerator and the cpu backend evaluates)')
    p.add_argument('--eval-mjx-impl', choices=['auto', 'jax', 'warp'],
                   help="mjx backend: MJX-JAX in float64 or MuJoCo Warp in float32 (pip install -e '.[warp]'; docs/parity.md); "
                        "default auto: Warp on a GPU where warp-lang is installed, else JAX")
    p.add_argument('--flow-steps', type=int, help="T, Euler steps at evaluation (default: the group's preset)")
    p.add_argument('--target-flow-steps', type=int, help='T for the TD-target actions (default: = --flow-steps)')
    p.add_argument('--log-interval', type=int, help='gradient steps per compiled chunk / log row (default 1000)')
    p.add_argument('--batch-size', type=int)
    p.add_argument('--lr', type=float)
    p.add_argument('--discount', type=float, help="gamma (default: the group's preset)")
    p.add_argument('--hidden-dims', type=int, nargs='+', help='MLP widths of actor and critic (default 512 512 512 512)')
    p.add_argument('--actor-q-agg', choices=['mean', 'min', 'first'], help='which Q feeds L_Q (default mean)')
    p.add_argument('--normalize-q-loss', type=parse_bool, help='divide L_Q by mean |Q| (default false)')
    p.add_argument('--compute-dtype', choices=['float32', 'bfloat16'],
                   help='network activations/matmuls (default float32; bfloat16 is faster on GPUs, see docs/benchmarks.md)')
    p.add_argument('--fused-critic-pass', type=parse_bool,
                   help='one online-critic pass for the critic loss and L_Q, same gradients (default false; docs/benchmarks.md)')
    p.add_argument('--pallas-layers', choices=('auto', 'off', 'epilogues', 'fused'), default='auto',
                   help="GPU speed option: hidden layers' bias, GELU and LayerNorm as Pallas kernels beside XLA's GEMMs "
                        "(epilogues; 1.13x at 40 seeds on an H200) or fused with them (fused, slower); same values "
                        "to rounding; default auto: epilogues on a GPU in float32, else off (docs/benchmarks.md)")
    p.add_argument('--devices', type=int,
                   help='local devices (GPUs) to split the members over, each training its own (default: as many as '
                        'divide the members evenly; CUDA_VISIBLE_DEVICES picks which)')
    p.add_argument('--dataset-dir', help='where OGBench dataset files are (default ~/.ogbench/data)')
    p.add_argument('--generate-missing', action='store_true', help='generate a missing dataset with OGBench oracles')
    p.add_argument('--run-dir', help='output folder (default runs/<env>-<time>)')
    p.add_argument('--resume', action='store_true', help='continue the run in --run-dir from its latest checkpoint')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    compile_cache.add_argument(p)
    return p


def make_config(args, base=None):
    """RunConfig from the CLI: the group's preset (or, with --resume, the saved config) overridden by
    the options given explicitly."""
    from vgfm_mjx.training import RunConfig

    env_id = args.env or (base.env_id if base else DEFAULT_ENV)
    task_id = parse_env_id(env_id)
    if base is None:
        preset = group_preset(task_id)
        agent = RunConfig().agent.replace(
            discount=preset.get('discount', 0.99), flow_steps=preset.get('flow_steps', 5), target_flow_steps=preset.get('flow_steps', 5)
        )
        base = RunConfig(env_id=env_id, alphas=(preset.get('alpha', 10.0),), tasks=(task_id.task,), agent=agent)
    agent_overrides = {
        'batch_size': args.batch_size, 'lr': args.lr, 'discount': args.discount, 'flow_steps': args.flow_steps,
        'actor_q_agg': args.actor_q_agg, 'normalize_q_loss': args.normalize_q_loss, 'compute_dtype': args.compute_dtype,
        'fused_critic_pass': args.fused_critic_pass,
        'hidden_dims': tuple(args.hidden_dims) if args.hidden_dims else None,
        'target_flow_steps': args.target_flow_steps if args.target_flow_steps is not None else args.flow_steps,
    }
    agent = base.agent.replace(**{k: v for k, v in agent_overrides.items() if v is not None})
    overrides = {
        'env_id': env_id, 'steps': args.steps, 'eval_interval': args.eval_interval, 'eval_episodes': args.eval_episodes,
        'eval_backend': args.eval_backend, 'eval_workers': args.eval_workers, 'eval_max_envs': args.eval_max_envs,
        'eval_mjx_impl': args.eval_mjx_impl, 'log_interval': args.log_interval,
        'dataset_dir': args.dataset_dir, 'alphas': tuple(args.alpha) if args.alpha else None,
        'tasks': tuple(args.tasks) if args.tasks else ((task_id.task,) if args.env else None),
    }
    if args.seeds is not None or args.seed_offset is not None:
        n = args.seeds if args.seeds is not None else len(base.seeds)
        off = args.seed_offset if args.seed_offset is not None else (base.seeds[0] if base.seeds else 0)
        overrides['seeds'] = tuple(range(off, off + n))
    cfg = dataclasses.replace(base, agent=agent, **{k: v for k, v in overrides.items() if v is not None})
    _validate(cfg)
    return cfg


def _validate(cfg) -> None:
    if not cfg.seeds:
        raise ValueError('--seeds must be at least 1')
    if any(t not in range(1, 6) for t in cfg.tasks):
        raise ValueError(f'--tasks must be in 1..5, got {list(cfg.tasks)}')
    if cfg.steps <= 0 or cfg.eval_interval <= 0 or cfg.log_interval <= 0:
        raise ValueError('--steps, --eval-interval and --log-interval must be positive')
    if cfg.agent.flow_steps < 1 or cfg.agent.target_flow_steps < 1:
        raise ValueError('--flow-steps must be at least 1')
    if cfg.eval_episodes < 0:
        raise ValueError('--eval-episodes must be >= 0')
    if cfg.eval_max_envs is not None and cfg.eval_max_envs < 1:
        raise ValueError('--eval-max-envs must be >= 1')


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from vgfm_mjx.checkpointing import CheckpointError
    from envs.interface import PhysicsOverflowError
    from vgfm_mjx.data.ogbench_data import DatasetMissingError
    from vgfm_mjx.runner import CONFIG_FILE, RunDirError, format_summary, train
    from vgfm_mjx.training import ConfigMismatchError, RunConfig, TrainingDivergedError

    try:
        base = None
        if args.resume:
            if not args.run_dir:
                raise RunDirError('--resume needs --run-dir (the folder of the run to continue)')
            saved = os.path.join(args.run_dir, CONFIG_FILE)
            if not os.path.exists(saved):
                raise RunDirError(f'--resume: nothing to resume in {args.run_dir!r} (no {CONFIG_FILE}); start it without --resume')
            import json

            with open(saved) as f:
                base = RunConfig.from_json(json.load(f))
        cfg = make_config(args, base)
        check_known_to_ogbench(cfg.task_id)
        compile_cache.enable_unless_warp(args.compile_cache, cfg.eval_backend, cfg.env_id, cfg.eval_mjx_impl,
                                         evaluates=cfg.eval_episodes > 0)
        run_dir = args.run_dir or os.path.join('runs', f'{cfg.env_id}-{time.strftime("%Y%m%d-%H%M%S")}')
        if args.generate_missing:
            from vgfm_mjx.data import generate_if_missing

            generate_if_missing(cfg.task_id, cfg.dataset_dir)
        members = cfg.members()
        print(f'VGFM on {cfg.env_id}: {len(members)} members (seeds {list(cfg.seeds)} x alpha {list(cfg.alphas)} x '
              f'tasks {list(cfg.tasks)}), {cfg.steps} steps, run dir {run_dir}', file=sys.stderr)
        summary = train(cfg, run_dir, resume=args.resume, progress=not args.no_progress,
                        eval_overlap=args.eval_overlap, pallas_layers=args.pallas_layers, devices=args.devices)
    except (ValueError, RunDirError, ConfigMismatchError, CheckpointError, DatasetMissingError, TrainingDivergedError,
            PhysicsOverflowError) as e:
        return fail(e)
    print(format_summary(summary))
    print(f'run dir: {run_dir}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
