"""Identities of the x-prediction parameterisation and the VGFM losses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgfm_mjx.agents.vgfm import VGFM, Batch, VGFMConfig

OBS, ACT = 7, 3


@pytest.fixture(scope='module')
def agent():
    return VGFM(VGFMConfig(hidden_dims=(32, 32)), OBS, ACT)


@pytest.fixture(scope='module')
def state(agent):
    return agent.init(jax.random.PRNGKey(0), alpha=2.0, task=0)


def _batch(key, n=64, action=None):
    k1, k2, k3 = jax.random.split(key, 3)
    actions = jax.random.uniform(k2, (n, ACT), minval=-1, maxval=1) if action is None else jnp.tile(action, (n, 1))
    return Batch(observations=jax.random.normal(k1, (n, OBS)), actions=actions, rewards=-jnp.ones(n),
                 masks=jnp.ones(n), next_observations=jax.random.normal(k3, (n, OBS)))


def test_velocity_is_x_prediction_identity(agent, state):
    key = jax.random.PRNGKey(1)
    obs = jax.random.normal(key, (16, OBS))
    at = jax.random.normal(jax.random.PRNGKey(2), (16, ACT))
    t = jnp.linspace(0.0, 0.9, 16)[:, None]
    a_hat = agent.predict(state.actor_params, obs, at, t)
    u = agent.velocity(a_hat, at, t)
    np.testing.assert_allclose(u, (a_hat - at) / (1 - t), rtol=1e-6)
    # one Euler step of length (1 - t) from a_t lands exactly on a_hat
    np.testing.assert_allclose(at + (1 - t) * u, a_hat, atol=1e-5)


def test_fm_residual_equals_velocity_error_below_clamp(agent, state):
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    a0, a1 = jax.random.normal(k[0], (32, ACT)), jax.random.uniform(k[1], (32, ACT), minval=-1, maxval=1)
    t = jax.random.uniform(k[2], (32, 1), maxval=0.95)
    at = (1 - t) * a0 + t * a1
    obs = jax.random.normal(k[3], (32, OBS))
    a_hat = agent.predict(state.actor_params, obs, at, t)
    np.testing.assert_allclose(agent.fm_residual(a_hat, a1, t), agent.velocity(a_hat, at, t) - (a1 - a0),
                               rtol=2e-4, atol=2e-4)


def test_one_euler_step_equals_one_prediction_from_noise(agent, state):
    obs = jax.random.normal(jax.random.PRNGKey(4), (20, OBS))
    key = jax.random.PRNGKey(5)
    x0 = jax.random.normal(key, (20, ACT))
    expected = jnp.clip(agent.predict(state.actor_params, obs, x0, jnp.zeros((20, 1))), -1, 1)
    np.testing.assert_allclose(agent.sample_actions(state.actor_params, obs, key, 1), expected, atol=1e-6)


def test_sampling_is_clipped_and_depends_on_T(agent, state):
    obs = 10 * jax.random.normal(jax.random.PRNGKey(6), (50, OBS))
    acts = {T: agent.sample_actions(state.actor_params, obs, jax.random.PRNGKey(7), T) for T in (1, 2, 5, 10)}
    for a in acts.values():
        assert a.shape == (50, ACT) and float(jnp.abs(a).max()) <= 1.0
    assert not np.allclose(acts[1], acts[5])


def test_fm_loss_is_zero_for_a_perfect_predictor_on_one_point(agent, state):
    """A network whose output is the dataset's only action has zero flow-matching loss at every t."""
    target = jnp.array([0.3, -0.5, 0.9])
    params = jax.tree_util.tree_map(lambda x: x, state.actor_params)
    last = sorted(params['MLP_0'].keys(), key=lambda n: int(n.split('_')[1]))[-1]
    params['MLP_0'][last] = {'kernel': jnp.zeros_like(params['MLP_0'][last]['kernel']), 'bias': target}
    batch = _batch(jax.random.PRNGKey(8), n=512, action=target)
    _, info = agent.actor_loss(params, state, batch, jax.random.PRNGKey(9))
    assert float(info['actor/fm_loss']) < 1e-10
    # ... and a wrong constant is penalised
    params['MLP_0'][last] = {'kernel': params['MLP_0'][last]['kernel'], 'bias': target + 0.1}
    _, info = agent.actor_loss(params, state, batch, jax.random.PRNGKey(9))
    assert float(info['actor/fm_loss']) > 1e-3


