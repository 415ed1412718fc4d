"""Evaluate saved checkpoints of a run over several Euler step counts T (the paper's inference sweep)."""

from __future__ import annotations

import os
import time

import jax
import numpy as np

from vgfm_mjx.checkpointing import CheckpointError, Checkpointer
from vgfm_mjx.evaluation import episode_seeds, evaluate, make_backend
from vgfm_mjx.training import RunConfig, build_agent, init_members, save_json_atomic


def select_steps(available: list[int], which: str) -> list[int]:
    """'latest' | 'all' | 'last3' | a step number."""
    if not available:
        raise CheckpointError('the run has no checkpoints yet')
    if which == 'latest':
        return available[-1:]
    if which == 'all':
        return available
    if which == 'last3':
        return available[-3:]
    try:
        step = int(which)
    except ValueError:
        raise CheckpointError(f"--checkpoint must be a step, 'latest', 'last3' or 'all', got {which!r}") from None
    if step not in available:
        raise CheckpointError(f'no checkpoint at step {step}; available: {available}')
    return [step]


def load_actor_params(run_dir: str, step: int, ckpt: Checkpointer | None = None):
    """(RunConfig, agent, member-stacked actor params, members) of checkpoint `step`."""
    ckpt = ckpt or Checkpointer(run_dir, create=False)
    meta = ckpt.read_meta(step)
    cfg = RunConfig.from_json(meta['config'])
    agent = build_agent(cfg.agent, meta['obs_dim'], meta['action_dim'])
    abstract = jax.eval_shape(lambda: init_members(agent, meta['members'], cfg.tasks))
    states = ckpt.restore(step, abstract)
    return cfg, agent, states.actor_params, meta['members']


def sweep(run_dir: str, flow_steps: list[int], which: str = 'latest', episodes: int | None = None,
          backend_name: str | None = None, workers: int | None = None, out_dir: str | None = None,
          max_envs: int | None = None, mjx_impl: str | None = None) -> dict:
    ckpt = Checkpointer(run_dir, create=False)
    steps = select_steps(ckpt.steps(), which)
    cfg, agent, first_params, members = load_actor_params(run_dir, steps[0], ckpt)
    episodes = episodes or cfg.eval_episodes or 50
    env_ids = [cfg.task_id.with_task(m['task']).env_id for m in members]
    backend = make_backend(backend_name or cfg.eval_backend, env_ids, episodes, workers,
                           max_envs or cfg.eval_max_envs, mjx_impl=mjx_impl or cfg.eval_mjx_impl)
    per_step, overflowed = {}, {}  # overflowed: episodes per (step, T, member) whose physics overflowed (kept)
    try:
        for step in steps:
            actor_params = first_params if step == steps[0] else load_actor_params(run_dir, step, ckpt)[2]
            seeds = episode_seeds([m['seed'] for m in members], episodes, eval_round=step)
            key = jax.random.fold_in(jax.random.PRNGKey(2_000_003), step)
            t0 = time.perf_counter()
            res = evaluate(backend, agent, actor_params, flow_steps, key, seeds)
            per_step[step] = {T: r['success'].mean(axis=1) for T, r in res.items()}
            overflowed[step] = {T: np.sum(r.get('physics_overflow', False), axis=-1) for T, r in res.items()}
            print(f'  checkpoint {step}: evaluated T={list(flow_steps)} in {time.perf_counter() - t0:.1f}s', flush=True)
    finally:
        backend.close()
        ckpt.close()

    rows = []  # one per member, T and checkpoint
    for step, by_t in per_step.items():
        for T, succ in by_t.items():
            over = np.broadcast_to(overflowed[step][T], succ.shape)  # 0 where the backend counts none (cpu)
            rows += [dict(m, step=step, flow_steps=T, success=float(succ[i]), physics_overflow_episodes=int(over[i]))
                     for i, m in enumerate(members)]
    score_steps = steps[-3:]
    score_rows = []  # OGBench score per member and T: mean over the last three evaluated checkpoints
    for T in flow_steps:
        score = np.mean([per_step[s][T] for s in score_steps], axis=0)
        score_rows += [dict(m, flow_steps=T, success=float(score[i])) for i, m in enumerate(members)]
    summary = _summarize(score_rows, flow_steps)
    result = {
        'run_dir': os.path.abspath(run_dir), 'env_id': cfg.env_id, 'backend': backend.name, 'episodes': episodes,
        'checkpoints': steps, 'score_checkpoints': score_steps, 'flow_steps': list(flow_steps),
        'per_checkpoint': rows, 'score_per_member': score_rows, 'summary': summary,
    }
    out_dir = out_dir or os.path.join(run_dir, 'eval', time.strftime('%Y%m%d-%H%M%S'))
    os.makedirs(out_dir, exist_ok=False)  # a new folder per sweep: earlier results are never overwritten
    save_json_atomic(os.path.join(out_dir, 'results.json'), result)
    from vgfm_mjx.plots import plot_run_learning_curves, plot_success_vs_flow_steps

    plot_success_vs_flow_steps(score_rows, os.path.join(out_dir, 'success_vs_T.png'),
                               f'{cfg.env_id}\ncheckpoints {score_steps}, {episodes} episodes')
    plot_run_learning_curves(run_dir, os.path.join(out_dir, 'learning_curves.png'), cfg.env_id)
    result['out_dir'] = out_dir
    return result


def _summarize(score_rows, flow_steps) -> list[dict]:
    groups: dict = {}
    for r in score_rows:
        groups.setdefault((r['task'], r['alpha'], r['flow_steps']), []).append(r['success'])
    return [
        {'task': t, 'alpha': a, 'flow_steps': T, 'seeds': len(v), 'mean': float(np.mean(v)), 'std': float(np.std(v)),
         'per_seed': [float(x) for x in v]}
        for (t, a, T), v in sorted(groups.items())
    ]


def format_table(result: dict) -> str:
    lines = [f"{result['env_id']}: success (%) mean ± std over seeds, averaged over checkpoints "
             f"{result['score_checkpoints']} ({result['episodes']} episodes each, {result['backend']} backend)",
             f"{'task':>4} {'alpha':>8} {'T':>4}  {'mean ± std':>12}  per seed"]
    for g in result['summary']:
        seeds = ' '.join(f'{100 * x:.0f}' for x in g['per_seed'])
        lines.append(f"{g['task']:>4} {g['alpha']:>8g} {g['flow_steps']:>4}  {100 * g['mean']:5.1f} ± {100 * g['std']:4.1f}  {seeds}")
    return '\n'.join(lines)
