"""MJX impl='warp' (MuJoCo Warp, float32, OGBench's model unchanged): one-step parity with OGBench from copied
states. Needs `pip install -e '.[warp]'`; skipped where warp-lang is not installed (the default CI)."""

import pytest

pytest.importorskip('warp')


def test_warp_cube_one_step_matches_ogbench_in_float32():
    from envs import registry
    from envs.parity import step_agreement

    env = registry.make('cube-single-play-singletask-task2-v0', impl='warp')
    env.size_for_batch(3)  # the worlds stepped together below (Warp's shared contact buffer)
    out = step_agreement(env, states=3, horizon=2, max_warmup=20, seed=0)
    assert out['states'] == 3
    errors = out['one_step_max_abs_err']
    assert max(errors.values()) < 1e-4, errors  # measured 6.5e-6 over 16 states (docs/parity.md, finding 26)
    assert sum(out['one_step_mismatches'].values()) == 0
