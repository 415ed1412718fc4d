"""vgfm_mjx.compile_cache: a second process loads the first one's compiled program instead of compiling it."""
import json
import subprocess
import sys

import pytest

from vgfm_mjx import compile_cache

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


def _run(cache_dir, stderr=None):
    out = subprocess.run([sys.executable, '-c', _PROGRAM, cache_dir], capture_output=True, text=True, check=True,
                         env={'JAX_PLATFORMS': 'cpu', 'PATH': '', 'HOME': '/nonexistent'})
    if stderr is not None:
        stderr.append(out.stderr)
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


def test_a_directory_that_cannot_be_made_warns_and_runs_without(tmp_path):
    (tmp_path / 'a_file').write_text('')
    err = []
    res = _run(str(tmp_path / 'a_file' / 'xla'), stderr=err)
    assert res['used'] is None and res['hits'] == 0 and res['y']
    assert 'no compilation cache' in err[0]


@pytest.mark.parametrize('backend, env_id, impl, evaluates, cached', [
    ('auto', 'scene-play-singletask-task2-v0', 'auto', True, False),  # default-ready on Warp: Warp runs
    ('mjx', 'cube-double-play-singletask-task1-v0', 'warp', True, False),
    ('mjx', 'scene-play-singletask-task2-v0', 'warp', False, True),  # no evaluation, so no Warp
    ('auto', 'cube-double-play-singletask-task1-v0', 'auto', True, False),  # default-ready on Warp since session 49
    ('auto', 'antmaze-large-navigate-singletask-task1-v0', 'auto', True, True),  # not default-ready: the cpu backend
    ('cpu', 'scene-play-singletask-task2-v0', 'warp', True, True),
    ('mjx', 'scene-play-singletask-task2-v0', 'jax', True, True),
])
def test_train_and_eval_leave_the_cache_off_where_warp_evaluates(monkeypatch, backend, env_id, impl, evaluates, cached):
    import jax

    from vgfm_mjx import evaluation

    monkeypatch.setattr(jax, 'default_backend', lambda: 'gpu')  # a GPU machine with warp-lang installed
    monkeypatch.setattr(evaluation.importlib.util, 'find_spec', lambda name: object())
    calls = []
    monkeypatch.setattr(compile_cache, 'enable', lambda d: calls.append(d) or d)
    monkeypatch.setattr(jax.config, 'update', lambda name, value: calls.append((name, value)))
    used = compile_cache.enable_unless_warp('DIR', backend, env_id, impl, evaluates=evaluates)
    assert calls == (['DIR'] if cached else [('jax_enable_compilation_cache', False)]) and used == (calls[0] if cached else None)


@pytest.mark.parametrize('impl, cached', [('jax', True), ('warp', False)])
def test_tools_of_one_impl_cache_only_mjx_jax(monkeypatch, impl, cached):
    import jax

    calls = []
    monkeypatch.setattr(compile_cache, 'enable', lambda d: calls.append(d) or d)
    monkeypatch.setattr(jax.config, 'update', lambda name, value: calls.append((name, value)))
    compile_cache.enable_for_impl('DIR', impl)
    assert calls == (['DIR'] if cached else [('jax_enable_compilation_cache', False)])
