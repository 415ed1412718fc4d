"""scene-play singletask environments in MJX (OGBench's SceneEnv, task mode): a cube, two buttons that lock
and unlock a drawer and a window.

OGBench keeps the button states outside MuJoCo and locks a joint by setting its damping in the *model*
(1e6 locked, 2.0 free). Here the button states are env state (`extras['button_states']`) and each
environment steps with its own `dof_damping` (`step_model`), so a vmapped batch holds different locks.
The toggle is OGBench's edge trigger, evaluated once per control step: a button flips when its joint was
above -0.02 before the 25 substeps and is at or below -0.02 after them. After the physics OGBench calls
mj_forward (in `_apply_button_states`), so scene observations carry a fresh effector pose, unlike cube's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs.cube import GOAL_TOLERANCE, CubeMjx, z_quat
from envs.manipspace import JAX_BROADPHASE_PAIRS
from envs.interface import EnvState

LOCKED_DAMPING, FREE_DAMPING = 1e6, 2.0  # OGBench's _apply_button_states
PRESS_THRESHOLD = -0.02  # a button toggles when its joint crosses this downwards within one control step
BUTTON_SCALE, DRAWER_SCALE, WINDOW_SCALE = 120.0, 18.0, 15.0
DRAWER_RANGE, WINDOW_RANGE = (-0.16, 0.0), (0.0, 0.2)
UNSTABLE_MARGIN = 0.2  # task mode: a cube this far outside the workspace is teleported (OGBench's post_step)


def toggle_buttons(before, after, states):
    """OGBench's edge trigger: a button flips when its joint goes from above PRESS_THRESHOLD (before the
    control step's substeps) to at or below it (after them)."""
    pressed = (before > PRESS_THRESHOLD) & (after <= PRESS_THRESHOLD)
    return jnp.where(pressed, 1 - states, states)


def lock_damping(states):
    """Damping of the joint each button locks (drawer, window): locked while the button's state is 0."""
    return jnp.where(states == 0, LOCKED_DAMPING, FREE_DAMPING)


