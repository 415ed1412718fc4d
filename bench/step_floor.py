"""How far the training step is from its floor: XLA's own count of the step's floating-point operations and of the
bytes its kernels move (the compiled module's cost analysis, after fusion), next to the device's two ceilings
measured here (a large device-to-device copy; a large matrix product at the step's precision), and the step's
measured time. Parts: the whole step (one vmapped gradient step, batch sampling included), the gradients alone,
and the optimiser with the Polyak update alone. Paper sizes, cube-single shapes, as bench/train_throughput.py.

  python bench/step_floor.py --seeds 8 40 [--compute-dtype bfloat16] [--json FILE] [--parts step]
                              [--train-defaults] [--hlo-dir DIR] [--pallas-layers [--pallas-tiles ROWS K WARPS]]

--train-defaults compiles the timed chunk and the counted step with train.py's XLA options; --hlo-dir writes the
counted step's optimized HLO (bytes per source scope: bench/trace_summary.py --hlo FILE).

time_flops = flops / matmul rate, time_bytes = bytes / copy bandwidth; the larger is the part's floor (no kernel
schedule of these bytes and operations runs much faster). Measured over floor is the gap. Prints one table last.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.train_throughput import VARIANT, add_pallas_arguments, bench_compiled, pallas_fields, synthetic_data  # noqa: E402
from vgfm_mjx.agents.vgfm import VGFM, VGFMConfig  # noqa: E402
from vgfm_mjx.training import DeviceData, gpu_chunk_compiler_options, init_members, make_train_chunk, sample_batch  # noqa: E402


def _median_time(fn, *args, repeats: int = 5) -> float:
    jax.block_until_ready(fn(*args))  # warm-up (and compilation)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def ceilings(copy_mib: int, matmul_n: int, dtype) -> dict:
    """Copy bandwidth (bytes read + written per second) and the matrix-product rate (flop/s) at `dtype`."""
    n = copy_mib * 2**20 // 4
    x = jax.random.normal(jax.random.PRNGKey(0), (n // 1024, 1024), jnp.float32)
    # `passes` dependent elementwise passes in one program (one read, one write each; not an identity XLA could
    # elide), so launch and dispatch costs are spread over them. Session 53's single pass per call read 2.19 and
    # 1.76 TB/s on an H200 where the step's own Adam+Polyak kernel moved 4.1 TB/s (docs/benchmarks.md).
    passes = 20
    copy = jax.jit(lambda v: jax.lax.fori_loop(0, passes, lambda i, u: u * 1.0001 + 1e-7, v))
    bandwidth = passes * 2 * 4 * x.size / _median_time(copy, x)
    a = jax.random.normal(jax.random.PRNGKey(1), (matmul_n, matmul_n), jnp.float32).astype(dtype)
    b = jax.random.normal(jax.random.PRNGKey(2), (matmul_n, matmul_n), jnp.float32).astype(dtype)
    matmul = jax.jit(lambda p, q: p @ q)
    rate = 2 * matmul_n**3 / _median_time(matmul, a, b)
    return {'copy_bytes_per_s': bandwidth, 'matmul_flop_per_s': rate}


def _cost(compiled) -> tuple[float, float]:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per module
        cost = cost[0]
    return float(cost.get('flops', 0.0)), float(cost.get('bytes accessed', 0.0))


def parts(agent: VGFM, seeds: int, offline, chunk: int, step_only: bool = False, compiler_options: dict | None = None,
          hlo_path: str | None = None) -> list[dict]:
    data = DeviceData.from_offline(offline)
    members = [dict(member=i, seed=i, alpha=500.0, task=1) for i in range(seeds)]
    states = init_members(agent, members, (1,))
    keys = jax.random.split(jax.random.PRNGKey(3), seeds)
    batches = jax.vmap(lambda k, s: sample_batch(data, k, s.task, agent.config.batch_size))(keys, states)

    def gradients(states, batches, keys):
        return jax.vmap(agent.gradients)(states, batches, keys)[:2]

    def optimiser(states, grads):  # what VGFM.update does after the gradients
        return jax.vmap(agent.apply_gradients)(states, *grads)

    rows = []
    # a one-step scan: XLA drops the loop
    one_step = make_train_chunk(agent, compiler_options=compiler_options).lower(states, data, 1).compile()
    flops, nbytes = _cost(one_step)
    if hlo_path:
        with open(hlo_path, 'w') as f:
            f.write(one_step.as_text())
    timed = bench_compiled(agent, offline, seeds, chunk, repeats=3, compiler_options=compiler_options)  # as timed there
    rows.append({'part': 'step', 'seeds': seeds, 'flops': flops, 'bytes': nbytes, 'measured_s': timed['chunk_s'] / chunk,
                 'compiler_options': compiler_options or {}, 'actor_param_abs_sum': timed['actor_param_abs_sum']})
    if step_only:
        return rows

    grads_fn = jax.jit(gradients).lower(states, batches, keys).compile()
    flops, nbytes = _cost(grads_fn)
    rows.append({'part': 'gradients', 'seeds': seeds, 'flops': flops, 'bytes': nbytes,
                 'measured_s': _median_time(grads_fn, states, batches, keys)})
    grads = grads_fn(states, batches, keys)
    opt_fn = jax.jit(optimiser).lower(states, grads).compile()
    flops, nbytes = _cost(opt_fn)
    rows.append({'part': 'optimiser+polyak', 'seeds': seeds, 'flops': flops, 'bytes': nbytes,
                 'measured_s': _median_time(opt_fn, states, grads)})
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--seeds', type=int, nargs='+', default=[8, 40])
    p.add_argument('--compute-dtype', default='float32', choices=['float32', 'bfloat16'])
    p.add_argument('--hidden', type=int, nargs='+', default=[512, 512, 512, 512])
    p.add_argument('--dataset-size', type=int, default=1_000_000)
    p.add_argument('--chunk', type=int, default=500, help='steps of the timed scan chunk')
    p.add_argument('--copy-mib', type=int, default=2048, help='size of the bandwidth probe')
    p.add_argument('--matmul-n', type=int, default=8192, help='size of the matrix-product probe')
    p.add_argument('--parts', default='all', choices=['all', 'step'], help='step: only the whole step (faster)')
    p.add_argument('--train-defaults', action='store_true',
                   help="compile with train.py's XLA options (training.gpu_chunk_compiler_options)")
    p.add_argument('--hlo-dir', help="write each counted step's optimized HLO text here")
    add_pallas_arguments(p)
    p.add_argument('--json', help='append the rows here (JSON lines)')
    args = p.parse_args()
    options = gpu_chunk_compiler_options() if args.train_defaults else None
    if args.hlo_dir:
        os.makedirs(args.hlo_dir, exist_ok=True)

    config = VGFMConfig(hidden_dims=tuple(args.hidden), compute_dtype=args.compute_dtype, **pallas_fields(args))
    agent = VGFM(config, obs_dim=28, action_dim=5)
    offline = synthetic_data(args.dataset_size, 28, 5)
    device = jax.devices()[0]
    print(f'device: {device.device_kind} ({jax.default_backend()}), jax {jax.__version__}, '
          f'XLA_FLAGS={os.environ.get("XLA_FLAGS", "")!r}', flush=True)
    ceil = ceilings(args.copy_mib, args.matmul_n, jnp.dtype(args.compute_dtype))
    print(json.dumps(ceil), flush=True)
    rows = []
    for s in args.seeds:
        hlo = os.path.join(args.hlo_dir, f'step_{args.compute_dtype}_{s}.txt') if args.hlo_dir else None
        for r in parts(agent, s, offline, args.chunk, args.parts == 'step', options, hlo):
            r.update(compute_dtype=args.compute_dtype, time_flops_s=r['flops'] / ceil['matmul_flop_per_s'],
                     time_bytes_s=r['bytes'] / ceil['copy_bytes_per_s'])
            r['floor_s'] = max(r['time_flops_s'], r['time_bytes_s'])
            rows.append(r)
            print(json.dumps(r), flush=True)
    if args.json:
        with open(args.json, 'a') as f:
            for r in rows:
                f.write(json.dumps({'device': device.device_kind, 'jax': jax.__version__, 'variant': VARIANT,
                                    'xla_flags': os.environ.get('XLA_FLAGS', ''), **ceil, **r}) + '\n')
    print(f"\ncopy {ceil['copy_bytes_per_s'] / 1e12:.2f} TB/s, {args.compute_dtype} matmul "
          f"{ceil['matmul_flop_per_s'] / 1e12:.0f} TFLOP/s ({device.device_kind})")
    print(f'{"part":<18}{"seeds":>6}{"GFLOP":>9}{"GB":>8}{"t_flops ms":>12}{"t_bytes ms":>12}{"measured ms":>13}{"x floor":>9}')
    for r in rows:
        print(f"{r['part']:<18}{r['seeds']:>6}{r['flops'] / 1e9:>9.1f}{r['bytes'] / 1e9:>8.2f}{r['time_flops_s'] * 1e3:>12.3f}"
              f"{r['time_bytes_s'] * 1e3:>12.3f}{r['measured_s'] * 1e3:>13.3f}{r['measured_s'] / r['floor_s']:>9.2f}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
