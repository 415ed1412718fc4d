"""MJX backend: every episode of every member (and every T) in one jitted rollout on the accelerator.

Resets are `vmap`-ped over (T values x members x episodes), the time limit is one `lax.scan`, the policy
(Alg. 2 for each T) is sampled inside the same jit, and finished episodes are frozen (their state, success
and length stop changing). Success is OGBench's `info['success']` of an episode's last step, as in the CPU
reference backend. Environments come from `envs.registry` (OGBench's own models; see docs/parity.md).

Physics runs in float64 by default (JAX's x64 mode, scoped to this backend; the policy stays float32). In
float32, MJX-JAX's constraint solver is fragile on this model (likely the Robotiq gripper's equality
constraints): from some states a 25-substep control step diverges from OGBench by tens of rad/s
(docs/parity.md). `precision=
'float32'` is available for speed studies.
"""

from __future__ import annotations

import contextlib
import importlib.util
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm


class MJXBackend:
    name = 'mjx'

    def __init__(self, env_ids: list[str], episodes: int, impl: str = 'jax', max_steps: int | None = None,
                 precision: str | None = None, chunk_steps: int = 25, progress: bool = True, world_batch: int = 0):
        """env_ids: one OGBench singletask id per member (one dataset); `max_steps` shortens the time limit
        (tests only; results then differ from OGBench's protocol). `precision` defaults to the impl's: float64
        for 'jax', float32 for 'warp' (the only one MuJoCo Warp has). `chunk_steps` control steps run per device
        call (see `_programs`). `world_batch` > 0 steps `run`'s worlds in groups of that size."""
        from envs import registry

        precision = precision or ('float32' if impl == 'warp' else 'float64')
        self.name = f'mjx ({impl}, {precision})'  # which physics produced a figure, in logs and results
        if precision not in ('float32', 'float64'):
            raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
        if impl == 'warp' and precision != 'float32':
            raise ValueError("impl='warp' (MuJoCo Warp) computes in float32: pass precision='float32'")
        if impl == 'warp' and importlib.util.find_spec('warp') is None:
            raise ValueError("impl='warp' (MuJoCo Warp) needs the warp-lang package: pip install -e '.[warp]' "
                             "(a CUDA GPU for speed), or use impl='jax'")
        self.precision = precision
        for env_id in dict.fromkeys(env_ids):  # fail before building anything
            if not registry.has_port(env_id):
                registry.make(env_id)  # raises UnknownEnvError, which lists the ports
        with self._precision():
            self.env = registry.make(env_ids[0], impl=impl)
        own = {env_ids[0]: self.env.task_id}
        for env_id in set(env_ids) - set(own):
            own[env_id] = registry.task_number(env_id) or registry.make(env_id, impl=impl).task_id
        self.task_index = np.asarray([own[e] - 1 for e in env_ids], np.int32)
        self.num_members = len(env_ids)
        self.episodes = episodes
        self.max_episode_steps = int(max_steps or self.env.max_episode_steps)
        self.chunk_steps = max(1, min(int(chunk_steps), self.max_episode_steps))
        self.progress = progress
        self.world_batch = int(world_batch)
        self._compiled = {}
        self.last_compile_s = 0.0  # compile time of the last run_many (0 when it reused a program)

    def _precision(self):
        """x64 for the env's model, tracing and execution (the model must be uploaded in the same mode)."""
        return jax.enable_x64(True) if self.precision == 'float64' else contextlib.nullcontext()

    def _start(self, num_t: int):
        """Reset every (T, member, episode) world; the T copies reset from the same key, so every policy starts
        from the same states. Resetting per T (rather than broadcasting one reset) keeps MuJoCo Warp's
        contact buffers, which all worlds share and which carry no batch axis, as they are."""
        env = self.env
        reset = jax.vmap(jax.vmap(jax.vmap(env.reset_task, in_axes=(0, None))))  # keys (T, M, E), tasks (T, M)

        def start(reset_keys, tasks):  # keys (M, E, 2), tasks (M,)
            shape = (num_t,) + reset_keys.shape[:2]
            keys = jnp.broadcast_to(reset_keys, (num_t,) + reset_keys.shape)
            states = reset(keys, jnp.broadcast_to(tasks, (num_t,) + tasks.shape))
            return states, jnp.ones(shape, bool), jnp.zeros(shape, bool), jnp.zeros(shape, jnp.int32)

        return start

    def _advance(self, carry, actions, t):
        """One control step of every episode still running at step index t; finished episodes are frozen."""
        states, active, success, length = carry
        active = active & (t < self.max_episode_steps)  # steps past the limit (a chunk's padding) change nothing
        actions = jnp.clip(actions, -1.0, 1.0)  # OGBench's evaluation clips actions too

        def step_running(state, action, running):  # one world; a finished one keeps its state
            new = self.env.step(state, action)
            # Data.where leaves MuJoCo Warp's shared (unbatched) buffers to `new`; they are scratch for the next step.
            data = new.data.where(~running, state.data)
            rest = jax.tree.map(lambda n, o: jnp.where(running, n, o), new.replace(data=None), state.replace(data=None))
            return rest.replace(data=data)

        new = jax.vmap(jax.vmap(jax.vmap(step_running)))(states, actions.astype(states.obs.dtype), active)
        success = jnp.where(active, new.success, success)
        return new, active & ~new.done, success, length + active

    def _programs(self, policies: tuple):
        """(start, chunk): `start` resets every episode; `chunk` advances all of them `self.chunk_steps` control
        steps in one `lax.scan`. The host calls `chunk` until every episode has ended or the time limit is
        reached: that is one device sync per chunk, a progress bar, and no work once all episodes are done
        (with a policy that reaches goals, most of the time limit)."""
        num_t = len(policies)

        def body(actor_params, carry, xs):
            step_key, t = xs
            keys = jax.random.split(step_key, num_t * self.num_members).reshape(num_t, self.num_members, -1)
            obs = carry[0].obs.astype(jnp.float32)  # the policy sees what the CPU backend gives it
            actions = jnp.stack([pol(actor_params, obs[i], keys[i]) for i, pol in enumerate(policies)])
            return self._advance(carry, actions, t), None

        def chunk(actor_params, carry, step_keys, first_step):
            ts = first_step + jnp.arange(step_keys.shape[0])
            return jax.lax.scan(lambda c, xs: body(actor_params, c, xs), carry, (step_keys, ts))[0]

        donate = () if jax.default_backend() == 'cpu' else (1,)  # the CPU cannot reuse donated buffers
        return jax.jit(self._start(num_t)), jax.jit(chunk, donate_argnums=donate)

    def run(self, policy, episode_seeds: np.ndarray, key) -> dict:
        """Roll out every episode once with a host-side policy (obs (M, E, D) numpy, key) -> actions (M, E, A),
        as CPUBackend.run does: one jitted batched step per control step (for scripted policies such as
        OGBench's oracles; trained policies go through `run_many`, which keeps them on the device).

        With `world_batch` B > 0 the M x E worlds step in groups of B, one program per group and control step,
        and groups whose episodes have all ended are skipped. The policy still sees every episode each step.
        On a CPU this avoids the XLA runtime stall of large programs (docs/parity.md, finding 18)."""
        M, E = self.num_members, self.episodes
        n = M * E
        B = min(self.world_batch or n, n)
        groups = -(-n // B)
        with self._precision():
            seeds = np.asarray(episode_seeds, np.int64).astype(np.uint32).reshape(n)
            seeds = np.concatenate([seeds, np.repeat(seeds[-1:], groups * B - n)])  # pad the last group
            tasks = np.concatenate([np.repeat(self.task_index, E), np.repeat(self.task_index[-1:], groups * B - n)])
            keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds)).reshape(groups, B, 1, -1)
            if 'host' not in self._compiled:  # reused by later runs
                self.env.size_for_batch(B)
                self._compiled['host'] = (jax.jit(self._start(1)), jax.jit(self._advance))
            start, advance = self._compiled['host']
            # Each group is B "members" (own task) of one episode each: carries of shape (1, B, 1).
            carries = [start(keys[g], jnp.asarray(tasks[g * B:(g + 1) * B])) for g in range(groups)]

            def flat(i, carry):  # field i of a group's carry, one row per world
                return np.asarray(carry[i]).reshape(B)
            for t in range(self.max_episode_steps):
                active = [flat(1, c).any() for c in carries]
                if not any(active):
                    break
                key, step_key = jax.random.split(key)
                obs = np.concatenate([np.asarray(c[0].obs).reshape(B, -1) for c in carries])[:n]
                actions = np.asarray(policy(obs.reshape(M, E, -1), step_key)).reshape(n, -1)
                actions = np.concatenate([actions, np.repeat(actions[-1:], groups * B - n, axis=0)])
                for g in range(groups):
                    if active[g]:
                        carries[g] = advance(carries[g], jnp.asarray(actions[g * B:(g + 1) * B]).reshape(1, B, 1, -1),
                                             jnp.int32(t))
            success = np.concatenate([flat(2, c) for c in carries])[:n].reshape(M, E)
            length = np.concatenate([flat(3, c) for c in carries])[:n].reshape(M, E)
            return {'success': success.astype(np.float32), 'length': length}

    def run_many(self, policies, actor_params, episode_seeds: np.ndarray, key) -> list[dict]:
        """Roll out every episode once per policy; the same initial states for every policy.

        policies: functions (actor_params, obs (M, E, D), keys (M, 2)) -> actions (M, E, A).
        episode_seeds: (M, E) ints; episode (m, e) resets from PRNGKey(seed). Returns one dict per policy
        with success (M, E) and length (M, E). Results do not depend on `chunk_steps`.
        """
        policies = tuple(policies)
        n_chunks = -(-self.max_episode_steps // self.chunk_steps)
        with self._precision():
            seeds = np.asarray(episode_seeds, np.int64).astype(np.uint32)
            reset_keys = jax.vmap(jax.vmap(jax.random.PRNGKey))(jnp.asarray(seeds))
            tasks = jnp.asarray(self.task_index)
            step_keys = jax.random.split(key, n_chunks * self.chunk_steps).reshape(n_chunks, self.chunk_steps, -1)
            if policies not in self._compiled:  # compiled ahead of time, so its cost is known apart
                t0 = time.perf_counter()
                self.env.size_for_batch(len(policies) * self.num_members * self.episodes)
                start, chunk = self._programs(policies)
                carry_shape = jax.eval_shape(start, reset_keys, tasks)
                start = start.lower(reset_keys, tasks).compile()
                chunk = chunk.lower(actor_params, carry_shape, step_keys[0], jnp.int32(0)).compile()
                self._compiled[policies] = (start, chunk)
                self.last_compile_s = time.perf_counter() - t0
            else:
                self.last_compile_s = 0.0
            start, chunk = self._compiled[policies]
            carry = start(reset_keys, tasks)
            total = int(np.prod(carry[1].shape))
            with tqdm(total=total, unit='episode', desc=f'mjx eval ({len(policies)} T x {total // len(policies)})',
                      disable=not self.progress, file=sys.stderr, leave=False) as bar:
                for c in range(n_chunks):
                    carry = chunk(actor_params, carry, step_keys[c], jnp.int32(c * self.chunk_steps))
                    remaining = int(carry[1].sum())  # the one sync per chunk
                    bar.set_postfix_str(f'step {min((c + 1) * self.chunk_steps, self.max_episode_steps)}'
                                        f'/{self.max_episode_steps}', refresh=False)
                    bar.update(total - remaining - bar.n)
                    if remaining == 0:
                        break
            success, length = np.asarray(carry[2]).astype(np.float32), np.asarray(carry[3])
        return [{'success': success[i], 'length': length[i]} for i in range(len(policies))]

    def close(self) -> None:
        self._compiled.clear()
