"""OGBench's scripted plan oracles driven from observations, as a policy for closed-loop parity.

OGBench's `CubePlanOracle` plans from the env's `info` dict (effector pose, cube poses, the target cube's
goal). For cube tasks all of it is in the state observation (OGBench's compute_observation, unscaled here)
and the task's goals, so the same oracle code can drive OGBench's CPU env and the MJX port through the
identical observation -> action path: a policy for `CPUBackend.run` and `MJXBackend.run` alike.

For a task with several cubes the oracle moves one cube at a time: among the cubes not yet within
OGBench's 4 cm of their goals, the one with the lowest goal (so stacks are built bottom up), then the
lowest index. OGBench's oracles draw their keyframe jitter and plan noise from NumPy's global generator, as in
its data collection. Here every episode has its own stream, swapped into that generator around each of its
plans, so an episode's noise depends on its seeds alone: not on how many episodes run beside it, on the order
the backend steps them, or on what the env draws from the same generator. Given the same episode seeds, OGBench's
env and the port get the same noise.
"""

from __future__ import annotations

import contextlib

import numpy as np

from envs.cube import GOAL_TOLERANCE
from envs.manipspace import GRIPPER_SCALE, XYZ_CENTER, XYZ_SCALE

NOISE = 0.1  # OGBench's data-collection oracle settings
NOISE_SMOOTHING = 0.5


def cube_info_from_obs(ob: np.ndarray, num_cubes: int, time: float) -> dict:
    """The entries of OGBench's cube `info` the plan oracle reads, recovered from one state observation."""
    info = {
        'proprio/effector_pos': ob[12:15] / XYZ_SCALE + XYZ_CENTER,
        'proprio/effector_yaw': np.array([np.arctan2(ob[16], ob[15])]),
        'proprio/gripper_opening': np.array([ob[17] / GRIPPER_SCALE]),
        'time': np.array([time]),
    }
    for i in range(num_cubes):
        o = 19 + 9 * i
        info[f'privileged/block_{i}_pos'] = ob[o:o + 3] / XYZ_SCALE + XYZ_CENTER
        info[f'privileged/block_{i}_yaw'] = np.array([np.arctan2(ob[o + 8], ob[o + 7])])
    return info


