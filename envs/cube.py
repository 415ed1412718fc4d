"""cube-single-play / cube-double-play singletask environments in MJX (OGBench's CubeEnv, task mode)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import broadphase
from envs.interface import EnvState
from envs.manipspace import JAX_BROADPHASE_PAIRS, XYZ_CENTER, XYZ_SCALE, ManipSpaceMjx

GOAL_TOLERANCE = 0.04  # OGBench: a cube is at its goal within 4 cm


def yaw_of_quat(q):
    """OGBench's lie.SO3.compute_yaw_radians."""
    return jnp.arctan2(2 * (q[..., 0] * q[..., 3] + q[..., 1] * q[..., 2]), 1 - 2 * (q[..., 2] ** 2 + q[..., 3] ** 2))


def z_quat(yaw):
    """lie.SO3.from_z_radians(yaw).wxyz."""
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], axis=-1)


class CubeMjx(ManipSpaceMjx):
    def __init__(self, env_id: str, impl: str = 'jax', success_timing: str = 'pre',
                 jax_broadphase_pairs: int | None = JAX_BROADPHASE_PAIRS):
        super().__init__(env_id, impl, success_timing, jax_broadphase_pairs)
        u = self.reference.unwrapped
        self.num_cubes = int(u._num_cubes)
        self.num_subtasks = self.num_cubes
        self.task_id = int(u.cur_task_id)  # the singletask id fixes the task (no cube permutation)
        # All tasks of the dataset, so members evaluating different tasks share one vmap (reset_task).
        self.task_init_xyzs, self.task_goal_xyzs = self.cube_task_tables(u.task_infos)
        m = u._model
        self.cube_qpos = np.asarray([m.jnt_qposadr[m.joint(f'object_joint_{i}').id] for i in range(self.num_cubes)])
        self.target_mocap = np.asarray(u._cube_target_mocap_ids)
        self.observation_size = 19 + 9 * self.num_cubes

    @staticmethod
    def cube_task_tables(task_infos):
        """(init, goal) cube positions of every task, (tasks, cubes, 3) each."""
        return (np.stack([np.asarray(t['init_xyzs']) for t in task_infos]),
                np.stack([np.asarray(t['goal_xyzs']) for t in task_infos]))

    def cube_xyz(self, qpos):
        return jnp.stack([qpos[a:a + 3] for a in self.cube_qpos])

    def cube_quat(self, qpos):
        return jnp.stack([qpos[a + 3:a + 7] for a in self.cube_qpos])

    def task_successes(self, d, extras):
        return jnp.linalg.norm(self.cube_xyz(d.qpos) - extras['goal_xyzs'], axis=-1) <= GOAL_TOLERANCE

    def cube_obs(self, d):
        """Per cube: position (scaled, centred), quaternion, cos and sin of its yaw."""
        c = jnp.asarray(XYZ_CENTER, d.qpos.dtype)
        xyz, quat = self.cube_xyz(d.qpos), self.cube_quat(d.qpos)
        yaw = yaw_of_quat(quat)
        cubes = jnp.concatenate([(xyz - c) * XYZ_SCALE, quat, jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]], axis=1)
        return cubes.reshape(-1)

    def observation(self, d, extras):
        return jnp.concatenate([self.proprio_obs(d), self.cube_obs(d)])

    def reset(self, key: jax.Array) -> EnvState:
        return self.reset_task(key, self.task_id - 1)

    def reset_task(self, key: jax.Array, task_index) -> EnvState:
        """Reset into task `task_index` (0-based, may be traced). OGBench's task-mode reset: home arm, IK to a random pinch pose, cubes at the task's initial
        positions with U(+-1 cm) xy noise and a uniform yaw. (OGBench's goal-observation pass before it
        restores qpos/qvel and leaves only stale ctrl/cfrc_ext behind, which the first step overwrites.)"""
        qpos, goals = self.reset_arm_and_cubes(key, task_index)
        d = self.new_data(qpos)
        d = d.replace(mocap_pos=d.mocap_pos.at[self.target_mocap].set(goals))
        extras = {'goal_xyzs': goals, 'success': jnp.zeros((), bool)}  # OGBench forces _success False at reset
        return self.initial_state(d, extras)

    def reset_arm_and_cubes(self, key, task_index):
        """qpos with the arm at IK of a random pinch pose and the cubes at the task's initial positions with
        U(+-1 cm) xy noise and a uniform yaw; the task's cube goals."""
        dtype = jnp.zeros(()).dtype
        k_arm, k_xy, k_yaw = jax.random.split(key, 3)
        qpos = jnp.asarray(self.qpos0, dtype).at[self.arm_qpos].set(self.initialize_arm(k_arm, dtype))
        xy_noise = jax.random.uniform(k_xy, (self.num_cubes, 2), dtype, -0.01, 0.01)
        yaws = jax.random.uniform(k_yaw, (self.num_cubes,), dtype, 0.0, 2 * jnp.pi)
        xyz = jnp.asarray(self.task_init_xyzs, dtype)[task_index].at[:, :2].add(xy_noise)
        for i, adr in enumerate(self.cube_qpos):
            qpos = qpos.at[adr:adr + 3].set(xyz[i]).at[adr + 3:adr + 7].set(z_quat(yaws[i]))
        return qpos, jnp.asarray(self.task_goal_xyzs, dtype)[task_index]

    def initial_state(self, d, extras) -> EnvState:
        extras = dict(extras, broadphase_overflow=broadphase.broadphase_overflow(self.model, d))  # sticky: see step
        return EnvState.initial(d, self.observation(d, extras), extras)

    def reference_arrays(self, ref_env) -> dict:
        """The OGBench CPU env's current state as numpy arrays (stack several for `state_from_arrays`)."""
        u = ref_env.unwrapped
        d = u._data
        return {'qpos': d.qpos.copy(), 'qvel': d.qvel.copy(), 'ctrl': d.ctrl.copy(), 'act': d.act.copy(),
                'time': np.asarray(d.time), 'qacc_warmstart': d.qacc_warmstart.copy(), 'site_xpos': d.site_xpos.copy(),
                'site_xmat': d.site_xmat.copy(), 'cfrc_ext': d.cfrc_ext.copy(),
                'goal_xyzs': d.mocap_pos[self.target_mocap].copy(), 'success': np.asarray(bool(u._success))}

    def extras_from_arrays(self, a: dict) -> dict:
        dtype = jnp.zeros(()).dtype
        return {'goal_xyzs': jnp.asarray(a['goal_xyzs'], dtype), 'success': jnp.asarray(a['success'], bool)}

    def state_from_arrays(self, a: dict) -> EnvState:
        """An MJX state equal to a `reference_arrays` snapshot (qpos, qvel, ctrl, act, warm start, the stale
        site poses and contact forces MuJoCo leaves in mjData, cached success); pure, so it can be vmapped."""
        dtype = jnp.zeros(()).dtype
        extras = self.extras_from_arrays(a)
        d = self.new_data(jnp.asarray(a['qpos'], dtype), self.step_model(extras))
        d = d.replace(qvel=jnp.asarray(a['qvel'], dtype), ctrl=jnp.asarray(a['ctrl'], dtype),
                      act=jnp.asarray(a['act'], dtype), time=jnp.asarray(a['time'], dtype),
                      qacc_warmstart=jnp.asarray(a['qacc_warmstart'], dtype))
        d = d.replace(site_xpos=jnp.asarray(a['site_xpos'], dtype),
                      site_xmat=jnp.asarray(a['site_xmat'], dtype).reshape(d.site_xmat.shape))
        d = d.replace(_impl=d._impl.replace(cfrc_ext=jnp.asarray(a['cfrc_ext'], dtype)))  # stale, as in MuJoCo
        d = d.replace(mocap_pos=d.mocap_pos.at[self.target_mocap].set(extras['goal_xyzs']))
        return self.initial_state(d, extras)

    def state_from_reference(self, ref_env) -> EnvState:
        """An MJX state equal to the OGBench CPU env's current state, for one-step parity checks."""
        return self.state_from_arrays(self.reference_arrays(ref_env))
