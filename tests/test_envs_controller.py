"""OGBench's damped-least-squares IK controller in JAX against OGBench's own NumPy controller."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import ogbench
import pytest

warnings.filterwarnings('ignore')


@pytest.fixture(scope='module')
def ogbench_cube():
    env = ogbench.make_env_and_datasets('cube-single-play-singletask-task2-v0', env_only=True)
    env.reset(seed=0)
    return env.unwrapped


def _targets(u, rng, n):
    from ogbench.manipspace import lie

    for i in range(n):
        pos = rng.uniform([0.25, -0.35, 0.05], [0.6, 0.35, 0.35])
        rot = lie.SO3.from_z_radians(rng.uniform(-np.pi, np.pi)) @ u._effector_down_rotation
        t_wa = lie.SE3.from_rotation_and_translation(rot, pos) @ u._T_pa
        q0 = u._home_qpos + rng.normal(0, 0.3, 6) * (i % 2)
        yield t_wa.translation(), t_wa.rotation().wxyz, q0


def test_ik_matches_ogbench_on_random_targets(ogbench_cube):
    from envs.controllers import DiffIK

    u = ogbench_cube
    with jax.enable_x64(True):
        ik = DiffIK(u._ik._model)
        solve = jax.jit(ik.solve)
        for pos, quat, q0 in _targets(u, np.random.default_rng(0), 12):
            ref = u._ik.solve(pos=pos, quat=quat, curr_qpos=q0.copy())
            out = np.asarray(solve(jnp.asarray(pos), jnp.asarray(quat), jnp.asarray(q0)))
            assert np.abs(ref - q0).max() > 1e-3  # the solve really moves the arm
            np.testing.assert_allclose(out, ref, atol=1e-9)


def test_quaternion_helpers_match_mujoco():
    import mujoco

    from envs.controllers import mat_to_quat, quat_to_vel, yaw_of_mat

    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        for _ in range(20):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, q)
            got = np.asarray(mat_to_quat(jnp.asarray(mat.reshape(3, 3))))
            np.testing.assert_allclose(np.abs(np.dot(got, q)), 1.0, atol=1e-12)  # same rotation, either sign
            vel = np.zeros(3)
            mujoco.mju_quat2Vel(vel, q, 1.0)
            np.testing.assert_allclose(np.asarray(quat_to_vel(jnp.asarray(q))), vel, atol=1e-12)
            yaw = np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
            assert abs(float(yaw_of_mat(jnp.asarray(mat.reshape(3, 3)))) - yaw) < 1e-9
