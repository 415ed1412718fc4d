"""Policy evaluation behind one function; backends (cpu reference now, mjx later) plug in by name.

A backend is built once per run for fixed members and episode count and offers
`run(policy, episode_seeds, key) -> {'success': (M, E), 'length': (M, E)}` and `close()`.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

BACKENDS = ('cpu',)


def make_backend(name: str, env_ids: list[str], episodes: int, workers: int | None = None):
    if name == 'cpu':
        from vgfm_mjx.evaluation.cpu import CPUBackend

        return CPUBackend(env_ids, episodes, workers=workers)
    if name == 'mjx':
        raise ValueError(
            "eval backend 'mjx' is not available yet for these environments (the MJX ports are not in this "
            "version); use --eval-backend cpu"
        )
    raise ValueError(f'unknown eval backend {name!r}; choose one of {BACKENDS}')


def episode_seeds(member_seeds, episodes: int, eval_round: int) -> np.ndarray:
    """Reset seeds (M, E): a function of (member's seed, round, episode), so members sharing a seed but
    differing in alpha see the same initial states (paired comparisons)."""
    out = np.zeros((len(member_seeds), episodes), np.int64)
    for m, seed in enumerate(member_seeds):
        ss = np.random.SeedSequence([int(seed), int(eval_round), 0x5EED])
        out[m] = ss.generate_state(episodes, np.uint32)
    return out


@functools.lru_cache(maxsize=None)
def _member_policy(agent, flow_steps: int):
    """jit(vmap over members) of Alg. 2 for one T; obs (M, E, D), one key per member."""

    def policy(actor_params, obs, keys):
        return jax.vmap(lambda p, o, k: agent.sample_actions(p, o, k, flow_steps))(actor_params, obs, keys)

    return jax.jit(policy)


def evaluate(backend, agent, actor_params, flow_steps_list, key, seeds: np.ndarray) -> dict[int, dict]:
    """Evaluate member-stacked `actor_params` with each T in `flow_steps_list`; same initial states for every T."""
    results = {}
    num_members = seeds.shape[0]
    for flow_steps in flow_steps_list:
        policy_fn = _member_policy(agent, int(flow_steps))
        key, run_key = jax.random.split(key)

        def policy(obs, step_key, _fn=policy_fn):
            return _fn(actor_params, obs, jax.random.split(step_key, num_members))

        results[int(flow_steps)] = backend.run(policy, seeds, run_key)
    return results
