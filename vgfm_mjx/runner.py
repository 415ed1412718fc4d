"""A training run on disk: run directory, resume, progress bar, logs, evaluation, checkpoints, summary."""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from vgfm_mjx import logs
from vgfm_mjx.checkpointing import Checkpointer
from vgfm_mjx.evaluation import episode_seeds, evaluate, make_backend, resolve_backend, resolve_mjx_impl
from vgfm_mjx.training import (
    ConfigMismatchError,
    DeviceData,
    RunConfig,
    TrainingDivergedError,
    build_agent,
    chunk_plan,
    config_differences,
    gpu_chunk_compiler_options,
    init_members,
    make_train_chunk,
    member_mesh,
    ogbench_score,
    replicate,
    save_json_atomic,
    shard_members,
)


class RunDirError(RuntimeError):
    pass


CONFIG_FILE = 'config.json'
RESULTS_FILE = 'train_results.json'
LEARNING_CURVES_FILE = 'learning_curves.png'  # redrawn after every evaluation (eval.py draws its own copy)


def check_run_dir(cfg: RunConfig, run_dir: str, resume: bool) -> int | None:
    """Validate run_dir for a new or resumed run; returns the step to resume from (None for a new run)."""
    has_run = os.path.exists(os.path.join(run_dir, CONFIG_FILE))
    ckpt = Checkpointer(run_dir, create=False) if os.path.isdir(os.path.join(run_dir, 'checkpoints')) else None
    ckpts = ckpt.steps() if ckpt else []
    if not resume:
        if has_run or ckpts:
            raise RunDirError(
                f'{run_dir!r} already holds a run; pass --resume to continue it, or choose a new --run-dir '
                '(nothing was overwritten)'
            )
        return None
    if not ckpts:
        raise RunDirError(f'--resume: nothing to resume in {run_dir!r} (no checkpoint found); start it without --resume')
    latest = ckpts[-1]
    saved = RunConfig.from_json(ckpt.read_meta(latest)['config'])
    diffs = config_differences(saved, cfg)
    if diffs:
        lines = '\n'.join(f'  {k}: checkpoint {a!r}, now {b!r}' for k, a, b in ((k, *v) for k, v in diffs.items()))
        raise ConfigMismatchError(
            f'the checkpoint in {run_dir!r} was made with a different configuration:\n{lines}\n'
            'resume with the same options (omit them to reuse the saved ones) or start a new --run-dir'
        )
    if latest >= cfg.steps:
        raise RunDirError(f'{run_dir!r} is already trained to step {latest} (>= --steps {cfg.steps}); nothing to do')
    return latest


EVAL_OVERLAP = ('auto', 'on', 'off')
PALLAS_LAYERS = {'off': {}, 'epilogues': {'pallas_layers': True, 'pallas_xla_gemm': True},
                 'fused': {'pallas_layers': True}}


def resolve_pallas_layers(pallas_layers: str, agent_config) -> str:
    """'auto' -> 'epilogues' where the chunk compiles for a GPU in float32 (the kernels' only target and dtype;
    faster there, docs/benchmarks.md), else 'off'; other modes unchanged, checked by training_agent_config."""
    if pallas_layers != 'auto':
        return pallas_layers
    return 'epilogues' if jax.default_backend() == 'gpu' and agent_config.compute_dtype == 'float32' else 'off'


def training_agent_config(agent_config, pallas_layers: str):
    """The agent config the training chunk compiles: `pallas_layers` (agents/pallas_layers.py; resolved, not 'auto')
    changes how the hidden layers are computed, not what (the same values and gradients up to float32 rounding;
    tested), so it is a speed option of this process and not part of the run's saved configuration; evaluation
    keeps flax's layers."""
    if pallas_layers not in PALLAS_LAYERS:
        raise ValueError(f'unknown --pallas-layers {pallas_layers!r}; choose one of {tuple(PALLAS_LAYERS) + ("auto",)}')
    if pallas_layers != 'off' and jax.default_backend() != 'gpu':
        raise ValueError(f'--pallas-layers {pallas_layers} compiles Pallas kernels for an NVIDIA GPU and JAX runs on '
                         f'{jax.default_backend()!r} here; leave it off (or auto)')
    return agent_config.replace(**PALLAS_LAYERS[pallas_layers]).check()  # before anything is written


