"""Locomotion MJX ports (antmaze, humanoidmaze, antsoccer): models, resets, success/termination timing and
one-step agreement against OGBench's own environments (CPU, float64)."""

import warnings

import numpy as np
import pytest

warnings.filterwarnings('ignore')

ANT = 'antmaze-large-navigate-singletask-task1-v0'
HUMANOID = 'humanoidmaze-medium-navigate-singletask-task1-v0'
SOCCER = 'antsoccer-arena-navigate-singletask-task4-v0'
_ENVS = {}


def make(env_id):
    import jax

    from envs import registry

    if env_id not in _ENVS:
        with jax.enable_x64(True):
            _ENVS[env_id] = registry.make(env_id)
    return _ENVS[env_id]


@pytest.mark.parametrize('env_id', [ANT, HUMANOID, SOCCER])
def test_model_is_ogbench_s_with_only_the_listed_changes(env_id):
    """The recompiled maze equals OGBench's compiled model in every numeric field but the numerics, the
    humanoid's sensors and the visual goal marker (which OGBench moves to the goal)."""
    env = make(env_id)
    m0, m1 = env.reference.unwrapped.model, env.mj_model
    target = m0.geom('target').id
    for name in ('body_mass', 'body_inertia', 'body_pos', 'jnt_range', 'jnt_stiffness', 'dof_damping',
                 'dof_armature', 'geom_size', 'geom_friction', 'geom_margin', 'geom_solref', 'geom_solimp',
                 'geom_condim', 'geom_priority', 'geom_contype', 'geom_conaffinity', 'actuator_gear',
                 'actuator_trntype', 'actuator_trnid', 'actuator_ctrlrange', 'qpos0'):
        np.testing.assert_array_equal(getattr(m1, name), getattr(m0, name), err_msg=name)
    keep = np.arange(m0.ngeom) != target
    np.testing.assert_array_equal(m1.geom_pos[keep], m0.geom_pos[keep])
    assert (m1.opt.timestep, m1.opt.integrator, m1.opt.cone) == (m0.opt.timestep, m0.opt.integrator, m0.opt.cone)
    assert [m1.numeric(i).name for i in range(m1.nnumeric)] == ['max_geom_pairs']
    assert m1.nsensor == (0 if env_id == HUMANOID else m0.nsensor)
    assert env.observation_size == env.reference.observation_space.shape[0]


def _place_on_goal(env, offset):
    """OGBench's state with the success body (torso, or the ball for antsoccer) at goal + offset."""
    u = env.reference.unwrapped
    goal = np.asarray(u.cur_goal_xy)
    if env.env_id == SOCCER:
        u.set_agent_ball_xy(u.get_agent_ball_xy()[0], goal + offset)  # the ant stays at its start
    else:
        u.set_xy(goal + offset)


# The humanoid and antsoccer cases compile their own ports (60-90 s each on a 2-core CI machine): slow, so the
# default run keeps the ant's; `pytest -m slow` runs them.
@pytest.mark.parametrize('env_id', [ANT, pytest.param(HUMANOID, marks=pytest.mark.slow),
                                    pytest.param(SOCCER, marks=pytest.mark.slow)])
def test_success_timing_and_one_step_match_ogbench(env_id):
    """Success body on the goal: OGBench and the port both report success on the first step ('pre': the
    state before the action), terminate, and give reward 0; 0.6 m away neither does. The next observation
    agrees with OGBench's from the same state."""
    import jax
    import jax.numpy as jnp

    from envs.parity import seeded_reset

    env = make(env_id)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        step, from_arrays = jax.jit(env.step), jax.jit(env.state_from_arrays)
        for offset, expect in ((np.zeros(2), True), (np.array([0.6, 0.0]), False)):
            seeded_reset(env.reference, 0)
            _place_on_goal(env, offset)
            s = from_arrays(env.reference_arrays(env.reference))
            action = rng.uniform(-1, 1, env.action_size)
            ob, reward, terminated, _, info = env.reference.step(action)
            s = step(s, jnp.asarray(action))
            assert bool(info['success']) is expect and terminated is expect
            assert bool(s.success) is expect and bool(s.terminated) is expect and bool(s.done) is expect
            assert float(s.reward) == reward == (0.0 if expect else -1.0)
            # right after the reset (the ant's feet on the floor, the humanoid falling): docs/parity.md has the
            # one-step figures over many states; contacts make single entries differ up to ~1e-4 here
            err = np.abs(np.asarray(s.obs) - ob).max()
            assert err < 1e-3


