"""Parity of an MJX port with OGBench's own MuJoCo environment: the figures of docs/parity.md.

  python -m envs.parity cube-single-play-singletask-task2-v0 --resets 200 --states 128 --horizon 20

1. Reset distribution: per observation component, mean and std over N resets in both; the z-score of the
   mean difference (two-sample, unequal variances) and the ratio of the stds.
2. One-step agreement: states reached by OGBench (reset + k random actions) are copied into MJX; the same
   random action is applied in both; max abs error per observation block, and disagreements in reward,
   success and termination.
3. Open-loop agreement: from those states, the same random action sequence for `horizon` steps; the median
   and max over states of the observation error after each step (contacts make this diverge eventually).

4. Closed-loop success (--closed-loop N, cube and scene): OGBench's plan oracles (envs.oracles) from observations,
   runs N episodes of every task of the dataset in OGBench's CPU env (the reference backend) and in the
   MJX port (the mjx backend's host-policy rollout); per task the success rates, their difference in
   standard errors, and the mean episode lengths. With a trained policy: `eval.py --eval-backend cpu|mjx`.
--resets 0 / --states 0 skip parts 1 / 2-3.
--precision float64 (default) runs the MJX env in JAX's x64 mode, as the mjx evaluation backend does;
float32 shows the solver fragility described in docs/parity.md. Prints a JSON line last.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import model_edits, registry
from envs.parity_record import mean_gap_z, success_gap
from vgfm_mjx import compile_cache

CPU_ENVS = 100  # --closed-loop: OGBench envs alive at once (about 230 MB each for manipulation: 23 GB)


def observation_blocks(env) -> dict[str, slice]:
    """Named slices of an observation: the env's own, else OGBench's manipulation layout."""
    if hasattr(env, 'observation_blocks'):
        return env.observation_blocks()
    blocks = {'arm_qpos': slice(0, 6), 'arm_qvel': slice(6, 12), 'effector_pos': slice(12, 15),
              'effector_yaw': slice(15, 17), 'gripper': slice(17, 18), 'gripper_contact': slice(18, 19)}
    for i in range(getattr(env, 'num_cubes', 0)):
        blocks[f'cube{i}_pos'] = slice(19 + 9 * i, 22 + 9 * i)
        blocks[f'cube{i}_quat_yaw'] = slice(22 + 9 * i, 28 + 9 * i)
    if getattr(env, 'num_buttons', 0):  # scene: per button one-hot state, position, velocity; drawer; window
        o = 19 + 9 * env.num_cubes
        for i in range(env.num_buttons):
            blocks[f'button{i}_state'] = slice(o + 4 * i, o + 4 * i + 2)
            blocks[f'button{i}_pos_vel'] = slice(o + 4 * i + 2, o + 4 * i + 4)
        o += 4 * env.num_buttons
        blocks['drawer'], blocks['window'] = slice(o, o + 2), slice(o + 2, o + 4)
    return blocks


def seeded_reset(ref, seed: int):
    """OGBench reset, reproducible: the mazes draw their start-cell noise from NumPy's global generator,
    which `reset(seed=...)` does not seed."""
    np.random.seed(seed)
    return ref.reset(seed=seed)


def reset_statistics(env, n: int, seed: int, mjx_obs=None) -> dict:
    """Means, stds and ranges of n initial observations of OGBench's env against the port's (`mjx_obs`: the
    port's n reset observations if already computed), and a two-sample KS test per varying component (which
    also sees differences of shape that leave the mean and std alone, e.g. a yaw drawn from another range)."""
    from scipy.stats import ks_2samp

    ref = env.reference
    ref_obs = np.stack([seeded_reset(ref, seed + i)[0] for i in range(n)])
    if mjx_obs is None:
        keys = jax.random.split(jax.random.PRNGKey(seed), n)
        mjx_obs = jax.jit(jax.vmap(env.reset))(keys).obs
    mjx_obs = np.asarray(mjx_obs, np.float64)
    m_r, m_m = ref_obs.mean(0), mjx_obs.mean(0)
    s_r, s_m = ref_obs.std(0, ddof=1), mjx_obs.std(0, ddof=1)
    se = np.sqrt(s_r ** 2 / n + s_m ** 2 / n)
    varying = s_r > 1e-9
    z = np.where(varying, (m_m - m_r) / np.where(varying, se, 1.0), 0.0)
    const_err = np.abs(m_m - m_r)[~varying]
    ranges = [np.abs(mjx_obs.min(0) - ref_obs.min(0)), np.abs(mjx_obs.max(0) - ref_obs.max(0))]
    ks_p = np.ones(ref_obs.shape[1])
    for i in np.flatnonzero(varying):
        ks_p[i] = ks_2samp(ref_obs[:, i], mjx_obs[:, i]).pvalue
    return {
        'resets': n, 'varying_components': int(varying.sum()),
        'max_abs_z': float(np.abs(z).max()), 'components_abs_z_over_3': int((np.abs(z) > 3).sum()),
        'std_ratio_range': [float((s_m / s_r)[varying].min()), float((s_m / s_r)[varying].max())],
        'constant_components_max_err': float(const_err.max()) if const_err.size else 0.0,
        'max_range_edge_err': float(np.max(ranges)),
        'min_ks_p': float(ks_p[varying].min()) if varying.any() else 1.0,
        'components_ks_p_under_0.001': int((ks_p[varying] < 1e-3).sum()),
        'per_component': {'ref_mean': m_r.tolist(), 'mjx_mean': m_m.tolist(), 'ref_std': s_r.tolist(),
                          'mjx_std': s_m.tolist(), 'z': z.tolist(), 'ks_p': ks_p.tolist()},
    }


def reference_trajectories(env, states: int, horizon: int, max_warmup: int, seed: int):
    """OGBench states after reset + k random steps, then `horizon` random actions with their outcomes."""
    ref, rng = env.reference, np.random.default_rng(seed)
    snaps, actions, obs, rewards, successes, terms = [], [], [], [], [], []
    for i in range(states):
        seeded_reset(ref, seed + i)
        for _ in range(int(rng.integers(0, max_warmup + 1))):
            ref.step(rng.uniform(-1, 1, env.action_size))
        snaps.append(env.reference_arrays(ref))
        acts = rng.uniform(-1, 1, (horizon, env.action_size))
        o, r, s, t = [], [], [], []
        for a in acts:
            ob, rew, term, _, info = ref.step(a)
            o.append(ob), r.append(rew), s.append(info['success']), t.append(term)
        actions.append(acts), obs.append(o), rewards.append(r), successes.append(s), terms.append(t)
    stacked = {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}
    return stacked, np.asarray(actions), np.asarray(obs), np.asarray(rewards), np.asarray(successes), np.asarray(terms)


def step_agreement(env, states: int, horizon: int, max_warmup: int, seed: int) -> dict:
    snaps, actions, ref_obs, ref_rew, ref_succ, ref_term = reference_trajectories(env, states, horizon, max_warmup, seed)
    state = jax.jit(jax.vmap(env.state_from_arrays))(snaps)
    step = jax.jit(jax.vmap(env.step))
    blocks = observation_blocks(env)
    curve, first, mismatch = [], {}, {'reward': 0, 'success': 0, 'terminated': 0}
    for h in range(horizon):
        state = step(state, jnp.asarray(actions[:, h], state.obs.dtype))
        err = np.abs(np.asarray(state.obs, np.float64) - ref_obs[:, h])
        curve.append({'step': h + 1, 'median_max_err': float(np.median(err.max(1))), 'max_err': float(err.max())})
        if h == 0:
            first = {name: float(err[:, sl].max()) for name, sl in blocks.items()}
            mismatch['reward'] = int((np.asarray(state.reward) != ref_rew[:, 0]).sum())
            mismatch['success'] = int((np.asarray(state.success) != ref_succ[:, 0]).sum())
            mismatch['terminated'] = int((np.asarray(state.terminated) != ref_term[:, 0]).sum())
    env.check_buffers(env.buffer_overflows(state), states)
    return {'states': states, 'one_step_max_abs_err': first, 'one_step_mismatches': mismatch, 'open_loop': curve}


def smoothed_random_actions(rng: np.random.Generator, n: int, steps: int, size: int, rho: float = 0.9,
                            sigma: float = 0.5) -> np.ndarray:
    """(n, steps, size) actions of a fixed stochastic policy: an AR(1) process a_t = rho a_{t-1} +
    sqrt(1 - rho^2) N(0, sigma^2), clipped to [-1, 1] (smooth random torques for locomotion)."""
    a = np.zeros((n, steps, size))
    prev = rng.normal(0, sigma, (n, size))
    for t in range(steps):
        prev = rho * prev + np.sqrt(1 - rho * rho) * rng.normal(0, sigma, (n, size))
        a[:, t] = prev
    return np.clip(a, -1.0, 1.0)


def torso_upright(qpos):
    """z of the torso's z axis from the root quaternion qpos[..., 3:7] (not necessarily normalised)."""
    x, y = qpos[..., 4], qpos[..., 5]
    return 1 - 2 * (x * x + y * y) / np.sum(qpos[..., 3:7] ** 2, axis=-1)