def resolve_eval_overlap(overlap: str, cfg: RunConfig) -> bool:
    """'auto' -> on where training runs on an accelerator and evaluation on the cpu backend (its OGBench envs
    step on the host's cores, which training leaves idle), else off: on a CPU both want the same cores, and the
    mjx backend shares the accelerator with training."""
    if overlap not in EVAL_OVERLAP:
        raise ValueError(f'unknown eval overlap {overlap!r}; choose one of {EVAL_OVERLAP}')
    if overlap != 'auto':
        return overlap == 'on'
    if cfg.eval_episodes == 0 or jax.default_backend() == 'cpu':
        return False
    return resolve_backend(cfg.eval_backend, cfg.env_id, resolve_mjx_impl(cfg.eval_mjx_impl)) == 'cpu'


def train(cfg: RunConfig, run_dir: str, resume: bool = False, data=None, progress: bool = True,
          eval_overlap: str = 'auto', pallas_layers: str = 'auto', devices: int | None = None) -> dict:
    """Train all members of `cfg`; returns the summary (also written to run_dir/train_results.json).

    The checkpoint of an evaluation step is saved before it is evaluated. With `eval_overlap` on
    (resolve_eval_overlap), the evaluation runs in a thread while training goes on; its rows are written when it
    ends (at the latest before the next checkpoint and at the end). Results are those of evaluation in turn: same
    parameters, starts and keys. A resumed run whose latest checkpoint has no evaluation rows (stopped while it
    was evaluated) evaluates it first. `pallas_layers` (resolve_pallas_layers, training_agent_config) is a speed
    option of the training chunk. `devices` (training.member_mesh; None: as many as divide the members evenly)
    splits the members over local devices: the same parameters as one device up to float rounding (the batched
    shapes differ); a resumed run is exact when it uses the device count of the run it continues."""
    overlap = resolve_eval_overlap(eval_overlap, cfg)
    pallas_layers = resolve_pallas_layers(pallas_layers, cfg.agent)
    train_agent_config = training_agent_config(cfg.agent, pallas_layers)
    members = cfg.members()
    mesh = member_mesh(len(members), devices)
    resume_step = check_run_dir(cfg, run_dir, resume)
    os.makedirs(run_dir, exist_ok=True)
    if data is None:
        from vgfm_mjx.data.ogbench_data import load_offline_dataset

        data = load_offline_dataset(cfg.task_id, cfg.tasks, cfg.dataset_dir)
    save_json_atomic(os.path.join(run_dir, CONFIG_FILE), cfg.to_json())
    agent = build_agent(cfg.agent, data.observations.shape[1], data.actions.shape[1])
    device_data = replicate(DeviceData.from_offline(data), mesh)
    states = shard_members(init_members(agent, members, cfg.tasks), mesh)
    ckpt = Checkpointer(run_dir)
    train_log, eval_log = os.path.join(run_dir, logs.TRAIN_LOG), os.path.join(run_dir, logs.EVAL_LOG)
    step = 0
    if resume_step is not None:
        states = ckpt.restore(resume_step, states)
        step = resume_step
        logs.truncate_after(train_log, step)
        logs.truncate_after(eval_log, step)
    successes = _successes_by_step(logs.read_rows(eval_log), cfg.agent.flow_steps, len(members))

    chunk = make_train_chunk(build_agent(train_agent_config, agent.obs_dim, agent.action_dim),
                             compiler_options=gpu_chunk_compiler_options(), mesh=mesh)
    backend = None
    env_ids = [cfg.task_id.with_task(m['task']).env_id for m in members]
    member_seeds = [m['seed'] for m in members]
    meta = {'config': cfg.to_json(), 'members': members, 'obs_dim': agent.obs_dim, 'action_dim': agent.action_dim}
    bar = tqdm(total=cfg.steps, initial=step, unit='step', dynamic_ncols=True, disable=not progress, file=sys.stderr)
    executor = ThreadPoolExecutor(1, thread_name_prefix='vgfm-eval') if overlap else None
    plotter = ThreadPoolExecutor(1, thread_name_prefix='vgfm-plot') if overlap else None
    pending = None  # (step, future) of the evaluation running beside training
    timing = _Timing(len(members), pallas_layers, 1 if mesh is None else mesh.size)

    def eval_params(actor_params):
        """The actor parameters evaluation reads: on one device (gathered there, a copy, where the members are
        split over several), and a copy where evaluation overlaps training, whose next chunk donates (and so frees)
        the state's buffers on an accelerator."""
        if mesh is not None:
            return jax.device_put(actor_params, jax.local_devices()[0])
        return jax.tree_util.tree_map(jnp.copy, actor_params) if overlap else actor_params

    def run_eval(at_step, actor_params):
        seeds = episode_seeds(member_seeds, cfg.eval_episodes, eval_round=at_step)
        key = jax.random.fold_in(jax.random.PRNGKey(1_000_003), at_step)
        return evaluate(backend, agent, actor_params, [cfg.agent.flow_steps], key, seeds)[cfg.agent.flow_steps]

    def log_eval(at_step, res):
        successes[at_step] = res['success'].mean(axis=1)
        logs.append_rows(eval_log, [
            _row(at_step, m, {'flow_steps': cfg.agent.flow_steps, 'success': float(res['success'][i].mean()),
                              'episodes': cfg.eval_episodes, 'mean_length': float(res['length'][i].mean()),
                              'backend': backend.name,
                              # episodes whose physics overflowed (MuJoCo Warp's EPA horizon; kept)
                              'physics_overflow_episodes': int(res['physics_overflow'][i].sum())
                              if 'physics_overflow' in res else 0})
            for i, m in enumerate(members)
        ])
        if plotter is not None:  # beside training like the evaluations, in a thread of its own (they wait for no figure)
            plotter.submit(draw_learning_curves, at_step)
        else:
            draw_learning_curves(at_step)

    def draw_learning_curves(at_step):
        try:  # a figure that cannot be drawn is no reason to stop training; its logs are all there
            from vgfm_mjx.plots import plot_run_learning_curves  # here: importing it selects matplotlib's Agg

            plot_run_learning_curves(run_dir, os.path.join(run_dir, LEARNING_CURVES_FILE), cfg.env_id)
        except Exception as e:
            print(f'warning: {LEARNING_CURVES_FILE} was not drawn at step {at_step}: {e!r}', file=sys.stderr)

    def finish_pending():
        nonlocal pending
        if pending is not None:
            at_step, future = pending
            pending = None
            with timing.add('eval_wait_s'):
                res, seconds = future.result()
            timing.totals['eval_beside_s'] += seconds
            log_eval(at_step, res)

    try:
        if cfg.eval_episodes > 0:
            bar.set_description('building eval envs')
            # no episode bar beside the step bar while both run
            with timing.add('eval_setup_s'):
                backend = make_backend(cfg.eval_backend, env_ids, cfg.eval_episodes, cfg.eval_workers,
                                       cfg.eval_max_envs, progress and not overlap, cfg.eval_mjx_impl)
            bar.set_description('')
            if resume_step is not None and resume_step not in successes:
                bar.set_description(f'evaluating {resume_step}')  # stopped while this checkpoint was evaluated
                log_eval(resume_step, run_eval(resume_step, eval_params(states.actor_params)))
        for n, do_eval in chunk_plan(step, cfg.steps, cfg.log_interval, cfg.eval_interval):
            with timing.chunk(n):
                states, metrics = chunk(states, device_data, n)
                metrics = jax.device_get(metrics)  # the chunk's one host sync
            step += n
            bad = [m['member'] for i, m in enumerate(members) if not all(np.isfinite(v[i]) for v in metrics.values())]
            if bad:
                last = ckpt.latest_step()
                raise TrainingDivergedError(
                    f'NaN/inf in the training losses at step {step} for members {bad} '
                    f'({[members[i] for i in bad]}). Nothing was saved for this step; the last good checkpoint '
                    f'is {last if last is not None else "none"}. Try a smaller learning rate or larger --alpha.'
                )
            logs.append_rows(train_log, [_row(step, m, {k: v[i] for k, v in metrics.items()}) for i, m in enumerate(members)])
            bar.update(n)
            bar.set_postfix(_postfix(metrics, successes), refresh=False)
            if not do_eval:
                continue
            bar.set_description('waiting for the last evaluation' if pending and not pending[1].done() else '')
            finish_pending()  # before this checkpoint: a resumed run re-evaluates only the checkpoint it resumes from
            with timing.add('checkpoint_s'):
                ckpt.save(step, states, meta)
            if cfg.eval_episodes == 0:
                continue
            if overlap:
                pending = (step, executor.submit(_timed, run_eval, step, eval_params(states.actor_params)))
                bar.set_description(f'evaluating {step} beside training')
            else:
                bar.set_description('evaluating')
                with timing.add('eval_wait_s'):
                    res = run_eval(step, eval_params(states.actor_params))
                log_eval(step, res)
                bar.set_description('')
                bar.set_postfix(_postfix(metrics, successes), refresh=True)
        bar.set_description('evaluating' if pending else '')
        finish_pending()
    finally:
        if pending is not None:  # training stopped with an evaluation running: keep its rows if it ends well
            at_step = pending[0]
            try:
                finish_pending()
            except Exception as e:  # the error that stopped training is the one to report
                print(f'the evaluation of step {at_step} failed too: {e!r}', file=sys.stderr)
        for pool in (executor, plotter):
            if pool is not None:
                pool.shutdown(wait=True)
        bar.close()
        if backend is not None:
            backend.close()
        ckpt.close()
    summary = dict(summarize(members, successes), timing=timing.summary())
    save_json_atomic(os.path.join(run_dir, RESULTS_FILE), summary)
    return summary


