"""Print the rows of a JSON-lines benchmark file as one table (variants side by side)."""

import json
import sys

rows = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
ref = next((r for r in rows if r['mode'] == 'reference-loop'), None)
print(f"device: {rows[0]['device']}, jax {rows[0]['jax']}")
print(f"{'variant':<18}{'unroll':>6}{'mode':>16}{'seeds':>6}{'steps/s':>9}{'seed-st/s':>11}{'compile':>9}{'vs ref':>8}"
      f"{'peak GiB':>9}  actor |params| sum")
for r in rows:
    vs = f"{r['seed_steps_per_s'] / ref['seed_steps_per_s']:.1f}x" if ref else '-'
    peak = r.get('peak_gib')
    print(f"{r['variant']:<18}{r['unroll']:>6}{r['mode']:>16}{r['seeds']:>6}{r['steps_per_s']:>9.0f}"
          f"{r['seed_steps_per_s']:>11.0f}{r['compile_s']:>8.1f}s{vs:>8}{'-' if peak is None else peak:>9}"
          f"  {r.get('actor_param_abs_sum', '-')}")
