"""Compile the training step for a Hopper GPU on a machine that has none (XLA's deviceless ahead-of-time compilation)
and report the optimized program: its kernels and the bytes they move per source scope and per kind of kernel
(bench/trace_summary.py --hlo), for train.py's own XLA options or others. The GPU machines are scarce; this lets a
CPU machine check option names against the device's XLA, see what XLA fuses, and rank variants by bytes before a
GPU call times them.

Needs jax's CUDA plugin, which the project's CPU install lacks: a venv of its own with the device image's versions
(jax 0.11.2 needs Python >= 3.12; on this machine /root/.pyenv/versions/3.12.1/bin/python):

  python3.12 -m venv /tmp/aot && /tmp/aot/bin/pip install jax==0.11.2 jaxlib==0.11.2 jax-cuda13-plugin==0.11.2 \\
      jax-cuda13-pjrt==0.11.2 flax optax orbax-checkpoint tqdm && /tmp/aot/bin/pip install --no-deps -e .
  /tmp/aot/bin/python bench/gpu_aot.py --seeds 8 40 [--target h100|h200] [--devices N] [--option NAME=VALUE ...]
      [--set FIELD=VALUE ...] [--autotune-results FILE] [--hlo-dir DIR] [--json FILE] [--label NAME]

--option adds an XLA option to the training chunk's jit (as training.gpu_chunk_compiler_options does); an option
this XLA does not know stops the script with XLA's own message, as it would stop the device run. --set changes a
VGFMConfig field (e.g. --set compute_dtype=bfloat16 --set fused_critic_pass=true).

What differs from the device's own compile: nothing is autotuned. XLA then keeps every GEMM a Triton fusion with
its default tiling, with the neighbouring elementwise work fused in, where the device's autotuner hands many GEMMs
to cuBLAS and leaves that work to separate kernels (session 53: 39 cuBLAS launches per step at 40 seeds). So the
bytes here are those of an all-Triton program, below the device program's (docs/benchmarks.md). Autotuning results
written on the device (XLA option xla_gpu_dump_autotune_results_to) can be loaded with --autotune-results to
compile the device's choices instead.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import os
import sys
import time

os.environ.setdefault('JAX_SKIP_CUDA_CONSTRAINTS_CHECK', '1')  # the plugin's check loads cuDNN, which is not needed here
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from bench.trace_summary import bytes_by, hlo_kernels, print_scope_bytes  # noqa: E402
from vgfm_mjx.agents.vgfm import VGFM, VGFMConfig  # noqa: E402
from vgfm_mjx.training import (MEMBER_AXIS, DeviceData, gpu_chunk_compiler_options, init_members,  # noqa: E402
                               make_train_chunk)

TARGETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'gpu_targets')


def gpu_mesh(target: str, devices: int = 1):
    """A 1-d mesh (axis MEMBER_AXIS) of `devices` described (absent) GPUs of one host."""
    from jax.experimental import topologies
    with open(os.path.join(TARGETS, f'{target}.txtpb')) as f:
        config = f.read()
    try:
        topology = topologies.get_topology_desc(platform='cuda', topology_name='', target_config=config,
                                                topology=f'1x1x{devices}')
    except NotImplementedError as e:
        raise SystemExit(f'{e}: this jax has no CUDA plugin. Install jax-cuda13-plugin and jax-cuda13-pjrt of the '
                         f'same version as jax ({jax.__version__}); see this script\'s docstring.') from None
    return topologies.make_mesh(topology, (devices,), (MEMBER_AXIS,))


def _value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return {'true': True, 'false': False}.get(text.lower(), text)


def _pairs(items: list[str], what: str) -> dict:
    out = {}
    for item in items:
        if '=' not in item:
            raise SystemExit(f'{what} {item!r}: write NAME=VALUE')
        name, value = item.split('=', 1)
        out[name] = _value(value)
    return out


def step_program(agent: VGFM, seeds: int, dataset_size: int, mesh, options: dict):
    """The one-step training chunk of `seeds` members (bench/step_floor.py's counted program), compiled for the
    described GPUs: on more than one, the members split over them as train.py --devices splits them (the program
    is then one device's). Inputs are shapes only: nothing is allocated."""
    members = [dict(member=i, seed=i, alpha=500.0, task=1) for i in range(seeds)]
    states = jax.eval_shape(lambda: init_members(agent, members, (1,)))
    n, obs_dim, act_dim = dataset_size, agent.obs_dim, agent.action_dim
    data = DeviceData(observations=(n, obs_dim), actions=(n, act_dim), next_observations=(n, obs_dim),
                      rewards=(1, n), masks=(1, n))
    data = jax.tree.map(lambda shape: jax.ShapeDtypeStruct(shape, 'float32'), data,
                        is_leaf=lambda x: isinstance(x, tuple))
    split = mesh.size > 1
    P = jax.sharding.PartitionSpec

    def place(tree, spec):
        return jax.tree.map(lambda v: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=jax.sharding.NamedSharding(mesh, spec)),
                            tree)

    placed = place(states, P(MEMBER_AXIS) if split else P()), place(data, P())
    with jax.sharding.use_abstract_mesh(mesh.abstract_mesh):  # Pallas kernels lower for this GPU
        chunk = make_train_chunk(agent, compiler_options=options, mesh=mesh if split else None)
        return chunk.lower(*placed, 1).compile()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--seeds', type=int, nargs='+', default=[8, 40])
    p.add_argument('--target', default='h100', choices=sorted(f[:-6] for f in os.listdir(TARGETS) if f.endswith('.txtpb')))
    p.add_argument('--option', action='append', default=[], help='XLA option NAME=VALUE of the training chunk')
    p.add_argument('--no-train-defaults', action='store_true', help="leave out train.py's options (CONCURRENT)")
    p.add_argument('--set', action='append', default=[], help='VGFMConfig field FIELD=VALUE')
    p.add_argument('--autotune-results', help='autotuning results written on the device, loaded for this compile')
    p.add_argument('--dataset-size', type=int, default=1_000_000)
    p.add_argument('--obs-dim', type=int, default=28, help='observation width (28: cube-single; humanoidmaze 69)')
    p.add_argument('--action-dim', type=int, default=5, help='action width (5: cube-single; humanoidmaze 21)')
    p.add_argument('--devices', type=int, default=1,
                   help="GPUs of one host the members are split over (train.py --devices); the bytes are one device's")
    p.add_argument('--hlo-dir', help="write each program's optimized HLO text here")
    p.add_argument('--json', help='append one row per seed count here (JSON lines)')
    p.add_argument('--label', default='', help='a name for this variant in the rows')
    args = p.parse_args()

    mesh = gpu_mesh(args.target, args.devices)
    if any(seeds % args.devices for seeds in args.seeds):
        raise SystemExit(f'--devices {args.devices} must divide every --seeds value')
    options = {} if args.no_train_defaults else gpu_chunk_compiler_options('gpu')
    options.update(_pairs(args.option, '--option'))
    if args.autotune_results:
        options['xla_gpu_load_autotune_results_from'] = os.path.abspath(args.autotune_results)
    fields = {f.name for f in dataclasses.fields(VGFMConfig)}
    overrides = _pairs(args.set, '--set')
    if unknown := sorted(set(overrides) - fields):
        raise SystemExit(f'unknown VGFMConfig field(s) {unknown}; known: {sorted(fields)}')
    agent = VGFM(VGFMConfig(**overrides), obs_dim=args.obs_dim, action_dim=args.action_dim)
    print(f'jax {jax.__version__}, target {args.target}, options {options}, config overrides {overrides}', flush=True)
    if args.hlo_dir:
        os.makedirs(args.hlo_dir, exist_ok=True)

    rows = []
    for seeds in args.seeds:
        t0 = time.perf_counter()
        try:
            compiled = step_program(agent, seeds, args.dataset_size, mesh, options)
        except jax.errors.JaxRuntimeError as e:
            raise SystemExit(f'XLA refused the compile: {e}') from None
        text = compiled.as_text()
        kernels = hlo_kernels(text)
        print(f'\n{seeds} seeds: compiled in {time.perf_counter() - t0:.1f} s')
        print_scope_bytes(kernels)
        print('by kind of kernel:')
        print_scope_bytes(kernels, 'kind')
        if args.hlo_dir:
            with open(os.path.join(args.hlo_dir, f'step_{args.label or "aot"}_{seeds}.txt'), 'w') as f:
                f.write(text)
        rows.append({'label': args.label, 'target': args.target, 'jax': jax.__version__, 'seeds': seeds, 'devices': args.devices,
                     'options': options, 'config': overrides, 'kernels': len(kernels),
                     'bytes': sum(v['bytes'] for v in kernels.values()), 'bytes_by_scope': dict(bytes_by(kernels, 'scope')),
                     'bytes_by_kind': dict(bytes_by(kernels, 'kind'))})
    if args.json:
        with open(args.json, 'a') as f:
            for r in rows:
                f.write(json.dumps(r) + '\n')
    print(f'\n{"label":<16}{"seeds":>6}{"kernels":>9}{"GB (HLO estimate)":>19}{"GB per member":>15}'
          + (f'   (one of {args.devices} devices)' if args.devices > 1 else ''))
    for r in rows:
        print(f"{r['label'] or '-':<16}{r['seeds']:>6}{r['kernels']:>9}{r['bytes'] / 1e9:>19.3f}"
              f"{r['bytes'] / 1e9 / (r['seeds'] // r['devices']):>15.3f}")  # one device's bytes over its members
    return 0


if __name__ == '__main__':
    sys.exit(main())
