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


def test_mjx_backend_steps_and_freezes_warp_worlds_like_the_env():
    """The backend's reset and frozen-episode step keep MuJoCo Warp's shared contact buffers intact: its worlds
    follow a plain vmap of env.step, and a finished world keeps its observation."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vgfm_mjx.evaluation.mjx import MJXBackend

    backend = MJXBackend(['cube-single-play-singletask-task2-v0'], episodes=2, impl='warp', precision='float32',
                         max_steps=3, progress=False)
    env = backend.env
    env.size_for_batch(2)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2)).reshape(1, 2, -1)
    tasks = jnp.asarray(backend.task_index)
    carry = jax.jit(backend._start(1))(keys, tasks)
    advance = jax.jit(backend._advance)
    direct = jax.vmap(env.reset_task, in_axes=(0, None))(keys[0], tasks[0])
    step = jax.jit(jax.vmap(env.step))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (3, 2, 5), minval=-1, maxval=1)
    np.testing.assert_allclose(carry[0].obs[0, 0], direct.obs, atol=1e-5)  # float32 IK, fused differently
    for t in range(2):
        carry = advance(carry, actions[t].reshape(1, 1, 2, 5), jnp.int32(t))
        direct = step(direct, actions[t])
        np.testing.assert_allclose(carry[0].obs[0, 0], direct.obs, atol=1e-4)
    frozen = np.asarray(carry[0].obs[0, 0, 1])
    carry = (carry[0], carry[1].at[0, 0, 1].set(False)) + tuple(carry[2:])  # world 1 has ended
    carry = advance(carry, actions[2].reshape(1, 1, 2, 5), jnp.int32(2))
    direct = step(direct, actions[2])
    np.testing.assert_allclose(carry[0].obs[0, 0, 0], direct.obs[0], atol=1e-4)
    np.testing.assert_array_equal(carry[0].obs[0, 0, 1], frozen)
    assert carry[3].tolist() == [[[3, 2]]]


def test_warp_buffer_overflow_stops_the_rollout_and_buffer_size_changes_nothing_else():
    """MuJoCo Warp drops contacts that do not fit its shared buffer and only prints a warning: a rollout that
    overflows it raises PhysicsOverflowError naming the buffer (host-policy and jitted rollouts alike). Below
    that, the buffer's size changes nothing: worlds stepped with room for 16 or 64 contacts each agree exactly."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs.interface import PhysicsOverflowError
    from vgfm_mjx.evaluation.mjx import MJXBackend

    env_id = 'cube-single-play-singletask-task2-v0'
    seeds = np.arange(2).reshape(1, 2)
    tight = MJXBackend([env_id], episodes=2, impl='warp', max_steps=2, progress=False, warp_contacts_per_world=2)
    with pytest.raises(PhysicsOverflowError, match=r'narrowphase.* 2 of 2 episodes.*2 contacts per world \(4 for the 2'):
        tight.run(lambda obs, key: np.zeros(obs.shape[:2] + (5,)), seeds, jax.random.PRNGKey(0))
    with pytest.raises(PhysicsOverflowError, match='narrowphase'):
        tight.run_many([lambda params, obs, keys: jnp.zeros(obs.shape[:2] + (5,))], None, seeds, jax.random.PRNGKey(0))
    recorded = MJXBackend([env_id], episodes=2, impl='warp', max_steps=2, progress=False, warp_contacts_per_world=2,
                          on_overflow='record')  # benchmarks: keep the episodes, count them
    with pytest.warns(UserWarning, match=r'2 of 2 episodes overflowed \(.*narrowphase'):
        out = recorded.run_many([lambda params, obs, keys: jnp.zeros(obs.shape[:2] + (5,))], None, seeds,
                                jax.random.PRNGKey(0))
    assert recorded.last_overflow_episodes == 2 and out[0]['length'].shape == (1, 2)
    assert out[0]['physics_overflow'].tolist() == [[True, True]]

    obs = {}
    for per_world in (16, 64):
        roomy = MJXBackend([env_id], episodes=2, impl='warp', max_steps=2, progress=False,
                           warp_contacts_per_world=per_world)
        if per_world == 16:  # room enough: no error
            roomy.run(lambda obs, key: np.zeros(obs.shape[:2] + (5,)), seeds, jax.random.PRNGKey(0))
            assert 0 < roomy.last_contacts_per_world_peak <= 16  # the cube on the floor
        env = roomy.env
        env.size_for_batch(3)
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 3))
        step = jax.jit(jax.vmap(env.step))
        for a in jax.random.uniform(jax.random.PRNGKey(4), (3, 3, 5), minval=-1, maxval=1):
            state = step(state, a)
        assert not env.buffer_overflows(state.data).any()
        obs[per_world] = np.asarray(state.obs)
    np.testing.assert_array_equal(obs[16], obs[64])


