"""The compiled training loop: members (seed x alpha x task) vmapped, K gradient steps per lax.scan.

The dataset lives on the accelerator and batches are drawn inside the jit; metrics come back once per
chunk. Checkpoints (Orbax) and evaluation happen at every evaluation interval.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import os

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from vgfm_mjx.agents.vgfm import VGFM, Batch, VGFMConfig
from vgfm_mjx.presets import TaskId, parse_env_id


class ConfigMismatchError(RuntimeError):
    pass


class TrainingDivergedError(RuntimeError):
    pass


@dataclasses.dataclass(frozen=True)
class RunConfig:
    env_id: str = 'cube-single-play-singletask-task2-v0'
    seeds: tuple[int, ...] = (0,)
    alphas: tuple[float, ...] = (500.0,)
    tasks: tuple[int, ...] = (2,)
    steps: int = 1_000_000
    eval_interval: int = 100_000
    eval_episodes: int = 50
    log_interval: int = 1_000  # gradient steps per compiled chunk (one host sync each)
    eval_backend: str = 'auto'  # 'auto' | 'cpu' | 'mjx' (vgfm_mjx.evaluation.resolve_backend)
    eval_workers: int | None = None
    eval_max_envs: int | None = None  # cpu backend: OGBench envs alive at once (default: half the free memory)
    eval_mjx_impl: str = 'auto'  # mjx backend: 'jax' (float64), 'warp' (MuJoCo Warp, float32; needs warp-lang) or
    # 'auto' (Warp on a GPU where warp-lang is installed, else JAX; vgfm_mjx.evaluation.resolve_mjx_impl)
    dataset_dir: str | None = None
    agent: VGFMConfig = VGFMConfig()

    @property
    def task_id(self) -> TaskId:
        return parse_env_id(self.env_id)

    def members(self) -> list[dict]:
        """One row per member, in the order of the member axis: task-major, then alpha, then seed."""
        rows = itertools.product(self.tasks, self.alphas, self.seeds)
        return [dict(member=i, task=int(t), alpha=float(a), seed=int(s)) for i, (t, a, s) in enumerate(rows)]

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d['agent'] = dataclasses.asdict(self.agent)
        return d

    @classmethod
    def from_json(cls, d: dict) -> 'RunConfig':
        d = dict(d)
        agent = dict(d.pop('agent'))
        agent['hidden_dims'] = tuple(agent['hidden_dims'])
        if 'pallas_tiles' in agent:
            agent['pallas_tiles'] = tuple(agent['pallas_tiles'])
        for k in ('seeds', 'alphas', 'tasks'):
            d[k] = tuple(d[k])
        return cls(agent=VGFMConfig(**agent), **d)


# Fields that may differ between a run and its resumption (they do not change the trained parameters).
RESUMABLE_FIELDS = ('steps', 'eval_workers', 'eval_max_envs', 'dataset_dir', 'eval_backend', 'eval_mjx_impl')


def config_differences(saved: RunConfig, current: RunConfig) -> dict:
    a, b = _flatten(saved.to_json()), _flatten(current.to_json())
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k) and k not in RESUMABLE_FIELDS}


def _flatten(d, prefix=''):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = list(v) if isinstance(v, (list, tuple)) else v
    return out


class DeviceData(flax.struct.PyTreeNode):
    observations: jax.Array
    actions: jax.Array
    next_observations: jax.Array
    rewards: jax.Array  # (n_tasks, N)
    masks: jax.Array  # (n_tasks, N)

    @classmethod
    def from_offline(cls, data) -> 'DeviceData':
        return cls(
            observations=jnp.asarray(data.observations),
            actions=jnp.asarray(data.actions),
            next_observations=jnp.asarray(data.next_observations),
            rewards=jnp.asarray(data.rewards),
            masks=jnp.asarray(data.masks),
        )


def sample_batch(data: DeviceData, key, task_row, batch_size: int) -> Batch:
    """Uniform minibatch drawn on device; `task_row` selects the member's relabelled rewards/masks."""
    idx = jax.random.randint(key, (batch_size,), 0, data.observations.shape[0])
    return Batch(
        observations=data.observations[idx],
        actions=data.actions[idx],
        rewards=data.rewards[task_row, idx],
        masks=data.masks[task_row, idx],
        next_observations=data.next_observations[idx],
    )


def init_members(agent: VGFM, members: list[dict], tasks: tuple[int, ...]):
    """Member-stacked train state. A member's key depends only on its seed (paired across alpha/task)."""
    keys = jnp.stack([jax.random.PRNGKey(m['seed']) for m in members])
    alphas = jnp.asarray([m['alpha'] for m in members], jnp.float32)
    task_rows = jnp.asarray([tasks.index(m['task']) for m in members], jnp.int32)
    return jax.jit(jax.vmap(agent.init))(keys, alphas, task_rows)


SCHEDULING_FLAG = 'xla_gpu_command_buffer_scheduling_mode'