class _Timing:
    """Wall-clock split of this process's run from the start of train(): training chunks (the first chunk of each
    length also compiles it, so it is kept apart from the throughput), building the evaluation backend, waits for
    evaluations, checkpoint saves; the rest (dataset loading, initialisation) is in wall_s only."""

    def __init__(self, num_members: int, pallas_layers: str = 'off', devices: int = 1):
        self.num_members = num_members
        self.pallas_layers = pallas_layers
        self.devices = devices
        self.t0 = time.perf_counter()
        self.seen_lengths: set[int] = set()
        # eval_beside_s: the evaluations' own time in the thread beside training (the overlap saved that less the waits)
        self.totals = {'compile_chunks_s': 0.0, 'train_chunks_s': 0.0, 'eval_setup_s': 0.0, 'eval_wait_s': 0.0,
                       'eval_beside_s': 0.0, 'checkpoint_s': 0.0}
        self.timed_steps = 0

    def add(self, key: str):
        return _Stopwatch(lambda dt: self.totals.__setitem__(key, self.totals[key] + dt))

    def chunk(self, n: int):
        first = n not in self.seen_lengths
        self.seen_lengths.add(n)

        def done(dt):
            if first:  # jax.jit compiles a chunk length on its first call
                self.totals['compile_chunks_s'] += dt
            else:
                self.totals['train_chunks_s'] += dt
                self.timed_steps += n
        return _Stopwatch(done)

    def summary(self) -> dict:
        train_s = self.totals['train_chunks_s']
        rate = self.num_members * self.timed_steps / train_s if train_s > 0 else None
        return {'device': jax.devices()[0].device_kind, 'devices': self.devices, 'members': self.num_members,
                'pallas_layers': self.pallas_layers,
                'wall_s': time.perf_counter() - self.t0,
                **self.totals, 'timed_steps': self.timed_steps, 'seed_steps_per_s': rate}