class CubeOraclePolicy:
    """A batch of OGBench cube plan oracles, one per (member, episode), behind the host policy interface
    (obs (M, E, D), key) -> actions (M, E, 5). Every call is one control step of all episodes, starting at
    the reset (one instance per rollout)."""

    per_episode_state = True  # a backend must give every episode its own row from the reset on (no slot reuse)

    def __init__(self, ref_env, goals: np.ndarray, episodes: int, noise: float = NOISE,
                 noise_smoothing: float = NOISE_SMOOTHING, seed: int = 0, episode_seeds=None):
        """ref_env: an OGBench cube env (its action normalisation, arm bounds and control step);
        goals: (M, num_cubes, 3) goal positions of each member's task. Episode (m, e) draws its oracle noise from
        a stream seeded by (seed, episode_seeds[m, e]); without episode_seeds, by (seed, m * episodes + e)."""
        from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle

        self.goals = np.asarray(goals, np.float64)
        self.num_cubes = self.goals.shape[1]
        self.dt = float(ref_env.unwrapped._control_timestep)
        self.episodes = episodes
        n = self.goals.shape[0] * episodes
        ids = np.arange(n) if episode_seeds is None else np.asarray(episode_seeds).reshape(-1)
        if ids.shape != (n,) or (ids < 0).any():
            raise ValueError(f'episode_seeds must be {self.goals.shape[0]} x {episodes} non-negative integers, '
                             f'got shape {np.shape(episode_seeds)}')
        self.noise_states = [np.random.RandomState(np.random.MT19937(np.random.SeedSequence([seed, int(i)]))).get_state()
                             for i in ids]
        self.oracles = [CubePlanOracle(env=ref_env, noise=noise, noise_smoothing=noise_smoothing) for _ in range(n)]
        self.started = np.zeros(n, bool)
        self.step = 0

    def _target(self, info, goals) -> int | None:
        pos = np.stack([info[f'privileged/block_{i}_pos'] for i in range(self.num_cubes)])
        left = np.flatnonzero(np.linalg.norm(pos - goals, axis=1) > GOAL_TOLERANCE)
        if left.size == 0:
            return None
        return int(left[np.lexsort((left, goals[left, 2]))][0])

    def _plan(self, oracle, ob, info, goals) -> None:
        block = self._target(info, goals)
        if block is None:  # every cube is at its goal: keep following the finished plan (it holds still)
            return
        info = dict(info, **{'privileged/target_block': block, 'privileged/target_block_pos': goals[block],
                             'privileged/target_block_yaw': np.zeros(1)})  # cubes are 4-fold symmetric
        oracle.reset(ob, info)

    @contextlib.contextmanager
    def episode_noise(self, i: int):
        """NumPy's global generator holds episode i's noise stream inside the block; outside it, what it held."""
        outside = np.random.get_state()
        np.random.set_state(self.noise_states[i])
        try:
            yield
        finally:
            self.noise_states[i] = np.random.get_state()
            np.random.set_state(outside)

    def _replan(self, i: int, ob: np.ndarray, info: dict) -> None:
        """Start episode i's next plan (at its reset and whenever its plan has ended)."""
        self._plan(self.oracles[i], ob, info, self.goals[i // self.episodes])

    def __call__(self, obs, key=None) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        m, e = obs.shape[:2]
        flat = obs.reshape(m * e, -1)
        actions = np.zeros((m * e, 5))
        for i, ob in enumerate(flat):
            info = cube_info_from_obs(ob, self.num_cubes, self.step * self.dt)
            if not self.started[i] or self.oracles[i].done:
                with self.episode_noise(i):  # OGBench's oracles draw only when they plan
                    self._replan(i, ob, info)
                self.started[i] = True
            actions[i] = self.oracles[i].select_action(ob, info)
        self.step += 1
        return np.clip(actions, -1.0, 1.0).reshape(m, e, 5)


# ------------------------------------------------------------------------------------------------- scene
DRAWER_OPEN_ENOUGH = -0.12  # drawer q (0 closed, -0.16 open) at which a cube fits through its opening


class SceneObjects:
    """Where the scene's buttons, drawer handle and window handle are, as functions of their slide joints,
    read once from OGBench's compiled model (rigid slides: site position = position at q = 0 + axis * q)."""

    def __init__(self, ref_env):
        import mujoco

        u = ref_env.unwrapped
        m = u._model
        d = mujoco.MjData(m)
        qadr = {n: int(m.jnt_qposadr[m.joint(n).id]) for n in
                ('buttonbox_joint_0', 'buttonbox_joint_1', 'drawer_slide', 'window_slide')}
        sites = {'buttonbox_joint_0': u._button_site_ids[0], 'buttonbox_joint_1': u._button_site_ids[1],
                 'drawer_slide': u._drawer_site_id, 'window_slide': u._window_site_id}
        self.origin, self.axis, self.yaw = {}, {}, {}
        for joint, site in sites.items():
            d.qpos[:] = m.qpos0
            mujoco.mj_kinematics(m, d)
            p0, mat = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()
            d.qpos[qadr[joint]] = 0.1
            mujoco.mj_kinematics(m, d)
            self.origin[joint], self.axis[joint] = p0, (d.site_xpos[site] - p0) / 0.1
            self.yaw[joint] = float(np.arctan2(mat[1, 0], mat[0, 0]))  # lie.SO3.compute_yaw_radians

    def site(self, joint: str, q: float) -> np.ndarray:
        return self.origin[joint] + self.axis[joint] * q


def scene_state_from_obs(ob: np.ndarray) -> dict:
    """Button states and the drawer and window joints from a scene state observation (OGBench's scalers)."""
    return {'buttons': np.array([int(np.argmax(ob[28:30])), int(np.argmax(ob[32:34]))]),
            'button_q': np.array([ob[30], ob[34]]) / 120.0, 'drawer': ob[36] / 18.0, 'window': ob[38] / 15.0}


class SceneOraclePolicy(CubeOraclePolicy):
    """OGBench's four scene plan oracles (cube, button, drawer, window) sequenced towards a task's goal, from
    observations, for closed-loop parity on scene. OGBench collects its scene data with these oracles on random
    single targets; a task needs a sequence, which this chooses afresh whenever the current plan ends:

    1. the cube, if it is not within 4 cm of its goal. A goal (or a cube) in the drawer first needs the drawer
       open, which needs it unlocked (button 0 state 1); the cube is then placed where its goal will be once
       the drawer reaches its goal position;
    2. the drawer, then the window, to their goal positions, each after pressing its button if it is locked;
    3. the buttons whose states differ from the goal's.

    Each plan is an OGBench oracle's unchanged keyframes, times, noise and random final effector pose."""

    def __init__(self, ref_env, goals: dict, episodes: int, noise: float = NOISE,
                 noise_smoothing: float = NOISE_SMOOTHING, seed: int = 0, episode_seeds=None):
        """goals: per member, 'xyzs' (M, 1, 3), 'buttons' (M, 2), 'drawer' (M,), 'window' (M,)."""
        from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
        from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
        from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

        super().__init__(ref_env, goals['xyzs'], episodes, noise, noise_smoothing, seed, episode_seeds)
        self.scene_goals = {k: np.asarray(v) for k, v in goals.items()}
        self.objects = SceneObjects(ref_env)
        kw = {'env': ref_env, 'noise': noise, 'noise_smoothing': noise_smoothing}
        self.cube_oracles = self.oracles
        self.oracles = list(self.cube_oracles)  # the plan each episode follows now
        self.others = [{'button': ButtonPlanOracle(**kw), 'drawer': DrawerPlanOracle(**kw),
                        'window': WindowPlanOracle(**kw)} for _ in self.cube_oracles]
        self.subtasks = [[] for _ in self.cube_oracles]  # the subtasks each episode planned, in order

    def next_subtask(self, ob: np.ndarray, member: int) -> tuple[str, int | float | np.ndarray] | None:
        """The next subtask towards member's goal, as (kind, target), or None once everything is at its goal."""
        g = {k: v[member] for k, v in self.scene_goals.items()}
        s = scene_state_from_obs(ob)
        cube = ob[19:22] / XYZ_SCALE + XYZ_CENTER
        goal = g['xyzs'][0]
        goal_in_drawer = self.in_drawer(goal, g['drawer'])
        if goal_in_drawer:  # where the goal is now: it moves with the drawer
            goal = goal + self.objects.axis['drawer_slide'] * (s['drawer'] - g['drawer'])
        if np.linalg.norm(cube - goal) > GOAL_TOLERANCE:
            if (goal_in_drawer or self.in_drawer(cube, s['drawer'])) and s['drawer'] > DRAWER_OPEN_ENOUGH:
                return ('button', 0) if s['buttons'][0] == 0 else ('drawer', -0.16)
            return 'cube', goal
        for i, (joint, q) in enumerate((('drawer', s['drawer']), ('window', s['window']))):
            if abs(q - g[joint]) > GOAL_TOLERANCE / 2:  # aim well inside the success band
                return ('button', i) if s['buttons'][i] == 0 else (joint, float(g[joint]))
        for i in range(2):
            if s['buttons'][i] != g['buttons'][i]:
                return 'button', i
        return None

    def in_drawer(self, pos: np.ndarray, drawer_q: float) -> bool:
        """OGBench's SceneEnv._is_in_drawer, with the drawer at drawer_q."""
        y = self.objects.site('drawer_slide', drawer_q)[1]
        return bool(np.all(np.array([0.21, y - 0.27, 0.0]) <= pos) and np.all(pos <= np.array([0.45, y - 0.07, 0.15])))

    def _replan(self, i: int, ob: np.ndarray, info: dict) -> None:
        member = i // self.episodes
        sub = self.next_subtask(ob, member)
        if sub is None:  # done: keep following the finished plan (it holds still)
            return
        kind, target = sub
        self.subtasks[i].append(kind if kind != 'button' else f'button{target}')
        s = scene_state_from_obs(ob)
        o = self.objects
        if kind == 'cube':
            info = dict(info, **{'privileged/target_block': 0, 'privileged/target_block_pos': target,
                                 'privileged/target_block_yaw': np.zeros(1)})
            oracle = self.cube_oracles[i]
        elif kind == 'button':
            joint = f'buttonbox_joint_{target}'
            info = dict(info, **{'privileged/target_button_top_pos': o.site(joint, s['button_q'][target])})
            oracle = self.others[i]['button']
        else:
            joint = f'{kind}_slide'
            info = dict(info, **{f'privileged/{kind}_handle_pos': o.site(joint, s[kind]),
                                 f'privileged/{kind}_handle_yaw': np.array([o.yaw[joint]]),
                                 f'privileged/target_{kind}_handle_pos': o.site(joint, target)})
            oracle = self.others[i][kind]
        oracle.reset(ob, info)
        self.oracles[i] = oracle


def task_goals(port, task_index: int):
    """One task's (0-based) goals for one member, as the oracle policies take them: the cube goals (1, cubes, 3)
    of a cube port, a dict of cube, button, drawer and window goals for scene."""
    t = slice(task_index, task_index + 1)
    goals = port.task_goal_xyzs[t]
    if not hasattr(port, 'task_goal_buttons'):
        return goals
    return {'xyzs': goals, 'buttons': port.task_goal_buttons[t], 'drawer': port.task_goal_drawer[t],
            'window': port.task_goal_window[t]}


def oracle_policy(ref_env, goals, episodes: int, **kw):
    """CubeOraclePolicy, or SceneOraclePolicy for scene's goals (a dict, see `task_goals`)."""
    return (SceneOraclePolicy if isinstance(goals, dict) else CubeOraclePolicy)(ref_env, goals, episodes, **kw)


def task_oracle(port, task_index: int, episodes: int, noise: float = NOISE, seed: int = 0):
    """The plan-oracle policy for `episodes` episodes of one task (0-based) of a cube or scene port."""
    return oracle_policy(port.reference, task_goals(port, task_index), episodes, noise=noise, seed=seed)


def run_oracle_episodes(port, start_seeds, noise: float = NOISE, seed: int = 0, edits=(), after_step=None,
                        substep_callback=None):
    """One episode per start seed of OGBench's own env for the port's task (C MuJoCo; with the envs.model_edits
    `edits` applied after its first reset), driven by the task's plan oracle. `after_step(i, env)` is called
    after each step of episode i, `substep_callback(m, d)` in every physics substep of the steps (MuJoCo's
    mjcb_control, after collision detection). Returns (success, length) arrays."""
    import mujoco

    from envs import model_edits
    from envs.manipspace import make_ogbench_env

    envs = [make_ogbench_env(port.env_id) for _ in start_seeds]
    obs = []
    for e, s in zip(envs, start_seeds):
        if edits:
            model_edits.apply(e.unwrapped._model, tuple(edits))
        obs.append(e.reset(seed=int(s))[0])
    n = len(envs)
    policy = task_oracle(port, port.task_id - 1, n, noise=noise, seed=seed)
    active, success, length = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, int)
    obs = np.stack(obs)
    mujoco.set_mjcb_control(substep_callback)
    try:
        while active.any():
            actions = policy(obs[None])[0]
            for i in np.flatnonzero(active):
                ob, _, terminated, truncated, info = envs[i].step(actions[i])
                obs[i], length[i], success[i] = ob, length[i] + 1, success[i] or info['success']
                active[i] = not (terminated or truncated)
                if after_step is not None:
                    after_step(i, envs[i])
    finally:
        mujoco.set_mjcb_control(None)
    return success, length
