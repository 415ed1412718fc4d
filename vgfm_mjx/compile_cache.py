"""JAX's persistent compilation cache for the tools that compile large MJX-JAX programs.

On the 2-core CPU a scene closed loop of `envs.parity` compiles its rollout for 2-4 minutes per batch size of
worlds, several times per run (docs/parity.md finding 66). With the cache on, a later process that builds the
same program (same model, shapes and options; the key is XLA's hash of the program) loads it instead.

Not for MuJoCo Warp: MJX's Warp calls go through Warp's FFI, whose calls carry per-process call ids
(warp/_src/jax/ffi.py), so an executable cached by one process could reach another program's callback.
"""
from __future__ import annotations

import os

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
    os.makedirs(cache_dir, exist_ok=True)
    jax.config.update('jax_compilation_cache_dir', cache_dir)
    jax.config.update('jax_persistent_cache_min_compile_time_secs', float(min_compile_secs))
    return cache_dir
