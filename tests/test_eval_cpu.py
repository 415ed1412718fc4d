"""CPU reference backend: environments reused for further episodes give the same episodes as one env each."""

import jax
import numpy as np
import pytest

from vgfm_mjx.evaluation import episode_seeds
from vgfm_mjx.evaluation.cpu import CPUBackend, default_max_envs

ENV = 'cube-single-play-singletask-task2-v0'


class RecordingPolicy:
    """Deterministic in the observation (so episodes do not depend on how slots share random keys); keeps
    every batch of observations it was given."""

    def __init__(self, obs_dim: int, action_dim: int):
        self.w = np.random.default_rng(0).normal(size=(obs_dim, action_dim)) / np.sqrt(obs_dim)
        self.seen = []

    def __call__(self, obs, key):
        self.seen.append(np.array(obs))
        return np.tanh(obs @ self.w)


def _episode_observations(seen: list, slots: int, members: int, episodes: int, length: int) -> np.ndarray:
    """(M, E, length, D): what the policy saw in each episode, given that every episode ran `length` steps
    and slot j played episodes j, j + slots, ... back to back."""
    seen = np.stack(seen)  # (steps, M, slots, D)
    out = np.zeros((members, episodes, length, seen.shape[-1]), seen.dtype)
    for e in range(episodes):
        k, j = divmod(e, slots)
        out[:, e] = np.moveaxis(seen[k * length:(k + 1) * length, :, j], 0, 1)
    return out


def test_reused_envs_play_the_same_episodes_as_one_env_per_episode():
    members, episodes = 2, 3
    seeds = episode_seeds([0, 1], episodes, eval_round=0)
    results, seen = {}, {}
    for max_envs in (members * episodes, members):  # one env per episode; one env per member (3 rounds)
        backend = CPUBackend([ENV] * members, episodes, workers=2, max_envs=max_envs)
        try:
            assert backend.slots == max_envs // members
            policy = RecordingPolicy(28, 5)
            results[max_envs] = backend.run(policy, seeds, jax.random.PRNGKey(0))
            length = backend.max_episode_steps
        finally:
            backend.close()
        assert (results[max_envs]['length'] == length).all()  # this policy never succeeds: full episodes
        seen[max_envs] = _episode_observations(policy.seen, max_envs // members, members, episodes, length)
        assert len(policy.seen) == length * episodes * members // max_envs
    for k in ('success', 'length'):
        np.testing.assert_array_equal(results[members][k], results[members * episodes][k])
    # Not bit-equal: OGBench's reset keeps MuJoCo's solver warm start from the env's previous episode (as in
    # one-env sequential evaluation), which moves the trajectory by about 1e-12.
    np.testing.assert_allclose(seen[members], seen[members * episodes], rtol=1e-5, atol=1e-8)
    firsts = seen[members][:, :, 0].reshape(members * episodes, -1)  # distinct seeds, distinct initial states
    assert len({row.tobytes() for row in firsts}) == members * episodes


def test_per_episode_state_policies_need_one_env_per_episode():
    class Stateful(RecordingPolicy):
        per_episode_state = True

    backend = CPUBackend([ENV], 2, workers=1, max_envs=1)
    try:
        with pytest.raises(ValueError, match='max_envs >= 2'):
            backend.run(Stateful(28, 5), episode_seeds([0], 2, eval_round=0), jax.random.PRNGKey(0))
    finally:
        backend.close()


def test_default_max_envs_and_bad_values():
    assert 1 <= default_max_envs([ENV]) < default_max_envs(['antmaze-large-navigate-singletask-v0'])
    with pytest.raises(ValueError, match='max_envs must be >= 1'):
        CPUBackend([ENV], 2, max_envs=0)
