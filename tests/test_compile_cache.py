"""vgfm_mjx.compile_cache: a second process loads the first one's compiled program instead of compiling it."""
import json
import subprocess
import sys

_PROGRAM = r"""
import json, sys
import jax, jax.numpy as jnp
from jax import monitoring
from vgfm_mjx import compile_cache
events = []
monitoring.register_event_listener(lambda name, **kw: events.append(name))
used = compile_cache.enable(sys.argv[1], min_compile_secs=0.0)
def f(x):
    for i in range(50):
        x = jnp.sin(x) * 1.01 + jnp.cos(x * i)
    return x
y = jax.jit(f)(jnp.arange(8.0))
print(json.dumps({'used': used, 'hits': events.count('/jax/compilation_cache/cache_hits'),
                  'misses': events.count('/jax/compilation_cache/cache_misses'), 'y': y.tolist()}))
"""


def _run(cache_dir):
    out = subprocess.run([sys.executable, '-c', _PROGRAM, cache_dir], capture_output=True, text=True, check=True,
                         env={'JAX_PLATFORMS': 'cpu', 'PATH': '', 'HOME': '/nonexistent'})
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_process_loads_the_cached_program(tmp_path):
    first = _run(str(tmp_path / 'xla'))
    assert first['used'] == str(tmp_path / 'xla') and first['hits'] == 0 and first['misses'] >= 1
    assert any((tmp_path / 'xla').iterdir())
    second = _run(str(tmp_path / 'xla'))
    assert second['hits'] >= 1 and second['misses'] == 0
    assert second['y'] == first['y']


def test_off_leaves_the_cache_off(tmp_path):
    res = _run('off')
    assert res['used'] is None and res['hits'] == 0
