"""The box broad phase of envs.broadphase: a lower bound on geom distances, the same contacts as MJX's all-pairs
collision, and an overflow flag the ports carry and the evaluation checks."""

import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import broadphase, physics  # noqa: F401  (physics: the colliders the ports use)
from envs.interface import BROADPHASE_OVERFLOW, PhysicsOverflowError

warnings.filterwarnings('ignore')


def _two_geoms(kind2: str, rng) -> str:
    size2 = {'box': ' '.join(f'{s:.3f}' for s in rng.uniform(0.01, 0.1, 3)), 'capsule': '0.03 0.08',
             'sphere': '0.05'}[kind2]
    pos = ' '.join(f'{p:.3f}' for p in rng.uniform(-0.25, 0.25, 3))
    euler = ' '.join(f'{e:.1f}' for e in rng.uniform(-180, 180, 3))
    return f"""<mujoco><worldbody>
    <body><freejoint/><geom type="box" size="0.12 0.05 0.02" euler="10 20 30"/></body>
    <body pos="{pos}" euler="{euler}"><freejoint/><geom type="{kind2}" size="{size2}"/></body>
    </worldbody></mujoco>"""


def test_box_gap_is_a_lower_bound_on_c_mujoco_s_distance():
    """Random poses of a box against a box, capsule or sphere: the bound never exceeds C MuJoCo's distance
    (mj_geomDistance), and it separates most of the pairs that are apart (it is not a trivial bound)."""
    rng = np.random.default_rng(0)
    separated = bounded = 0
    with jax.enable_x64(True):
        for i in range(60):
            m = mujoco.MjModel.from_xml_string(_two_geoms(('box', 'capsule', 'sphere')[i % 3], rng))
            d = mujoco.MjData(m)
            mujoco.mj_forward(m, d)
            dist = mujoco.mj_geomDistance(m, d, 0, 1, 10.0, None)
            mx = mjx.put_model(m, impl='jax')
            dx = mjx.make_data(mx).replace(geom_xpos=jnp.asarray(d.geom_xpos),
                                           geom_xmat=jnp.asarray(d.geom_xmat.reshape(-1, 3, 3)))
            gap = float(broadphase.box_gap(mx, dx, np.array([0]), np.array([1]))[0])
            assert gap <= dist + 1e-9, (i, gap, dist)
            if dist > 0.02:
                separated += 1
                bounded += gap > 0
    assert separated >= 20 and bounded >= 0.8 * separated, (separated, bounded)


# A free box resting on another, both among 40 static boxes (MuJoCo pairs each free box with all of them), and
# a free capsule lying on one of the static boxes
_CLUTTER = """<mujoco><worldbody>
  {static}
  <body pos="0 0 0.3"><freejoint/><geom type="box" size="0.05 0.05 0.05"/></body>
  <body pos="0.01 0.005 0.3999" euler="0 0 20"><freejoint/><geom type="box" size="0.05 0.04 0.05"/></body>
  <body pos="1.6 0.8 0.22" euler="0 90 0"><freejoint/><geom type="capsule" size="0.02 0.1"/></body>
</worldbody></mujoco>"""


def _clutter():
    static = ''.join(f'<geom type="box" pos="{0.4 * (i % 8)} {0.4 * (i // 8)} {0.1 if i else 0.2}" '
                     f'size="0.15 0.15 {0.1 if i else 0.05}"/>' for i in range(40))
    return mujoco.MjModel.from_xml_string(_CLUTTER.format(static=static))


def _active(d):
    c = d._impl.contact
    on = np.asarray(c.dist) < np.asarray(c.includemargin)
    rows = np.c_[np.asarray(c.geom)[on], np.asarray(c.dist)[on], np.asarray(c.pos)[on]]
    return rows[np.lexsort(rows.T[::-1])]


def test_culled_collision_gives_mjx_s_contacts_and_flags_too_many_pairs_in_reach():
    m = _clutter()
    with jax.enable_x64(True):
        full = mjx.put_model(m, impl='jax')
        culled = broadphase.with_box_broadphase(full, 4)
        n_full, n_culled = mjx.make_data(full)._impl.contact.dist.shape[0], mjx.make_data(culled)._impl.contact.dist.shape[0]
        assert n_culled < n_full / 5, (n_culled, n_full)  # box-box: 81 pairs -> 4, capsule-box: 40 -> 4
        d_full = jax.jit(mjx.forward)(full, mjx.make_data(full))
        d_culled = jax.jit(mjx.forward)(culled, mjx.make_data(culled))
        want = _active(d_full)
        assert len(want) >= 5 and len({tuple(g) for g in want[:, :2]}) == 3  # box on box, box on base, capsule on box
        np.testing.assert_allclose(_active(d_culled), want, atol=1e-12, rtol=0)
        counts = np.asarray(broadphase.candidate_counts(culled, d_culled))
        assert broadphase.culled_groups(culled, d_culled) == ['BOX-BOX condim 3', 'CAPSULE-BOX condim 3']
        assert counts[0] >= 2 and counts[1] >= 1  # the pairs in contact are within reach
        assert not bool(broadphase.broadphase_overflow(culled, d_culled))
        assert bool(broadphase.broadphase_overflow(broadphase.with_box_broadphase(full, 1), d_culled))
        assert not bool(broadphase.broadphase_overflow(full, d_full))  # unmarked: MJX's own collision
        with pytest.raises(ValueError, match='already has'):
            broadphase.with_box_broadphase(culled, 8)


def test_port_state_carries_the_overflow_and_evaluation_stops_on_it():
    """A cube port with one pair per group: with the arm at home and the cube on the table nothing is flagged; with
    the cube on a finger pad (the pad and the fingertip's boxes within reach) the state is flagged at once,
    `buffer_overflows` reports it and `check_buffers` raises with a message that says what to do."""
    from envs import registry

    with jax.enable_x64(True):
        env = registry.make('cube-single-play-singletask-task2-v0', impl='jax', jax_broadphase_pairs=1)
        m = env.mj_model
        pads = [g for g in range(m.ngeom) if 'pad' in m.body(m.geom_bodyid[g]).name and m.geom_contype[g]]
        home = np.asarray(env.qpos0, np.float64).copy()
        home[env.arm_qpos] = env.home_qpos
        d = mujoco.MjData(m)
        d.qpos[:] = home
        mujoco.mj_kinematics(m, d)
        cube = int(env.cube_qpos[0])
        on_pad = home.copy()
        on_pad[cube:cube + 3] = d.geom_xpos[pads[0]]
        extras = {'goal_xyzs': jnp.asarray(env.task_goal_xyzs[1]), 'success': jnp.zeros((), bool)}
        states = jax.jit(jax.vmap(lambda q: env.initial_state(env.new_data(q), extras)))(jnp.asarray([home, on_pad]))
        assert np.asarray(states.extras['broadphase_overflow']).tolist() == [False, True]
        bits = env.buffer_overflows(states)
        assert bits.tolist() == [0, BROADPHASE_OVERFLOW]
        with pytest.raises(PhysicsOverflowError, match='box broad phase found more than 1 geom pairs'):
            env.check_buffers(bits, 2)
        env.check_buffers(bits[:1], 1)  # no overflow: passes
