"""The functional environment interface shared by every MJX port: reset(key) -> state, step(state, action) -> state.

`EnvState` is a pytree, so `jax.vmap` batches environments and `jax.lax.scan` rolls them out.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

# MuJoCo Warp overflow bits that are no buffer overflow: the solver's and line search's iteration limits (MuJoCo
# stops there too), and sensors these ports do not have
_NOT_OVERFLOWS = ('ITERATIONS', 'LS_ITERATIONS', 'CONTACT_MATCH', 'TACTILE')


class PhysicsOverflowError(RuntimeError):
    """MuJoCo Warp dropped contacts or constraint rows in a rollout: its buffers were too small."""


@functools.cache  # read on every control step of a host rollout
def _overflow_flags() -> tuple:
    from mujoco.mjx.third_party.mujoco_warp import OverflowType

    return tuple(f for f in OverflowType if f.name not in _NOT_OVERFLOWS)  # single bits (ALL is no member here)


@functools.cache
def _epa_horizon_bit() -> int:  # imported only for impl='warp': MuJoCo Warp needs warp-lang
    from mujoco.mjx.third_party.mujoco_warp import OverflowType

    return int(OverflowType.EPA_HORIZON)


@functools.cache
def _overflow_mask() -> int:
    return sum(int(f) for f in _overflow_flags())


# Not a MuJoCo Warp bit: MJX-JAX's box broad phase (envs.broadphase) found more pairs within reach than it collides
BROADPHASE_OVERFLOW = 1 << 40


def overflow_names(bits) -> str:
    """Overflow bits (any ints, or'ed together: MuJoCo Warp's, BROADPHASE_OVERFLOW) as names: 'narrowphase,
    nefc'; '' for none."""
    bits = int(np.bitwise_or.reduce(np.asarray(bits, np.int64).ravel(), initial=0))
    names = ['box broad phase'] if bits & BROADPHASE_OVERFLOW else []
    if bits & ~BROADPHASE_OVERFLOW:
        names += [f.name.lower() for f in _overflow_flags() if bits & int(f)]
    return ', '.join(names)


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

    def set_warp_buffers(self, contacts_per_world: int | None = None, constraints_per_world: int | None = None):
        """Override MuJoCo Warp's buffer sizes (None keeps the port's); before tracing, since blank_data reads
        them. A rollout that overflows them raises PhysicsOverflowError (check_buffers)."""
        if contacts_per_world is not None:
            self.warp_contacts_per_world = int(contacts_per_world)
        if constraints_per_world is not None:
            self.warp_constraints_per_world = int(constraints_per_world)

    def size_for_batch(self, worlds: int) -> None:
        """Called before tracing a program that steps `worlds` envs together: MuJoCo Warp sizes its shared
        contact buffer by it (blank_data); impl='jax' ignores it."""
        self.warp_batch = int(worlds)

    def buffer_overflows(self, state) -> np.ndarray:
        """Per world of a batched EnvState (or its mjx data; its batch shape), the overflow bits since the
        world's reset, 0 where none overflowed (`overflow_names` reads them). MuJoCo Warp drops what does not fit
        its buffers (contacts past naconmax, constraint rows past njmax, collision work past its buffers) and only
        prints a warning; its bits are sticky until a reset, so a world's last state tells. MJX-JAX has fixed
        slots; with the box broad phase of the manipulation ports a state records whether a substep had more
        pairs within reach than it collides (BROADPHASE_OVERFLOW; only an EnvState carries it)."""
        data = state.data if isinstance(state, EnvState) else state
        shape = np.shape(data.qpos)[:-1]
        if self.impl != 'warp':
            over = state.extras.get('broadphase_overflow') if isinstance(state, EnvState) else None
            if over is None:
                return np.zeros(shape, np.int64)
            return np.where(np.asarray(over).reshape(shape), BROADPHASE_OVERFLOW, 0).astype(np.int64)
        return np.asarray(data._impl.overflow).reshape(shape) & _overflow_mask()

    def contacts_in_buffer(self, data) -> int:
        """MuJoCo Warp: the contacts its last step put in the buffer that the worlds of `data` share (past its
        size when it overflowed); 0 for MJX-JAX."""
        return int(np.asarray(data._impl.nacon).reshape(-1)[0]) if self.impl == 'warp' else 0

    def check_buffers(self, bits, worlds: int) -> None:
        """Raise PhysicsOverflowError if any of `bits` (per episode, from buffer_overflows) is set, for a rollout
        that stepped `worlds` worlds together. MuJoCo Warp's EPA-horizon overflow never raises: its horizon has a
        fixed size (24 edges), no buffer that a rerun could enlarge, and it drops one pair's contact for a substep in
        rare episodes (1 of 1,600 random-policy scene episodes on an H100); the mjx backend counts those episodes."""
        bits = np.asarray(bits, np.int64)
        if self.impl == 'warp':
            bits = bits & ~_epa_horizon_bit()
        bad = int(np.count_nonzero(bits))
        if bad and self.impl != 'warp':
            raise PhysicsOverflowError(
                f'MJX-JAX\'s box broad phase found more than {getattr(self, "jax_broadphase_pairs", None)} geom pairs '
                f'within reach in one collision-function group in {bad} of {np.size(bits)} episodes of {self.env_id}: '
                'pairs that could touch were not collided, so these results are not OGBench\'s physics. Rerun with '
                'more pairs per group (registry.make(..., jax_broadphase_pairs=K); envs.parity: '
                '--jax-broadphase-pairs K, 0 for none), or evaluate on OGBench\'s own envs (train.py / eval.py: '
                '--eval-backend cpu).')
        if bad:
            raise PhysicsOverflowError(
                f'MuJoCo Warp overflowed its buffers ({overflow_names(bits)}) in {bad} of {np.size(bits)} episodes of '
                f'{self.env_id}: it dropped contacts or constraint rows, so these results are not OGBench\'s physics. '
                f'Its buffers: {self.warp_contacts_per_world} contacts per world ({self.warp_contacts_per_world * worlds}'
                f' for the {worlds} worlds stepped together) and {self.warp_constraints_per_world} constraint rows per '
                'world. Rerun with larger ones: MJXBackend(warp_contacts_per_world=..., warp_constraints_per_world=...) '
                '(envs.parity: --warp-contacts-per-world, --warp-constraints-per-world), or evaluate on OGBench\'s '
                'own envs (train.py / eval.py: --eval-backend cpu).')

    def blank_data(self):
        """mjx.make_data for this env's impl (shapes only). Warp makes data from the MjModel, with its contact
        buffer sized for `warp_batch` worlds, and its kernels are compiled first, in parallel (prebuild_kernels)."""
        if self.impl == 'warp':
            from envs.physics_warp import prebuild_kernels

            naconmax, njmax = self.warp_contacts_per_world * self.warp_batch, self.warp_constraints_per_world
            prebuild_kernels(self.mj_model, self.model, naconmax, njmax)  # in parallel, before the first step
            return mjx.make_data(self.mj_model, impl='warp', naconmax=naconmax, njmax=njmax)
        return mjx.make_data(self.model)
