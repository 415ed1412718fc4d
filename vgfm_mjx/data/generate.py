"""Regenerate OGBench manipulation 'play' datasets offline with the scripted plan oracles OGBench ships.

The procedure follows OGBench's own data generation (the `data_gen_scripts` of the OGBench repository):
the environment in `data_collection` mode without termination, the plan oracles with action noise 0.1 and
noise smoothing 0.5, a new target whenever the oracle finishes one, per-episode cube stacking
probabilities, scene's health check with retry, 1001-step episodes, 1000 training episodes plus 10% for
validation, and OGBench's keys and dtypes in NAME.npz / NAME-val.npz.

Each episode is a function of (--seed, episode index) alone (it seeds both the environment and the global
NumPy generator the oracles draw from), so the bytes written do not depend on the number of workers.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import time
import warnings

import numpy as np

from vgfm_mjx.data.ogbench_data import dataset_files

NOISE = 0.1
NOISE_SMOOTHING = 0.5


@dataclasses.dataclass(frozen=True)
class PlaySpec:
    gym_id: str  # OGBench's goal-conditioned env id used for collection
    family: str  # 'cube' | 'scene' | 'puzzle'
    p_stack: tuple[float, float]  # per-episode stacking probability ~ U[low, high]


PLAY_DATASETS = {
    'cube-single-play-v0': PlaySpec('cube-single-v0', 'cube', (0.0, 0.0)),
    'cube-double-play-v0': PlaySpec('cube-double-v0', 'cube', (0.0, 0.25)),
    'scene-play-v0': PlaySpec('scene-v0', 'scene', (0.5, 0.5)),
    'puzzle-3x3-play-v0': PlaySpec('puzzle-3x3-v0', 'puzzle', (0.5, 0.5)),
    'puzzle-4x4-play-v0': PlaySpec('puzzle-4x4-v0', 'puzzle', (0.5, 0.5)),
}


def episode_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0])


def _make_env_and_oracles(spec: PlaySpec, steps: int):
    warnings.filterwarnings('ignore')
    os.environ.setdefault('MUJOCO_GL', 'egl')
    import gymnasium
    import ogbench.manipspace  # noqa: F401  (registers the environments)
    from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
    from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
    from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
    from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

    env = gymnasium.make(spec.gym_id, terminate_at_goal=False, mode='data_collection', max_episode_steps=steps)
    kw = dict(env=env, noise=NOISE, noise_smoothing=NOISE_SMOOTHING)
    if spec.family == 'cube':
        oracles = {'cube': CubePlanOracle(**kw)}
    elif spec.family == 'scene':
        oracles = {'cube': CubePlanOracle(**kw), 'button': ButtonPlanOracle(**kw),
                   'drawer': DrawerPlanOracle(**kw), 'window': WindowPlanOracle(**kw)}
    else:
        oracles = {'button': ButtonPlanOracle(gripper_always_closed=True, **kw)}
    return env, oracles


def _scene_healthy(qpos: np.ndarray) -> bool:
    """OGBench's scene check: the cube stays visible unless it is in the drawer."""
    xyz = qpos[:, 14:17]
    too_far_right = (xyz[:, 1] >= 0.29).any()
    left_outside_drawer = ((xyz[:, 1] <= -0.3) & ((xyz[:, 2] < 0.06) | (xyz[:, 2] > 0.08))).any()
    return not (too_far_right or left_outside_drawer)


def collect_episode(env, oracles, spec: PlaySpec, seed: int) -> dict:
    """One episode of `env.spec.max_episode_steps` steps; returns OGBench's per-step arrays and stats."""
    np.random.seed(seed)  # the oracles draw their noise from NumPy's global generator
    first_reset = True
    retries = 0
    while True:
        ob, info = env.reset(seed=seed) if first_reset else env.reset()
        first_reset = False
        low, high = spec.p_stack
        p_stack = np.random.uniform(low, high) if high > low else low  # drawn only where OGBench draws it
        oracle = oracles[info['privileged/target_task']]
        oracle.reset(ob, info)
        cols = {k: [] for k in ('observations', 'actions', 'terminals', 'qpos', 'qvel', 'button_states')}
        plans, plans_reached = 0, 0
        done = False
        while not done:
            action = np.clip(np.asarray(oracle.select_action(ob, info)), -1, 1)
            next_ob, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            if oracle.done:
                plans += 1
                plans_reached += bool(env.unwrapped._success)  # the oracle's current target is satisfied
                new_ob, new_info = env.unwrapped.set_new_target(p_stack=p_stack)
                oracle = oracles[new_info['privileged/target_task']]
                oracle.reset(new_ob, new_info)
            cols['observations'].append(ob)
            cols['actions'].append(action)
            cols['terminals'].append(done)
            cols['qpos'].append(info['prev_qpos'])
            cols['qvel'].append(info['prev_qvel'])
            if 'prev_button_states' in info:
                cols['button_states'].append(info['prev_button_states'])
            ob = next_ob
        episode = {k: np.asarray(v) for k, v in cols.items() if v}
        if spec.family != 'scene' or _scene_healthy(episode['qpos']):
            episode['_stats'] = np.array([plans, plans_reached, retries])
            return episode
        retries += 1