def ks_tests(rollouts: dict) -> dict:
    """The per-feature KS results of a `rollout_statistics` result (its other entries are metadata)."""
    return {k: v for k, v in rollouts.items() if isinstance(v, dict) and 'ks' in v}


def _locomotion_features(env, qpos, start_qpos, ncon) -> dict:
    """Per episode: torso displacement, height, uprightness (z of the body z axis) and contact count (for
    antsoccer also the ball's displacement)."""
    upright = torso_upright(qpos)
    out = {'displacement': np.linalg.norm(qpos[:, :2] - start_qpos[:, :2], axis=1), 'height': qpos[:, 2],
           'upright': upright, 'fallen': (upright < 0).astype(float), 'contacts': np.asarray(ncon, float)}
    ball = getattr(env, 'BALL_XY', None)
    if ball is not None:
        out['ball_displacement'] = np.linalg.norm(qpos[:, ball] - start_qpos[:, ball], axis=1)
    return out


def contacts_within_margin(data, worlds: int) -> np.ndarray:
    """Per world, the contacts with distance below their margin (C MuJoCo's ncon) in batched MJX data."""
    impl = data._impl
    if hasattr(impl, 'contact'):  # MJX-JAX: fixed contact slots per world
        return np.sum(np.asarray(impl.contact.dist) < np.asarray(impl.contact.includemargin), axis=1)
    # MuJoCo Warp: one buffer for all worlds, its first nacon entries in use, each tagged with its world
    used = np.arange(impl.contact__dist.shape[0]) < int(np.asarray(impl.nacon).reshape(-1)[0])
    within = used & (np.asarray(impl.contact__dist) < np.asarray(impl.contact__includemargin))
    return np.bincount(np.asarray(impl.contact__worldid)[within], minlength=worlds)


