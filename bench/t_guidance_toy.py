"""How much of the value guidance reaches the executed action after T Euler steps (a toy, no training).

The actor loss at flow time t is, per sample, (alpha / d) ||a_hat - a_1||^2 / (1 - t)^2 - Q(s, a_hat)
(vgfm_mjx.agents.vgfm: the FM residual (a_hat - a_1)/(1 - t), averaged over the d action dimensions, and
L_Q = -Q). For a linear critic Q(s, a) = g . a its minimiser over a_hat, for a given a_t, is

    a_hat*(a_t, t) = E[a_1 | a_t] + (1 - t)^2 * d g / (2 alpha),

so the pull towards higher Q shrinks as (1 - t)^2 along the flow. Alg. 2's last Euler step returns a_hat at
t = 1 - 1/T exactly (its step (a_hat - a_t)/(1 - t) * 1/T cancels the divisor), where the pull is 1/T^2 of
the one at t = 0; earlier steps pass on part of theirs through a_t. With behaviour actions a_1 ~ N(mu, sigma^2)
per dimension (E[a_1 | a_t] is then linear in a_t), this script runs VGFM.sample_actions, the project's own
sampler, with a_hat* in place of the network, and reports how far the pull moves the executed action, as a
fraction of what it moves at T = 1, next to the exact recursion (they differ only where the final clip acts).

    python bench/t_guidance_toy.py [--sigmas 0.05 0.1 0.2 0.5 1.0] [--samples 200000]
    python bench/t_guidance_toy.py --trained [--steps 20000] [--seeds 4]

It assumes what the network can only approximate (an exact minimiser, a linear critic, Gaussian data), so it
explains a direction, not a success rate (docs/results.md, the protocol run's T sweep). `--trained` checks the
network: the project's training loop (critic, actor loss, Adam; small networks) on a one-step bandit dataset,
actions N(0, sigma^2) in 2 dimensions and reward a[0] (every transition terminal, so Q = a[0] is what the critic
must learn), paired with members trained on reward 0 (same seeds: same initialisation and minibatches). The
retained guidance is then the executed action's mean a[0], guided minus unguided, over its value at T = 1.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from vgfm_mjx.agents.vgfm import VGFM, VGFMConfig


class ClosedFormVGFM(VGFM):
    """VGFM whose actor is the exact minimiser of the actor loss for N(mu, sigma^2) data and Q = g . a."""

    def __init__(self, mu: float, sigma: float, shift_at_t0: float, action_dim: int = 1):
        super().__init__(VGFMConfig(hidden_dims=(8,)), obs_dim=1, action_dim=action_dim)
        self.mu, self.sigma, self.shift = mu, sigma, shift_at_t0

    def conditional_mean(self, a_t, t):
        """E[a_1 | a_t] for a_t = (1 - t) a_0 + t a_1, a_0 ~ N(0, 1), a_1 ~ N(mu, sigma^2)."""
        s2 = self.sigma ** 2
        return self.mu + t * s2 / ((1 - t) ** 2 + t ** 2 * s2) * (a_t - t * self.mu)

    def predict(self, actor_params, obs, noisy_actions, t):
        return self.conditional_mean(noisy_actions, t) + (1 - t) ** 2 * self.shift


def mean_recursion(agent: ClosedFormVGFM, flow_steps: int) -> float:
    """The executed action's mean, before the final clip: the Euler map is affine in x, so its mean follows it."""
    m, dt = 0.0, 1.0 / flow_steps
    for i in range(flow_steps):
        t = i * dt
        m = m + (float(agent.predict(None, None, m, t)) - m) / (1 - t) * dt
    return m


