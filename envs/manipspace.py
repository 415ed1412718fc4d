"""Shared machinery of OGBench's manipulation environments (UR5e + Robotiq 2F-85) inside MJX.

The MuJoCo model is OGBench's own: the CPU environment is built once, reset (which compiles it and applies
OGBench's actuator gain edits), and its `MjModel` is uploaded to MJX. The only changes are those MJX needs,
all made in `prepare_model` (listed in MJX_MODEL_CHANGES) and covered by the parity figures in docs/parity.md.
"""

from __future__ import annotations

import copy
import itertools
import os
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import broadphase, model_edits, physics
from envs.controllers import DiffIK, quat_mul, yaw_of_mat
from envs.interface import EnvState, MjxEnv

XYZ_CENTER = np.array([0.425, 0.0, 0.0])
XYZ_SCALE = 10.0
GRIPPER_SCALE = 3.0
ACTION_SCALE = np.array([0.05, 0.05, 0.05, 0.3, 1.0])  # OGBench's unnormalisation of the relative action

# Box broad phase (envs.broadphase): pairs collided per collision-function group. In oracle episodes of scene at most
# 9 box pairs and 8 capsule-box pairs were within reach at once (docs/parity.md, finding 65)
JAX_BROADPHASE_PAIRS = 32

# What the JAX backend (impl='jax') needs changed in OGBench's model (the first two are envs.model_edits, which
# OGBench's CPU envs can take too). impl='warp' uses the model unchanged.
MJX_MODEL_CHANGES = {
    'jax': (
        'every colliding cylinder (r, half-length h) becomes a box of half-sizes (r, r, h): MJX-JAX has no '
        'cylinder-mesh/cylinder-box collisions; the box keeps the axial extent and the flat ends. These are the '
        "UR5e wrist_3 'eef_collision' (all manipulation envs) and, in scene, the button rods and caps and the "
        'window-handle discs',
        'the Robotiq 2F-85 mesh geoms (base_mount, base, drivers, couplers, spring links, followers) become two '
        'boxes each (the link\'s visual geom is the second) that contain the hull slab by slab, the fingertips\' '
        '(four each) aligned with their pads, covering only the hull outside the pads and turned to follow its '
        'taper, colliding only with what lies outside the robot (convex-mesh collisions '
        'dominate MJX cost; the pads are boxes already). Turning them off made cube-double task 4 easier than in '
        'OGBench, and one bounding box per link failed scene tasks 4 and 5 (docs/parity.md findings 30, 31, 33, 34, 50)',
        'body pairs of fixtures (bodies that are static or move only on limited slide joints: scene\'s drawer, '
        'window and buttons) whose geoms cannot touch anywhere in their joint ranges (kept more than 1 cm apart '
        'over a grid of slide positions 2 cm past each limit) are excluded from collision detection: MJX-JAX has '
        'no broad phase, so every remaining pair costs a contact slot each substep; C MuJoCo never finds '
        'contacts between them',
        f'a box broad phase (envs.broadphase; `jax_broadphase_pairs`, default {JAX_BROADPHASE_PAIRS}): per '
        'collision-function group only the K pairs nearest by their bounding boxes are collided; a substep with '
        'more than K pairs within reach is flagged and stops evaluation and parity, so no pair that can touch '
        'is left out',
    ),
    'warp': (),
}
FIXTURE_SLACK = 0.02  # m beyond each slide range: joint limits are soft, so a pushed fixture can overshoot them
FIXTURE_CLEARANCE = 0.01  # m of gap required beyond the geoms' margins and the sampling bound
FIXTURE_GRID = 0.004  # m between sampled joint positions


def make_ogbench_env(env_id: str, **kwargs):
    warnings.filterwarnings('ignore')
    os.environ.setdefault('MUJOCO_GL', 'egl')
    import ogbench

    env = ogbench.make_env_and_datasets(env_id, env_only=True, **kwargs)
    env.reset(seed=0)  # compiles the model and applies OGBench's post-compilation edits
    return env


def prepare_model(model: mujoco.MjModel, impl: str) -> mujoco.MjModel:
    """A copy of OGBench's compiled model with the changes of MJX_MODEL_CHANGES[impl]."""
    if impl not in MJX_MODEL_CHANGES:
        raise ValueError(f"impl must be one of {list(MJX_MODEL_CHANGES)}, got {impl!r}")
    m = copy.deepcopy(model)
    if impl == 'jax':
        model_edits.apply(m)
    return m


