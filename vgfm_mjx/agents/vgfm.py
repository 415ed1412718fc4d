"""Value-Guided Flow Matching (VGFM): an x-prediction flow actor guided by a clipped double-Q critic.

The actor network predicts the final action a_hat(s, a_t, t); its velocity is u = (a_hat - a_t) / (1 - t).
Actor loss (paper Eq. 11): alpha * ||u - (a_1 - a_0)||^2 - Q(s, a_hat) at one random flow time t, with
gradients only through the network at that t (no backpropagation through the ODE). The critic is a
TD3+BC-style ensemble of Q networks with layer norm and Polyak-averaged targets (paper Eq. 12).

Everything here is a pure function of one *member* (one seed/alpha/task); the training loop vmaps it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

from vgfm_mjx.agents import pallas_layers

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
    # One online-critic pass over the rows (s, a) of L_critic and (s, a_hat) of L_Q instead of two. The weight
    # gradients come from the first rows only, so the gradients are those of the two passes (up to rounding).
    fused_critic_pass: bool = False
    # The hidden layers as Pallas kernels that keep GEMM, bias, GELU and LayerNorm on chip (agents/pallas_layers.py;
    # float32; a speed option under test; the fused critic pass keeps XLA's layers for its online critic).
    # Tiles: (rows, K step, warps) per kernel. pallas_xla_gemm keeps XLA's GEMMs (cuBLAS) and leaves Pallas only
    # the epilogues (bias, GELU, LayerNorm; the K step is then unused). pallas_actor False leaves the actor's layers
    # (no LayerNorm, so only bias and GELU to fuse) to XLA, which can fuse them into its own GEMMs.
    pallas_layers: bool = False
    pallas_tiles: tuple[int, int, int] = (32, 32, 16)
    pallas_xla_gemm: bool = False
    pallas_actor: bool = True

    def replace(self, **kwargs) -> 'VGFMConfig':
        return dataclasses.replace(self, **kwargs)

    def check(self) -> 'VGFMConfig':
        """This config, or a ValueError that says which fields conflict and how to fix them."""
        if self.compute_dtype not in ('float32', 'bfloat16'):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.pallas_layers and self.compute_dtype != 'float32':
            raise ValueError('pallas_layers computes in float32: set compute_dtype to float32 or pallas_layers off')
        if self.pallas_xla_gemm and not self.pallas_layers:
            raise ValueError('pallas_xla_gemm is a mode of pallas_layers: set pallas_layers too')
        return self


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


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _matmul_param_rows(x, kernel, n: int):
    """x @ kernel (rows, in) x (in, out), as nn.Dense computes it; kernel's gradient comes from the first n rows."""
    return jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))


def _matmul_param_rows_fwd(x, kernel, n):
    return _matmul_param_rows(x, kernel, n), (x, kernel)


def _matmul_param_rows_bwd(n, res, dy):
    x, kernel = res
    return dy @ kernel.T, x[:n].T @ dy[:n]


_matmul_param_rows.defvjp(_matmul_param_rows_fwd, _matmul_param_rows_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _param_rows(p, rows: int, n: int):
    """p broadcast to `rows` rows; only the first n send gradients back to p."""
    return jnp.broadcast_to(p, (rows,) + p.shape)


def _param_rows_fwd(p, rows, n):
    return _param_rows(p, rows, n), None


def _param_rows_bwd(rows, n, _, ct):
    return (ct[:n].sum(axis=0),)


_param_rows.defvjp(_param_rows_fwd, _param_rows_bwd)


def _mlp_param_rows(params, x, n: int, depth: int, layer_norm: bool, dtype):
    """MLP.apply on 2-d x, op for op, except that the parameter gradients come from the first n rows only
    (the input gradient from all). Epsilon and float32 statistics are nn.LayerNorm's defaults."""
    rows = x.shape[0]

    def dense(x, p):
        x, kernel, bias = (jnp.asarray(v, dtype) for v in (x, p['kernel'], p['bias']))
        return _matmul_param_rows(x, kernel, n) + _param_rows(bias, rows, n)

    for i in range(depth):
        x = nn.gelu(dense(x, params[f'Dense_{i}']))
        if layer_norm:
            p = params[f'LayerNorm_{i}']
            x32 = x.astype(jnp.promote_types(dtype, jnp.float32))
            mean = x32.mean(-1, keepdims=True)
            var = jnp.maximum(0.0, jnp.square(x32).mean(-1, keepdims=True) - jnp.square(mean))
            mul = jax.lax.rsqrt(var + 1e-6) * _param_rows(p['scale'], rows, n)
            x = jnp.asarray((x - mean) * mul + _param_rows(p['bias'], rows, n), dtype)
    return dense(x, params[f'Dense_{depth}']).astype(jnp.float32)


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
        self.config = config.check()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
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
        cfg = self.config
        if cfg.pallas_layers and cfg.pallas_actor:
            x = jnp.concatenate([obs, noisy_actions, t], axis=-1)
            return pallas_layers.mlp_apply(actor_params['MLP_0'], x, len(cfg.hidden_dims), cfg.actor_layer_norm,
                                           cfg.pallas_tiles, cfg.pallas_xla_gemm)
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
        cfg = self.config
        if cfg.pallas_layers:
            x = jnp.concatenate([obs, actions], axis=-1)
            mlp = functools.partial(pallas_layers.mlp_apply, x=x, depth=len(cfg.hidden_dims),
                                    layer_norm=cfg.critic_layer_norm, tiles=cfg.pallas_tiles,
                                    xla_gemm=cfg.pallas_xla_gemm)
            return jax.vmap(mlp)(critic_params['VmapMLP_0'])[..., 0]
        return self.critic.apply({'params': critic_params}, obs, actions)

    def q_values_param_rows(self, critic_params, obs, actions, n: int):
        """q_values on 2-d inputs whose critic-parameter gradients come from the first n rows only."""
        cfg = self.config
        x = jnp.concatenate([obs, actions], axis=-1)
        mlp = functools.partial(_mlp_param_rows, x=x, n=n, depth=len(cfg.hidden_dims), layer_norm=cfg.critic_layer_norm,
                                dtype=cfg.compute_dtype)
        return jax.vmap(mlp)(critic_params['VmapMLP_0'])[..., 0]

    # ------------------------------------------------------------------------------------ losses
    def td_target(self, state: TrainState, batch: Batch, key):
        """r + gamma * mask * min_i Q_target_i(s', pi(s')), pi(s') sampled with target_flow_steps Euler steps."""
        cfg = self.config
        with jax.named_scope('td_target'):  # scopes name the compiled kernels' sources (bench/trace_summary.py --hlo)
            next_actions = self.sample_actions(state.actor_params, batch.next_observations, key, cfg.target_flow_steps)
            next_q = self.q_values(state.target_critic_params, batch.next_observations, next_actions).min(axis=0)
            return jax.lax.stop_gradient(batch.rewards + cfg.discount * batch.masks * next_q)

    @staticmethod
    def _critic_loss_from(q, target_q):
        loss = jnp.square(q - target_q).mean()
        return loss, {'critic/loss': loss, 'critic/q_mean': q.mean(), 'critic/target_q_mean': target_q.mean()}

    def critic_loss(self, critic_params, state: TrainState, batch: Batch, key):
        target_q = self.td_target(state, batch, key)
        with jax.named_scope('critic_loss'):
            q = self.q_values(critic_params, batch.observations, batch.actions)
            return self._critic_loss_from(q, target_q)

    def _actor_prediction(self, actor_params, batch: Batch, key):
        """a_hat at one random flow time, the FM loss, and the actions that L_Q feeds to the critic."""
        k_noise, k_time = jax.random.split(key)
        a1 = batch.actions
        a0 = jax.random.normal(k_noise, a1.shape)
        t = jax.random.uniform(k_time, a1.shape[:-1] + (1,))  # U[0, 1)
        at = (1.0 - t) * a0 + t * a1
        a_hat = self.predict(actor_params, batch.observations, at, t)
        fm_loss = jnp.square(self.fm_residual(a_hat, a1, t)).mean()  # mean over batch and dims (FQL's reduction)
        q_actions = jnp.clip(a_hat, -1.0, 1.0) if self.config.clip_actor_actions else a_hat
        return q_actions, fm_loss

    def _actor_loss_from(self, qs, fm_loss, alpha):
        cfg = self.config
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
        loss = alpha * fm_loss + q_loss
        return loss, {'actor/loss': loss, 'actor/fm_loss': fm_loss, 'actor/q_loss': q_loss, 'actor/q': q.mean()}

    def actor_loss(self, actor_params, state: TrainState, batch: Batch, key):
        with jax.named_scope('actor_fm'):
            q_actions, fm_loss = self._actor_prediction(actor_params, batch, key)
        with jax.named_scope('actor_q'):
            qs = self.q_values(state.critic_params, batch.observations, q_actions)  # critic is not updated here
            return self._actor_loss_from(qs, fm_loss, state.alpha)

    def fused_losses(self, params, state: TrainState, batch: Batch, key):
        """critic_loss + actor_loss with one online-critic pass over [(s, a); (s, a_hat)]; the gradient with
        respect to (actor_params, critic_params) equals the two losses' own gradients (fused_critic_pass)."""
        actor_params, critic_params = params
        k_critic, k_actor = jax.random.split(key)
        target_q = self.td_target(state, batch, k_critic)
        q_actions, fm_loss = self._actor_prediction(actor_params, batch, k_actor)
        n = batch.actions.shape[0]
        obs = jnp.concatenate([batch.observations, batch.observations])
        qs = self.q_values_param_rows(critic_params, obs, jnp.concatenate([batch.actions, q_actions]), n)
        critic_loss, critic_info = self._critic_loss_from(qs[:, :n], target_q)
        actor_loss, actor_info = self._actor_loss_from(qs[:, n:], fm_loss, state.alpha)
        return critic_loss + actor_loss, {**critic_info, **actor_info}

    # ------------------------------------------------------------------------------------ update
    def gradients(self, state: TrainState, batch: Batch, key):
        """(actor_grads, critic_grads, metrics) of one step: critic and actor losses from the same state."""
        if self.config.fused_critic_pass:
            (actor_grads, critic_grads), info = jax.grad(self.fused_losses, has_aux=True)(
                (state.actor_params, state.critic_params), state, batch, key)
            return actor_grads, critic_grads, info
        k_critic, k_actor = jax.random.split(key)  # the same split as in fused_losses
        critic_grads, critic_info = jax.grad(self.critic_loss, has_aux=True)(state.critic_params, state, batch, k_critic)
        actor_grads, actor_info = jax.grad(self.actor_loss, has_aux=True)(state.actor_params, state, batch, k_actor)
        return actor_grads, critic_grads, {**critic_info, **actor_info}

    def update(self, state: TrainState, batch: Batch, key) -> tuple[TrainState, dict]:
        """One gradient step of critic and actor from the same state (FQL's joint update order)."""
        actor_grads, critic_grads, info = self.gradients(state, batch, key)
        return self.apply_gradients(state, actor_grads, critic_grads), info

    def apply_gradients(self, state: TrainState, actor_grads, critic_grads) -> TrainState:
        """Adam on actor and critic, then the Polyak update of the target critic."""
        with jax.named_scope('adam'):
            critic_updates, critic_opt_state = self.critic_tx.update(critic_grads, state.critic_opt_state)
            critic_params = optax.apply_updates(state.critic_params, critic_updates)
            actor_updates, actor_opt_state = self.actor_tx.update(actor_grads, state.actor_opt_state)
            actor_params = optax.apply_updates(state.actor_params, actor_updates)
        with jax.named_scope('polyak'):
            target = optax.incremental_update(critic_params, state.target_critic_params, self.config.tau)

        return state.replace(
            step=state.step + 1,
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
        )
