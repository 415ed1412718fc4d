"""Shared fixtures: tiny OGBench-format datasets made here (tests never download)."""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings

import numpy as np
import pytest

os.environ.setdefault('MUJOCO_GL', 'egl')
# The suite's time is mostly XLA compiling MJX programs that then run a few steps: LLVM's cheapest code
# generation and the older elemental emitter (no fusion emitters) compile them faster (docs/testing.md);
# fast-math stays off either way.
# Flags of your own in XLA_FLAGS come first and win; VGFM_TEST_XLA_OPTIMIZE=1 keeps XLA's usual optimisation.
_TEST_XLA_FLAGS = ['--xla_force_host_platform_device_count=1']
if os.environ.get('VGFM_TEST_XLA_OPTIMIZE') != '1':
    _TEST_XLA_FLAGS += ['--xla_backend_optimization_level=0', '--xla_llvm_disable_expensive_passes=true',
                        '--xla_cpu_use_fusion_emitters=false']
_OWN_XLA_FLAGS = os.environ.get('XLA_FLAGS', '').split()
_OWN_XLA_FLAG_NAMES = {f.split('=')[0] for f in _OWN_XLA_FLAGS}
os.environ['XLA_FLAGS'] = ' '.join(_OWN_XLA_FLAGS + [f for f in _TEST_XLA_FLAGS if f.split('=')[0] not in _OWN_XLA_FLAG_NAMES])
warnings.filterwarnings('ignore', module='gymnasium')

# One XLA compilation cache for the whole test session, in a fresh directory (nothing carries over between
# sessions): tests that build the same program afresh (a new env or jit closure, train.py in a subprocess) then
# compile it once. An environment variable, not jax.config, so that the subprocesses share it too.
# VGFM_TEST_COMPILE_CACHE=DIR keeps a cache of your own across sessions instead.
_OWN_CACHE = 'VGFM_TEST_COMPILE_CACHE' in os.environ
_CACHE_DIR = os.environ['VGFM_TEST_COMPILE_CACHE'] if _OWN_CACHE else tempfile.mkdtemp(prefix='vgfm-test-xla-cache-')
os.environ['JAX_COMPILATION_CACHE_DIR'] = _CACHE_DIR


def pytest_unconfigure(config):
    if not _OWN_CACHE:  # the directory made above, whatever a test did to os.environ since
        shutil.rmtree(_CACHE_DIR, ignore_errors=True)


def write_random_dataset(path: str, env_id: str, episodes: int, steps: int, seed: int = 0) -> None:
    """A few episodes of OGBench's env under smoothed random actions, saved in OGBench's file layout
    (observations, actions, terminals, qpos, qvel[, button_states]; the last row of an episode is terminal)."""
    import ogbench

    env = ogbench.make_env_and_datasets(env_id, env_only=True)
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ('observations', 'actions', 'terminals', 'qpos', 'qvel', 'button_states')}
    for ep in range(episodes):
        ob, info = env.reset(seed=seed * 1000 + ep)
        action = np.zeros(env.action_space.shape)
        for t in range(steps):
            action = np.clip(0.7 * action + 0.3 * rng.uniform(-1, 1, action.shape), -1, 1)
            u = env.unwrapped
            cols['observations'].append(ob)
            cols['actions'].append(action)
            cols['terminals'].append(float(t == steps - 1))
            cols['qpos'].append(u._data.qpos.copy())
            cols['qvel'].append(u._data.qvel.copy())
            if hasattr(u, '_cur_button_states'):
                cols['button_states'].append(u._cur_button_states.copy())
            ob, *_ = env.step(action)
    env.close()
    out = {k: np.asarray(v) for k, v in cols.items() if v}
    out['observations'] = out['observations'].astype(np.float32)
    out['actions'] = out['actions'].astype(np.float32)
    out['terminals'] = out['terminals'].astype(np.float32)
    np.savez(path, **out)


@pytest.fixture(scope='session')
def cube_dataset_dir(tmp_path_factory):
    """cube-single-play-v0 (train + val) with a handful of short random episodes."""
    root = tmp_path_factory.mktemp('ogbench_data')
    env_id = 'cube-single-play-singletask-task2-v0'
    write_random_dataset(str(root / 'cube-single-play-v0.npz'), env_id, episodes=4, steps=40, seed=0)
    write_random_dataset(str(root / 'cube-single-play-v0-val.npz'), env_id, episodes=1, steps=40, seed=1)
    return str(root)


def _assert_same_reset_distribution(env, mjx_obs, constant_tol=1e-12):
    """Against as many OGBench resets: no component's mean off by more than 4.5 standard errors (the max of
    ~70 |z| values stays below 4 with probability > 0.99), no std ratio beyond 4 standard deviations of a
    log std ratio (sqrt(2 / (n - 1)) for normal samples), and no component's two-sample KS p under 1e-4 (the
    smallest of ~70 independent p values falls there with probability < 0.01). Components OGBench leaves
    constant must match it to constant_tol."""
    from envs.parity import reset_statistics

    n = len(mjx_obs)
    stats = reset_statistics(env, n, 0, mjx_obs)
    assert stats['max_abs_z'] < 4.5, stats['max_abs_z']
    lo, hi = stats['std_ratio_range']
    bound = np.exp(4 * np.sqrt(2 / (n - 1)))
    assert 1 / bound < lo and hi < bound, (lo, hi, bound)
    assert stats['constant_components_max_err'] < constant_tol, stats['constant_components_max_err']
    assert stats['min_ks_p'] > 1e-4, stats['min_ks_p']
    return stats


@pytest.fixture
def assert_same_reset_distribution():
    """The check above, for the ports' reset tests (a port's n reset observations against n of OGBench's)."""
    return _assert_same_reset_distribution