def _timed(fn, *args):
    t = time.perf_counter()
    return fn(*args), time.perf_counter() - t


class _Stopwatch:
    def __init__(self, done):
        self.done = done

    def __enter__(self):
        self.t = time.perf_counter()

    def __exit__(self, *exc):
        self.done(time.perf_counter() - self.t)
        return False


def _row(step, member, values) -> dict:
    return {'step': int(step), **member, **{k: _plain(v) for k, v in values.items()}}


def _plain(v):
    """JSON-friendly scalar: numpy/JAX numbers become Python int/float, strings stay."""
    if isinstance(v, (str, bool, int)):
        return v
    v = np.asarray(v)
    return int(v) if np.issubdtype(v.dtype, np.integer) else float(v)


def _postfix(metrics, successes) -> dict:
    out = {
        'critic': f"{np.mean(metrics['critic/loss']):.3g}",
        'fm': f"{np.mean(metrics['actor/fm_loss']):.3g}",
        'Q': f"{np.mean(metrics['actor/q']):.3g}",
    }
    if successes:
        out['success'] = f'{np.mean(successes[max(successes)]):.2f}'
    return out


def _successes_by_step(rows, flow_steps, num_members) -> dict[int, np.ndarray]:
    by_step: dict[int, np.ndarray] = {}
    for r in rows:
        if r.get('flow_steps') == flow_steps:
            by_step.setdefault(r['step'], np.full(num_members, np.nan))[r['member']] = r['success']
    return by_step


