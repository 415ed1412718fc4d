"""antmaze-large/giant-navigate singletask environments in MJX (OGBench's MazeEnv over its AntEnv).

The model is OGBench's own maze XML (the ant plus one static box per wall), recompiled with one change,
listed in MJX_MODEL_CHANGES: MJX-JAX has no broad phase, so every leg capsule is paired with every wall
(1,575 contact slots in antmaze-large). `max_geom_pairs` makes MJX keep, per collision-function group and
per world, only the K geom pairs whose bounding spheres are nearest. OGBench's unused `init_qpos` numeric
is deleted first: MJX reads its options as numeric_data[numeric id], so any numeric after a 15-vector is
misread (ogbench_env_spec.md, section 10.2).

Stepping is Gymnasium's MujocoEnv: ctrl = action (MuJoCo clamps it to [-1, 1]), 5 RK4 steps of 0.02 s.
Success is the torso xy within 0.5 of the goal cell's centre, evaluated 'pre' (on the state before the
action), with termination on success, reward success - 1, and a 1000-step time limit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import physics  # noqa: F401  (its MJX patches: C MuJoCo's plane-capsule contact frame)
from envs.interface import EnvState, MjxEnv
from envs.manipspace import make_ogbench_env

GOAL_TOLERANCE = 0.5
MAX_GEOM_PAIRS = 16

MJX_MODEL_CHANGES = {
    'jax': (
        "OGBench's unused 'init_qpos' numeric is deleted (it breaks MJX's reading of its options)",
        (f'numeric max_geom_pairs = {MAX_GEOM_PAIRS}: per collision-function group (capsule-box, sphere-box, '
         '...) only the K pairs with the nearest bounding spheres are collided, in each world and substep'),
    ),
    'warp': ("OGBench's unused 'init_qpos' numeric is deleted",),
}


def recompile_for_mjx(xml_path: str, impl: str, max_geom_pairs: int = MAX_GEOM_PAIRS) -> mujoco.MjModel:
    """OGBench's maze XML compiled again with the changes of MJX_MODEL_CHANGES[impl]."""
    if impl not in MJX_MODEL_CHANGES:
        raise ValueError(f"impl must be one of {list(MJX_MODEL_CHANGES)}, got {impl!r}")
    spec = mujoco.MjSpec.from_file(xml_path)
    for numeric in list(spec.numerics):
        if numeric.name == 'init_qpos':
            spec.delete(numeric)
    if impl == 'jax':
        spec.add_numeric(name='max_geom_pairs', data=[float(max_geom_pairs)])
    return spec.compile()


