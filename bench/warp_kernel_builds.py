"""Time a port's first MuJoCo Warp reset and step from an empty kernel cache, with the ports' parallel kernel
prebuild (envs.physics_warp.prebuild_kernels) and without it (Warp builds each module at its first launch, one
after another). Each variant runs in a fresh process with its own empty WARP_CACHE_PATH, so nothing is shared.

    python bench/warp_kernel_builds.py scene-play-singletask-task2-v0 --worlds 1600 --json out.jsonl
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def first_steps(env_id: str, worlds: int) -> dict:
    """Seconds to build the port, then its first jitted batched reset and step (kernel builds included)."""
    import jax
    import jax.numpy as jnp

    from envs import registry

    t0 = time.perf_counter()
    env = registry.make(env_id, impl='warp')
    env.size_for_batch(worlds)
    build_s = time.perf_counter() - t0
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), worlds))
    jax.block_until_ready(state.obs)
    reset_s = time.perf_counter() - t0 - build_s
    step, action = jax.jit(jax.vmap(env.step)), jnp.zeros((worlds, env.action_size))
    t1 = time.perf_counter()
    state = step(state, action)
    jax.block_until_ready(state.obs)
    step_s = time.perf_counter() - t1
    t2 = time.perf_counter()  # once more: what is left once the kernels and the program exist
    jax.block_until_ready(step(state, action).obs)
    return {'build_s': build_s, 'first_reset_s': reset_s, 'first_step_s': step_s,
            'warm_step_s': time.perf_counter() - t2, 'device': str(jax.devices()[0])}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('env_id')
    p.add_argument('--worlds', type=int, default=1600)
    p.add_argument('--variants', nargs='+', default=['serial', 'parallel'], choices=['serial', 'parallel'])
    p.add_argument('--json', help='append one line per variant to this file')
    p.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(first_steps(args.env_id, args.worlds)))
        return 0
    rows = []
    for variant in args.variants:
        with tempfile.TemporaryDirectory(prefix='warpcache_') as cache:
            env = dict(os.environ, WARP_CACHE_PATH=cache, VGFM_WARP_PREBUILD='1' if variant == 'parallel' else '0')
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, os.path.abspath(__file__), args.env_id, '--worlds',
                                  str(args.worlds), '--child'], env=env, capture_output=True, text=True)
            if out.returncode != 0:
                sys.stderr.write(out.stderr[-4000:])
                return out.returncode
            row = {'env': args.env_id, 'variant': variant, 'worlds': args.worlds, 'cpu_count': os.cpu_count(),
                   'process_s': time.perf_counter() - t0, **json.loads(out.stdout.strip().splitlines()[-1])}
        rows.append(row)
        print(f"{variant:>8}: build {row['build_s']:.1f} s, first reset {row['first_reset_s']:.1f} s, first step "
              f"{row['first_step_s']:.1f} s, warm step {row['warm_step_s']:.2f} s ({row['process_s']:.1f} s in all)",
              flush=True)
        if args.json:
            with open(args.json, 'a') as f:
                f.write(json.dumps(row) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
