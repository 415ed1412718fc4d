"""The clamp-aware implicitfast step of envs.physics against C MuJoCo's mj_step (float64)."""

import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import ogbench
from mujoco import mjx

from envs import physics
from envs.manipspace import prepare_model

warnings.filterwarnings('ignore')


def test_implicitfast_step_matches_c_mujoco_with_saturated_servos():
    env = ogbench.make_env_and_datasets('cube-single-play-singletask-task2-v0', env_only=True)
    env.reset(seed=1)
    u = env.unwrapped
    model = prepare_model(u._model, 'jax')
    with jax.enable_x64(True):
        mx = mjx.put_model(model, impl='jax')
        step = jax.jit(physics.step)
        plain = jax.jit(mjx.step)
        # (0.2, 100): every servo and the gripper clamp; (0.0, 30): the arm servos do not; (0.0, 5) and
        # (0.02, 5): the gripper's tendon actuator is unsaturated (its cross terms matter), wrists clamp in the last
        for offset, grip in [(0.2, 100.0), (0.0, 30.0), (0.0, 5.0), (0.02, 5.0)]:
            d = mujoco.MjData(model)
            d.qpos[:], d.qvel[:], d.mocap_pos[:] = u._data.qpos, u._data.qvel, u._data.mocap_pos
            d.ctrl[:] = np.r_[u._data.qpos[:6] + offset, grip]
            dj = mjx.make_data(mx).replace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel),
                                           ctrl=jnp.asarray(d.ctrl), mocap_pos=jnp.asarray(d.mocap_pos))
            ours, theirs = step(mx, dj), plain(mx, dj)
            mujoco.mj_step(model, d)
            np.testing.assert_allclose(np.asarray(ours.qvel), d.qvel, atol=1e-9)
            np.testing.assert_allclose(np.asarray(ours.qpos), d.qpos, atol=1e-11)
            # MJX's own implicitfast keeps the clamped actuators' damping and misses by orders of magnitude more
            assert np.abs(np.asarray(theirs.qvel) - d.qvel).max() > 1e-3