class AntMazeMjx(MjxEnv):
    def __init__(self, env_id: str, impl: str = 'jax', success_timing: str = 'pre',
                 max_geom_pairs: int = MAX_GEOM_PAIRS):
        if success_timing not in ('pre', 'post'):
            raise ValueError("success_timing must be 'pre' (OGBench >= 1.2) or 'post' (before 1.2)")
        self.env_id, self.impl, self.success_timing = env_id, impl, success_timing
        ref = make_ogbench_env(env_id)
        u = ref.unwrapped
        self.reference = ref
        self.max_episode_steps = ref.spec.max_episode_steps
        self.mj_model = recompile_for_mjx(u.fullpath, impl, max_geom_pairs)
        self.model = mjx.put_model(self.mj_model, impl=impl)
        self.n_substeps = int(u.frame_skip)
        self.task_id = int(u.cur_task_id)
        self.init_qpos, self.init_qvel = np.asarray(u.init_qpos), np.asarray(u.init_qvel)
        self.reset_noise = float(u._reset_noise_scale)
        self.xy_noise = float(u._noise * u._maze_unit / 4)
        self.task_init_xy = np.asarray([u.ij_to_xy(t['init_ij']) for t in u.task_infos], np.float64)
        self.task_goal_xy = np.asarray([u.ij_to_xy(t['goal_ij']) for t in u.task_infos], np.float64)
        self.observation_size = self.mj_model.nq + self.mj_model.nv
        self.action_size = self.mj_model.nu

    @staticmethod
    def observation_blocks() -> dict[str, slice]:
        return {'torso_pos': slice(0, 3), 'torso_quat': slice(3, 7), 'joint_pos': slice(7, 15),
                'torso_linvel': slice(15, 18), 'torso_angvel': slice(18, 21), 'joint_vel': slice(21, 29)}

    def observation(self, qpos, qvel):
        return jnp.concatenate([qpos, qvel])

    def reset(self, key: jax.Array) -> EnvState:
        return self.reset_task(key, self.task_id - 1)

    def reset_task(self, key: jax.Array, task_index) -> EnvState:
        """OGBench's reset: qpos0 + U(+-0.1) on every entry (the torso quaternion is left unnormalised),
        qvel 0.1 N(0, 1), then the torso xy at the task's start cell + U(+-1 m) per axis."""
        dtype = jnp.zeros(()).dtype
        k_q, k_v, k_xy = jax.random.split(key, 3)
        m = self.mj_model
        qpos = jnp.asarray(self.init_qpos, dtype) + jax.random.uniform(k_q, (m.nq,), dtype, -self.reset_noise,
                                                                       self.reset_noise)
        qvel = jnp.asarray(self.init_qvel, dtype) + self.reset_noise * jax.random.normal(k_v, (m.nv,), dtype)
        xy = jnp.asarray(self.task_init_xy, dtype)[task_index]
        qpos = qpos.at[:2].set(xy + jax.random.uniform(k_xy, (2,), dtype, -self.xy_noise, self.xy_noise))
        d = mjx.forward(self.model, mjx.make_data(self.model).replace(qpos=qpos, qvel=qvel))
        extras = {'goal_xy': jnp.asarray(self.task_goal_xy, dtype)[task_index]}
        # the observation is built from qpos as set: C MuJoCo keeps the unnormalised quaternion in qpos
        return EnvState.initial(d, self.observation(qpos, qvel), extras)

    def is_success(self, d, extras):
        return jnp.linalg.norm(d.qpos[:2] - extras['goal_xy']) <= GOAL_TOLERANCE

    def physics_step(self, d, action):
        """One control step of the physics: ctrl = action, 5 RK4 steps."""
        d = d.replace(ctrl=jnp.asarray(action, d.qpos.dtype))
        return jax.lax.fori_loop(0, self.n_substeps, lambda _, x: mjx.step(self.model, x), d)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        d, extras = state.data, state.extras
        pre = self.is_success(d, extras)
        d = self.physics_step(d, action)
        success = pre if self.success_timing == 'pre' else self.is_success(d, extras)
        step = state.step + 1
        return EnvState(data=d, obs=self.observation(d.qpos, d.qvel), reward=success.astype(d.qpos.dtype) - 1.0,
                        done=success | (step >= self.max_episode_steps), terminated=success, success=success,
                        step=step, extras=extras)

    # ------------------------------------------------------------------------------ parity helpers
    def reference_arrays(self, ref_env) -> dict:
        u = ref_env.unwrapped
        d = u.data
        return {'qpos': d.qpos.copy(), 'qvel': d.qvel.copy(), 'qacc_warmstart': d.qacc_warmstart.copy(),
                'time': np.asarray(d.time), 'goal_xy': np.asarray(u.cur_goal_xy, np.float64)}

    def state_from_arrays(self, a: dict) -> EnvState:
        dtype = jnp.zeros(()).dtype
        qpos, qvel = jnp.asarray(a['qpos'], dtype), jnp.asarray(a['qvel'], dtype)
        d = mjx.make_data(self.model).replace(qpos=qpos, qvel=qvel, time=jnp.asarray(a['time'], dtype),
                                              qacc_warmstart=jnp.asarray(a['qacc_warmstart'], dtype))
        d = mjx.forward(self.model, d)
        return EnvState.initial(d, self.observation(qpos, qvel), {'goal_xy': jnp.asarray(a['goal_xy'], dtype)})

    def state_from_reference(self, ref_env) -> EnvState:
        return self.state_from_arrays(self.reference_arrays(ref_env))