def test_warp_plane_capsule_contact_frame_is_c_mujocos():
    """With envs.physics_warp, MuJoCo Warp's plane-capsule contacts of a steep capsule (70 degrees, where Warp's
    own code falls back to a fixed tangent) have C MuJoCo's frames, distances and points."""
    import jax
    import mujoco
    import numpy as np
    from mujoco import mjx

    import envs.physics_warp  # noqa: F401

    xml = """<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
    <body pos="0 0 .18" euler="0 20 35"><freejoint/><geom type="capsule" size=".03 .2"/></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert d.ncon == 1
    mx = mjx.put_model(m, impl='warp')
    dx = jax.jit(mjx.forward)(mx, mjx.make_data(m, impl='warp'))
    n = int(np.asarray(dx._impl.nacon).reshape(-1)[0])
    dist = np.asarray(dx._impl.contact__dist)[:n]
    i = int(np.argmin(dist))
    np.testing.assert_allclose(dist[i], d.contact.dist[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(dx._impl.contact__pos)[i], d.contact.pos[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(dx._impl.contact__frame)[i].reshape(-1), d.contact.frame[0], atol=1e-6)


@pytest.mark.parametrize('env_id', ['antmaze-large-navigate-singletask-task1-v0',
                                    'humanoidmaze-medium-navigate-singletask-task1-v0'])
def test_warp_locomotion_one_step_matches_ogbench(env_id):
    from envs import registry
    from envs.parity import step_agreement

    env = registry.make(env_id, impl='warp')
    env.size_for_batch(4)
    out = step_agreement(env, states=4, horizon=1, max_warmup=20, seed=0)
    errors = out['one_step_max_abs_err']
    assert max(errors.values()) < 2e-3, errors  # float32; the JAX frame of Warp gave 0.1-0.5 on the ant
    assert sum(out['one_step_mismatches'].values()) == 0


@pytest.mark.parametrize('gap', [0.008, -0.003])
def test_warp_capsule_box_contacts_within_margin_are_c_mujocos(gap):
    """A capsule beside a wall box, inside the geoms' summed margin (the ant's legs and the maze walls) or
    touching it: MuJoCo Warp has C MuJoCo's contacts (MJX-JAX needed envs.physics for this) and accelerations."""
    import jax
    import mujoco
    import numpy as np
    from mujoco import mjx

    xml = f"""<mujoco><option gravity="0 0 0"/><worldbody><geom type="box" size=".1 .5 .5" margin=".01"/>
    <body pos="{0.13 + gap} 0 0" euler="30 0 0"><freejoint/><geom type="capsule" size=".03 .2" margin=".01"/></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert d.ncon == 2
    dx = jax.jit(mjx.forward)(mjx.put_model(m, impl='warp'), mjx.make_data(m, impl='warp'))
    n = int(np.asarray(dx._impl.nacon).reshape(-1)[0])
    assert n == 2
    order = np.argsort(np.asarray(dx._impl.contact__pos)[:n, 1])
    c_order = np.argsort(d.contact.pos[:, 1])
    np.testing.assert_allclose(np.asarray(dx._impl.contact__dist)[:n][order], d.contact.dist[c_order], atol=1e-6)
    np.testing.assert_allclose(np.asarray(dx._impl.contact__pos)[:n][order], d.contact.pos[c_order], atol=1e-6)
    np.testing.assert_allclose(np.asarray(dx.qacc), d.qacc, rtol=1e-4, atol=1e-3)


def test_warp_prebuild_lists_every_kernel_module_a_step_launches():
    """envs.physics_warp's dry step finds every kernel module that the port's jitted reset and step launch on
    MuJoCo Warp (launches of no threads load nothing), so prebuild_kernels leaves none to compile one by one."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import warp as wp

    from envs import physics_warp, registry

    env = registry.make('cube-single-play-singletask-task2-v0', impl='warp')
    env.size_for_batch(2)
    launched = set()
    real = {name: getattr(wp, name) for name in ('launch', 'launch_tiled')}

    def recorder(name):
        def launch(kernel, *args, **kwargs):
            if int(np.prod(kwargs.get('dim', args[0] if args else 1))) > 0:
                launched.add(kernel.module.name)
            return real[name](kernel, *args, **kwargs)
        return launch

    for name in real:
        setattr(wp, name, recorder(name))
    try:
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 2))
        jax.block_until_ready(jax.jit(jax.vmap(env.step))(state, jnp.zeros((2, 5))).obs)
    finally:
        for name, fn in real.items():
            setattr(wp, name, fn)
    naconmax, njmax = env.warp_contacts_per_world * 2, env.warp_constraints_per_world
    found = {module.name for module, _ in physics_warp.kernel_modules(env.mj_model, env.model, naconmax, njmax)}
    assert any(name.startswith('ccd_kernel_builder') for name in found)  # the convex-collision kernels
    assert len(launched) > 20 and launched <= found, sorted(launched - found)
    assert physics_warp.prebuild_kernels(env.mj_model, env.model, naconmax, njmax) == len(
        physics_warp.kernel_modules(env.mj_model, env.model, naconmax, njmax))


def test_warp_epa_horizon_overflow_is_counted_not_raised():
    """No buffer size fixes MuJoCo Warp's EPA horizon (a fixed size), so an evaluation counts the episodes that
    ran out of it and goes on; a buffer overflow beside it still raises."""
    import numpy as np
    from mujoco.mjx.third_party.mujoco_warp import OverflowType

    from envs.interface import MjxEnv, PhysicsOverflowError
    from vgfm_mjx.evaluation.mjx import MJXBackend

    env = MjxEnv()
    env.impl, env.env_id = 'warp', 'scene-play-singletask-task2-v0'
    backend = MJXBackend.__new__(MJXBackend)  # only the check, without building a port
    backend.env, backend.on_overflow = env, 'raise'
    bits = np.array([0, int(OverflowType.EPA_HORIZON), 0])
    with pytest.warns(UserWarning, match=r'1 of 3 episodes overflowed \(epa_horizon\)'):
        backend._check_buffers(bits, 3)
    assert backend.last_overflow_episodes == 1
    with pytest.raises(PhysicsOverflowError, match='narrowphase'):
        backend._check_buffers(bits | int(OverflowType.NARROWPHASE), 3)