def fixture_joints(m: mujoco.MjModel, body: int) -> list[int] | None:
    """The joints that move a fixture (a body that is static or moves only on limited slide joints: scene's
    drawer, window and buttons), [] for a static body, None for anything else (arm, gripper, free objects)."""
    joints = []
    while m.body_weldid[body] != 0:
        for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_SLIDE or not m.jnt_limited[j]:
                return None
            joints.append(j)
        body = m.body_parentid[body]
    return joints


def fixture_gap(m: mujoco.MjModel, geoms1, geoms2, joints) -> float:
    """A lower bound on the distance between any geom of `geoms1` and any of `geoms2`, less their margins, over
    all positions of the slide `joints` within their ranges widened by FIXTURE_SLACK.

    The positions are sampled on a grid of at most FIXTURE_GRID spacing. A slide moves a body by the distance
    it slides, and the signed distance of two convex geoms changes by at most the distance they move relative
    to each other, so the minimum over the grid, less the sum of the half spacings, bounds the minimum over the
    whole range from below."""
    grids = []
    for j in joints:
        lo, hi = m.jnt_range[j, 0] - FIXTURE_SLACK, m.jnt_range[j, 1] + FIXTURE_SLACK
        grids.append(np.linspace(lo, hi, int(np.ceil((hi - lo) / FIXTURE_GRID)) + 1))
    cell = sum((g[1] - g[0]) / 2 for g in grids)  # the slides' axes need not be orthogonal
    d = mujoco.MjData(m)
    gap = np.inf
    for values in itertools.product(*grids):
        d.qpos[:] = m.qpos0
        d.qpos[m.jnt_qposadr[joints]] = values
        mujoco.mj_kinematics(m, d)
        for g1, g2 in itertools.product(geoms1, geoms2):
            margin = max(m.geom_margin[g1], m.geom_margin[g2])
            gap = min(gap, mujoco.mj_geomDistance(m, d, g1, g2, 1.0, None) - margin)
            if gap - cell <= FIXTURE_CLEARANCE:
                return gap - cell  # close enough to touch: no need to look further
    return gap - cell


def unreachable_fixture_pairs(m: mujoco.MjModel) -> list[tuple[int, int]]:
    """Body pairs of fixtures none of whose colliding geoms come within FIXTURE_CLEARANCE of each other anywhere
    in their joint ranges (fixture_gap), so that C MuJoCo can never find a contact between them."""
    collides = (m.geom_contype | m.geom_conaffinity) > 0
    geoms = {b: [g for g in range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b]) if collides[g]]
             for b in range(m.nbody)}
    joints = {b: fixture_joints(m, b) for b in range(m.nbody) if geoms[b]}
    fixtures = [b for b, js in joints.items() if js is not None]
    out = []
    for i, b1 in enumerate(fixtures):
        for b2 in fixtures[i + 1:]:
            if m.body_weldid[b1] == m.body_weldid[b2]:
                continue  # filtered by MuJoCo already
            moving = sorted(set(joints[b1]) | set(joints[b2]))
            if len(moving) > 2:
                continue  # the grid grows as the product of the ranges; no OGBench fixture pair needs this
            if fixture_gap(m, geoms[b1], geoms[b2], moving) > FIXTURE_CLEARANCE:
                out.append((b1, b2))
    return out


def exclude_body_pairs(model, pairs):
    """An MJX model that also skips these body pairs (MuJoCo's <exclude> signature, body1 << 16 + body2)."""
    extra = [(min(a, b) << 16) + max(a, b) for a, b in pairs]
    signature = np.unique(np.concatenate([np.asarray(model.exclude_signature), np.asarray(extra, np.int64)]))
    return model.replace(exclude_signature=signature.astype(np.asarray(model.exclude_signature).dtype))