def _worker(args):
    name, indices, seed, steps = args
    spec = PLAY_DATASETS[name]
    env, oracles = _make_env_and_oracles(spec, steps)
    out = [collect_episode(env, oracles, spec, episode_seed(seed, i)) for i in indices]
    env.close()
    return out


_DTYPES = {'terminals': bool, 'button_states': np.int64}


def _stack(episodes: list[dict]) -> dict:
    keys = [k for k in episodes[0] if not k.startswith('_')]
    return {k: np.concatenate([e[k] for e in episodes]).astype(_DTYPES.get(k, np.float32)) for k in keys}


def _write_atomic(path: str, arrays: dict) -> None:
    tmp = f'{path}.partial-{os.getpid()}'
    try:
        with open(tmp, 'wb') as f:  # a file object: np.savez would otherwise append '.npz' to the name
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def generate(name: str, episodes: int = 1000, steps: int = 1001, seed: int = 0, workers: int | None = None,
             dataset_dir: str | None = None, force: bool = False, progress: bool = True) -> dict:
    """Generate NAME.npz (episodes) and NAME-val.npz (max(1, episodes // 10)); returns a summary."""
    if name not in PLAY_DATASETS:
        raise ValueError(f'cannot generate {name!r}: supported datasets are {", ".join(PLAY_DATASETS)}')
    if episodes < 1 or steps < 2:
        raise ValueError('--episodes must be >= 1 and --steps >= 2')
    train_path, val_path = dataset_files(name, dataset_dir)
    existing = [p for p in (train_path, val_path) if os.path.exists(p)]
    if existing and not force:
        raise FileExistsError(f'{", ".join(existing)} already exist; pass --force to overwrite them')
    os.makedirs(os.path.dirname(train_path), exist_ok=True)
    num_val = max(1, episodes // 10)
    total = episodes + num_val
    workers = max(1, min(workers or os.cpu_count() or 1, total))
    # small contiguous blocks keep the progress bar moving; results are reassembled in episode order
    block = max(1, min(10, total // (4 * workers) or 1))
    jobs = [(name, list(range(i, min(i + block, total))), seed, steps) for i in range(0, total, block)]
    t0 = time.perf_counter()
    results: list[dict] = []
    from tqdm.auto import tqdm

    with tqdm(total=total, unit='episode', desc=f'generating {name}', disable=not progress) as bar:
        if workers == 1:
            for job in jobs:
                results += _worker(job)
                bar.update(len(job[1]))
        else:
            with mp.get_context('spawn').Pool(workers) as pool:
                for chunk in pool.imap(_worker, jobs):
                    results += chunk
                    bar.update(len(chunk))
    elapsed = time.perf_counter() - t0
    stats = np.stack([r['_stats'] for r in results])
    train, val = _stack(results[:episodes]), _stack(results[episodes:])
    _write_atomic(val_path, val)
    _write_atomic(train_path, train)
    summary = {
        'dataset': name, 'seed': seed, 'episodes': episodes, 'val_episodes': num_val, 'steps_per_episode': steps,
        'train_transitions': int(len(train['observations'])), 'val_transitions': int(len(val['observations'])),
        'workers': workers, 'seconds': round(elapsed, 1),
        'oracle_plans_per_episode': float(stats[:, 0].mean()),
        'oracle_plans_reaching_target': float(stats[:, 1].sum() / max(1, stats[:, 0].sum())),
        'scene_health_retries': int(stats[:, 2].sum()),
        'files': [train_path, val_path], 'note': 'regenerated with OGBench oracles, not the downloaded files',
    }
    with open(train_path.replace('.npz', '.generation.json'), 'w') as f:
        json.dump(summary, f, indent=2)
    return summary


def generate_if_missing(task_id, dataset_dir: str | None) -> None:
    """For train.py --generate-missing: generate the full dataset of `task_id` unless its files exist."""
    train_path, val_path = dataset_files(task_id.dataset_name, dataset_dir)
    if os.path.exists(train_path) and os.path.exists(val_path):
        return
    if task_id.dataset_name not in PLAY_DATASETS:
        raise ValueError(f'{task_id.dataset_name!r} is missing and cannot be generated here (supported: '
                         f'{", ".join(PLAY_DATASETS)}); locomotion datasets need OGBench\'s expert policies')
    summary = generate(task_id.dataset_name, dataset_dir=dataset_dir, force=False)
    print(f"generated {summary['train_transitions']} transitions in {summary['seconds']} s", flush=True)
