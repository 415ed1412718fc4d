"""OGBench singletask ids -> MJX environments.

`make(env_id)` builds the port of one OGBench singletask environment; `known_env_ids()` lists what has a
port. Ids follow OGBench: `<dataset>-singletask-task<N>-v0`, or without `-task<N>` for OGBench's default
task of that dataset.
"""

from __future__ import annotations

import re

_ID = re.compile(r'^(?P<dataset>[a-z0-9-]+?)-singletask(?:-task(?P<task>[1-5]))?-(?P<version>v\d+)$')
NUM_TASKS = 5


def _cube(env_id, **kwargs):
    from envs.cube import CubeMjx

    return CubeMjx(env_id, **kwargs)


def _scene(env_id, **kwargs):
    from envs.scene import SceneMjx

    return SceneMjx(env_id, **kwargs)


def _locomaze(cls_name):
    def make(env_id, **kwargs):
        from envs import locomaze

        return getattr(locomaze, cls_name)(env_id, **kwargs)
    return make


# dataset name (without version) -> constructor.
PORTS = {
    'cube-single-play': _cube,
    'cube-double-play': _cube,
    'scene-play': _scene,
    'antmaze-large-navigate': _locomaze('AntMazeMjx'),
    'antmaze-giant-navigate': _locomaze('AntMazeMjx'),
    'humanoidmaze-medium-navigate': _locomaze('HumanoidMazeMjx'),
    'humanoidmaze-large-navigate': _locomaze('HumanoidMazeMjx'),
    'antsoccer-arena-navigate': _locomaze('AntSoccerMjx'),
}


class UnknownEnvError(ValueError):
    pass


# Ports and MJX impls with measured closed-loop success parity whose GPU sweep beats the lockstep cpu backend;
# only these are the default evaluation backend ('auto'). tests/test_envs_mjx.py checks that each has 200-episode
# parity JSONs for its five tasks in docs/runs/. cube-single on MuJoCo Warp: all five tasks agree over 200 episodes
# (docs/parity.md, finding 36; |z| <= 0.58) and its sweep is 6.9x the cpu backend (docs/benchmarks.md, session 13).
# scene on MuJoCo Warp: all five tasks agree over 200 episodes (pooled table; |z| <= 0.62) and on an H200 its sweep
# (66.7 s; 205 s counting the first run's kernel builds and the compile, session 34) beats the cpu backend's on the
# same kind of machine (about 470 s, session 37) by 7x (2.3x).
# Not cube-single on MJX-JAX: its sweep is 2.3x slower than the cpu backend on a 16-core H100 machine (session 8).
# cube-double on MuJoCo Warp: all five tasks agree over 200 episodes or more, and on an H100 its sweep (28.0 s; 61 s
# counting the compile) is 4.7x the cpu backend's (131.2 s) on the same machine (session 49). On MJX-JAX
# cube-double has its 200-episode parity with today's model (findings 57-64) and scene too few closed loops yet; no
# MJX-JAX sweep has been timed on the GPU since the box broad phase (finding 65). Locomotion has no goal-reaching policy to measure
# success parity with (there MJX-JAX is 1.7x faster than the cpu backend and MuJoCo Warp 9-11x).
DEFAULT_READY: dict[str, tuple[str, ...]] = {'cube-single-play': ('warp',), 'cube-double-play': ('warp',),
                                              'scene-play': ('warp',)}


def known_env_ids() -> list[str]:
    ids = []
    for dataset in PORTS:
        ids.append(f'{dataset}-singletask-v0')
        ids.extend(f'{dataset}-singletask-task{t}-v0' for t in range(1, NUM_TASKS + 1))
    return ids


def _dataset(env_id: str) -> str | None:
    m = _ID.match(env_id)
    if m is None or m['version'] != 'v0':
        return None
    return m['dataset'] if m['dataset'] in PORTS else None


def task_number(env_id: str) -> int | None:
    """N of `-taskN` in an OGBench singletask id; None for the alias without it (OGBench's default task)."""
    m = _ID.match(env_id)
    return int(m['task']) if m and m['task'] else None


def has_port(env_id: str) -> bool:
    return _dataset(env_id) is not None


def default_ready(env_id: str, impl: str) -> bool:
    """Whether 'auto' should evaluate `env_id` in MJX with `impl` (measured speed and success parity)."""
    return impl in DEFAULT_READY.get(_dataset(env_id), ())


def make(env_id: str, **kwargs):
    """The MJX port of `env_id` (kwargs: impl='jax'|'warp', success_timing='pre'|'post')."""
    dataset = _dataset(env_id)
    if dataset is None:
        raise UnknownEnvError(
            f'no MJX port of {env_id!r}. Environments with a port: ' + ', '.join(known_env_ids())
            + '. Evaluate others with the CPU reference backend (--eval-backend cpu).'
        )
    return PORTS[dataset](env_id, **kwargs)
