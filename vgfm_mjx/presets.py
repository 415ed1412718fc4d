"""Per-task-group hyperparameters of the paper (Sec. IV-B) and OGBench singletask id parsing."""

from __future__ import annotations

import dataclasses
import re

# The paper's Table II groups. alpha and T from Sec. IV-B; gamma from the FQL protocol (0.995 for long horizons).
TASK_GROUPS = {
    'antmaze-large-navigate': dict(alpha=5.0, discount=0.99, flow_steps=5),
    'antmaze-giant-navigate': dict(alpha=5.0, discount=0.995, flow_steps=5),
    'humanoidmaze-medium-navigate': dict(alpha=10.0, discount=0.995, flow_steps=5),
    'humanoidmaze-large-navigate': dict(alpha=10.0, discount=0.995, flow_steps=5),
    'antsoccer-arena-navigate': dict(alpha=5.0, discount=0.995, flow_steps=5),
    'cube-single-play': dict(alpha=500.0, discount=0.99, flow_steps=2),
    'cube-double-play': dict(alpha=50.0, discount=0.99, flow_steps=5),
    'scene-play': dict(alpha=50.0, discount=0.99, flow_steps=5),
}

# OGBench's default task when the id has no -taskN (ogbench README / env registrations).
DEFAULT_TASK = {'antsoccer': 4, 'cube': 2, 'scene': 2, 'puzzle-3x3': 4, 'puzzle-4x4': 4}

_ID = re.compile(r'^(?P<dataset>[a-z0-9-]+?)-singletask(?:-task(?P<task>[1-5]))?-(?P<version>v\d+)$')


@dataclasses.dataclass(frozen=True)
class TaskId:
    dataset: str  # e.g. 'cube-single-play' (the dataset file is f'{dataset}-{version}.npz')
    task: int  # 1..5
    version: str  # 'v0'

    @property
    def env_id(self) -> str:
        """The OGBench dataset-style singletask id of this task, e.g. cube-single-play-singletask-task2-v0."""
        return f'{self.dataset}-singletask-task{self.task}-{self.version}'

    @property
    def gym_id(self) -> str:
        """The gymnasium id OGBench registers: the dataset type (navigate/play) removed."""
        family = self.dataset.rsplit('-', 1)[0]
        return f'{family}-singletask-task{self.task}-{self.version}'

    @property
    def dataset_name(self) -> str:
        return f'{self.dataset}-{self.version}'

    def with_task(self, task: int) -> 'TaskId':
        return dataclasses.replace(self, task=int(task))


def parse_env_id(env_id: str) -> TaskId:
    """Parse an OGBench singletask id; raise ValueError saying what ids look like."""
    m = _ID.match(env_id)
    if m is None:
        raise ValueError(
            f'unknown env id {env_id!r}: expected an OGBench singletask id such as '
            f"'cube-single-play-singletask-task2-v0' (known groups: {', '.join(TASK_GROUPS)})"
        )
    dataset = m['dataset']
    task = m['task']
    if task is None:
        task = next((t for prefix, t in DEFAULT_TASK.items() if dataset.startswith(prefix)), 1)
    return TaskId(dataset=dataset, task=int(task), version=m['version'])


def group_preset(task_id: TaskId) -> dict:
    """The paper's hyperparameters for this task's group (empty for groups outside Table II)."""
    return dict(TASK_GROUPS.get(task_id.dataset, {}))


def check_known_to_ogbench(task_id: TaskId) -> None:
    """Raise a clear error when gymnasium/OGBench does not register this singletask environment."""
    import gymnasium
    import ogbench  # noqa: F401  (registers the environments)

    gym_id = task_id.gym_id
    if gym_id not in gymnasium.registry:
        known = sorted({k.split('-singletask')[0] for k in gymnasium.registry if '-singletask' in k})
        raise ValueError(
            f'unknown env id {task_id.env_id!r}: OGBench has no environment {gym_id!r}. '
            f"Known singletask environment families: {', '.join(known)}"
        )
