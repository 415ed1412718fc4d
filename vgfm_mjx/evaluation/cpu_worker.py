"""Worker process of the CPU reference backend: a shard of OGBench's own MuJoCo environments.

Imports no JAX (workers are spawned and must start fast and stay single-threaded).
"""

from __future__ import annotations

import os
import warnings


def make_ogbench_env(env_id: str):
    """OGBench's singletask environment for a dataset-style id (TimeLimit wrapper included)."""
    warnings.filterwarnings('ignore')
    import ogbench

    return ogbench.make_env_and_datasets(env_id, env_only=True)


def worker_main(conn, env_ids: list[str], model_edits: tuple[str, ...] = ()) -> None:
    """Serve reset/step commands for `env_ids` over a pipe until 'close'. `model_edits` (names in
    envs.model_edits, a diagnostic) are applied to each env's compiled model after its first reset; OGBench
    compiles once, so later resets keep them."""
    import faulthandler

    import numpy as np

    faulthandler.enable()  # a crash in MuJoCo or a GL library prints its traceback to stderr
    os.environ.setdefault('MUJOCO_GL', 'egl')
    try:
        envs = [make_ogbench_env(e) for e in env_ids]
        if model_edits:
            from envs import model_edits as edits

            for env in envs:
                env.reset(seed=0)
                edits.apply(env.unwrapped._model, model_edits)
        conn.send(('ready', [envs[0].spec.max_episode_steps] if envs else [0]))
    except Exception as e:  # report construction errors to the parent instead of hanging it
        conn.send(('error', f'{type(e).__name__}: {e}'))
        return
    while True:
        cmd, payload = conn.recv()
        if cmd == 'reset':  # payload: (env index, seed) pairs
            obs = [envs[i].reset(seed=seed)[0] for i, seed in payload]
            conn.send(np.stack(obs).astype(np.float32))
        elif cmd == 'step':
            actions, active = payload
            n = len(envs)
            obs = np.zeros((n, envs[0].observation_space.shape[0]), np.float32) if n else None
            done = np.zeros(n, bool)
            success = np.zeros(n, bool)
            for i, env in enumerate(envs):
                if not active[i]:
                    continue
                ob, _, terminated, truncated, info = env.step(actions[i])
                obs[i] = ob
                done[i] = terminated or truncated
                success[i] = bool(info['success'])
            conn.send((obs, done, success))
        elif cmd == 'close':
            for env in envs:
                env.close()
            conn.close()
            return
