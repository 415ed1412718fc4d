"""Policy evaluation behind one function; backends plug in by name.

'cpu' is the reference: OGBench's own MuJoCo environments in worker processes, in lockstep. 'mjx' runs the
MJX ports of `envs` (where one exists) as one jitted rollout on the accelerator. A backend is built once per
run for fixed members and episode count and offers
`run_many(policies, actor_params, episode_seeds, key) -> [{'success': (M, E), 'length': (M, E)}, ...]`
(one result per policy, all from the same initial states) and `close()`.
"""

from __future__ import annotations

import functools
import importlib.util

import jax
import numpy as np

BACKENDS = ('auto', 'cpu', 'mjx')


MJX_IMPLS = ('auto', 'jax', 'warp')


def resolve_mjx_impl(impl: str) -> str:
    """'auto' -> 'warp' (MuJoCo Warp: OGBench's meshes, float32) when JAX runs on a GPU and warp-lang is
    installed, else 'jax' (float64; the path that runs on CPUs)."""
    if impl not in MJX_IMPLS:
        raise ValueError(f'unknown MJX impl {impl!r}; choose one of {MJX_IMPLS}')
    if impl != 'auto':
        return impl
    return 'warp' if jax.default_backend() == 'gpu' and importlib.util.find_spec('warp') is not None else 'jax'


def resolve_backend(name: str, env_id: str, mjx_impl: str = 'auto') -> str:
    """'auto' -> 'mjx' when JAX runs on a GPU and the environment's MJX port is default-ready with the resolved
    impl (success parity measured, and faster than the cpu backend on the GPU machine; envs.registry.DEFAULT_READY),
    else 'cpu'."""
    if name not in BACKENDS:
        raise ValueError(f'unknown eval backend {name!r}; choose one of {BACKENDS}')
    if name != 'auto':
        return name
    from envs import registry

    ready = registry.default_ready(env_id, resolve_mjx_impl(mjx_impl))
    return 'mjx' if ready and jax.default_backend() == 'gpu' else 'cpu'


def make_backend(name: str, env_ids: list[str], episodes: int, workers: int | None = None,
                 max_envs: int | None = None, progress: bool = True, mjx_impl: str = 'auto'):
    """workers and max_envs (OGBench envs alive at once) are the cpu backend's, mjx_impl ('auto', 'jax' or
    'warp', each in its default precision; resolve_mjx_impl) the mjx backend's. Both show a progress bar of
    finished episodes unless `progress` is False."""
    impl = resolve_mjx_impl(mjx_impl)
    name = resolve_backend(name, env_ids[0], impl)
    if name == 'cpu':
        from vgfm_mjx.evaluation.cpu import CPUBackend

        return CPUBackend(env_ids, episodes, workers=workers, max_envs=max_envs, progress=progress)
    from vgfm_mjx.evaluation.mjx import MJXBackend  # raises envs.registry.UnknownEnvError for ids without a port

    return MJXBackend(env_ids, episodes, impl=impl, progress=progress)


def episode_seeds(member_seeds, episodes: int, eval_round: int) -> np.ndarray:
    """Reset seeds (M, E): a function of (member's seed, round, episode), so members sharing a seed but
    differing in alpha see the same initial states (paired comparisons)."""
    out = np.zeros((len(member_seeds), episodes), np.int64)
    for m, seed in enumerate(member_seeds):
        ss = np.random.SeedSequence([int(seed), int(eval_round), 0x5EED])
        out[m] = ss.generate_state(episodes, np.uint32)
    return out


@functools.lru_cache(maxsize=None)
def member_policy(agent, flow_steps: int):
    """vmap over members of Alg. 2 for one T: (actor_params, obs (M, E, D), keys (M, 2)) -> (M, E, A).
    Cached, so a backend can reuse what it compiled for the same (agent, T)."""

    def policy(actor_params, obs, keys):
        return jax.vmap(lambda p, o, k: agent.sample_actions(p, o, k, flow_steps))(actor_params, obs, keys)

    return policy


def evaluate(backend, agent, actor_params, flow_steps_list, key, seeds: np.ndarray) -> dict[int, dict]:
    """Evaluate member-stacked `actor_params` with each T in `flow_steps_list`; same initial states for every T."""
    flow_steps_list = [int(t) for t in flow_steps_list]
    policies = [member_policy(agent, t) for t in flow_steps_list]
    return dict(zip(flow_steps_list, backend.run_many(policies, actor_params, seeds, key)))
