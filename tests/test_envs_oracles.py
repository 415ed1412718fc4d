"""The plan oracles' per-episode noise streams (envs.oracles): an episode's plan noise depends on its seeds alone."""

import warnings

import numpy as np

warnings.filterwarnings('ignore')


def test_episode_noise_depends_on_its_seeds_alone():
    """Episode seed 7's first plan is the same alone, beside another episode, and after unrelated draws from
    NumPy's global generator (the env's reset draws from it too); another seed plans differently; and the
    oracles leave the global generator as they found it."""
    import gymnasium
    import ogbench.manipspace  # noqa: F401

    from envs.oracles import CubeOraclePolicy

    env = gymnasium.make('cube-single-v0', mode='task', max_episode_steps=200)
    goals = np.asarray(env.unwrapped.task_infos[0]['goal_xyzs'])[None]
    ob, _ = env.reset(seed=0, options={'task_id': 1})

    def first_plans(episode_seeds, draws_before=0):
        policy = CubeOraclePolicy(env, goals, len(episode_seeds), seed=3, episode_seeds=np.array([episode_seeds]))
        np.random.seed(11)
        np.random.uniform(size=draws_before)
        outside = np.random.get_state()[1].copy(), np.random.get_state()[2]
        policy(np.tile(ob, (1, len(episode_seeds), 1)))
        after = np.random.get_state()
        assert (after[1] == outside[0]).all() and after[2] == outside[1]
        return [o._plan for o in policy.oracles]

    alone = first_plans([7])[0]
    beside = first_plans([5, 7])
    np.testing.assert_array_equal(alone, beside[1])
    np.testing.assert_array_equal(alone, first_plans([7], draws_before=13)[0])
    assert beside[0].shape != alone.shape or np.abs(beside[0] - alone).max() > 1e-3