def rollout_statistics(env, episodes: int, steps: int, seed: int, batch: int = 0) -> dict:
    """Measurement 4 for locomotion until a policy exists: the same smoothed random torques (one sequence per
    episode, shared by both) from each env's own reset distribution, `steps` control steps; per feature the
    two-sample Kolmogorov-Smirnov test of OGBench's vs MJX's distribution over episodes. batch > 0 runs the
    MJX episodes in groups of that many worlds, one compiled program for all groups (the results do not
    depend on it): a way round the CPU runtime's stall of large humanoid batches (docs/parity.md, finding 18)."""
    import mujoco
    from scipy.stats import ks_2samp

    rng = np.random.default_rng(seed)
    actions = smoothed_random_actions(rng, episodes, steps, env.action_size)
    ref, u = env.reference, env.reference.unwrapped
    qpos, start, ncon = [], [], []
    for i in range(episodes):
        seeded_reset(ref, seed + i)
        start.append(u.data.qpos.copy())
        for t in range(steps):  # no termination: the distribution after exactly `steps` steps
            u.step(actions[i, t])
        mujoco.mj_forward(u.model, u.data)
        qpos.append(u.data.qpos.copy()), ncon.append(u.data.ncon)
    ref_f = _locomotion_features(env, np.asarray(qpos), np.asarray(start), ncon)

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    state = jax.jit(jax.vmap(env.reset))(keys)
    start_m = np.asarray(state.data.qpos, np.float64)
    step = jax.vmap(env.physics_step)

    @jax.jit
    def rollout(data, acts):  # all control steps in one program, then the contacts of the final states
        data = jax.lax.scan(lambda d, a: (step(d, a), None), data, acts)[0]
        return jax.vmap(lambda d: mjx.forward(env.model, d))(data)

    acts = jnp.asarray(actions.swapaxes(0, 1), state.obs.dtype)  # (steps, episodes, size)
    # MuJoCo Warp: one program (its contact buffer, shared by the worlds, has no episode axis to slice)
    size = episodes if batch <= 0 or env.impl == 'warp' else min(batch, episodes)
    groups = -(-episodes // size)
    data0 = state.data
    if groups > 1:
        idx = np.minimum(np.arange(groups * size), episodes - 1)  # the last group padded with the last episode
        data0, acts = jax.tree.map(lambda x: x[idx], state.data), acts[:, idx]
    final_qpos, mjx_ncon = [], []
    for g in range(groups):
        sl = slice(g * size, (g + 1) * size)
        data = rollout(data0 if groups == 1 else jax.tree.map(lambda x, sl=sl: x[sl], data0), acts[:, sl])
        mjx_ncon.append(contacts_within_margin(data, size))
        env.check_buffers(env.buffer_overflows(data), size)
        final_qpos.append(np.asarray(data.qpos, np.float64))
    final_qpos, mjx_ncon = np.concatenate(final_qpos)[:episodes], np.concatenate(mjx_ncon)[:episodes]
    mjx_f = _locomotion_features(env, final_qpos, start_m, mjx_ncon)
    out = {'episodes': episodes, 'steps': steps, 'policy': 'AR(1) random torques, rho 0.9, sigma 0.5',
           'mjx_worlds_per_program': size,  # which episodes end upside down (bench/fallen_episodes.py replays them)
           'fallen_episodes': {'ogbench': np.flatnonzero(ref_f['fallen']).tolist(),
                               'mjx': np.flatnonzero(mjx_f['fallen']).tolist()}}
    for k in ref_f:
        res = ks_2samp(ref_f[k], mjx_f[k])
        out[k] = {'ogbench_mean': float(ref_f[k].mean()), 'mjx_mean': float(mjx_f[k].mean()),
                  'ogbench_std': float(ref_f[k].std()), 'mjx_std': float(mjx_f[k].std()),
                  'ks': float(res.statistic), 'p': float(res.pvalue)}
    return out


def closed_loop_success(env_id: str, episodes: int, seed: int, workers: int | None = None,
                        noises: tuple[float, ...] | None = None, cpu_envs: int = CPU_ENVS,
                        world_batch: int = 0, min_world_batch: int = 0, impl: str = 'jax', precision: str = 'float64',
                        tasks: tuple[int, ...] | None = None, cpu_model_edits: tuple[str, ...] = (),
                        warp_buffers: dict | None = None, env_kwargs: dict | None = None) -> list[dict]:
    """Part 4 with OGBench's plan oracle, every task of env_id's dataset (or those numbered in `tasks`), both
    backends, one result per noise level. The MJX backend is built once; OGBench's side runs in chunks of at
    most `cpu_envs` environments (one task's episodes at a time): an OGBench manipulation env holds about
    230 MB, so the 1,000 episodes of five tasks at once would need 230 GB. `world_batch` > 0 steps the MJX
    worlds in groups of that size (`min_world_batch`: see MJXBackend.run); `impl` and `precision` choose the MJX
    side's physics (MJXBackend), `warp_buffers` its MuJoCo Warp buffer sizes (MJXBackend's warp_* arguments),
    `env_kwargs` the port's constructor arguments (jax_broadphase_pairs).
    `cpu_model_edits` (envs.model_edits names) replaces the MJX side by OGBench's CPU env with those edits to
    its model, driven by the same oracle noise streams as the reference: an ablation that measures what the
    edits alone change, apart from MJX's colliders and solver; the rows then name that side 'edited'."""
    from envs.oracles import NOISE, CubeOraclePolicy, SceneOraclePolicy
    from vgfm_mjx.evaluation import episode_seeds
    from vgfm_mjx.evaluation.cpu import CPUBackend
    from vgfm_mjx.evaluation.mjx import MJXBackend

    if not env_id.startswith(('cube-', 'scene-')):
        raise NotImplementedError(f'--closed-loop drives OGBench manipulation plan oracles (cube, scene); {env_id} has none')
    base = env_id.replace(f'-task{registry.task_number(env_id)}', '') if registry.task_number(env_id) else env_id
    all_tasks = tuple(range(1, registry.NUM_TASKS + 1))
    tasks = all_tasks if tasks is None else tuple(tasks)
    if not tasks or not set(tasks) <= set(all_tasks):
        raise ValueError(f'tasks must be numbers 1..{registry.NUM_TASKS}, got {tasks}')
    env_ids = [base.replace('-singletask-', f'-singletask-task{t}-') for t in tasks]
    # reset seeds by task number: a task starts from the same states whichever tasks run beside it. They seed the
    # oracle's per-episode noise streams too (envs.oracles), so episode e of a task gets the same plan noise on
    # both sides, whatever --cpu-envs chunks OGBench's side (before session 30 the noise was seeded per chunk and
    # per side). Its start states are the same only for OGBench against itself (--cpu-model-edits): the MJX side
    # draws its own from the same distribution (PRNGKey(seed))
    seeds = episode_seeds([t - 1 for t in tasks], episodes, eval_round=seed)
    t_start = time.perf_counter()

    def phase(msg):  # where a run's time goes, on stderr as it goes: a run cut off by a time limit still tells
        print(f'[closed loop {time.perf_counter() - t_start:7.1f} s] {msg}', file=sys.stderr, flush=True)

    mjx_backend = MJXBackend(env_ids, episodes, impl=impl, precision=precision, world_batch=world_batch,
                             min_world_batch=min_world_batch, env_kwargs=env_kwargs, **(warp_buffers or {}))
    phase(f'MJX backend built ({impl}, {len(env_ids)} tasks x {episodes} episodes)')
    env = mjx_backend.env
    task_index = mjx_backend.task_index
    goals = env.task_goal_xyzs[task_index]
    if env_id.startswith('scene-'):
        oracle, name = SceneOraclePolicy, 'scene plan oracles, sequenced'
        goals = {'xyzs': goals, 'buttons': env.task_goal_buttons[task_index],
                 'drawer': env.task_goal_drawer[task_index], 'window': env.task_goal_window[task_index]}
    else:
        oracle, name = CubeOraclePolicy, 'CubePlanOracle'
    chunks = [(m, e0, min(e0 + cpu_envs, episodes)) for m in range(len(env_ids)) for e0 in range(0, episodes, cpu_envs)]

    def run_cpu(noise, edits=()):
        """OGBench's side, chunk by chunk. A task's chunks of one size share one backend: building an OGBench
        manipulation env takes about a second of a CPU core, which dominated the run when every chunk built its
        own. A reused env starts each episode from its own seed as a fresh one does (CPUBackend's docstring)."""
        merged = {'success': np.zeros((len(env_ids), episodes), np.float32),
                  'length': np.zeros((len(env_ids), episodes), np.int32)}
        backend, built_for = None, None
        try:
            for c, (m, e0, e1) in enumerate(chunks):
                t0 = time.perf_counter()
                if built_for != (m, e1 - e0):
                    if backend is not None:
                        backend.close()
                        backend = None  # the finally below must not close it again if the next build fails
                    backend = CPUBackend([env_ids[m]], e1 - e0, workers=workers, max_envs=e1 - e0, model_edits=edits)
                    built_for = (m, e1 - e0)
                t1 = time.perf_counter()
                policy = oracle(env.reference, jax.tree.map(lambda g, m=m: g[m:m + 1], goals), e1 - e0, noise=noise,
                                seed=seed, episode_seeds=seeds[m:m + 1, e0:e1])
                res = backend.run(policy, seeds[m:m + 1, e0:e1], jax.random.PRNGKey(seed))
                phase(f'OGBench chunk {c + 1}/{len(chunks)} (task {tasks[m]}, episodes {e0}-{e1 - 1}'
                      f'{", edited" if edits else ""}): {t1 - t0:.1f} s to build envs, {time.perf_counter() - t1:.1f} s to run')
                for k in merged:
                    merged[k][m, e0:e1] = res[k][0]
        finally:
            if backend is not None:
                backend.close()
        return merged

    out = []
    for noise in (NOISE,) if noises is None else noises:
        results, times = {}, {}
        t0 = time.perf_counter()
        results['cpu'] = run_cpu(noise)
        times['cpu'] = round(time.perf_counter() - t0, 1)
        phase(f'cpu side done, noise {noise}: {times["cpu"]} s')
        t0 = time.perf_counter()
        if cpu_model_edits:
            side = 'edited'
            results[side] = run_cpu(noise, tuple(cpu_model_edits))
        else:
            side = 'mjx'
            policy = oracle(env.reference, goals, episodes, noise=noise, seed=seed, episode_seeds=seeds)
            results[side] = mjx_backend.run(policy, seeds, jax.random.PRNGKey(seed))
        times[side] = round(time.perf_counter() - t0, 1)
        phase(f'{side} side done, noise {noise}: {times[side]} s')
        res = {'policy': f'OGBench {name} from observations, noise {noise}', 'sides': ['cpu', side],
               'episodes_per_task': episodes, 'tasks': _success_rows(env_ids, results, episodes, side),
               'seconds': times, 'cpu_envs_at_once': cpu_envs, 'oracle_noise_streams': 'per episode (envs.oracles)'}
        res.update({'cpu_model_edits': list(cpu_model_edits)} if cpu_model_edits else
                   {'mjx_impl': impl, 'mjx_precision': precision})
        if impl == 'warp' and not cpu_model_edits:  # how full Warp's contact buffer got (its size: warp_buffers)
            res['warp_contacts_per_world_peak'] = round(mjx_backend.last_contacts_per_world_peak, 2)
        out.append(res)
    return out


def _success_rows(env_ids, results, episodes, side='mjx') -> list[dict]:
    """Per task: both success rates (OGBench's, 'cpu', and `side`'s), their difference in standard errors, and
    the mean episode lengths."""
    rows = []
    for m, env_id_m in enumerate(env_ids):
        sc, sm = results['cpu']['success'][m], results[side]['success'][m]
        lc, lm = results['cpu']['length'][m].astype(float), results[side]['length'][m].astype(float)
        pc, pm = float(sc.mean()), float(sm.mean())
        se, z, within = success_gap(pc, pm, episodes)
        rows.append({'env_id': env_id_m, 'cpu_success': pc, f'{side}_success': pm, 'se_diff': se, 'z': float(z),
                     'within_2se': within, 'cpu_mean_length': float(lc.mean()), f'{side}_mean_length': float(lm.mean()),
                     'length_z': mean_gap_z(lc, lm),
                     # per episode, so runs of other seeds pool into length comparisons too (envs.parity_record)
                     'per_episode': {k: {'success': results[k]['success'][m].astype(int).tolist(),
                                         'length': results[k]['length'][m].astype(int).tolist()} for k in ('cpu', side)}})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('env_id')
    p.add_argument('--resets', type=int, default=200)
    p.add_argument('--states', type=int, default=128, help='copied states for one-step and open-loop agreement')
    p.add_argument('--horizon', type=int, default=20)
    p.add_argument('--max-warmup', type=int, default=50, help='random OGBench steps before a state is copied')
    p.add_argument('--impl', default='jax', choices=['jax', 'warp'])
    p.add_argument('--precision', default='float64', choices=['float32', 'float64'])
    p.add_argument('--closed-loop', type=int, default=0, metavar='N',
                   help='episodes per task of closed-loop success parity with the plan oracle (0: skip)')
    p.add_argument('--rollout-batch', type=int, metavar='B',
                   help='MJX worlds per program in --rollouts and --closed-loop; 0: all at once (default on a GPU); 16 (default on a '
                        'CPU) avoids the CPU runtime stall of docs/parity.md finding 18 and is faster there')
    p.add_argument('--rollout-batch-min', type=int, default=0, metavar='M',
                   help='--closed-loop: halve the last group of worlds down to M worlds as its episodes end (each new size '
                        'is one more compile; 0: keep B). Running worlds are repacked into fewer groups either way')
    p.add_argument('--rollouts', type=int, nargs=2, default=[0, 0], metavar=('EPISODES', 'STEPS'),
                   help='locomotion: distribution parity after STEPS steps of smoothed random torques (0: skip)')
    p.add_argument('--oracle-noise', type=float, nargs='+', default=[0.1],
                   help="plan-oracle noise levels for --closed-loop (OGBench's data collection: 0.1)")
    p.add_argument('--tasks', type=int, nargs='+', metavar='K',
                   help='--closed-loop: only these tasks of the dataset (default: all five)')
    p.add_argument('--workers', type=int, help='CPU reference workers for --closed-loop')
    p.add_argument('--cpu-envs', type=int, default=CPU_ENVS,
                   help='--closed-loop: OGBench envs alive at once on the CPU side (about 230 MB each)')
    p.add_argument('--cpu-model-edits', nargs='+', default=[], metavar='EDIT',
                   help="--closed-loop ablation: compare OGBench's CPU env with itself under these model edits "
                        f"(envs.model_edits: {' '.join(model_edits.EDITS)}) instead of with MJX")
    p.add_argument('--warp-contacts-per-world', type=int, metavar='C',
                   help="--impl warp: contact buffer slots per world (default: the port's warp_contacts_per_world); "
                        'a run that overflows it stops with an error')
    p.add_argument('--warp-constraints-per-world', type=int, metavar='R',
                   help="--impl warp: constraint rows per world (default: the port's warp_constraints_per_world)")
    p.add_argument('--jax-broadphase-pairs', type=int, metavar='K',
                   help="cube and scene on impl='jax': pairs per collision-function group of the box broad phase "
                        "(envs.broadphase; default: the port's, envs.manipspace.JAX_BROADPHASE_PAIRS); 0 collides "
                        'every pair, as MJX does')
    compile_cache.add_argument(p)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--json', help='write the result here too')
    args = p.parse_args(argv)
    compile_cache.enable_for_impl(args.compile_cache, args.impl)
    with jax.enable_x64(args.precision == 'float64'):
        return _run(args)


def _run(args) -> int:
    env_kwargs = {}
    if args.jax_broadphase_pairs is not None:
        if args.impl != 'jax' or not args.env_id.startswith(('cube-', 'scene-')):
            print('error: --jax-broadphase-pairs is for cube and scene ports on --impl jax', file=sys.stderr)
            return 2
        env_kwargs['jax_broadphase_pairs'] = args.jax_broadphase_pairs or None
    try:
        env = registry.make(args.env_id, impl=args.impl, **env_kwargs)
    except registry.UnknownEnvError as e:
        print(f'error: {e}', file=sys.stderr)
        return 2
    env.set_warp_buffers(args.warp_contacts_per_world, args.warp_constraints_per_world)  # None keeps the port's
    warp_buffers = {'warp_contacts_per_world': args.warp_contacts_per_world,  # the same, for closed_loop_success's
                    'warp_constraints_per_world': args.warp_constraints_per_world}  # own MJXBackend
    env.size_for_batch(max(1, args.resets, args.states, args.rollouts[0]))  # the largest batch stepped together
    out = {'env_id': args.env_id, 'impl': args.impl, 'platform': jax.default_backend(),
           'device': str(jax.devices()[0].device_kind), 'dtype': str(jnp.zeros(()).dtype),
           'seed': args.seed}  # runs of other seeds are independent samples (envs.parity_record pools them)
    if args.env_id.startswith(('cube-', 'scene-')):  # which version of the JAX model (docs/parity.md finding 31)
        out['mjx_model_edits'] = model_edits.recorded(args.impl)
    if args.impl == 'jax' and hasattr(env, 'jax_broadphase_pairs'):  # None: every pair collided (envs.broadphase)
        out['jax_broadphase_pairs'] = env.jax_broadphase_pairs
    if args.impl == 'warp':  # its buffer sizes (a run that overflowed them stopped with PhysicsOverflowError)
        out['warp_buffers'] = {'contacts_per_world': env.warp_contacts_per_world,
                               'constraints_per_world': env.warp_constraints_per_world}
    if args.resets:
        t0 = time.perf_counter()
        out['reset'] = reset_statistics(env, args.resets, args.seed)
        out['reset_s'] = round(time.perf_counter() - t0, 1)
        print('reset:', {k: v for k, v in out['reset'].items() if k != 'per_component'}, flush=True)
    if args.states:
        t0 = time.perf_counter()
        out['step'] = step_agreement(env, args.states, args.horizon, args.max_warmup, args.seed + 10_000)
        out['step_s'] = round(time.perf_counter() - t0, 1)
        print('one step:', out['step']['one_step_max_abs_err'], out['step']['one_step_mismatches'], flush=True)
        print('open loop:', [(c['step'], f"{c['median_max_err']:.2g}", f"{c['max_err']:.2g}")
                             for c in out['step']['open_loop']])
    rollout_batch = (16 if jax.default_backend() == 'cpu' else 0) if args.rollout_batch is None else args.rollout_batch
    if args.rollouts[0]:
        t0 = time.perf_counter()
        out['rollouts'] = rollout_statistics(env, args.rollouts[0], args.rollouts[1], args.seed + 20_000,
                                             rollout_batch)
        out['rollouts_s'] = round(time.perf_counter() - t0, 1)
        r = out['rollouts']
        print(f"rollouts ({r['policy']}, {r['episodes']} episodes x {r['steps']} steps):")
        for k, t in ks_tests(r).items():
            print(f"  {k:<17} ogbench {t['ogbench_mean']:.3f}±{t['ogbench_std']:.3f}  "
                  f"mjx {t['mjx_mean']:.3f}±{t['mjx_std']:.3f}  KS {t['ks']:.3f} p {t['p']:.3f}", flush=True)
        print('  upside down at the end: ' + ', '.join(f'{side} {len(ep)} (episodes {ep[:8]}{" ..." if len(ep) > 8 else ""})'
                                                     for side, ep in r['fallen_episodes'].items()), flush=True)
    if args.closed_loop:
        out['closed_loop'] = closed_loop_success(args.env_id, args.closed_loop, args.seed, args.workers,
                                                 tuple(args.oracle_noise), cpu_envs=args.cpu_envs,
                                                 world_batch=rollout_batch, min_world_batch=args.rollout_batch_min,
                                                 impl=args.impl, precision=args.precision,
                                                 tasks=args.tasks, cpu_model_edits=tuple(args.cpu_model_edits),
                                                 warp_buffers=warp_buffers, env_kwargs=env_kwargs)
        for res in out['closed_loop']:
            b = res['sides'][1]
            print(f"closed loop ({res['policy']}, {args.closed_loop} episodes per task, seconds {res['seconds']}"
                  + (f", cpu vs cpu with {res['cpu_model_edits']}" if b == 'edited' else '') + '):')
            print(f"{'task':<40} {'cpu':>6} {b:>6} {'z':>6} {'len cpu':>8} {'len ' + b:>8} {'len z':>6}")
            for r in res['tasks']:
                print(f"{r['env_id']:<40} {r['cpu_success']:>6.3f} {r[b + '_success']:>6.3f} {r['z']:>6.2f} "
                      f"{r['cpu_mean_length']:>8.1f} {r[b + '_mean_length']:>8.1f} {r['length_z']:>6.2f}", flush=True)
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(out, f)
    print(json.dumps({k: v for k, v in out.items() if k != 'reset'}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
