"""Value-Guided Flow Matching (VGFM): an x-prediction flow actor guided by a clipped double-Q critic.

The actor network predicts the final action a_hat(s, a_t, t); its velocity is u = (a_hat - a_t) / (1 - t).
Actor loss (paper Eq. 11): alpha * ||u - (a_1 - a_0)||^2 - Q(s, a_hat) at one random flow time t, with
gradients only through the network at that t (no backpropagation through the ODE). The critic is a
TD3+BC-style ensemble of Q networks with layer norm and Polyak-averaged targets (paper Eq. 12).

Everything here is a pure function of one *member* (one seed/alpha/task); the training loop vmaps it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

Params = Any


@dataclasses.dataclass(frozen=True)
class VGFMConfig:
    """Static hyperparameters shared by all members of one jit (per-member alpha/task live in TrainState)."""

    hidden_dims: tuple[int, ...] = (512, 512, 512, 512)  # actor and critic trunks (paper Sec. IV-B)
    actor_layer_norm: bool = False  # FQL's default for flow actors
    critic_layer_norm: bool = True  # layer norm in the Q networks (TD3+BC/ReBRAC/FQL style)
    num_critics: int = 2  # clipped double Q
    lr: float = 3e-4  # Adam, actor and critic
    batch_size: int = 256
    discount: float = 0.99
    tau: float = 0.005  # Polyak rate of the target critic
    flow_steps: int = 5  # T: Euler steps at evaluation (Alg. 2); changeable without retraining
    target_flow_steps: int = 5  # T used to sample pi(s') for the TD target (paper silent; = evaluation T)
    min_one_minus_t: float = 0.05  # clamp of (1 - t) in u = (a_hat - a_t)/(1 - t); see README
    actor_q_agg: str = 'mean'  # which Q feeds L_Q: 'mean' (FQL) | 'min' | 'first' (TD3)
    normalize_q_loss: bool = False  # divide L_Q by stop_grad(mean |Q|) (TD3+BC's lambda); paper: off
    clip_actor_actions: bool = True  # clip a_hat to [-1, 1] before the critic in L_Q (as FQL does)
    compute_dtype: str = 'float32'  # activations/matmuls of both networks; 'bfloat16' is a speed option

    def replace(self, **kwargs) -> 'VGFMConfig':
        return dataclasses.replace(self, **kwargs)


_default_init = nn.initializers.variance_scaling(1.0, 'fan_avg', 'uniform')


class MLP(nn.Module):
    hidden_dims: tuple[int, ...]
    out_dim: int
    layer_norm: bool = False
    dtype: str = 'float32'  # compute dtype; parameters and the output stay float32

    @nn.compact
    def __call__(self, x):
        for width in self.hidden_dims:
            x = nn.gelu(nn.Dense(width, kernel_init=_default_init, dtype=self.dtype)(x))
            if self.layer_norm:
                x = nn.LayerNorm(dtype=self.dtype)(x)
        return nn.Dense(self.out_dim, kernel_init=_default_init, dtype=self.dtype)(x).astype(jnp.float32)


class XPredActor(nn.Module):
    """a_hat(s, a_t, t): the network predicts the final (clean) action, not a velocity."""

    hidden_dims: tuple[int, ...]
    action_dim: int
    layer_norm: bool = False
    dtype: str = 'float32'

    @nn.compact
    def __call__(self, obs, noisy_actions, times):
        x = jnp.concatenate([obs, noisy_actions, times], axis=-1)
        return MLP(self.hidden_dims, self.action_dim, self.layer_norm, self.dtype)(x)


class QEnsemble(nn.Module):
    """num_critics independent Q(s, a) networks; returns shape (num_critics, ...batch)."""

    hidden_dims: tuple[int, ...]
    num_critics: int = 2
    layer_norm: bool = True
    dtype: str = 'float32'

    @nn.compact
    def __call__(self, obs, actions):
        ensemble = nn.vmap(
            MLP,
            variable_axes={'params': 0},
            split_rngs={'params': True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        q = ensemble(self.hidden_dims, 1, self.layer_norm, self.dtype)(jnp.concatenate([obs, actions], axis=-1))
        return q[..., 0]


class TrainState(flax.struct.PyTreeNode):
    """Everything one member needs to continue training exactly (checkpointed whole)."""

    step: jax.Array
    key: jax.Array
    actor_params: Params
    critic_params: Params
    target_critic_params: Params
    actor_opt_state: Any
    critic_opt_state: Any
    alpha: jax.Array  # per-member behaviour-regularisation weight
    task: jax.Array  # per-member index into the dataset's reward/mask rows


class Batch(flax.struct.PyTreeNode):
    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    masks: jax.Array
    next_observations: jax.Array


class VGFM:
    """Networks and pure functions of the VGFM algorithm for fixed shapes and a static config."""

    def __init__(self, config: VGFMConfig, obs_dim: int, action_dim: int):
        self.config = config
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        if config.compute_dtype not in ('float32', 'bfloat16'):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {config.compute_dtype!r}")
        self.actor = XPredActor(config.hidden_dims, action_dim, config.actor_layer_norm, config.compute_dtype)
        self.critic = QEnsemble(config.hidden_dims, config.num_critics, config.critic_layer_norm, config.compute_dtype)
        self.actor_tx = optax.adam(config.lr)
        self.critic_tx = optax.adam(config.lr)

    # ----------------------------------------------------------------------------------------- init
    def init(self, key: jax.Array, alpha, task) -> TrainState:
        key, k_actor, k_critic = jax.random.split(key, 3)
        obs = jnp.zeros((1, self.obs_dim))
        act = jnp.zeros((1, self.action_dim))
        actor_params = self.actor.init(k_actor, obs, act, jnp.zeros((1, 1)))['params']
        critic_params = self.critic.init(k_critic, obs, act)['params']
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            key=key,
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            actor_opt_state=self.actor_tx.init(actor_params),
            critic_opt_state=self.critic_tx.init(critic_params),
            alpha=jnp.asarray(alpha, jnp.float32),
            task=jnp.asarray(task, jnp.int32),
        )

    # ------------------------------------------------------------------------------- flow pieces
    def predict(self, actor_params, obs, noisy_actions, t):
        """a_hat(s, a_t, t); t has shape batch + (1,)."""
        return self.actor.apply({'params': actor_params}, obs, noisy_actions, t)

    def velocity(self, a_hat, noisy_actions, t):
        """u = (a_hat - a_t) / (1 - t) (x-prediction, Eq. 5). (1 - t) is clamped from below as a guard;
        Alg. 2 only evaluates t <= 1 - 1/T, so the clamp never acts at inference for T <= 1/min_one_minus_t."""
        return (a_hat - noisy_actions) / jnp.maximum(1.0 - t, self.config.min_one_minus_t)

    def fm_residual(self, a_hat, a1, t):
        """u - (a_1 - a_0), computed as (a_hat - a_1) / (1 - t).

        Both are equal because a_t + (1 - t)(a_1 - a_0) = a_1. Clamping (1 - t) here only caps the weight
        1/(1 - t)^2 of samples with t near 1 (at 1/min_one_minus_t^2); the minimiser stays a_hat = a_1.
        Clamping inside u instead would move the minimiser to a_t + eps (a_1 - a_0) for those t.
        """
        return (a_hat - a1) / jnp.maximum(1.0 - t, self.config.min_one_minus_t)

    def sample_actions(self, actor_params, obs, key, flow_steps: int):
        """Alg. 2: T Euler steps of the ODE from Gaussian noise; final action clipped to [-1, 1].

        `flow_steps` is static. With T = 1 this is exactly one a_hat call at t = 0 (u = a_hat - x0).
        """
        x = jax.random.normal(key, obs.shape[:-1] + (self.action_dim,), jnp.float32)  # float32 also under x64
        dt = 1.0 / flow_steps
        for i in range(flow_steps):  # static, small T: unrolled
            t = jnp.full(obs.shape[:-1] + (1,), i * dt, jnp.float32)
            a_hat = self.predict(actor_params, obs, x, t)
            x = x + self.velocity(a_hat, x, t) * dt
        return jnp.clip(x, -1.0, 1.0)

    def q_values(self, critic_params, obs, actions):
        return self.critic.apply({'params': critic_params}, obs, actions)

    # ------------------------------------------------------------------------------------ losses
    def critic_loss(self, critic_params, state: TrainState, batch: Batch, key):
        cfg = self.config
        next_actions = self.sample_actions(state.actor_params, batch.next_observations, key, cfg.target_flow_steps)
        next_q = self.q_values(state.target_critic_params, batch.next_observations, next_actions).min(axis=0)
        target_q = batch.rewards + cfg.discount * batch.masks * next_q
        q = self.q_values(critic_params, batch.observations, batch.actions)
        loss = jnp.square(q - jax.lax.stop_gradient(target_q)).mean()
        return loss, {'critic/loss': loss, 'critic/q_mean': q.mean(), 'critic/target_q_mean': target_q.mean()}

    def actor_loss(self, actor_params, state: TrainState, batch: Batch, key):
        cfg = self.config
        k_noise, k_time = jax.random.split(key)
        a1 = batch.actions
        a0 = jax.random.normal(k_noise, a1.shape)
        t = jax.random.uniform(k_time, a1.shape[:-1] + (1,))  # U[0, 1)
        at = (1.0 - t) * a0 + t * a1
        a_hat = self.predict(actor_params, batch.observations, at, t)
        fm_loss = jnp.square(self.fm_residual(a_hat, a1, t)).mean()  # mean over batch and dims (FQL's reduction)

        q_actions = jnp.clip(a_hat, -1.0, 1.0) if cfg.clip_actor_actions else a_hat
        qs = self.q_values(state.critic_params, batch.observations, q_actions)  # critic is not updated here
        if cfg.actor_q_agg == 'mean':
            q = qs.mean(axis=0)
        elif cfg.actor_q_agg == 'min':
            q = qs.min(axis=0)
        elif cfg.actor_q_agg == 'first':
            q = qs[0]
        else:
            raise ValueError(f"actor_q_agg must be 'mean', 'min' or 'first', got {cfg.actor_q_agg!r}")
        q_loss = -q.mean()
        if cfg.normalize_q_loss:
            q_loss = q_loss / jax.lax.stop_gradient(jnp.abs(q).mean() + 1e-6)
        loss = state.alpha * fm_loss + q_loss
        return loss, {'actor/loss': loss, 'actor/fm_loss': fm_loss, 'actor/q_loss': q_loss, 'actor/q': q.mean()}

    # ------------------------------------------------------------------------------------ update
    def update(self, state: TrainState, batch: Batch, key) -> tuple[TrainState, dict]:
        """One gradient step of critic and actor from the same state (FQL's joint update order)."""
        k_critic, k_actor = jax.random.split(key)
        critic_grads, critic_info = jax.grad(self.critic_loss, has_aux=True)(state.critic_params, state, batch, k_critic)
        actor_grads, actor_info = jax.grad(self.actor_loss, has_aux=True)(state.actor_params, state, batch, k_actor)

        critic_updates, critic_opt_state = self.critic_tx.update(critic_grads, state.critic_opt_state)
        critic_params = optax.apply_updates(state.critic_params, critic_updates)
        actor_updates, actor_opt_state = self.actor_tx.update(actor_grads, state.actor_opt_state)
        actor_params = optax.apply_updates(state.actor_params, actor_updates)
        target = optax.incremental_update(critic_params, state.target_critic_params, self.config.tau)

        new_state = state.replace(
            step=state.step + 1,
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
        )
        return new_state, {**critic_info, **actor_info}