def test_actor_loss_combines_alpha_fm_and_q(agent, state):
    batch = _batch(jax.random.PRNGKey(10))
    loss, info = agent.actor_loss(state.actor_params, state, batch, jax.random.PRNGKey(11))
    np.testing.assert_allclose(loss, state.alpha * info['actor/fm_loss'] + info['actor/q_loss'], rtol=1e-6)
    np.testing.assert_allclose(info['actor/q_loss'], -info['actor/q'], rtol=1e-6)


def test_q_guidance_moves_predictions_uphill():
    """With alpha = 0 the actor follows dQ/da: a few updates raise Q(s, a_hat) (value guidance works)."""
    agent = VGFM(VGFMConfig(hidden_dims=(32, 32), lr=1e-3), OBS, ACT)
    state = agent.init(jax.random.PRNGKey(12), alpha=0.0, task=0)
    batch = _batch(jax.random.PRNGKey(13))
    key = jax.random.PRNGKey(14)
    q_before = agent.actor_loss(state.actor_params, state, batch, key)[1]['actor/q']
    grad_fn = jax.jit(jax.grad(lambda p: agent.actor_loss(p, state, batch, key)[0]))
    params, opt = state.actor_params, agent.actor_tx.init(state.actor_params)
    for _ in range(20):
        updates, opt = agent.actor_tx.update(grad_fn(params), opt)
        params = jax.tree_util.tree_map(lambda p, u: p + u, params, updates)
    q_after = agent.actor_loss(params, state, batch, key)[1]['actor/q']
    assert float(q_after) > float(q_before)


def test_td_target_uses_min_of_target_critics_and_masks(agent, state):
    batch = _batch(jax.random.PRNGKey(15))
    batch = batch.replace(masks=jnp.zeros_like(batch.masks))
    _, info = agent.critic_loss(state.critic_params, state, batch, jax.random.PRNGKey(16))
    np.testing.assert_allclose(info['critic/target_q_mean'], batch.rewards.mean(), rtol=1e-6)  # mask 0: target = r
    batch = batch.replace(masks=jnp.ones_like(batch.masks))
    key = jax.random.PRNGKey(16)
    next_a = agent.sample_actions(state.actor_params, batch.next_observations, key, agent.config.target_flow_steps)
    next_q = agent.q_values(state.target_critic_params, batch.next_observations, next_a)
    assert next_q.shape == (2, 64)
    _, info = agent.critic_loss(state.critic_params, state, batch, key)
    expected = (batch.rewards + agent.config.discount * next_q.min(axis=0)).mean()
    np.testing.assert_allclose(info['critic/target_q_mean'], expected, rtol=1e-5)


def test_update_moves_targets_by_polyak(agent, state):
    new, info = jax.jit(agent.update)(state, _batch(jax.random.PRNGKey(17)), jax.random.PRNGKey(18))
    assert int(new.step) == 1
    tau = agent.config.tau
    for t_new, c_new, t_old in zip(jax.tree_util.tree_leaves(new.target_critic_params),
                                   jax.tree_util.tree_leaves(new.critic_params),
                                   jax.tree_util.tree_leaves(state.target_critic_params)):
        np.testing.assert_allclose(t_new, tau * c_new + (1 - tau) * t_old, rtol=1e-5, atol=1e-7)
    assert all(np.isfinite(float(v)) for v in info.values())


def test_fused_critic_pass_gives_the_two_passes_gradients(agent, state):
    """One critic pass over [(s, a); (s, a_hat)]: L_Q must not leak into the critic's gradient, and the actor's
    gradient through Q(s, a_hat) must be intact (the state's critic is trained, so Q is not flat)."""
    fused = VGFM(agent.config.replace(fused_critic_pass=True), OBS, ACT)
    batch, key = _batch(jax.random.PRNGKey(20)), jax.random.PRNGKey(21)
    update = jax.jit(agent.update)
    trained = state
    for i in range(20):
        trained, _ = update(trained, _batch(jax.random.PRNGKey(30 + i)), jax.random.PRNGKey(50 + i))
    _assert_same_gradients(agent, fused, trained, batch, key, atol_scale=1e-6, info_rtol=1e-6)


def _assert_same_gradients(agent, other, state, batch, key, atol_scale, info_rtol):
    """`other`'s update gradients and metrics equal `agent`'s to rounding."""
    actor0, critic0, info0 = jax.jit(agent.gradients)(state, batch, key)
    actor1, critic1, info1 = jax.jit(other.gradients)(state, batch, key)
    for g0, g1 in ((actor0, actor1), (critic0, critic1)):
        jax.tree_util.tree_map(
            lambda a, b: np.testing.assert_allclose(b, a, rtol=1e-4, atol=atol_scale * float(jnp.abs(a).max())), g0, g1)
    for name in info0:
        np.testing.assert_allclose(info1[name], info0[name], rtol=info_rtol)


