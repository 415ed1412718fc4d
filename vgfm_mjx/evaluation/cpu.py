"""CPU reference backend: OGBench's own MuJoCo environments, all episodes of all members in lockstep.

Environments live in worker processes (built once, reused by every evaluation of a run). Each step the
policy is called once for the whole (members x slots) batch. An episode ends on OGBench's termination
(success) or its TimeLimit; its success is `info['success']` of its last step.

An OGBench manipulation env holds about 180-230 MB (its model's texture and mesh buffers), so 8 seeds x 50
episodes of cube would need 70-90 GB at one env per episode. The backend therefore keeps at most `max_envs`
envs alive: `slots` per member, and slot j of member m plays episodes j, j + slots, j + 2 * slots, ... one
after another, resetting as soon as its episode ends. Each episode is reset with its own seed, so the slotting
changes it only through MuJoCo's solver warm start, which OGBench's reset carries over from the env's previous
episode (about 1e-12, as in one-env sequential evaluation), and through how the policy's per-step keys are shared.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import os
import sys

import numpy as np
from tqdm.auto import tqdm

from vgfm_mjx.evaluation.cpu_worker import worker_main

# Upper bounds of one OGBench env's memory, measured with mujoco 4.0.1 / ogbench 1.2.2: manipulation
# (cube, scene, puzzle) 180-230 MB, locomotion 2-4 MB. Only used to size the default `max_envs`.
_ENV_BYTES = {'manipulation': 250e6, 'locomotion': 10e6}
_MANIPULATION = ('cube-', 'scene-', 'puzzle-')


def _mem_available() -> float | None:
    try:
        with open('/proc/meminfo') as f:
            for line in f:
                if line.startswith('MemAvailable:'):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def default_max_envs(env_ids: list[str], fraction: float = 0.5) -> int:
    """Envs the backend may keep alive: `fraction` of the available memory over an env's upper bound
    (256 where the available memory cannot be read)."""
    per_env = max(_ENV_BYTES['manipulation' if e.startswith(_MANIPULATION) else 'locomotion'] for e in env_ids)
    avail = _mem_available()
    return 256 if avail is None else max(1, int(fraction * avail / per_env))


@functools.lru_cache(maxsize=None)
def _jitted(policy):
    import jax

    return jax.jit(policy)


class CPUBackend:
    name = 'cpu'

    def __init__(self, env_ids: list[str], episodes: int, workers: int | None = None, max_envs: int | None = None,
                 progress: bool = True, model_edits: tuple[str, ...] = ()):
        """env_ids: one OGBench singletask id per member. Each member gets min(episodes, max_envs // members)
        envs (at least one); `max_envs` defaults to what half of the available memory holds. `model_edits`
        (envs.model_edits names) runs OGBench's envs with MJX-JAX's model edits: a diagnostic, not a reference."""
        self.num_members = len(env_ids)
        self.episodes = episodes
        self.progress = progress
        if max_envs is not None and max_envs < 1:
            raise ValueError(f'max_envs must be >= 1, got {max_envs}')
        max_envs = max_envs or default_max_envs(env_ids)
        self.slots = max(1, min(episodes, max_envs // self.num_members))
        flat = [env_id for env_id in env_ids for _ in range(self.slots)]
        workers = max(1, min(workers or os.cpu_count() or 1, len(flat)))
        self._shards = np.array_split(np.arange(len(flat)), workers)
        self._worker_of = np.concatenate([np.full(len(sh), w) for w, sh in enumerate(self._shards)])
        self._local_of = np.concatenate([np.arange(len(sh)) for sh in self._shards])
        ctx = mp.get_context('spawn')
        self._conns, self._procs = [], []
        for shard in self._shards:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=worker_main, args=(child, [flat[i] for i in shard], tuple(model_edits)),
                               daemon=True)
            proc.start()
            child.close()  # the worker holds its own end; with ours closed, a worker that dies gives EOFError, not a hang
            self._conns.append(parent)
            self._procs.append(proc)
        limits = []
        for conn, proc in zip(self._conns, self._procs):
            try:
                status, payload = conn.recv()
            except EOFError:  # the worker died without a word (a crash, or killed from outside)
                proc.join(timeout=5)
                self.close()
                raise RuntimeError(f'a CPU evaluation worker exited while building its OGBench environments '
                                   f'(exit code {proc.exitcode}); its stderr is above') from None
            if status == 'error':
                self.close()
                raise RuntimeError(f'CPU evaluation worker failed to build its OGBench environments: {payload}')
            limits.extend(payload)
        self.max_episode_steps = max(limits)

    def _scatter(self, flat_payload_fn, cmd):
        for conn, shard in zip(self._conns, self._shards):
            conn.send((cmd, flat_payload_fn(shard)))
        return [conn.recv() for conn in self._conns]

    def run(self, policy, episode_seeds: np.ndarray, key) -> dict:
        """Roll out every episode once. policy(obs (M, S, D), key) -> actions (M, S, A), S = self.slots
        (= E when all episodes fit in memory at once); rows of slots whose episodes are over are frozen.

        episode_seeds: (M, E) ints for OGBench's env.reset(seed=...). Returns success (M, E) and lengths.
        """
        import jax

        M, E, S = self.num_members, self.episodes, self.slots
        if S < E and getattr(policy, 'per_episode_state', False):
            raise ValueError(f'{type(policy).__name__} keeps state per episode row, but this backend reuses each of its '
                             f'{S} envs per member for several episodes; build it with max_envs >= {M * E}')
        seeds = np.asarray(episode_seeds).reshape(M, E)
        episode = np.tile(np.arange(S), M)  # episode index (within its member) that each slot plays
        member = np.repeat(np.arange(M), S)
        obs = self._reset(np.arange(M * S), seeds[member, episode])
        active = np.ones(M * S, bool)
        success = np.zeros((M, E), np.float32)
        lengths = np.zeros((M, E), np.int32)
        bar = tqdm(total=M * E, unit='episode', desc=f'cpu eval ({M} x {E}, {M * S} envs)', disable=not self.progress,
                   file=sys.stderr, leave=False)
        for _ in range(self.max_episode_steps * -(-E // S)):  # TimeLimit ends every episode within this
            if not active.any():
                break
            key, step_key = jax.random.split(key)
            actions = np.asarray(policy(obs.reshape(M, S, -1), step_key)).reshape(M * S, -1)
            actions = np.clip(actions, -1.0, 1.0)  # OGBench's evaluation clips actions too
            replies = self._scatter(lambda s: (actions[s], active[s]), 'step')
            new_obs = np.concatenate([r[0] for r in replies])
            done = np.concatenate([r[1] for r in replies]) & active
            step_success = np.concatenate([r[2] for r in replies])
            obs = np.where(active[:, None], new_obs, obs)
            live = np.flatnonzero(active)
            success[member[live], episode[live]] = step_success[live]
            lengths[member[live], episode[live]] += 1
            ended = np.flatnonzero(done)
            bar.update(ended.size)
            episode[ended] += S  # the slot's next episode, if its member has one left
            refill = ended[episode[ended] < E]
            active[ended[episode[ended] >= E]] = False
            if refill.size:
                obs[refill] = self._reset(refill, seeds[member[refill], episode[refill]])
        bar.close()
        return {'success': success, 'length': lengths}

    def _reset(self, slots: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """OGBench's env.reset(seed) for the given slots; their observations in that order."""
        owners = self._worker_of[slots]
        mine = [np.flatnonzero(owners == w) for w in range(len(self._conns))]
        for conn, rows in zip(self._conns, mine):
            if rows.size:
                conn.send(('reset', [(int(self._local_of[slots[i]]), int(seeds[i])) for i in rows]))
        out = [None] * len(slots)
        for conn, rows in zip(self._conns, mine):
            if rows.size:
                for i, ob in zip(rows, conn.recv()):
                    out[i] = ob
        return np.stack(out)

    def run_many(self, policies, actor_params, episode_seeds: np.ndarray, key) -> list[dict]:
        """`run` once per member policy (actor_params, obs (M, E, D), keys (M, 2)) -> actions, each with
        its own key and the same initial states."""
        import jax

        out = []
        for policy in policies:
            key, run_key = jax.random.split(key)
            fn = _jitted(policy)
            out.append(self.run(lambda obs, k, fn=fn: fn(actor_params, obs, jax.random.split(k, self.num_members)),
                                episode_seeds, run_key))
        return out

    def close(self) -> None:
        for conn, proc in zip(self._conns, self._procs):
            try:
                conn.send(('close', None))
            except (BrokenPipeError, OSError):
                pass
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []
