"""JAX's persistent compilation cache for train.py, eval.py and the tools that compile large MJX-JAX programs.

On the 2-core CPU a scene closed loop of `envs.parity` compiles its rollout for 2-4 minutes per batch size of
worlds, several times per run (docs/parity.md finding 66). With the cache on, a later process that builds the
same program (same model, shapes and options; the key is XLA's hash of the program) loads it instead.

Not for MuJoCo Warp: MJX's Warp calls go through Warp's FFI, whose calls carry per-process call ids
(warp/_src/jax/ffi.py), so an executable cached by one process could reach another program's callback.
"""
from __future__ import annotations

import os
import sys

import jax

DEFAULT_DIR = os.path.join(os.path.expanduser('~'), '.cache', 'vgfm_mjx', 'xla')


def enable(cache_dir: str | None = DEFAULT_DIR, min_compile_secs: float = 1.0) -> str | None:
    """Turn on JAX's persistent compilation cache in cache_dir (None or 'off': leave it off) and return the
    directory in use. A directory the user set already (JAX_COMPILATION_CACHE_DIR) is kept. Programs that
    compile in under min_compile_secs are not written (JAX's own threshold)."""
    if cache_dir is None or cache_dir == 'off':
        return None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    try:
        os.makedirs(cache_dir, exist_ok=True)
    except OSError as e:  # a cache is only a speed-up: go on without it
        print(f"warning: no compilation cache ({e}); pass --compile-cache DIR or 'off'", file=sys.stderr)
        return None
    jax.config.update('jax_compilation_cache_dir', cache_dir)
    jax.config.update('jax_persistent_cache_min_compile_time_secs', float(min_compile_secs))
    return cache_dir


def enable_unless_warp(cache_dir: str | None, eval_backend: str, env_id: str, mjx_impl: str,
                       evaluates: bool = True) -> str | None:
    """enable(cache_dir) for a train.py or eval.py process unless its evaluation runs MuJoCo Warp (the resolved
    backend is 'mjx' with impl 'warp'). Call it before anything compiles: JAX decides once, at the first
    compile, whether a process uses the cache."""
    if evaluates:
        from vgfm_mjx.evaluation import resolve_backend, resolve_mjx_impl

        impl = resolve_mjx_impl(mjx_impl)
        if resolve_backend(eval_backend, env_id, impl) == 'mjx':
            return enable_for_impl(cache_dir, impl)
    return enable(cache_dir)


def enable_for_impl(cache_dir: str | None, impl: str) -> str | None:
    """enable(cache_dir) for a tool that runs one MJX impl: MJX-JAX ('jax') only; 'warp' keeps the cache off."""
    if impl == 'jax':
        return enable(cache_dir)
    return disable_for_warp()


def disable_for_warp() -> None:
    """Keep this process off the cache, even one the user set (JAX_COMPILATION_CACHE_DIR): it runs MuJoCo Warp."""
    if jax.config.jax_compilation_cache_dir and jax.config.jax_enable_compilation_cache:
        print('note: JAX compilation cache off for this process: MuJoCo Warp programs cannot be cached '
              '(vgfm_mjx.compile_cache)', file=sys.stderr)
    jax.config.update('jax_enable_compilation_cache', False)


def add_argument(parser) -> None:
    """The --compile-cache option of train.py, eval.py, envs.parity and bench/paired_closed_loop.py."""
    parser.add_argument('--compile-cache', default=DEFAULT_DIR, metavar='DIR',
                        help="JAX's persistent compilation cache: a later run that builds the same programs (same "
                             "model, shapes and options) loads them instead of compiling (vgfm_mjx.compile_cache; "
                             "default %(default)s; 'off' disables it). Never used when MuJoCo Warp runs")
