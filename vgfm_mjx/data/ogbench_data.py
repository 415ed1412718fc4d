"""OGBench singletask datasets: find or download the files, load and relabel them with OGBench's own code.

Several tasks of one dataset share observations and actions and differ only in the relabelled rewards and
masks, so `load_offline_dataset` returns rewards/masks with a leading task axis; members of a run index it.
"""

from __future__ import annotations

import dataclasses
import os
import socket

import numpy as np

from vgfm_mjx.presets import TaskId

DEFAULT_DATASET_DIR = '~/.ogbench/data'
ACTION_CLIP_EPS = 1e-5  # FQL clips dataset actions to 1e-5 inside [-1, 1]


class DatasetMissingError(RuntimeError):
    pass


def dataset_files(dataset_name: str, dataset_dir: str | None) -> tuple[str, str]:
    """Where OGBench keeps (and looks for) NAME.npz and NAME-val.npz."""
    root = os.path.expanduser(dataset_dir or DEFAULT_DATASET_DIR)
    return os.path.join(root, f'{dataset_name}.npz'), os.path.join(root, f'{dataset_name}-val.npz')


def dataset_paths(task_id: TaskId, dataset_dir: str | None) -> tuple[str, str]:
    return dataset_files(task_id.dataset_name, dataset_dir)


def generate_command(task_id: TaskId, dataset_dir: str | None) -> str:
    cmd = f'python -m vgfm_mjx.data generate {task_id.dataset_name}'
    if dataset_dir:
        cmd += f' --dataset-dir {dataset_dir}'
    return cmd


def ensure_dataset(task_id: TaskId, dataset_dir: str | None, download_timeout_s: float = 30.0) -> str:
    """Return the training file's path; download it like OGBench does if missing; else a clear error."""
    train, val = dataset_paths(task_id, dataset_dir)
    if os.path.exists(train) and os.path.exists(val):
        return train
    import ogbench

    old_timeout = socket.getdefaulttimeout()
    socket.setdefaulttimeout(download_timeout_s)
    try:
        ogbench.download_datasets([task_id.dataset_name], os.path.dirname(train))
    except Exception as e:  # no network, server down, ...
        for path in (train + '.tmp', val + '.tmp'):  # OGBench's partial downloads never look complete
            if os.path.exists(path):
                os.remove(path)
        from vgfm_mjx.data.generate import PLAY_DATASETS

        if task_id.dataset_name in PLAY_DATASETS:
            how = (f'  - regenerate it offline with OGBench\'s oracles: {generate_command(task_id, dataset_dir)}\n'
                   f'    (or add --generate-missing to train.py)')
        else:
            how = '  - (this dataset cannot be regenerated here: it needs OGBench\'s expert policies)'
        raise DatasetMissingError(
            f'dataset {task_id.dataset_name!r} is not in {os.path.dirname(train)} and could not be downloaded '
            f'({type(e).__name__}: {e}).\n'
            f'  - copy {os.path.basename(train)} and {os.path.basename(val)} there (or pass --dataset-dir DIR), or\n'
            f'{how}'
        ) from None
    finally:
        socket.setdefaulttimeout(old_timeout)
    return train


@dataclasses.dataclass
class OfflineData:
    """A singletask dataset on the host, rewards/masks relabelled for each of `tasks`."""

    observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, action_dim) float32, clipped to 1e-5 inside [-1, 1]
    next_observations: np.ndarray  # (N, obs_dim)
    rewards: np.ndarray  # (n_tasks, N)
    masks: np.ndarray  # (n_tasks, N): 0 where the task is complete (bootstrapping stops)
    terminals: np.ndarray  # (N,): trajectory ends (not used for bootstrapping)
    tasks: tuple[int, ...]

    @property
    def size(self) -> int:
        return self.observations.shape[0]


def load_offline_dataset(task_id: TaskId, tasks: tuple[int, ...], dataset_dir: str | None = None) -> OfflineData:
    """Load `task_id`'s dataset once and relabel it for every task in `tasks` with OGBench's relabel_dataset."""
    import ogbench
    from ogbench.relabel_utils import relabel_dataset

    train_path = ensure_dataset(task_id, dataset_dir)
    first = task_id.with_task(tasks[0])
    env, train, _ = ogbench.make_env_and_datasets(first.env_id, dataset_path=train_path, add_info=True)
    rewards, masks = [train['rewards']], [train['masks']]
    for task in tasks[1:]:
        other = task_id.with_task(task)
        task_env = ogbench.make_env_and_datasets(other.env_id, env_only=True)
        relabelled = dict(train)  # relabel_dataset writes 'rewards'/'masks' into the dict it is given
        relabel_dataset(other.gym_id, task_env, relabelled)
        rewards.append(relabelled['rewards'])
        masks.append(relabelled['masks'])
        task_env.close()
    env.close()
    return OfflineData(
        observations=train['observations'].astype(np.float32),
        actions=np.clip(train['actions'], -1 + ACTION_CLIP_EPS, 1 - ACTION_CLIP_EPS).astype(np.float32),
        next_observations=train['next_observations'].astype(np.float32),
        rewards=np.stack(rewards).astype(np.float32),
        masks=np.stack(masks).astype(np.float32),
        terminals=train['terminals'].astype(np.float32),
        tasks=tuple(int(t) for t in tasks),
    )

