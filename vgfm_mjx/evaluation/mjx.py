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
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm


class MJXBackend:
    name = 'mjx'
    on_overflow = 'raise'
    last_overflow_episodes, last_overflow_names = 0, ''  # of the last run

    def __init__(self, env_ids: list[str], episodes: int, impl: str = 'jax', max_steps: int | None = None,
                 precision: str | None = None, chunk_steps: int = 25, progress: bool = True, world_batch: int = 0,
                 min_world_batch: int = 0, warp_contacts_per_world: int | None = None,
                 warp_constraints_per_world: int | None = None, env_kwargs: dict | None = None,
                 on_overflow: str = 'raise'):
        """env_ids: one OGBench singletask id per member (one dataset); `max_steps` shortens the time limit
        (tests only; results then differ from OGBench's protocol). `precision` defaults to the impl's: float64
        for 'jax', float32 for 'warp' (the only one MuJoCo Warp has). `chunk_steps` control steps run per device
        call (see `_programs`). `world_batch` > 0 steps `run`'s worlds in groups of that size, and
        `min_world_batch` lets `run` halve a last group down to that size as its episodes end (see `run`).
        `warp_contacts_per_world` and `warp_constraints_per_world` override the env's MuJoCo Warp buffer sizes
        (envs.interface.MjxEnv); a rollout that overflows them raises envs.interface.PhysicsOverflowError, or
        with `on_overflow='record'` (benchmarks) warns and counts the episodes (`last_overflow_episodes`; per
        episode `physics_overflow` in the results). See `_check_buffers` for the one overflow never raised.
        `env_kwargs` go to the port's constructor (registry.make), e.g. jax_broadphase_pairs."""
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
            self.env = registry.make(env_ids[0], impl=impl, **(env_kwargs or {}))
        own = {env_ids[0]: self.env.task_id}
        for env_id in set(env_ids) - set(own):
            own[env_id] = registry.task_number(env_id) or registry.make(env_id, impl=impl).task_id
        self.env.set_warp_buffers(warp_contacts_per_world, warp_constraints_per_world)
        self.task_index = np.asarray([own[e] - 1 for e in env_ids], np.int32)
        self.num_members = len(env_ids)
        self.episodes = episodes
        self.max_episode_steps = int(max_steps or self.env.max_episode_steps)
        self.chunk_steps = max(1, min(int(chunk_steps), self.max_episode_steps))
        self.progress = progress
        self.world_batch = int(world_batch)
        self.min_world_batch = int(min_world_batch)
        self._compiled = {}
        self.last_compile_s = 0.0  # compile time of the last run_many (0 when it reused a program)
        self.last_contacts_per_world_peak = 0.0  # of the last `run` (MuJoCo Warp's buffer use; 0 for MJX-JAX)
        if on_overflow not in ('raise', 'record'):
            raise ValueError(f"on_overflow must be 'raise' or 'record', got {on_overflow!r}")
        self.on_overflow = on_overflow

    def _check_buffers(self, bits, worlds: int, final: bool = True) -> None:
        """Raise on overflowed physics buffers (env.check_buffers), or record them (on_overflow='record'); at
        the end of a run, count the episodes that overflowed and were kept (`last_overflow_episodes`, and
        `physics_overflow` per episode in the results): with 'raise', MuJoCo Warp's EPA horizon, which
        env.check_buffers does not raise on."""
        bits = np.asarray(bits, np.int64)
        if self.on_overflow == 'raise':
            self.env.check_buffers(bits, worlds)
        if final:
            from envs.interface import overflow_names

            self.last_overflow_episodes = int(np.count_nonzero(bits))
            self.last_overflow_names = overflow_names(bits)
            if self.last_overflow_episodes:
                warnings.warn(f'{self.env.env_id}: {self.last_overflow_episodes} of {np.size(bits)} episodes '
                              f'overflowed ({self.last_overflow_names}); their results are kept and counted '
                              '(physics_overflow)', stacklevel=3)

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

        With `world_batch` B > 0 the M x E worlds step in groups of B, one program per group and control step.
        On a CPU this avoids the XLA runtime stall of large programs (docs/parity.md, finding 18). A frozen
        (finished) world costs as much as a running one, so the running worlds are repacked into fewer groups as
        episodes end, and once one group is left it is halved while its running worlds fit, down to
        `min_world_batch` (each new size is one more compile; 0: no halving). The policy still sees every
        episode each step (a finished one's last observation); an episode's results do not depend on the groups
        it stepped in beyond float rounding (`repack_worlds`)."""
        M, E = self.num_members, self.episodes
        n = M * E
        size = min(self.world_batch or n, n)
        smallest = min(self.min_world_batch or size, size)
        with self._precision():
            seeds = np.asarray(episode_seeds, np.int64).astype(np.uint32).reshape(n)
            tasks = np.repeat(self.task_index, E)
            if 'host' not in self._compiled:  # reused by later runs; jit traces each group size once
                self._compiled['host'] = (jax.jit(self._start(1)), jax.jit(self._advance))
            start, advance = self._compiled['host']

            def start_groups(episodes, size):  # one carry (1, size, 1) per group; slots past the end stay idle
                slots = np.full(-(-len(episodes) // size) * size, -1)
                slots[:len(episodes)] = episodes
                filled = np.where(slots < 0, episodes[-1], slots)
                self.env.size_for_batch(size)  # before tracing a program of this size (MuJoCo Warp's buffers)
                keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds[filled]))
                carries = []
                for g in range(len(slots) // size):
                    part = slice(g * size, (g + 1) * size)
                    states, active, success, length = start(keys[part].reshape(size, 1, -1), jnp.asarray(tasks[filled[part]]))
                    carries.append((states, active & jnp.asarray(slots[part] >= 0).reshape(1, size, 1), success, length))
                return carries, slots.reshape(-1, size)

            carries, slots = start_groups(np.arange(n), size)
            obs = success = length = None
            overflow = np.zeros(n, np.int64)  # per episode, read each step: repacking drops finished worlds
            largest = size  # groups only shrink
            peak = 0.0  # MuJoCo Warp: the most contacts per world a group's buffer held after a step

            def read_back():  # every group's slots into per-episode host arrays (idle slots are -1)
                nonlocal obs, success, length, peak
                for c, s in zip(carries, slots):
                    own = s >= 0
                    o = np.asarray(c[0].obs).reshape(len(s), -1)
                    if obs is None:
                        obs, success, length = np.zeros((n, o.shape[1]), o.dtype), np.zeros(n, np.float32), np.zeros(n, np.int32)
                    obs[s[own]] = o[own]
                    success[s[own]] = np.asarray(c[2]).reshape(-1)[own]
                    length[s[own]] = np.asarray(c[3]).reshape(-1)[own]
                    overflow[s[own]] = self.env.buffer_overflows(c[0]).reshape(-1)[own]
                    peak = max(peak, self.env.contacts_in_buffer(c[0].data) / len(s))
                return [np.asarray(c[1]).reshape(-1) & (s >= 0) for c, s in zip(carries, slots)]

            # in control steps, not episodes: most episodes of a scripted policy end late, so finished episodes
            # make a poor ETA; the step ETA is an upper bound (groups shrink and the loop stops once all end)
            with tqdm(total=self.max_episode_steps, unit='step', desc=f'{self.name} host-policy rollout ({M} x {E})',
                       disable=not self.progress, file=sys.stderr, leave=False, mininterval=2.0) as bar:
                for t in range(self.max_episode_steps):
                    running = read_back()
                    self._check_buffers(overflow, largest, final=False)  # at once: a long rollout with dropped contacts is lost anyway
                    alive = int(sum(r.sum() for r in running))
                    bar.set_postfix_str(f'{alive}/{n} episodes running, {len(carries)} x {size} worlds', refresh=False)
                    bar.update(t - bar.n)
                    if alive == 0:
                        break
                    new_size = size
                    if -(-alive // size) == 1:
                        while new_size // 2 >= max(alive, smallest):
                            new_size //= 2
                    if new_size != size or -(-alive // size) < sum(bool(r.any()) for r in running):
                        episodes = np.concatenate([s[r] for s, r in zip(slots, running)])
                        template = start_groups(episodes, new_size)[0] if new_size != size else carries
                        carries, slots = repack_worlds(carries, np.concatenate(running), new_size, template), \
                            np.concatenate([episodes, np.full(-len(episodes) % new_size, -1)]).reshape(-1, new_size)
                        size = new_size
                        running = [np.asarray(c[1]).reshape(-1) for c in carries]
                    key, step_key = jax.random.split(key)
                    actions = np.asarray(policy(obs.reshape(M, E, -1), step_key)).reshape(n, -1)
                    for c, (carry, s) in enumerate(zip(carries, slots)):
                        if running[c].any():
                            acts = actions[np.where(s >= 0, s, 0)].reshape(1, size, 1, -1)
                            carries[c] = advance(carry, jnp.asarray(acts), jnp.int32(t))
            read_back()
            self._check_buffers(overflow, largest)
            self.last_contacts_per_world_peak = peak
            return {'success': success.reshape(M, E), 'length': length.reshape(M, E),
                    'physics_overflow': overflow.reshape(M, E) != 0}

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
            overflow = self.env.buffer_overflows(carry[0])
            self._check_buffers(overflow, total)
        overflow = np.asarray(overflow).reshape(success.shape) != 0
        return [{'success': success[i], 'length': length[i], 'physics_overflow': overflow[i]}
                for i in range(len(policies))]

    def close(self) -> None:
        self._compiled.clear()


def repack_worlds(carries: list, running: np.ndarray, size: int, template: list) -> list:
    """The running worlds of `carries` (groups of (1, B, 1)-batched run carries, `running` their flat mask) in
    ceil(count / size) groups of `size`, in order; the last group is padded with idle (not running) copies of
    the first world. Leaves without the batch prefix (MuJoCo Warp's contact buffers, shared by a group's worlds
    and rewritten by every step) come from `template`, carries of the new size."""
    idx = np.flatnonzero(running)
    groups = -(-len(idx) // size)
    idx = np.concatenate([idx, np.full(groups * size - len(idx), idx[0])])
    idle = np.arange(groups * size) >= running.sum()
    b = np.asarray(carries[0][1]).shape[1]

    def gather(*leaves):  # one leaf of every group -> the new groups' leaves (None: not batched)
        if leaves[0].shape[:3] != (1, b, 1):
            return _Groups(None)
        flat = np.concatenate([np.asarray(x) for x in leaves], axis=1)[:, idx]
        return _Groups([jnp.asarray(flat[:, g * size:(g + 1) * size]) for g in range(groups)])

    gathered = jax.tree.leaves(jax.tree.map(gather, *carries))  # a _Groups is a leaf: not a registered pytree
    out = []
    for g in range(groups):
        # the template's structure: MuJoCo Warp's Data records its buffer sizes as static pytree metadata
        tmpl_leaves, structure = jax.tree.flatten(template[min(g, len(template) - 1)])
        assert len(tmpl_leaves) == len(gathered), 'a template of another env'
        carry = jax.tree.unflatten(structure, [t if p.leaves is None else p.leaves[g]
                                               for p, t in zip(gathered, tmpl_leaves)])
        active = carry[1] & jnp.asarray(~idle[g * size:(g + 1) * size]).reshape(1, size, 1)
        out.append((carry[0], active, carry[2], carry[3]))
    return out


class _Groups:
    def __init__(self, leaves):
        self.leaves = leaves