def gpu_chunk_compiler_options(backend: str | None = None) -> dict:
    """XLA options train.py compiles its training chunk with: on a GPU, CONCURRENT command-buffer scheduling.

    XLA's default (LHS) makes each command of a CUDA graph wait for the one before, so the update's independent
    chains (the TD target's actor calls, the critic's forward, the actor loss) run one after another. CONCURRENT
    lets the graph follow the data dependencies: on an H100, 1.17x at 1 seed, 1.07x at 8, 1.03x at 40 (float32)
    and 1.11x at 8 seeds in bfloat16, with parameters equal to rounding (docs/benchmarks.md, session 52); this route
    on an H200: 1.14x at 8 seeds, 1.01x at 40 (session 53). Only the training chunk gets it: evaluation (MuJoCo
    Warp's FFI calls among others) keeps XLA's default. A mode the user sets in XLA_FLAGS wins; nothing is set on
    other backends. `backend`: the one compiled for (default: jax's; bench/gpu_aot.py compiles for an absent GPU)."""
    if (backend or jax.default_backend()) != 'gpu' or SCHEDULING_FLAG in os.environ.get('XLA_FLAGS', ''):
        return {}
    return {SCHEDULING_FLAG: 'CONCURRENT'}


MEMBER_AXIS = 'members'


def member_mesh(num_members: int, devices: int | None = None) -> Mesh | None:
    """A 1-d mesh of local devices that splits the member axis, or None where one device trains them all.

    Members are independent, so each device trains its own slice with no communication. `devices` None: the most
    local devices of jax's default backend that divide the members evenly (1 on a CPU unless the host platform is
    told to show more). Limit them with CUDA_VISIBLE_DEVICES or `devices`."""
    available = jax.local_devices()
    if devices is None:
        devices = max(d for d in range(1, len(available) + 1) if num_members % d == 0)
    elif not 1 <= devices <= len(available):
        raise ValueError(f'--devices {devices}: this process sees {len(available)} {jax.default_backend()} '
                         f'device(s); choose 1 to {len(available)}')
    elif num_members % devices:
        raise ValueError(f'--devices {devices} does not divide the {num_members} members evenly (seeds x alphas x '
                         f'tasks); choose a divisor of {num_members}')
    return None if devices == 1 else Mesh(np.array(available[:devices]), (MEMBER_AXIS,))


def shard_members(tree, mesh: Mesh | None):
    """`tree` with its leading (member) axis split over `mesh`; unchanged without a mesh."""
    return tree if mesh is None else jax.device_put(tree, NamedSharding(mesh, PartitionSpec(MEMBER_AXIS)))


def replicate(tree, mesh: Mesh | None):
    """`tree` copied whole to every device of `mesh` (the dataset); unchanged without a mesh."""
    return tree if mesh is None else jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def make_train_chunk(agent: VGFM, unroll: int = 1, compiler_options: dict | None = None, mesh: Mesh | None = None):
    """jit: (states, data, num_steps) -> (states, per-member metrics averaged over the chunk).

    `unroll` > 1 unrolls that many steps per loop iteration (a speed knob; results are unchanged).
    `compiler_options`: XLA options of this jit alone (e.g. gpu_chunk_compiler_options()). `mesh` (member_mesh):
    each device runs the chunk on its own members (shard_map; states from shard_members, data from replicate)."""
    batch_size = agent.config.batch_size

    def member_step(data, state):
        key, k_batch, k_update = jax.random.split(state.key, 3)
        with jax.named_scope('batch'):
            batch = sample_batch(data, k_batch, state.task, batch_size)
        return agent.update(state.replace(key=key), batch, k_update)

    def chunk(states, data, num_steps):
        def body(carry, _):
            return jax.vmap(member_step, in_axes=(None, 0))(data, carry)

        states, infos = jax.lax.scan(body, states, None, length=num_steps, unroll=min(unroll, num_steps))
        return states, jax.tree.map(lambda x: x.mean(axis=0), infos)

    def split_chunk(states, data, num_steps):  # `chunk` on each device's own members
        # check_vma off: the Pallas kernels' output shapes carry no varying-axes type, which the check requires
        # (found compiling for two H100s offline); the members' chunks share nothing, so there is nothing to check
        members, whole = PartitionSpec(MEMBER_AXIS), PartitionSpec()
        return jax.shard_map(functools.partial(chunk, num_steps=num_steps), mesh=mesh,
                             in_specs=(members, whole), out_specs=members, check_vma=False)(states, data)

    donate = () if jax.default_backend() == 'cpu' else (0,)  # CPU cannot donate; avoid its warning
    return jax.jit(chunk if mesh is None else split_chunk, static_argnums=2, donate_argnums=donate,
                   compiler_options=compiler_options or None)


def chunk_plan(start: int, steps: int, log_interval: int, eval_interval: int) -> list[tuple[int, bool]]:
    """(chunk length, evaluate after) from `start`; boundaries depend only on step numbers, so a resumed
    run replays exactly the chunks of an uninterrupted one."""
    plan, step = [], start
    while step < steps:
        next_eval = min((step // eval_interval + 1) * eval_interval, steps)
        n = min(log_interval, next_eval - step)
        step += n
        plan.append((n, step == next_eval))
    return plan


def ogbench_score(successes_by_step: dict[int, np.ndarray], last: int = 3) -> np.ndarray:
    """OGBench/FQL score: mean success of the last `last` evaluations (per member)."""
    steps = sorted(successes_by_step)[-last:]
    return np.mean([successes_by_step[s] for s in steps], axis=0)


@functools.lru_cache(maxsize=None)
def build_agent(agent_config: VGFMConfig, obs_dim: int, action_dim: int) -> VGFM:
    return VGFM(agent_config, obs_dim, action_dim)


def save_json_atomic(path: str, obj) -> None:
    tmp = path + '.tmp'
    with open(tmp, 'w') as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)
