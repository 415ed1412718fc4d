"""OGBench's scripted plan oracles driven from observations, as a policy for closed-loop parity.

OGBench's `CubePlanOracle` plans from the env's `info` dict (effector pose, cube poses, the target cube's
goal). For cube tasks all of it is in the state observation (OGBench's compute_observation, unscaled here)
and the task's goals, so the same oracle code can drive OGBench's CPU env and the MJX port through the
identical observation -> action path: a policy for `CPUBackend.run` and `MJXBackend.run` alike.

For a task with several cubes the oracle moves one cube at a time: among the cubes not yet within
OGBench's 4 cm of their goals, the one with the lowest goal (so stacks are built bottom up), then the
lowest index. The oracle draws its keyframe jitter and plan noise from NumPy's global generator, as in
OGBench's data collection; `seed` seeds it.
"""

from __future__ import annotations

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

    def __init__(self, ref_env, goals: np.ndarray, episodes: int, noise: float = NOISE,
                 noise_smoothing: float = NOISE_SMOOTHING, seed: int = 0):
        """ref_env: an OGBench cube env (its action normalisation, arm bounds and control step);
        goals: (M, num_cubes, 3) goal positions of each member's task."""
        from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle

        self.goals = np.asarray(goals, np.float64)
        self.num_cubes = self.goals.shape[1]
        self.dt = float(ref_env.unwrapped._control_timestep)
        np.random.seed(seed)
        n = self.goals.shape[0] * episodes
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

    def __call__(self, obs, key=None) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        m, e = obs.shape[:2]
        flat = obs.reshape(m * e, -1)
        actions = np.zeros((m * e, 5))
        for i, (oracle, ob) in enumerate(zip(self.oracles, flat)):
            goals = self.goals[i // e]
            info = cube_info_from_obs(ob, self.num_cubes, self.step * self.dt)
            if not self.started[i] or oracle.done:
                self._plan(oracle, ob, info, goals)
                self.started[i] = True
            actions[i] = oracle.select_action(ob, info)
        self.step += 1
        return np.clip(actions, -1.0, 1.0).reshape(m, e, 5)
