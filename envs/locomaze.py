"""OGBench's locomotion singletask environments in MJX: antmaze-large/giant, humanoidmaze-medium/large and
antsoccer-arena (OGBench's MazeEnv / BallEnv over its AntEnv or HumanoidEnv).

The model is OGBench's own maze XML (the agent plus one static box per wall, and the ball for antsoccer),
recompiled with the changes listed in MJX_MODEL_CHANGES. MJX-JAX has no broad phase, so every limb is paired
with every wall (1,575 contact slots in antmaze-large). `max_geom_pairs` makes MJX keep, per
collision-function group and per world, only the K geom pairs whose bounding spheres are nearest. OGBench's
unused `init_qpos` numeric is deleted first: MJX reads its options as numeric_data[numeric id], so any numeric
after a 15-vector is misread (ogbench_env_spec.md, section 10.2).

Common to all: success is the agent's (antsoccer: the ball's) xy within 0.5 of the goal cell's centre,
evaluated 'pre' (on the state before the action), with termination on success, reward success - 1, and
OGBench's time limit (1000 steps; humanoidmaze 2000). The start xy is the task's start cell + U(+-1 m) per axis.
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
        (f'numeric max_geom_pairs = {MAX_GEOM_PAIRS}: per collision-function group '
         '(capsule-box, sphere-box, ...) only the K pairs with the nearest bounding spheres are collided, in each '
         'world and substep'),
        ("humanoid: its 34 sensors are deleted; the observation's one sensor value, torso_subtreelinvel, is MJX's "
         "subtree_linvel of the torso (sensors do not act on the dynamics; the acceleration-stage ones would cost "
         "an extra pass per substep)"),
    ),
    'warp': (
        "OGBench's unused 'init_qpos' numeric is deleted",
        ("humanoid: its sensors other than torso_subtreelinvel (the observation's one sensor value) are deleted; "
         "they do not act on the dynamics"),
    ),
}
# The sensor the humanoid's observation reads (impl='warp' keeps it; MuJoCo Warp has no mjx.subtree_vel).
HUMANOID_SENSOR = 'torso_subtreelinvel'


def recompile_for_mjx(xml_path: str, impl: str, max_geom_pairs: int | None = MAX_GEOM_PAIRS,
                      drop_sensors: bool = False, walls_collide: bool = True,
                      keep_sensors: tuple[str, ...] = ()) -> mujoco.MjModel:
    """OGBench's maze XML compiled again with the changes of MJX_MODEL_CHANGES[impl]; `drop_sensors` deletes
    the sensors not named in `keep_sensors`; `walls_collide=False` (the humanoid's reset test, run away from all
    walls) takes the walls out of collision detection."""
    if impl not in MJX_MODEL_CHANGES:
        raise ValueError(f"impl must be one of {list(MJX_MODEL_CHANGES)}, got {impl!r}")
    spec = mujoco.MjSpec.from_file(xml_path)
    for numeric in list(spec.numerics):
        if numeric.name == 'init_qpos':
            spec.delete(numeric)
    if drop_sensors:
        for sensor in list(spec.sensors):
            if sensor.name not in keep_sensors:
                spec.delete(sensor)
    if not walls_collide:
        for geom in spec.geoms:
            if geom.name.startswith('block_'):
                geom.contype = geom.conaffinity = 0
    if impl == 'jax' and max_geom_pairs is not None:
        spec.add_numeric(name='max_geom_pairs', data=[float(max_geom_pairs)])
    return spec.compile()


def _dtype():
    return jnp.zeros(()).dtype


class LocoMazeMjx(MjxEnv):
    """Shared maze machinery. Agents set `agent_reset` (joint noise) and `observation`, and may extend
    `physics_step`."""

    drop_sensors = False
    warp_sensors: tuple[str, ...] = ()  # sensors kept with impl='warp' when drop_sensors

    def __init__(self, env_id: str, impl: str = 'jax', success_timing: str = 'pre',
                 max_geom_pairs: int | None = None):
        if success_timing not in ('pre', 'post'):
            raise ValueError("success_timing must be 'pre' (OGBench >= 1.2) or 'post' (before 1.2)")
        self.env_id, self.impl, self.success_timing = env_id, impl, success_timing
        if impl == 'warp':
            from envs import physics_warp  # noqa: F401  (C MuJoCo's plane-capsule frame, before any Warp step)
        ref = make_ogbench_env(env_id)
        u = ref.unwrapped
        self.reference = ref
        self.max_episode_steps = ref.spec.max_episode_steps
        k = MAX_GEOM_PAIRS if max_geom_pairs is None else max_geom_pairs
        self.mj_model = recompile_for_mjx(u.fullpath, impl, k, drop_sensors=self.drop_sensors,
                                          keep_sensors=self.warp_sensors if impl == 'warp' else ())
        self.model = mjx.put_model(self.mj_model, impl=impl)
        self.n_substeps = int(u.frame_skip)
        self.task_id = int(u.cur_task_id)
        self.init_qpos, self.init_qvel = np.asarray(u.init_qpos), np.asarray(u.init_qvel)
        self.xy_noise = float(u._noise * u._maze_unit / 4)
        self.task_init_xy = self._task_xy(u, 'agent_init_ij' if 'agent_init_ij' in u.task_infos[0] else 'init_ij')
        self.task_goal_xy = self._task_xy(u, 'goal_ij')
        self.observation_size = int(ref.observation_space.shape[0])
        self.action_size = self.mj_model.nu

    @staticmethod
    def _task_xy(u, key):
        return np.asarray([u.ij_to_xy(t[key]) for t in u.task_infos], np.float64)

    def _noisy_xy(self, key, task_xy, task_index):
        xy = jnp.asarray(task_xy, _dtype())[task_index]
        return xy + jax.random.uniform(key, (2,), _dtype(), -self.xy_noise, self.xy_noise)

    # ------------------------------------------------------------------ agent hooks
    def agent_reset(self, key):
        """(qpos, qvel) of the agent's base reset (OGBench's reset_model), before the start xy is set."""
        raise NotImplementedError

    def observation(self, d):
        raise NotImplementedError

    def physics_step(self, d, action):
        """ctrl = action (MuJoCo clamps it to the ctrlrange), then the frame_skip physics steps."""
        d = d.replace(ctrl=jnp.asarray(action, d.qpos.dtype))
        return jax.lax.fori_loop(0, self.n_substeps, lambda _, x: mjx.step(self.model, x), d)

    def place(self, qpos, key, task_index):
        """The start xy (OGBench's set_xy after the second base reset)."""
        return qpos.at[:2].set(self._noisy_xy(key, self.task_init_xy, task_index))

    def success_xy(self, qpos):
        return qpos[:2]

    # ------------------------------------------------------------------ interface
    def reset(self, key: jax.Array) -> EnvState:
        return self.reset_task(key, self.task_id - 1)

    def reset_task(self, key: jax.Array, task_index) -> EnvState:
        k_agent, k_xy = jax.random.split(key)
        qpos, qvel = self.agent_reset(k_agent)
        qpos = self.place(qpos, k_xy, task_index)
        d = self._forward(self.blank_data().replace(qpos=qpos, qvel=qvel))
        extras = {'goal_xy': jnp.asarray(self.task_goal_xy, _dtype())[task_index]}
        return EnvState.initial(d, self.observation(d), extras)

    def _forward(self, d):
        """mj_forward (OGBench's set_state). MJX writes normalised quaternions back into qpos; C MuJoCo keeps
        qpos as set (the ant's reset leaves its quaternions unnormalised, and the observation shows them).
        Integration normalises them either way, so only the reset observation depends on this."""
        return mjx.forward(self.model, d).replace(qpos=d.qpos)

    def is_success(self, d, extras):
        return jnp.linalg.norm(self.success_xy(d.qpos) - extras['goal_xy']) <= GOAL_TOLERANCE

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        d, extras = state.data, state.extras
        pre = self.is_success(d, extras)
        d = self.physics_step(d, action)
        success = pre if self.success_timing == 'pre' else self.is_success(d, extras)
        step = state.step + 1
        return EnvState(data=d, obs=self.observation(d), reward=success.astype(d.qpos.dtype) - 1.0,
                        done=success | (step >= self.max_episode_steps), terminated=success, success=success,
                        step=step, extras=extras)

    # ------------------------------------------------------------------ parity helpers
    def reference_arrays(self, ref_env) -> dict:
        u = ref_env.unwrapped
        d = u.data
        return {'qpos': d.qpos.copy(), 'qvel': d.qvel.copy(), 'qacc_warmstart': d.qacc_warmstart.copy(),
                'time': np.asarray(d.time), 'goal_xy': np.asarray(u.cur_goal_xy, np.float64)}

    def state_from_arrays(self, a: dict) -> EnvState:
        dtype = _dtype()
        d = self.blank_data().replace(
            qpos=jnp.asarray(a['qpos'], dtype), qvel=jnp.asarray(a['qvel'], dtype),
            time=jnp.asarray(a['time'], dtype), qacc_warmstart=jnp.asarray(a['qacc_warmstart'], dtype))
        d = self._forward(d)
        return EnvState.initial(d, self.observation(d), {'goal_xy': jnp.asarray(a['goal_xy'], dtype)})

    def state_from_reference(self, ref_env) -> EnvState:
        return self.state_from_arrays(self.reference_arrays(ref_env))


class AntMazeMjx(LocoMazeMjx):
    """OGBench's AntEnv: observation concat(qpos, qvel); ctrl = action (MuJoCo clamps it to [-1, 1]), then 5
    RK4 steps of 0.02 s (Gymnasium's MujocoEnv)."""

    def __init__(self, env_id: str, **kwargs):
        super().__init__(env_id, **kwargs)
        self.reset_noise = float(self.reference.unwrapped._reset_noise_scale)

    def observation_blocks(self) -> dict[str, slice]:
        return {'torso_pos': slice(0, 3), 'torso_quat': slice(3, 7), 'joint_pos': slice(7, 15),
                'torso_linvel': slice(15, 18), 'torso_angvel': slice(18, 21), 'joint_vel': slice(21, 29)}

    def agent_reset(self, key):
        """qpos0 + U(+-0.1) on every entry (free-joint quaternions are left unnormalised), qvel 0.1 N(0, 1)."""
        k_q, k_v = jax.random.split(key)
        m, dtype = self.mj_model, _dtype()
        qpos = jnp.asarray(self.init_qpos, dtype) + jax.random.uniform(k_q, (m.nq,), dtype, -self.reset_noise,
                                                                       self.reset_noise)
        qvel = jnp.asarray(self.init_qvel, dtype) + self.reset_noise * jax.random.normal(k_v, (m.nv,), dtype)
        return qpos, qvel

    def observation(self, d):
        # qpos as integrated: C MuJoCo keeps the unnormalised quaternions of the reset in qpos
        return jnp.concatenate([d.qpos, d.qvel])


class AntSoccerMjx(AntMazeMjx):
    """OGBench's BallEnv: the ant and a free ball (qpos[15:22], qvel[14:20]); success when the *ball* is within
    0.5 of the goal. The ant's reset noise covers the ball's qpos and qvel too (OGBench's), then the ant and
    the ball are placed at their noisy start cells."""

    BALL_XY = slice(15, 17)

    def __init__(self, env_id: str, **kwargs):
        super().__init__(env_id, **kwargs)
        self.task_ball_xy = self._task_xy(self.reference.unwrapped, 'ball_init_ij')

    def observation_blocks(self) -> dict[str, slice]:
        return {'ant_pos': slice(0, 3), 'ant_quat': slice(3, 7), 'joint_pos': slice(7, 15),
                'ball_pos': slice(15, 18), 'ball_quat': slice(18, 22), 'ant_linvel': slice(22, 25),
                'ant_angvel': slice(25, 28), 'joint_vel': slice(28, 36), 'ball_linvel': slice(36, 39),
                'ball_angvel': slice(39, 42)}

    def place(self, qpos, key, task_index):
        k_ant, k_ball = jax.random.split(key)
        qpos = qpos.at[:2].set(self._noisy_xy(k_ant, self.task_init_xy, task_index))
        return qpos.at[self.BALL_XY].set(self._noisy_xy(k_ball, self.task_ball_xy, task_index))

    def success_xy(self, qpos):
        return qpos[self.BALL_XY]


class HumanoidMazeMjx(LocoMazeMjx):
    """OGBench's HumanoidEnv (dm_control's 21-motor humanoid): Euler with implicit joint damping, 5 steps of
    5 ms per control step (DMC-style stepping: positions, velocities and the subtree COM velocity of the
    observation are those of the new state). Reset: rejection-sampled until no contact, at xy = (0, 0)."""

    drop_sensors = True
    warp_sensors = (HUMANOID_SENSOR,)
    EXTREMITIES = ('left_hand', 'left_foot', 'right_hand', 'right_foot')
    MAX_RESET_TRIES = 64

    def __init__(self, env_id: str, **kwargs):
        super().__init__(env_id, **kwargs)
        m = self.mj_model
        self.torso, self.head = m.body('torso').id, m.body('head').id
        self.extremities = np.array([m.body(n).id for n in self.EXTREMITIES])
        self.hinge_range = np.asarray(m.jnt_range[1:], np.float64)  # joints 1.. are the hinges, in qpos order
        # The reset test runs at xy = (0, 0), 2 m or more from any wall: walls out, all limb pairs in. It is
        # collision detection only, in MJX-JAX for either impl (its contacts are per world, Warp's are not).
        check = recompile_for_mjx(self.reference.unwrapped.fullpath, 'jax', None, drop_sensors=True,
                                  walls_collide=False)
        self.reset_check_model = mjx.put_model(check, impl='jax')
        if self.impl == 'warp':
            sensor = m.sensor(HUMANOID_SENSOR)
            self.com_vel_sensor = slice(int(m.sensor_adr[sensor.id]), int(m.sensor_adr[sensor.id]) + 3)

    def observation_blocks(self) -> dict[str, slice]:
        return {'root_xy': slice(0, 2), 'joint_pos': slice(2, 23), 'head_height': slice(23, 24),
                'extremities': slice(24, 36), 'torso_vertical': slice(36, 39), 'com_vel': slice(39, 42),
                'root_vel': slice(42, 48), 'joint_vel': slice(48, 69)}

    def _sample_pose(self, key):
        """One candidate of OGBench's reset_model: quaternion normalise(U(0, 1)^4), hinges uniform over their
        ranges, qvel 0.1 N(0, 1); the root position stays at qpos0."""
        k_quat, k_vel, k_hinge = jax.random.split(key, 3)
        dtype = _dtype()
        quat = jax.random.uniform(k_quat, (4,), dtype)
        quat = quat / jnp.linalg.norm(quat)
        lo, hi = jnp.asarray(self.hinge_range[:, 0], dtype), jnp.asarray(self.hinge_range[:, 1], dtype)
        hinges = jax.random.uniform(k_hinge, lo.shape, dtype, lo, hi)
        qpos = jnp.asarray(self.init_qpos, dtype).at[3:7].set(quat).at[7:].set(hinges)
        qvel = 0.1 * jax.random.normal(k_vel, (self.mj_model.nv,), dtype)
        return qpos, qvel

    def _in_contact(self, qpos):
        m = self.reset_check_model
        d = mjx.kinematics(m, mjx.make_data(m).replace(qpos=qpos))
        d = mjx.collision(m, d)
        con = d._impl.contact
        return jnp.any(con.dist < con.includemargin)

    def agent_reset(self, key):
        """Rejection sampling as OGBench's, as a while_loop (acceptance about 73%)."""
        def cond(carry):
            _, _, _, contact, tries = carry
            return contact & (tries < self.MAX_RESET_TRIES)

        def body(carry):
            key, _, _, _, tries = carry
            key, k = jax.random.split(key)
            qpos, qvel = self._sample_pose(k)
            return key, qpos, qvel, self._in_contact(qpos), tries + 1

        key, k = jax.random.split(key)
        qpos, qvel = self._sample_pose(k)
        _, qpos, qvel, _, _ = jax.lax.while_loop(cond, body, (key, qpos, qvel, self._in_contact(qpos), 1))
        return qpos, qvel

    def observation(self, d):
        """OGBench's get_ob from a state whose kinematics and com velocities are current."""
        if self.impl == 'warp':
            com_vel = d.sensordata[self.com_vel_sensor]
        else:
            com_vel = mjx.subtree_vel(self.model, d)._impl.subtree_linvel[self.torso]  # = torso_subtreelinvel
        rot = d.xmat[self.torso]
        limbs = (d.xpos[self.extremities] - d.xpos[self.torso]) @ rot  # torso frame (row vector x R)
        return jnp.concatenate([d.qpos[:2], d.qpos[7:], d.xpos[self.head, 2:3], limbs.reshape(-1), rot[2],
                                com_vel, d.qvel])

    def physics_step(self, d, action):
        d = super().physics_step(d, action)
        # mj_step1 of OGBench's DMC-style step: kinematics and com velocities of the new state. MuJoCo Warp
        # has no separate com_vel: its forward (a superset; qacc_warmstart is left alone) also fills the sensor.
        m = self.model
        if self.impl == 'warp':
            return mjx.forward(m, d)
        return mjx.com_vel(m, mjx.com_pos(m, mjx.kinematics(m, d)))
