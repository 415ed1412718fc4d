"""Training throughput: gradient steps/s and seed-steps/s of the compiled multi-member loop, and of the
same update driven the way FQL/OGBench drive it (a Python loop, NumPy batches on the host, one jitted
update per step). Paper sizes (4x512 MLPs, batch 256, T = 5 target actions), cube-single shapes.

  python bench/train_throughput.py                       # seeds 1 8 40 + reference loop
  python bench/train_throughput.py --seeds 8 --profile DIR   # also a perfetto trace of a few chunks

Prints one table last; --json writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from vgfm_mjx.agents.vgfm import VGFM, Batch, VGFMConfig  # noqa: E402
from vgfm_mjx.data.ogbench_data import OfflineData  # noqa: E402
from vgfm_mjx.training import DeviceData, gpu_chunk_compiler_options, init_members, make_train_chunk  # noqa: E402


VARIANT = os.environ.get('BENCH_VARIANT', 'default')


def synthetic_data(n: int, obs_dim: int, action_dim: int, seed: int = 0) -> OfflineData:
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
    return OfflineData(
        observations=obs,
        actions=rng.uniform(-1, 1, (n, action_dim)).astype(np.float32),
        next_observations=np.roll(obs, -1, axis=0),
        rewards=-(rng.random((1, n)) < 0.9).astype(np.float32),
        masks=np.ones((1, n), np.float32),
        terminals=np.zeros(n, np.float32),
        tasks=(1,),
    )


def bench_compiled(agent, data, seeds: int, chunk: int, repeats: int, profile_dir: str | None = None, unroll: int = 1,
                   compiler_options: dict | None = None) -> dict:
    members = [dict(member=i, seed=i, alpha=500.0, task=1) for i in range(seeds)]
    states = init_members(agent, members, (1,))
    device_data = DeviceData.from_offline(data)
    chunk_fn = make_train_chunk(agent, unroll=unroll, compiler_options=compiler_options)
    t0 = time.perf_counter()
    compiled = chunk_fn.lower(states, device_data, chunk).compile()
    compile_s = time.perf_counter() - t0
    states, m = compiled(states, device_data)  # warm-up run
    jax.block_until_ready(m)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        states, m = compiled(states, device_data)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    # The same members, chunks and keys give the same parameters unless the numerics changed (e.g. an XLA flag that
    # picks other kernels): compare this across variants of one dtype.
    checksum = float(sum(np.abs(np.asarray(x, np.float64)).sum() for x in jax.tree.leaves(jax.device_get(states.actor_params))))
    if profile_dir:
        os.makedirs(profile_dir, exist_ok=True)
        with open(os.path.join(profile_dir, 'hlo.txt'), 'w') as f:  # for bench/trace_summary.py --hlo
            f.write(compiled.as_text())
        with jax.profiler.trace(profile_dir, create_perfetto_trace=True):
            for _ in range(2):
                states, m = compiled(states, device_data)
            jax.block_until_ready(m)
    t = float(np.median(times))
    return {'mode': 'compiled', 'variant': VARIANT, 'unroll': unroll, 'compiler_options': compiler_options or {}, 'seeds': seeds, 'chunk': chunk, 'compile_s': compile_s, 'chunk_s': t,
            'steps_per_s': chunk / t, 'seed_steps_per_s': seeds * chunk / t,
            'spread': float((max(times) - min(times)) / t), 'actor_param_abs_sum': checksum,
            'peak_gib': _peak_gib(), 'finite': bool(np.isfinite(jax.device_get(m['critic/loss'])).all())}


def _peak_gib():
    stats = jax.devices()[0].memory_stats() or {}  # None on the CPU
    return round(stats['peak_bytes_in_use'] / 2**30, 2) if 'peak_bytes_in_use' in stats else None


def bench_reference_loop(agent, data, steps: int) -> dict:
    """FQL-style: host NumPy sampling, one jitted update call per step, metrics fetched every 1000 steps."""
    state = agent.init(jax.random.PRNGKey(0), 500.0, 0)
    update = jax.jit(agent.update)
    rng = np.random.default_rng(0)
    key = jax.random.PRNGKey(1)
    bs = agent.config.batch_size

    def host_batch():
        idx = rng.integers(0, data.size, bs)
        return Batch(observations=data.observations[idx], actions=data.actions[idx], rewards=data.rewards[0, idx],
                     masks=data.masks[0, idx], next_observations=data.next_observations[idx])

    t0 = time.perf_counter()
    key, k = jax.random.split(key)
    state, info = update(state, host_batch(), k)
    jax.block_until_ready(info)
    compile_s = time.perf_counter() - t0
    for _ in range(50):  # warm-up
        key, k = jax.random.split(key)
        state, info = update(state, host_batch(), k)
    jax.block_until_ready(info)
    t0 = time.perf_counter()
    for i in range(steps):
        key, k = jax.random.split(key)
        state, info = update(state, host_batch(), k)
        if (i + 1) % 1000 == 0:
            jax.device_get(info)
    jax.block_until_ready(info)
    t = time.perf_counter() - t0
    return {'mode': 'reference-loop', 'variant': VARIANT, 'unroll': 1, 'seeds': 1, 'chunk': 1, 'compile_s': compile_s, 'chunk_s': t / steps,
            'steps_per_s': steps / t, 'seed_steps_per_s': steps / t, 'spread': 0.0, 'finite': True}


def add_pallas_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--pallas-layers', action='store_true', help='VGFMConfig.pallas_layers: hidden layers as Pallas kernels')
    p.add_argument('--pallas-tiles', type=int, nargs=3, metavar=('ROWS', 'K', 'WARPS'), help='VGFMConfig.pallas_tiles')
    p.add_argument('--pallas-xla-gemm', action='store_true', help="VGFMConfig.pallas_xla_gemm: XLA's GEMMs, Pallas "
                   'epilogues')
    p.add_argument('--pallas-critic-only', action='store_true', help="VGFMConfig.pallas_actor false: the actor keeps "
                   "XLA's layers")


def pallas_fields(args) -> dict:
    """The VGFMConfig fields add_pallas_arguments' flags set."""
    return {'pallas_layers': args.pallas_layers, 'pallas_xla_gemm': args.pallas_xla_gemm,
            'pallas_actor': not args.pallas_critic_only,
            **({'pallas_tiles': tuple(args.pallas_tiles)} if args.pallas_tiles else {})}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--seeds', type=int, nargs='+', default=[1, 8, 40])
    p.add_argument('--chunk', type=int, default=1000, help='gradient steps per compiled chunk')
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--dataset-size', type=int, default=1_000_000)
    p.add_argument('--hidden', type=int, nargs='+', default=[512, 512, 512, 512])
    p.add_argument('--target-flow-steps', type=int, default=5)
    p.add_argument('--reference-steps', type=int, default=2000, help='0 skips the reference-style loop')
    p.add_argument('--unroll', type=int, default=1, help='lax.scan unroll of the training chunk')
    p.add_argument('--matmul-precision', default=None, help="jax_default_matmul_precision (e.g. tensorfloat32)")
    p.add_argument('--compute-dtype', default='float32', choices=['float32', 'bfloat16'])
    p.add_argument('--fused-critic-pass', action='store_true', help='VGFMConfig.fused_critic_pass: one online-critic pass for both losses')
    add_pallas_arguments(p)
    p.add_argument('--prng', default=None, help="jax_default_prng_impl (e.g. rbg)")
    p.add_argument('--profile', help='write a perfetto trace of the first --seeds value here')
    p.add_argument('--train-defaults', action='store_true',
                   help="compile the chunk with train.py's XLA options (training.gpu_chunk_compiler_options); train.py's "
                        "GPU float32 default also has --pallas-layers --pallas-xla-gemm (its --pallas-layers auto)")
    p.add_argument('--json', help='append the rows here (JSON lines)')
    args = p.parse_args()

    if args.prng:
        jax.config.update('jax_default_prng_impl', args.prng)
    if args.matmul_precision:
        jax.config.update('jax_default_matmul_precision', args.matmul_precision)
    cfg = VGFMConfig(hidden_dims=tuple(args.hidden), target_flow_steps=args.target_flow_steps, compute_dtype=args.compute_dtype,
                     fused_critic_pass=args.fused_critic_pass, **pallas_fields(args))
    agent = VGFM(cfg, obs_dim=28, action_dim=5)
    data = synthetic_data(args.dataset_size, 28, 5)
    device = jax.devices()[0]
    print(f'device: {device.device_kind} ({jax.default_backend()}), jax {jax.__version__}', flush=True)
    rows = []

    def record(row):  # each row as it is measured, so a process stopped at a time limit keeps what it had
        rows.append(row)
        print(json.dumps(row), flush=True)
        if args.json:
            with open(args.json, 'a') as f:
                f.write(json.dumps({'device': device.device_kind, 'jax': jax.__version__,
                                    'xla_flags': os.environ.get('XLA_FLAGS', ''), **row}) + '\n')

    options = gpu_chunk_compiler_options() if args.train_defaults else None
    for i, s in enumerate(args.seeds):
        record(bench_compiled(agent, data, s, args.chunk, args.repeats, args.profile if i == 0 else None, args.unroll,
                              options))
    if args.reference_steps:
        record(bench_reference_loop(agent, data, args.reference_steps))
    ref = next((r for r in rows if r['mode'] == 'reference-loop'), None)
    one = next((r for r in rows if r['mode'] == 'compiled' and r['seeds'] == 1), None)
    print(f'\nvariant {VARIANT}, unroll {args.unroll}, XLA_FLAGS={os.environ.get("XLA_FLAGS", "")!r}, '
          f'chunk compiler_options={rows[0].get("compiler_options", {}) if rows else {}}')
    print(f'{"mode":<15}{"seeds":>6}{"steps/s":>10}{"seed-steps/s":>14}{"compile s":>11}{"vs 1 seed":>11}{"vs ref":>9}')
    for r in rows:
        vs1 = f"{r['seed_steps_per_s'] / one['seed_steps_per_s']:.2f}x" if one else '-'
        vsr = f"{r['seed_steps_per_s'] / ref['seed_steps_per_s']:.1f}x" if ref else '-'
        print(f"{r['mode']:<15}{r['seeds']:>6}{r['steps_per_s']:>10.0f}{r['seed_steps_per_s']:>14.0f}{r['compile_s']:>11.1f}{vs1:>11}{vsr:>9}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
