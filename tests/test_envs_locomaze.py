"""antmaze MJX port: model, reset shapes and statistics, success/termination timing against OGBench (CPU)."""

import warnings

import numpy as np
import pytest

warnings.filterwarnings('ignore')

ENV_ID = 'antmaze-large-navigate-singletask-task1-v0'


@pytest.fixture(scope='module')
def ant():
    import jax

    from envs import registry

    with jax.enable_x64(True):
        yield registry.make(ENV_ID)


def test_model_is_ogbench_s_with_only_the_listed_changes(ant):
    """The recompiled maze equals OGBench's compiled model in every numeric field but the numerics (and the
    visual goal marker, which OGBench moves to the goal)."""
    m0, m1 = ant.reference.unwrapped.model, ant.mj_model
    target = m0.geom('target').id
    for name in ('body_mass', 'body_inertia', 'body_pos', 'jnt_range', 'dof_damping', 'dof_armature', 'geom_size',
                 'geom_friction', 'geom_margin', 'geom_solref', 'geom_solimp', 'actuator_gear', 'actuator_trntype',
                 'actuator_trnid', 'actuator_ctrlrange', 'qpos0'):
        np.testing.assert_array_equal(getattr(m1, name), getattr(m0, name), err_msg=name)
    keep = np.arange(m0.ngeom) != target
    np.testing.assert_array_equal(m1.geom_pos[keep], m0.geom_pos[keep])
    assert (m1.opt.timestep, m1.opt.integrator) == (m0.opt.timestep, m0.opt.integrator)
    assert [m1.numeric(i).name for i in range(m1.nnumeric)] == ['max_geom_pairs']


def test_reset_observation_and_success_timing_match_ogbench(ant):
    """Torso placed on the goal: OGBench and the port both report success on the first step ('pre': the
    state before the action), terminate, and give reward 0; 0.6 m away neither does."""
    import jax
    import jax.numpy as jnp

    with jax.enable_x64(True):
        state = jax.jit(ant.reset)(jax.random.PRNGKey(0))
        assert state.obs.shape == (29,) and ant.action_size == 8
        assert abs(float(jnp.linalg.norm(state.obs[3:7])) - 1.0) > 1e-4  # unnormalised quaternion, as OGBench's
        ref = ant.reference
        u = ref.unwrapped
        step = jax.jit(ant.step)
        goal = np.asarray(u.cur_goal_xy)
        for offset, expect in ((np.zeros(2), True), (np.array([0.6, 0.0]), False)):
            ref.reset(seed=0)
            u.set_xy(goal + offset)
            s = ant.state_from_reference(ref)
            action = np.zeros(8)
            _, reward, terminated, _, info = ref.step(action)
            s = step(s, jnp.asarray(action))
            assert bool(info['success']) is expect and terminated is expect
            assert bool(s.success) is expect and bool(s.terminated) is expect and bool(s.done) is expect
            assert float(s.reward) == reward == (0.0 if expect else -1.0)