class ManipSpaceMjx(MjxEnv):
    """Arm, gripper, IK controller, proprioceptive observation and step loop shared by cube and scene."""

    def __init__(self, env_id: str, impl: str = 'jax', success_timing: str = 'pre',
                 jax_broadphase_pairs: int | None = JAX_BROADPHASE_PAIRS):
        """`jax_broadphase_pairs`: impl='jax' only, pairs per collision-function group of the box broad phase
        (envs.broadphase); None collides every pair in every substep, as MJX does."""
        if success_timing not in ('pre', 'post'):
            raise ValueError("success_timing must be 'pre' (OGBench >= 1.2) or 'post' (before 1.2)")
        self.env_id = env_id
        self.impl = impl
        if impl == 'warp':
            from envs import physics_warp  # noqa: F401  (C MuJoCo's plane-capsule frame, before any Warp step)
        self.success_timing = success_timing
        ref = make_ogbench_env(env_id)
        u = ref.unwrapped
        self.reference = ref  # OGBench's CPU env, kept for tasks, constants and parity tools
        self.max_episode_steps = ref.spec.max_episode_steps
        self.mj_model = prepare_model(u._model, impl)
        self.model = mjx.put_model(self.mj_model, impl=impl)
        if impl == 'warp':  # MuJoCo Warp computes cfrc_ext (the contact feature) only when asked to
            opt = self.model.opt
            self.model = self.model.replace(opt=opt.replace(_impl=opt._impl.replace(run_rne_postconstraint=True)))
        if impl == 'jax':
            self.excluded_fixture_pairs = unreachable_fixture_pairs(self.mj_model)
            self.model = exclude_body_pairs(self.model, self.excluded_fixture_pairs)
            if jax_broadphase_pairs is not None:
                self.model = broadphase.with_box_broadphase(self.model, jax_broadphase_pairs)
        self.jax_broadphase_pairs = jax_broadphase_pairs if impl == 'jax' else None
        self.n_substeps = int(round(u._control_timestep / u._model.opt.timestep))
        self.ik = DiffIK(u._ik._model)

        m = u._model
        self.arm_qpos = np.asarray(m.jnt_qposadr[u._arm_joint_ids])
        self.arm_dofs = np.asarray(m.jnt_dofadr[u._arm_joint_ids])
        self.arm_actuators = np.asarray(u._arm_actuator_ids)
        self.gripper_actuators = np.asarray(u._gripper_actuator_ids)
        self.gripper_qpos = int(m.jnt_qposadr[u._gripper_opening_joint_id])
        self.pinch_site = int(u._pinch_site_id)
        self.right_pad_body = int(m.body('ur5e/robotiq/right_pad').id)
        self.home_qpos = np.asarray(u._home_qpos)
        self.workspace_bounds = np.asarray(u._workspace_bounds)
        self.arm_sampling_bounds = np.asarray(u._arm_sampling_bounds)
        self.t_pa_pos = np.asarray(u._T_pa.translation())
        self.t_pa_quat = np.asarray(u._T_pa.rotation().wxyz)
        self.qpos0 = np.asarray(m.qpos0)
        self.action_size = 5

    # -------------------------------------------------------------------------------- controller
    def _down_quat(self, yaw):
        """Rz(yaw) * R_down (R_down: 180 degrees about x) as wxyz."""
        return jnp.stack([jnp.zeros_like(yaw), jnp.cos(yaw / 2), jnp.sin(yaw / 2), jnp.zeros_like(yaw)])

    def _attachment_target(self, pinch_pos, yaw):
        """Pinch pose (pos, Rz(yaw) R_down) -> attachment-site pose through OGBench's fixed T_pa."""
        q = self._down_quat(yaw)
        w, v = q[0], q[1:]
        t = jnp.asarray(self.t_pa_pos, pinch_pos.dtype)
        rotated = t + 2 * w * jnp.cross(v, t) + 2 * jnp.cross(v, jnp.cross(v, t))  # R(q) t
        return pinch_pos + rotated, quat_mul(q, jnp.asarray(self.t_pa_quat, pinch_pos.dtype))

    def _solve_arm(self, pinch_pos, yaw, q_start):
        pos, quat = self._attachment_target(pinch_pos, yaw)
        return self.ik.solve(pos, quat, q_start)

    def set_control(self, d, action):
        """OGBench's `set_control`: relative end-effector action -> IK joint targets and gripper command."""
        a = action * jnp.asarray(ACTION_SCALE, action.dtype)
        pinch_pos = d.site_xpos[self.pinch_site]
        yaw = yaw_of_mat(d.site_xmat[self.pinch_site])
        opening = jnp.clip(d.qpos[self.gripper_qpos] / 0.8, 0.0, 1.0)
        lo, hi = (jnp.asarray(b, pinch_pos.dtype) for b in self.workspace_bounds)
        target_pos = jnp.clip(pinch_pos + a[:3], lo, hi)
        total = yaw + a[3]
        target_yaw = jnp.arctan2(jnp.sin(total), jnp.cos(total))  # the yaw of Rz(a) Rz(yaw) R_down^-1
        target_opening = jnp.clip(opening + a[4], 0.0, 1.0)
        q_target = self._solve_arm(target_pos, target_yaw, d.qpos[self.arm_qpos])
        ctrl = d.ctrl.at[self.arm_actuators].set(q_target)
        ctrl = ctrl.at[self.gripper_actuators].set(255.0 * target_opening)
        return d.replace(ctrl=ctrl)

    def physics(self, d, model=None):
        """25 physics substeps (implicitfast, 2 ms) and the contact forces of mj_rnePostConstraint. Returns the
        data and whether the box broad phase overflowed in a substep: after a step the data still hold the geom
        poses its collision detection used (integration changes qpos only), so each substep is checked on them."""
        model = self.model if model is None else model
        if self.impl != 'jax':
            d = jax.lax.fori_loop(0, self.n_substeps, lambda _, x: mjx.step(model, x), d)
            return d, jnp.zeros((), bool)  # warp: rne_postconstraint inside each forward; its buffers flag overflows

        def substep(_, carry):
            d, over = carry
            d = physics.step(model, d)
            return d, over | broadphase.broadphase_overflow(model, d)

        d, over = jax.lax.fori_loop(0, self.n_substeps, substep, (d, jnp.zeros((), bool)))
        return mjx.rne_postconstraint(model, d), over

    # ------------------------------------------------------------------------------- observation
    def proprio_obs(self, d):
        """The 19 common entries (OGBench's compute_observation, states)."""
        c = jnp.asarray(XYZ_CENTER, d.qpos.dtype)
        yaw = yaw_of_mat(d.site_xmat[self.pinch_site])
        contact = jnp.clip(jnp.linalg.norm(d.cfrc_ext[self.right_pad_body]) / 50.0, 0.0, 1.0)
        return jnp.concatenate([
            d.qpos[self.arm_qpos], d.qvel[self.arm_dofs], (d.site_xpos[self.pinch_site] - c) * XYZ_SCALE,
            jnp.stack([jnp.cos(yaw), jnp.sin(yaw)]),
            jnp.clip(d.qpos[self.gripper_qpos] / 0.8, 0.0, 1.0)[None] * GRIPPER_SCALE, contact[None],
        ])

    # ------------------------------------------------------------------------------------- reset
    def initialize_arm(self, key, dtype):
        """OGBench's initialize_arm: pinch target ~ U(arm bounds), yaw ~ U(-pi, pi), IK from home."""
        k_pos, k_yaw = jax.random.split(key)
        lo, hi = (jnp.asarray(b, dtype) for b in self.arm_sampling_bounds)
        pos = jax.random.uniform(k_pos, (3,), dtype, lo, hi)
        yaw = jax.random.uniform(k_yaw, (), dtype, -jnp.pi, jnp.pi)
        return self._solve_arm(pos, yaw, jnp.asarray(self.home_qpos, dtype))

    def new_data(self, qpos, model=None):
        # `model` may carry traced per-env fields (scene's locks)
        return mjx.forward(self.model if model is None else model, self.blank_data().replace(qpos=qpos))

    # -------------------------------------------------------------------------------------- step
    def task_successes(self, d, extras):
        """Per-subtask booleans of the state in d (family-specific)."""
        raise NotImplementedError

    def observation(self, d, extras):
        raise NotImplementedError

    def step_model(self, extras):
        """The MJX model this environment steps with (scene: joint damping set by its locks)."""
        return self.model

    def post_physics(self, prev, d, extras):
        """Family logic after the physics (scene's buttons), given the data before it; returns (d, extras)."""
        return d, extras

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """OGBench's ManipSpaceEnv.step for one environment (vmap for many)."""
        d, extras = state.data, state.extras
        action = jnp.asarray(action, d.qpos.dtype)
        pre_success = extras['success']
        pre_reward = jnp.sum(self.task_successes(d, extras)) - self.num_subtasks
        d = self.set_control(d, action)
        d, over = self.physics(d, self.step_model(extras))
        d, extras = self.post_physics(state.data, d, extras)
        post_ok = self.task_successes(d, extras)
        extras = dict(extras, success=jnp.all(post_ok), broadphase_overflow=extras['broadphase_overflow'] | over)
        if self.success_timing == 'pre':
            success, reward = pre_success, pre_reward
        else:
            success, reward = extras['success'], jnp.sum(post_ok) - self.num_subtasks
        step = state.step + 1
        terminated = success
        done = terminated | (step >= self.max_episode_steps)
        return EnvState(data=d, obs=self.observation(d, extras), reward=reward.astype(d.qpos.dtype), done=done,
                        terminated=terminated, success=success, step=step, extras=extras)