def trained_retention(sigma: float, alpha: float, steps: int, seeds: int, flow_steps: list[int], samples: int):
    """Per seed, the retained value guidance of a trained VGFM actor at each T (see the module docstring), and the
    guided-minus-unguided shift at T = 1 itself."""
    from vgfm_mjx.data.ogbench_data import OfflineData
    from vgfm_mjx.training import DeviceData, RunConfig, build_agent, init_members, make_train_chunk

    n, d = 20_000, 2
    rng = np.random.default_rng(0)
    actions = np.clip(rng.normal(0.0, sigma, (n, d)), -1 + 1e-5, 1 - 1e-5).astype(np.float32)
    obs = np.zeros((n, 1), np.float32)
    rewards = np.stack([actions[:, 0], np.zeros(n, np.float32)])  # task 1: reward a[0]; task 2: no reward
    data = OfflineData(observations=obs, actions=actions, next_observations=obs, rewards=rewards,
                       masks=np.zeros((2, n), np.float32), terminals=np.ones(n, np.float32), tasks=(1, 2))
    cfg = RunConfig(env_id='cube-single-play-singletask-task1-v0', seeds=tuple(range(seeds)), alphas=(alpha,),
                    tasks=(1, 2), agent=VGFMConfig(hidden_dims=(128, 128), flow_steps=1, target_flow_steps=1))
    agent = build_agent(cfg.agent, 1, d)
    states = init_members(agent, cfg.members(), cfg.tasks)
    chunk = make_train_chunk(agent)
    device_data = DeviceData.from_offline(data)
    for _ in range(steps // 1000):
        states, _ = chunk(states, device_data, 1000)
    x = jnp.zeros((samples, 1))
    out = {}
    for T in flow_steps:
        sample = jax.jit(jax.vmap(lambda p, k: agent.sample_actions(p, x, k, T)[:, 0].mean()))
        means = np.asarray(sample(states.actor_params, jax.random.split(jax.random.PRNGKey(1), seeds * 2)))
        out[T] = means[:seeds] - means[seeds:]  # task-major member axis: guided seeds first
    return {T: out[T] / out[1] for T in flow_steps}, out[1]


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--sigmas', type=float, nargs='+', default=[0.05, 0.1, 0.2, 0.5, 1.0],
                   help='behaviour-action std per dimension')
    p.add_argument('--flow-steps', type=int, nargs='+', default=[1, 2, 5, 10])
    p.add_argument('--samples', type=int, default=200_000)
    p.add_argument('--shift', type=float, default=0.05, help='d g / (2 alpha): the pull at t = 0 (small, so that '
                   'the final clip to [-1, 1] does not act)')
    p.add_argument('--trained', action='store_true', help='train VGFM actors on a one-step bandit instead')
    p.add_argument('--steps', type=int, default=20_000, help='--trained: gradient steps')
    p.add_argument('--seeds', type=int, default=4, help='--trained: seeds')
    p.add_argument('--alpha', type=float, default=10.0, help='--trained: alpha (the pull at t = 0 is 1/alpha)')
    args = p.parse_args()
    if args.trained:
        print(f'trained VGFM (2 x 128, {args.steps} steps, alpha {args.alpha:g}): retained value guidance per seed')
        for sigma in args.sigmas:
            r, shift = trained_retention(sigma, args.alpha, args.steps, args.seeds, args.flow_steps, args.samples)
            print(f'sigma {sigma:g} (shift at T=1 {np.mean(shift):.3f}; the exact minimiser {1 / args.alpha:.3f}): ' + '  '.join(
                f'T={T}: {np.mean(v):.3f} ± {np.std(v) / np.sqrt(len(v)):.3f}' for T, v in r.items()))
        return
    obs = jnp.zeros((args.samples, 1))
    key = jax.random.PRNGKey(0)
    print('retained value guidance: mean shift of the executed action by the guidance / the same at T = 1;')
    print('sampler (exact recursion, before the final clip to [-1, 1])')
    print(f"{'sigma':>6} " + ' '.join(f'{"T=" + str(T):>17}' for T in args.flow_steps))
    for sigma in args.sigmas:
        agent = ClosedFormVGFM(mu=0.0, sigma=sigma, shift_at_t0=args.shift)
        unguided = ClosedFormVGFM(mu=0.0, sigma=sigma, shift_at_t0=0.0)
        ref = mean_recursion(agent, 1)
        cells = []
        for T in args.flow_steps:
            # The same noise with and without the pull: the Euler map is affine in x and the pull enters it additively,
            # so without the final clip every sample moves by the recursion's shift exactly.
            base = unguided.sample_actions(None, obs, key, T)
            sampled, exact = float((agent.sample_actions(None, obs, key, T) - base).mean()), mean_recursion(agent, T)
            clipped = float(jnp.mean(jnp.abs(base) >= 1.0))
            if clipped == 0.0 and abs(sampled - exact) > 1e-3 * abs(exact):
                raise SystemExit(f'sampler and recursion disagree at sigma {sigma}, T {T}: {sampled} vs {exact}')
            cells.append(f'{sampled / ref:8.3f} ({exact / ref:6.3f})')
        print(f'{sigma:>6g} ' + ' '.join(f'{c:>17}' for c in cells))


if __name__ == '__main__':
    main()