def summarize(members: list[dict], successes: dict[int, np.ndarray]) -> dict:
    """Per member and per (task, alpha) group over seeds: last success and the OGBench score."""
    if not successes:
        return {'members': members, 'groups': [], 'eval_steps': []}
    score = ogbench_score(successes)
    rows = [dict(m, score=float(score[i]), last_success=float(successes[max(successes)][i])) for i, m in enumerate(members)]
    groups = {}
    for r in rows:
        groups.setdefault((r['task'], r['alpha']), []).append(r['score'])
    group_rows = [
        {'task': t, 'alpha': a, 'seeds': len(v), 'score_mean': float(np.mean(v)), 'score_std': float(np.std(v))}
        for (t, a), v in groups.items()
    ]
    return {'members': rows, 'groups': group_rows, 'eval_steps': sorted(successes)}


def format_timing(timing: dict) -> str:
    rate = f"{timing['seed_steps_per_s']:,.0f} seed-steps/s" if timing.get('seed_steps_per_s') else 'no chunk timed'
    pallas = f", Pallas layers: {timing['pallas_layers']}" if timing.get('pallas_layers', 'off') != 'off' else ''
    devices = f" x {timing['devices']}" if timing.get('devices', 1) > 1 else ''
    return (f"training: {rate} ({timing['members']} members, {timing['device']}{devices}{pallas}); "
            f"{timing['wall_s']:.0f} s in all: "
            f"chunks {timing['train_chunks_s']:.0f} s, first chunks (compilation) {timing['compile_chunks_s']:.0f} s, "
            f"building the evaluation backend {timing['eval_setup_s']:.0f} s, waiting for evaluations "
            f"{timing['eval_wait_s']:.0f} s" + (f" (of {timing['eval_beside_s']:.0f} s they ran beside training)"
                                                 if timing['eval_beside_s'] else '') +
            f", checkpoints {timing['checkpoint_s']:.0f} s")


def format_summary(summary: dict) -> str:
    timing = [format_timing(summary['timing'])] if summary.get('timing') else []
    if not summary['groups']:
        return '\n'.join(['no evaluations were run'] + timing)
    steps = summary['eval_steps'][-3:]
    lines = [f'OGBench score = mean success over evaluations at steps {steps}', f"{'task':>4} {'alpha':>8} {'seeds':>5}  score (mean ± std over seeds)"]
    for g in summary['groups']:
        lines.append(f"{g['task']:>4} {g['alpha']:>8g} {g['seeds']:>5}  {100 * g['score_mean']:5.1f} ± {100 * g['score_std']:4.1f}")
    return '\n'.join(lines + timing)