@pytest.mark.parametrize('env_id', [ANT, SOCCER])
def test_ant_resets_are_ogbench_s(env_id, assert_same_reset_distribution):
    """qpos0 + U(+-0.1) everywhere (quaternions unnormalised, as OGBench leaves them), start cell(s) +-1 m,
    and the same distribution as OGBench's resets."""
    import jax

    env = make(env_id)
    with jax.enable_x64(True):
        obs = np.asarray(jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 64)).obs)
    assert obs.shape == (64, env.observation_size) and env.action_size == 8
    assert_same_reset_distribution(env, obs)
    assert np.abs(np.linalg.norm(obs[:, 3:7], axis=1) - 1.0).max() > 1e-3
    np.testing.assert_array_less(np.abs(obs[:, :2] - env.task_init_xy[env.task_id - 1]), 1.0)
    if env_id == SOCCER:
        np.testing.assert_array_less(np.abs(obs[:, 15:17] - env.task_ball_xy[env.task_id - 1]), 1.0)
        np.testing.assert_array_less(np.abs(obs[:, 17] - 0.5), 0.1)


def test_humanoid_resets_are_contact_free_and_ogbench_s(assert_same_reset_distribution):
    """Rejection sampling: no contact in any reset pose at xy = (0, 0), where OGBench tests it (checked with C
    MuJoCo; moved to the start xy, a limb may then touch a wall, in OGBench too), quaternion components in
    [0, 1] and normalised, hinges inside their ranges, root at height 1.5 and the start cell +- 1 m; the same
    distribution as OGBench's resets."""
    import jax
    import mujoco

    env = make(HUMANOID)
    with jax.enable_x64(True):
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 32))
    qpos = np.asarray(states.data.qpos)
    assert states.obs.shape == (32, 69) and env.action_size == 21
    assert_same_reset_distribution(env, states.obs)
    np.testing.assert_allclose(np.linalg.norm(qpos[:, 3:7], axis=1), 1.0, atol=1e-12)
    assert qpos[:, 3:7].min() >= 0 and np.all(qpos[:, 2] == 1.5)
    rng = env.hinge_range
    assert np.all((qpos[:, 7:] >= rng[:, 0]) & (qpos[:, 7:] <= rng[:, 1]))
    np.testing.assert_array_less(np.abs(qpos[:, :2] - env.task_init_xy[0]), 1.0)
    m = env.reference.unwrapped.model
    d = mujoco.MjData(m)
    for q in qpos:
        d.qpos[:] = q
        d.qpos[:2] = 0.0
        mujoco.mj_forward(m, d)
        assert d.ncon == 0


@pytest.mark.slow
def test_rollouts_in_groups_equal_rollouts_at_once():
    """envs.parity's rollout statistics do not depend on --rollout-batch (groups of 4 worlds, the last one
    padded, against all 10 at once), and the same torques give OGBench and MJX statistics of the same kind."""
    import jax

    from envs.parity import ks_tests, rollout_statistics

    env = make(ANT)
    with jax.enable_x64(True):
        at_once, grouped = (rollout_statistics(env, 10, 3, seed=5, batch=b) for b in (0, 4))
    assert at_once['mjx_worlds_per_program'] == 10 and grouped['mjx_worlds_per_program'] == 4
    assert grouped['fallen_episodes'] == at_once['fallen_episodes']
    for k, v in ks_tests(at_once).items():
        assert grouped[k]['ogbench_mean'] == v['ogbench_mean']
        np.testing.assert_allclose([grouped[k]['mjx_mean'], grouped[k]['mjx_std']], [v['mjx_mean'], v['mjx_std']],
                                   rtol=0, atol=1e-12)
