"""Replay rollout-parity episodes that ended upside down, paired: MJX and C MuJoCo from the same start state.

  python bench/fallen_episodes.py antmaze-large-navigate-singletask-task1-v0 --episode 17

`envs.parity --rollouts 200 100` compares distributions: its two sides draw their reset noise independently
and share only the torques, so one MJX fall against none in OGBench says little by itself. This script takes
MJX episode i of that run (the same reset key and the same AR(1) torques; its JSON lists the fallen ones under
`fallen_episodes`), copies the start state into OGBench's env and steps both with the same torques. It
repeats this from K copies of the start whose joint velocities are perturbed by N(0, eps^2) in both
simulators. If C MuJoCo falls from some of the perturbed starts too, the fall is a knife-edge outcome of the
dynamics; if only MJX falls, it points to a physics difference.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import registry
from envs.parity import seeded_reset, smoothed_random_actions, torso_upright


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('env_id')
    p.add_argument('--episode', type=int, required=True, help='index in the envs.parity rollout run')
    p.add_argument('--episodes', type=int, default=200, help='episodes of that run (the torques depend on it)')
    p.add_argument('--steps', type=int, default=100)
    p.add_argument('--seed', type=int, default=0, help="envs.parity's --seed")
    p.add_argument('--perturbations', type=int, default=16, metavar='K')
    p.add_argument('--eps', type=float, default=1e-6, help='std of the joint-velocity perturbation')
    args = p.parse_args(argv)
    jax.config.update('jax_enable_x64', True)

    env = registry.make(args.env_id)
    seed = args.seed + 20_000  # envs.parity's rollout seed
    actions = smoothed_random_actions(np.random.default_rng(seed), args.episodes, args.steps, env.action_size)
    acts = actions[args.episode]
    key = jax.random.split(jax.random.PRNGKey(seed), args.episodes)[args.episode]
    start = jax.jit(env.reset)(key).data
    q0, v0 = np.asarray(start.qpos, np.float64), np.asarray(start.qvel, np.float64)
    rng = np.random.default_rng(1)
    dv = np.concatenate([np.zeros((1, v0.size)), rng.normal(0, args.eps, (args.perturbations, v0.size))])

    # MJX: every start (unperturbed first) in one batch, upright after every control step
    step = jax.vmap(env.physics_step, in_axes=(0, None))
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(dv),) + x.shape), start)
    batch = batch.replace(qvel=jnp.asarray(v0 + dv))

    def control_step(d, a):
        d = step(d, a)
        return d, d.qpos

    mjx_qpos = np.asarray(jax.jit(lambda d: jax.lax.scan(control_step, d, jnp.asarray(acts))[1])(batch))
    mjx_up = torso_upright(mjx_qpos)  # (steps, K + 1): after each control step

    # C MuJoCo: OGBench's env, its own step, from the same starts
    ref = env.reference
    u = ref.unwrapped
    c_qpos = np.zeros_like(mjx_qpos)
    for k in range(len(dv)):
        seeded_reset(ref, seed + args.episode)
        u.data.qpos[:], u.data.qvel[:] = q0, v0 + dv[k]
        u.data.qacc_warmstart[:] = np.asarray(start.qacc_warmstart)
        mujoco.mj_forward(u.model, u.data)
        for t in range(args.steps):
            u.step(acts[t])
            c_qpos[t, k] = u.data.qpos
    c_up = torso_upright(c_qpos)

    def first_fall(up):
        below = np.flatnonzero(up < 0)
        return int(below[0]) + 1 if below.size else None

    print(f'{args.env_id}, episode {args.episode} of {args.episodes}, {args.steps} steps, '
          f'{args.perturbations} perturbed starts (qvel + N(0, {args.eps:g}^2))')
    err = np.abs(mjx_qpos[:, 0] - c_qpos[:, 0]).max(axis=1)
    print('unperturbed, max |qpos MJX - C| after step ' +
          ', '.join(f'{t}: {err[t - 1]:.1e}' for t in sorted({1, 5, 10, 20, 50, args.steps}) if t <= args.steps))
    print(f"unperturbed: MJX final upright {mjx_up[-1, 0]:+.3f} (first below 0 at step {first_fall(mjx_up[:, 0])}), "
          f"C {c_up[-1, 0]:+.3f} (step {first_fall(c_up[:, 0])})")
    print(f'perturbed starts ending upside down: MJX {int((mjx_up[-1, 1:] < 0).sum())} of {args.perturbations}, '
          f'C {int((c_up[-1, 1:] < 0).sum())} of {args.perturbations}')
    print(f'min upright over the episode, unperturbed: MJX {mjx_up[:, 0].min():+.3f}, C {c_up[:, 0].min():+.3f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
