"""CPU reference backend: OGBench's own MuJoCo environments, all episodes of all members in lockstep.

Environments live in worker processes (built once, reused by every evaluation of a run). Each step the
policy is called once for the whole (members x episodes) batch; finished episodes are frozen. An episode
ends on OGBench's termination (success) or its TimeLimit; its success is `info['success']` of its last step.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import os

import numpy as np

from vgfm_mjx.evaluation.cpu_worker import worker_main


@functools.lru_cache(maxsize=None)
def _jitted(policy):
    import jax

    return jax.jit(policy)


class CPUBackend:
    name = 'cpu'

    def __init__(self, env_ids: list[str], episodes: int, workers: int | None = None):
        """env_ids: one OGBench singletask id per member; `episodes` environments are made for each."""
        self.num_members = len(env_ids)
        self.episodes = episodes
        flat = [env_id for env_id in env_ids for _ in range(episodes)]
        workers = max(1, min(workers or os.cpu_count() or 1, len(flat)))
        self._shards = np.array_split(np.arange(len(flat)), workers)
        ctx = mp.get_context('spawn')
        self._conns, self._procs = [], []
        for shard in self._shards:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=worker_main, args=(child, [flat[i] for i in shard]), daemon=True)
            proc.start()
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
        """Roll out every episode once. policy(obs (M, E, D), key) -> actions (M, E, A).

        episode_seeds: (M, E) ints for OGBench's env.reset(seed=...). Returns success (M, E) and lengths.
        """
        import jax

        M, E = self.num_members, self.episodes
        seeds = np.asarray(episode_seeds).reshape(-1)
        obs = np.concatenate(self._scatter(lambda s: seeds[s], 'reset'))
        active = np.ones(M * E, bool)
        success = np.zeros(M * E, bool)
        lengths = np.zeros(M * E, np.int32)
        for _ in range(self.max_episode_steps):
            if not active.any():
                break
            key, step_key = jax.random.split(key)
            actions = np.asarray(policy(obs.reshape(M, E, -1), step_key)).reshape(M * E, -1)
            actions = np.clip(actions, -1.0, 1.0)  # OGBench's evaluation clips actions too
            replies = self._scatter(lambda s: (actions[s], active[s]), 'step')
            new_obs = np.concatenate([r[0] for r in replies])
            done = np.concatenate([r[1] for r in replies])
            step_success = np.concatenate([r[2] for r in replies])
            obs = np.where(active[:, None], new_obs, obs)
            success = np.where(active, step_success, success)
            lengths += active
            active &= ~done
        return {'success': success.reshape(M, E).astype(np.float32), 'length': lengths.reshape(M, E)}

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
