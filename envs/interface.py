"""The functional environment interface shared by every MJX port: reset(key) -> state, step(state, action) -> state.

`EnvState` is a pytree, so `jax.vmap` batches environments and `jax.lax.scan` rolls them out.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
from mujoco import mjx


class EnvState(flax.struct.PyTreeNode):
    data: Any  # mjx.Data
    obs: jax.Array
    reward: jax.Array  # reward of the last step (OGBench's value; 0 after reset)
    done: jax.Array  # terminated or truncated at the last step
    terminated: jax.Array
    success: jax.Array  # OGBench's info['success'] of the last step
    step: jax.Array  # steps taken in this episode
    extras: dict  # family-specific state (goals, cached success, button states, ...)

    @classmethod
    def initial(cls, data, obs, extras) -> EnvState:
        """The state after a reset (or a copied reference state): no reward, not done, step 0."""
        false = jnp.zeros((), bool)
        return cls(data=data, obs=obs, reward=jnp.zeros((), obs.dtype), done=false, terminated=false, success=false,
                   step=jnp.zeros((), jnp.int32), extras=extras)


class MjxEnv:
    """Base of the ports. Subclasses set the sizes and implement `reset` and `step` as pure functions."""

    env_id: str
    observation_size: int
    action_size: int = 5
    max_episode_steps: int
    impl: str = 'jax'  # MJX's 'jax' or 'warp' (MuJoCo Warp); subclasses set mj_model and model (mjx.put_model)
    # MuJoCo Warp keeps one contact buffer for all worlds stepped together (naconmax), sized per world here and
    # multiplied by `warp_batch`; constraint rows are per world. Warp drops contacts past naconmax: its defaults
    # for cube (48 in all, 64 rows) overflow at 16 worlds.
    warp_contacts_per_world: int = 64
    warp_constraints_per_world: int = 256
    warp_batch: int = 1

    def reset(self, key: jax.Array) -> EnvState:
        raise NotImplementedError

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        raise NotImplementedError

    def size_for_batch(self, worlds: int) -> None:
        """Called before tracing a program that steps `worlds` envs together: MuJoCo Warp sizes its shared
        contact buffer by it (blank_data); impl='jax' ignores it."""
        self.warp_batch = int(worlds)

    def blank_data(self):
        """mjx.make_data for this env's impl (shapes only). Warp makes data from the MjModel, with its contact
        buffer sized for `warp_batch` worlds."""
        if self.impl == 'warp':
            return mjx.make_data(self.mj_model, impl='warp', naconmax=self.warp_contacts_per_world * self.warp_batch,
                                 njmax=self.warp_constraints_per_world)
        return mjx.make_data(self.model)