@pytest.mark.parametrize('xla_gemm', [False, True])
def test_pallas_layers_give_flax_values_and_gradients(agent, state, xla_gemm):
    """The hidden layers as Pallas kernels (here in Pallas's interpreter; with xla_gemm only their epilogues) and
    their hand-written backward pass: the same Q values, predictions and update gradients as the flax networks, up to
    float32 rounding."""
    pallas = VGFM(agent.config.replace(pallas_layers=True, pallas_tiles=(16, 16, 4), pallas_xla_gemm=xla_gemm), OBS, ACT)
    # Initial biases and LayerNorm parameters are 0 and 1: jitter every leaf so that a kernel that drops or
    # misplaces one of them shows.
    leaves, treedef = jax.tree_util.tree_flatten((state.actor_params, state.critic_params, state.target_critic_params))
    keys = jax.random.split(jax.random.PRNGKey(24), len(leaves))
    actor, critic, target = jax.tree_util.tree_unflatten(
        treedef, [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    state = state.replace(actor_params=actor, critic_params=critic, target_critic_params=target)
    batch, key = _batch(jax.random.PRNGKey(22)), jax.random.PRNGKey(23)
    t = jax.random.uniform(key, (batch.actions.shape[0], 1))
    assert 'pallas_call' in str(jax.make_jaxpr(pallas.q_values)(state.critic_params, batch.observations, batch.actions))
    np.testing.assert_allclose(pallas.q_values(state.critic_params, batch.observations, batch.actions),
                               agent.q_values(state.critic_params, batch.observations, batch.actions), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pallas.predict(state.actor_params, batch.observations, batch.actions, t),
                               agent.predict(state.actor_params, batch.observations, batch.actions, t), rtol=1e-5, atol=1e-6)
    odd = batch.observations[:63], batch.actions[:63]  # rows off the row tile: plain XLA ops
    assert 'pallas_call' not in str(jax.make_jaxpr(pallas.q_values)(state.critic_params, *odd))
    np.testing.assert_allclose(pallas.q_values(state.critic_params, *odd), agent.q_values(state.critic_params, *odd),
                               rtol=1e-5, atol=1e-6)
    _assert_same_gradients(agent, pallas, state, batch, key, atol_scale=1e-5, info_rtol=1e-5)
    with pytest.raises(ValueError, match='float32'):
        VGFM(agent.config.replace(pallas_layers=True, compute_dtype='bfloat16'), OBS, ACT)
    with pytest.raises(ValueError, match='pallas_layers'):
        VGFM(agent.config.replace(pallas_xla_gemm=True), OBS, ACT)
    critic_only = VGFM(pallas.config.replace(pallas_actor=False), OBS, ACT)
    assert 'pallas_call' not in str(jax.make_jaxpr(critic_only.predict)(state.actor_params, batch.observations,
                                                                        batch.actions, t))
    assert 'pallas_call' in str(jax.make_jaxpr(critic_only.q_values)(state.critic_params, batch.observations,
                                                                     batch.actions))


@pytest.mark.parametrize('xla_gemm', [False, True])
def test_pallas_layers_leave_widths_off_powers_of_two_to_xla(xla_gemm):
    """Pallas's Triton lowering takes only power-of-two blocks (a 300-wide layer fails to compile for a GPU), so a
    layer of another width runs as plain XLA ops beside the Pallas layers, with the same values."""
    flax_agent = VGFM(VGFMConfig(hidden_dims=(24, 32)), OBS, ACT)
    pallas = VGFM(flax_agent.config.replace(pallas_layers=True, pallas_tiles=(16, 16, 4), pallas_xla_gemm=xla_gemm),
                  OBS, ACT)
    state = flax_agent.init(jax.random.PRNGKey(3), alpha=2.0, task=0)
    batch = _batch(jax.random.PRNGKey(4))
    jaxpr = str(jax.make_jaxpr(pallas.q_values)(state.critic_params, batch.observations, batch.actions))
    assert jaxpr.count('pallas_call') == 1  # the 32-wide layer only
    np.testing.assert_allclose(pallas.q_values(state.critic_params, batch.observations, batch.actions),
                               flax_agent.q_values(state.critic_params, batch.observations, batch.actions),
                               rtol=1e-5, atol=1e-6)
