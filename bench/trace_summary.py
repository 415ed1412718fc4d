"""Summarise a JAX perfetto trace: device time per kernel name (top N), kernel count, busy fraction; with the
compiled module's HLO text (--hlo), also device time per source scope of the update (the jax.named_scope names
in VGFM: td_target, critic_loss, actor_fm, actor_q, adam, polyak, batch) and XLA-level bytes per scope.

  python bench/trace_summary.py DIR [--top 25] [--hlo DIR/hlo.txt]
  python bench/trace_summary.py --hlo FILE          # bytes per scope from the HLO alone (no trace)

Bytes per scope are an estimate from the HLO's shapes: each kernel-level instruction (fusion, custom call, copy,
...) counts its output and its operands once; an operand larger than 32 MiB (the dataset a batch is gathered from)
counts as its output's size, and a library call's scratch workspace is left out. XLA's own cost analysis weighs
operands by use, and on a GPU it leaves out the GEMMs handed to cuBLAS (docs/benchmarks.md, session 53).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re

SCOPES = ('td_target', 'critic_loss', 'actor_fm', 'actor_q', 'adam', 'polyak', 'batch')
_DTYPE_BYTES = {'pred': 1, 's8': 1, 'u8': 1, 's16': 2, 'u16': 2, 'f16': 2, 'bf16': 2, 's32': 4, 'u32': 4, 'f32': 4,
                's64': 8, 'u64': 8, 'f64': 8}
_FREE = {'parameter', 'get-tuple-element', 'tuple', 'bitcast', 'constant', 'while', 'conditional', 'call',
         'after-all', 'opt-barrier', 'partition-id', 'replica-id'}
_INSTR = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.+?)\s+([\w\-]+)\((.*)$')
_SHAPE = re.compile(r'\b(pred|[subf]\d+|bf16)\[([\d,]*)\]')
_BIG_OPERAND = 32 * 2**20


def _shape_bytes(type_text: str) -> int:
    total = 0
    for dtype, dims in _SHAPE.findall(type_text):
        n = 1
        for d in filter(None, dims.split(',')):
            n *= int(d)
        total += n * _DTYPE_BYTES.get(dtype, 4)
    return total


def scope_of(op_name: str) -> str:
    for s in SCOPES:
        if re.search(rf'\b{s}\b', op_name):
            return s
    return 'other'


def hlo_kernels(text: str) -> dict[str, dict]:
    """Kernel-level instructions of an optimized HLO module: name -> {opcode, scope, bytes}."""
    called = set(re.findall(r'calls=%?([\w.\-]+)', text))  # fused computations: their instructions are not kernels
    shapes, kernels, computation = {}, {}, None
    for line in text.splitlines():
        head = re.match(r'^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$', line)
        if head and not line.startswith(' '):
            computation = head.group(1)
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        name, type_text, opcode, rest = m.groups()
        if opcode == 'custom-call':  # a library call's scratch workspace (last tuple element, s8/u8) is not traffic
            type_text = re.sub(r',\s*[su]8\[\d*\](\{[^}]*\})?\)\s*$', ')', type_text)
        out = _shape_bytes(type_text)
        shapes[name] = out
        if computation in called or opcode in _FREE:
            continue
        operand_text = rest.split(')', 1)[0]
        operands = [shapes.get(o, 0) for o in re.findall(r'%([\w.\-]+)', operand_text)]
        nbytes = out + sum(min(b, out) if b > _BIG_OPERAND else b for b in operands)
        op_name = re.search(r'op_name="([^"]*)"', line)
        kernels[name] = {'opcode': opcode, 'scope': scope_of(op_name.group(1) if op_name else ''), 'bytes': nbytes,
                         'kind': kernel_kind(name, opcode, line)}
    return kernels


def kernel_kind(name: str, opcode: str, line: str) -> str:
    """gemm (a cuBLAS call or a Triton GEMM fusion), reduction, elementwise, or the opcode."""
    if opcode == 'custom-call':
        target = re.search(r'custom_call_target="([^"]*)"', line)
        return 'gemm' if target and re.search(r'cublas|gemm', target.group(1)) else 'custom-call'
    if opcode != 'fusion':
        return opcode
    if name.startswith('gemm_fusion') or re.search(r'"kind":"__triton_[a-z_]*gemm', line) or '__cublas' in line:
        return 'gemm'
    if 'kind=kInput' in line:  # XLA's reduction (and transpose) emitters
        return 'transpose' if 'transpose' in name else 'reduction'
    return 'elementwise'


def _sanitized(name: str) -> str:
    return re.sub(r'[.\-]', '_', name)


def _kernel_for(event: dict, kernels: dict[str, dict], by_kernel_name: dict[str, dict]):
    """The HLO instruction a trace event ran, by its name (XLA names a fusion's kernel after it, '.' as '_') or by
    an argument of the event that names it."""
    candidates = [event.get('name', '')] + [v for v in (event.get('args') or {}).values() if isinstance(v, str)]
    for c in candidates:
        for key in (c, c.split(':')[0]):
            found = kernels.get(key) or by_kernel_name.get(_sanitized(key))
            if found:
                return found
    return None


def bytes_by(kernels: dict[str, dict], field: str) -> collections.Counter:
    """Bytes per source scope (field='scope') or per kind of kernel (field='kind')."""
    per = collections.Counter()
    for k in kernels.values():
        per[k[field]] += k['bytes']
    return per


def print_scope_bytes(kernels: dict[str, dict], field: str = 'scope') -> None:
    """Bytes and kernel counts per source scope (field='scope') or per kind of kernel (field='kind')."""
    per = bytes_by(kernels, field)
    count = collections.Counter(k[field] for k in kernels.values())
    total = sum(per.values())
    if field == 'scope':
        print(f'HLO estimate: {len(kernels)} kernel-level instructions, {total / 1e9:.3f} GB')
    for s, b in per.most_common():
        print(f'  {s:<12} {100 * b / total:6.2f}%  {b / 1e9:8.3f} GB  {count[s]:5d} instructions')


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('trace_dir', nargs='?')
    p.add_argument('--top', type=int, default=25)
    p.add_argument('--hlo', help="the traced module's optimized HLO text (compiled.as_text())")
    args = p.parse_args()
    kernels = None
    if args.hlo:
        with open(args.hlo) as f:
            kernels = hlo_kernels(f.read())
        print_scope_bytes(kernels)
        print('by kind of kernel:')
        print_scope_bytes(kernels, 'kind')
    if not args.trace_dir:
        if not args.hlo:
            p.error('give a trace directory, --hlo, or both')
        return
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
    device_events = [e for e in events if e.get('ph') == 'X' and e.get('pid') in device_pids]
    if not device_events:
        print('no device events in', path, '; processes:', sorted(set(names.values()))[:10])
        return
    per_name = collections.defaultdict(lambda: [0.0, 0])
    for e in device_events:
        per_name[e['name']][0] += e.get('dur', 0.0)
        per_name[e['name']][1] += 1
    total = sum(v[0] for v in per_name.values())
    span = max(e['ts'] + e.get('dur', 0) for e in device_events) - min(e['ts'] for e in device_events)
    print(f'{len(device_events)} device events, {len(per_name)} names, busy {total / 1e3:.1f} ms over a span of {span / 1e3:.1f} ms')
    for name, (dur, n) in sorted(per_name.items(), key=lambda kv: -kv[1][0])[: args.top]:
        print(f'{100 * dur / total:6.2f}%  {dur / 1e3:9.2f} ms  {n:7d}x  {name[:110]}')
    if kernels is not None:
        print('device time per scope (events matched to the HLO by name or args):')
        print('  args of the longest event:', json.dumps(max(device_events, key=lambda e: e.get('dur', 0)).get('args', {}))[:300])
        # cuBLAS kernels carry their library's names, and kernels inside a CUDA graph name the graph: those stay
        # unmatched. Effective bandwidth = the matched kernels' HLO-estimated bytes over their device time.
        per_scope, scope_bytes = collections.Counter(), collections.Counter()
        by_kernel_name = {_sanitized(n): k for n, k in kernels.items()}
        for e in device_events:
            k = _kernel_for(e, kernels, by_kernel_name)
            scope = k['scope'] if k else 'unmatched'
            per_scope[scope] += e.get('dur', 0.0)
            scope_bytes[scope] += k['bytes'] if k else 0
        for s, d in per_scope.most_common():
            rate = f'{scope_bytes[s] / (d * 1e-6) / 1e12:6.2f} TB/s' if s != 'unmatched' and d else ''
            print(f'  {s:<12} {100 * d / total:6.2f}%  {d / 1e3:9.2f} ms  {rate}')


if __name__ == '__main__':
    main()