class SceneMjx(CubeMjx):
    num_buttons = 2

    def __init__(self, env_id: str, impl: str = 'jax', success_timing: str = 'pre',
                 jax_broadphase_pairs: int | None = JAX_BROADPHASE_PAIRS):
        super().__init__(env_id, impl, success_timing, jax_broadphase_pairs)
        u = self.reference.unwrapped
        m = u._model
        self.num_subtasks = 5  # cube, two buttons, drawer, window
        self.button_qpos = np.asarray([m.jnt_qposadr[m.joint(f'buttonbox_joint_{i}').id] for i in range(2)])
        self.button_dofs = np.asarray([m.jnt_dofadr[m.joint(f'buttonbox_joint_{i}').id] for i in range(2)])
        self.drawer_qpos, self.window_qpos = (int(m.jnt_qposadr[m.joint(n).id]) for n in ('drawer_slide', 'window_slide'))
        self.drawer_dof, self.window_dof = (int(m.jnt_dofadr[m.joint(n).id]) for n in ('drawer_slide', 'window_slide'))
        self.cube_dofs = np.asarray([m.jnt_dofadr[m.joint(f'object_joint_{i}').id] for i in range(self.num_cubes)])
        self.object_sampling_bounds = np.asarray(u._object_sampling_bounds)
        tasks = u.task_infos
        self.task_init_buttons = np.stack([t['init']['button_states'] for t in tasks]).astype(np.int32)
        self.task_goal_buttons = np.stack([t['goal']['button_states'] for t in tasks]).astype(np.int32)
        self.task_init_drawer = np.asarray([t['init']['drawer_pos'] for t in tasks])
        self.task_goal_drawer = np.asarray([t['goal']['drawer_pos'] for t in tasks])
        self.task_init_window = np.asarray([t['init']['window_pos'] for t in tasks])
        self.task_goal_window = np.asarray([t['goal']['window_pos'] for t in tasks])
        self.observation_size = 19 + 9 * self.num_cubes + 4 * self.num_buttons + 4

    @staticmethod
    def cube_task_tables(task_infos):
        return (np.stack([np.asarray(t['init']['block_xyzs']) for t in task_infos]),
                np.stack([np.asarray(t['goal']['block_xyzs']) for t in task_infos]))

    # ------------------------------------------------------------------------------ locks, buttons
    def step_model(self, extras):
        """The model with the drawer and window damping of the current button states (button 0 locks the
        drawer, button 1 the window)."""
        damping = lock_damping(extras['button_states']).astype(self.model.dof_damping.dtype)
        dof_damping = jnp.asarray(self.model.dof_damping).at[jnp.array([self.drawer_dof, self.window_dof])].set(damping)
        return self.model.replace(dof_damping=dof_damping)

    def _stabilise(self, d, key):
        """OGBench's task-mode guard: a cube outside the workspace by 0.2 is teleported to a random pose on
        the table with zero velocity."""
        lo, hi = (jnp.asarray(b, d.qpos.dtype) for b in self.workspace_bounds)
        xyz = self.cube_xyz(d.qpos)
        unhealthy = jnp.any((xyz <= lo - UNSTABLE_MARGIN) | (xyz >= hi + UNSTABLE_MARGIN))
        k_xy, k_yaw = jax.random.split(key)
        blo, bhi = (jnp.asarray(b, d.qpos.dtype) for b in self.object_sampling_bounds)
        xy = jax.random.uniform(k_xy, (self.num_cubes, 2), d.qpos.dtype, blo, bhi)
        yaw = jax.random.uniform(k_yaw, (self.num_cubes,), d.qpos.dtype, 0.0, 2 * jnp.pi)
        qpos, qvel = d.qpos, d.qvel
        for i, (adr, dof) in enumerate(zip(self.cube_qpos, self.cube_dofs)):
            qpos = qpos.at[adr:adr + 3].set(jnp.stack([xy[i, 0], xy[i, 1], jnp.asarray(0.02, qpos.dtype)]))
            qpos = qpos.at[adr + 3:adr + 7].set(z_quat(yaw[i]))
            qvel = qvel.at[dof:dof + 6].set(0.0)
        return d.replace(qpos=jnp.where(unhealthy, qpos, d.qpos), qvel=jnp.where(unhealthy, qvel, d.qvel))

    def post_physics(self, prev, d, extras):
        """OGBench's post_step: instability guard, button toggles, locks, then mj_forward (fresh kinematics;
        MuJoCo's forward leaves the contact forces of mj_rnePostConstraint and the warm start as they are)."""
        key, k_stab = jax.random.split(extras['key'])
        d = self._stabilise(d, k_stab)
        states = toggle_buttons(prev.qpos[self.button_qpos], d.qpos[self.button_qpos], extras['button_states'])
        extras = dict(extras, button_states=states, key=key)
        fresh = mjx.forward(self.step_model(extras), d)
        d = fresh.replace(qacc_warmstart=d.qacc_warmstart, _impl=fresh._impl.replace(cfrc_ext=d._impl.cfrc_ext))
        return d, extras

    # --------------------------------------------------------------------------- success, observation
    def task_successes(self, d, extras):
        cube_ok = jnp.linalg.norm(self.cube_xyz(d.qpos) - extras['goal_xyzs'], axis=-1) <= GOAL_TOLERANCE
        button_ok = extras['button_states'] == extras['goal_buttons']
        drawer_ok = jnp.abs(d.qpos[self.drawer_qpos] - extras['goal_drawer']) <= GOAL_TOLERANCE
        window_ok = jnp.abs(d.qpos[self.window_qpos] - extras['goal_window']) <= GOAL_TOLERANCE
        return jnp.concatenate([cube_ok, button_ok, drawer_ok[None], window_ok[None]])

    def observation(self, d, extras):
        buttons = []
        for i in range(self.num_buttons):
            buttons += [jax.nn.one_hot(extras['button_states'][i], 2, dtype=d.qpos.dtype),
                        d.qpos[self.button_qpos[i]][None] * BUTTON_SCALE, d.qvel[self.button_dofs[i]][None]]
        return jnp.concatenate([self.proprio_obs(d), self.cube_obs(d), *buttons,
                                jnp.stack([d.qpos[self.drawer_qpos] * DRAWER_SCALE, d.qvel[self.drawer_dof],
                                           d.qpos[self.window_qpos] * WINDOW_SCALE, d.qvel[self.window_dof]])])

    # ------------------------------------------------------------------------------------- reset
    def reset_task(self, key: jax.Array, task_index) -> EnvState:
        """OGBench's task-mode reset: arm and cube as in cube (§6.5 of the spec), button states set to the
        task's, drawer and window at the task's positions with U(+-1 cm) noise, clipped to their ranges."""
        k_cube, k_drawer, k_window, k_state = jax.random.split(key, 4)
        qpos, goals = self.reset_arm_and_cubes(k_cube, task_index)
        dtype = qpos.dtype
        drawer = jnp.asarray(self.task_init_drawer, dtype)[task_index] + jax.random.uniform(k_drawer, (), dtype, -0.01, 0.01)
        window = jnp.asarray(self.task_init_window, dtype)[task_index] + jax.random.uniform(k_window, (), dtype, -0.01, 0.01)
        qpos = qpos.at[self.drawer_qpos].set(jnp.clip(drawer, *DRAWER_RANGE))
        qpos = qpos.at[self.window_qpos].set(jnp.clip(window, *WINDOW_RANGE))
        extras = {'goal_xyzs': goals, 'success': jnp.zeros((), bool),  # OGBench forces _success False at reset
                  'button_states': jnp.asarray(self.task_init_buttons)[task_index],
                  'goal_buttons': jnp.asarray(self.task_goal_buttons)[task_index],
                  'goal_drawer': jnp.asarray(self.task_goal_drawer, dtype)[task_index],
                  'goal_window': jnp.asarray(self.task_goal_window, dtype)[task_index], 'key': k_state}
        d = self.new_data(qpos, self.step_model(extras))
        d = d.replace(mocap_pos=d.mocap_pos.at[self.target_mocap].set(goals))
        return self.initial_state(d, extras)

    # ------------------------------------------------------------------------------ parity helpers
    def reference_arrays(self, ref_env) -> dict:
        u = ref_env.unwrapped
        return dict(super().reference_arrays(ref_env), button_states=np.asarray(u._cur_button_states, np.int32),
                    goal_buttons=np.asarray(u._target_button_states, np.int32),
                    goal_drawer=np.asarray(u._target_drawer_pos), goal_window=np.asarray(u._target_window_pos))

    def extras_from_arrays(self, a: dict) -> dict:
        dtype = jnp.zeros(()).dtype
        return dict(super().extras_from_arrays(a), button_states=jnp.asarray(a['button_states'], jnp.int32),
                    goal_buttons=jnp.asarray(a['goal_buttons'], jnp.int32),
                    goal_drawer=jnp.asarray(a['goal_drawer'], dtype), goal_window=jnp.asarray(a['goal_window'], dtype),
                    key=jax.random.PRNGKey(0))  # only the rare instability teleport draws from it
