"""The clamp-aware implicitfast step of envs.physics against C MuJoCo's mj_step (float64)."""

import copy
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import ogbench
import pytest
from mujoco import mjx

from envs import physics
from envs.manipspace import prepare_model

warnings.filterwarnings('ignore')

# XLA's usual optimisation level for the few programs below whose run time, compiled at the suite's level 0
# (tests/conftest.py), outweighs the compile time it saves; the suite's other flags stay
FULL_OPTIMISATION = {'xla_backend_optimization_level': 3}


def _servo_saturation_cases():
    """The cube arm from an OGBench reset, per servo-saturation case (MJX model, C data after one
    mj_step, MJX data before it)."""
    env = ogbench.make_env_and_datasets('cube-single-play-singletask-task2-v0', env_only=True)
    env.reset(seed=1)
    u = env.unwrapped
    model = prepare_model(u._model, 'jax')
    mx = mjx.put_model(model, impl='jax')
    # (0.2, 100): every servo and the gripper clamp; (0.0, 30): the arm servos do not; (0.0, 5) and
    # (0.02, 5): the gripper's tendon actuator is unsaturated (its cross terms matter), wrists clamp in the last
    for offset, grip in [(0.2, 100.0), (0.0, 30.0), (0.0, 5.0), (0.02, 5.0)]:
        d = mujoco.MjData(model)
        d.qpos[:], d.qvel[:], d.mocap_pos[:] = u._data.qpos, u._data.qvel, u._data.mocap_pos
        d.ctrl[:] = np.r_[u._data.qpos[:6] + offset, grip]
        dj = mjx.make_data(mx).replace(qpos=jnp.array(d.qpos), qvel=jnp.array(d.qvel),  # copies: d steps next
                                       ctrl=jnp.array(d.ctrl), mocap_pos=jnp.array(d.mocap_pos))
        mujoco.mj_step(model, d)
        yield mx, d, dj


def test_implicitfast_step_matches_c_mujoco_with_saturated_servos():
    """envs.physics' implicitfast step drops a clamped actuator's damping, as C MuJoCo does: mj_step's result."""
    with jax.enable_x64(True):
        step = jax.jit(physics.step)
        for mx, d, dj in _servo_saturation_cases():
            ours = step(mx, dj)
            np.testing.assert_allclose(np.asarray(ours.qvel), d.qvel, atol=1e-9)
            np.testing.assert_allclose(np.asarray(ours.qpos), d.qpos, atol=1e-11)


@pytest.mark.slow  # a second step program to compile (about a minute on 2 CPU cores), only to show the need
def test_mjx_own_implicitfast_misses_c_mujoco_with_saturated_servos():
    """Why envs.physics has its own implicitfast step: MJX's keeps the clamped actuators' damping."""
    with jax.enable_x64(True):
        plain = jax.jit(mjx.step)
        for mx, d, dj in _servo_saturation_cases():
            assert np.abs(np.asarray(plain(mx, dj).qvel) - d.qvel).max() > 1e-3


def test_sparse_elliptic_newton_hessian_equals_mjx_dense_one():
    """envs.physics replaces MJX's dense J^T C J (nefc x nefc C) by per-cone blocks; same Newton direction."""
    from mujoco.mjx._src import solver

    env = ogbench.make_env_and_datasets('cube-single-play-singletask-task2-v0', env_only=True)
    env.reset(seed=3)
    u = env.unwrapped
    model = prepare_model(u._model, 'jax')
    with jax.enable_x64(True):
        mx = mjx.put_model(model, impl='jax')
        c = mujoco.MjData(model)
        c.qpos[:], c.mocap_pos[:] = u._data.qpos, u._data.mocap_pos
        c.qpos[u._model.jnt_qposadr[u._model.joint('object_joint_0').id] + 2] -= 0.001  # 1 mm into the table
        mujoco.mj_forward(model, c)
        assert c.ncon > 0  # the cube's contacts with the table are active
        # C's forward laid out in MJX's constraint rows: no MJX forward program to compile (30 s on 2 cores)
        d = mjx.put_data(model, c, impl='jax')

        def both(d, qacc):
            ctx = solver.Context.create(mx, d.replace(qacc=qacc))
            ctx = solver._update_constraint(mx, d, ctx)  # cone Hessians at this qacc
            return ctx.h, physics._mjx_update_gradient(mx, d, ctx).Mgrad, physics._update_gradient_elliptic(mx, d, ctx).Mgrad

        # at the suite's level 0 its dense 1242-row products ran 4.4 s a call against 0.01 s, which outweighs the
        # ~3 s of compile that level saves
        both = jax.jit(both, compiler_options=FULL_OPTIMISATION)
        rng, cone_terms = np.random.default_rng(0), 0
        for _ in range(4):
            qacc = d.qacc_smooth + jnp.asarray(rng.normal(0, 20, mx.nv))
            h, dense, sparse = both(d, qacc)
            cone_terms += int((np.abs(np.asarray(h)).max(axis=(1, 2)) > 0).sum())
            np.testing.assert_allclose(np.asarray(sparse), np.asarray(dense), rtol=1e-9, atol=1e-9)
        assert cone_terms > 0  # some cones were in the middle zone, so the block terms were compared


def test_ant_rk4_step_with_steep_leg_on_the_floor_matches_c_mujoco():
    """The ant's lower leg touches the floor at 72 degrees from horizontal: MJX's own plane-capsule frame
    falls back to a fixed tangent there (0.089 m/s off after one RK4 step from this state); with C's frame
    (envs.physics) the step matches mj_step to 7e-8. (Other states leave up to ~1e-4: docs/parity.md, 14.)"""
    from envs.locomaze import recompile_for_mjx

    env = ogbench.make_env_and_datasets('antmaze-large-navigate-singletask-task1-v0', env_only=True)
    np.random.seed(0)  # OGBench's maze start noise comes from NumPy's global generator; this fixes the state
    env.reset(seed=0)
    u = env.unwrapped
    rng = np.random.default_rng(0)
    for _ in range(20):
        env.step(rng.uniform(-1, 1, 8))
    model = recompile_for_mjx(u.fullpath, 'jax')
    with jax.enable_x64(True):
        mx = mjx.put_model(model, impl='jax')
        d = mujoco.MjData(model)
        d.qpos[:], d.qvel[:], d.ctrl[:], d.qacc_warmstart[:] = u.data.qpos, u.data.qvel, 0.5, u.data.qacc_warmstart
        dj = mjx.make_data(mx).replace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel), ctrl=jnp.asarray(d.ctrl),
                                       qacc_warmstart=jnp.asarray(d.qacc_warmstart))
        mujoco.mj_forward(model, d)
        assert d.ncon >= 1  # the leg is on the floor
        dj = jax.jit(mjx.step)(mx, dj)
        mujoco.mj_step(model, d)
        np.testing.assert_allclose(np.asarray(dj.qvel), d.qvel, atol=1e-6)


def test_ant_leg_within_the_margin_of_a_wall_gets_c_mujoco_s_contact():
    """The ant's leg 6 mm from a wall, inside the 0.02 contact margin: C MuJoCo makes a contact and the
    solver pushes on it; MJX's own capsule-box collider reports none (dist 1) and qacc came out 19.7 off.
    With envs.physics' margin-aware collider the contact, its distance and qacc match C."""
    from envs.locomaze import recompile_for_mjx

    env = ogbench.make_env_and_datasets('antmaze-large-navigate-singletask-task1-v0', env_only=True)
    u = env.unwrapped
    np.random.seed(3)  # the maze start noise (NumPy's global generator): this state is reproducible
    env.reset(seed=3)
    rng = np.random.default_rng(7)
    q = u.data.qpos.copy()
    q[:2] = (-1.15, 0.6)  # near the wall block_1_0, whose face is at x = -2
    u.set_state(q, u.data.qvel.copy())
    model = u.model
    wall = model.geom('block_1_0').id
    margin_contact = None
    for _ in range(60):
        env.step(rng.uniform(-1, 1, 8))
        mujoco.mj_forward(model, u.data)
        for c in u.data.contact[:u.data.ncon]:
            if wall in (c.geom1, c.geom2) and 0 < c.dist < c.includemargin:
                margin_contact = c
        if margin_contact is not None:
            break
    assert margin_contact is not None, 'no leg came within the margin of the wall: pick another start'
    d = u.data
    with jax.enable_x64(True):
        mx = mjx.put_model(recompile_for_mjx(u.fullpath, 'jax'), impl='jax')
        dj = mjx.make_data(mx).replace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel), ctrl=jnp.asarray(d.ctrl),
                                       qacc_warmstart=jnp.asarray(d.qacc_warmstart))
        dj = jax.jit(mjx.forward)(mx, dj)
    con = dj._impl.contact
    geom, dist = np.asarray(con.geom), np.asarray(con.dist)
    pair = np.flatnonzero((geom[:, 0] == margin_contact.geom1) & (geom[:, 1] == margin_contact.geom2))
    assert np.min(np.abs(dist[pair] - margin_contact.dist)) < 1e-9
    np.testing.assert_allclose(np.asarray(dj.qacc), d.qacc, atol=1e-7)


def test_line_search_while_loop_returns_what_mjx_scan_returns():
    """The while-loop line search gives MJX's scan-with-cond values, batched (each world stopping at its
    own iteration) and where the iteration cap cuts the loop short."""
    def cond(v):
        return v['x'] > 1e-3

    def body(v):
        return {'x': v['x'] * 0.5, 'n': v['n'] + 1}

    x0 = jnp.array([1.0, 1e-4, 0.3, 1e6])  # 10 steps, none, 9, capped at 12
    init = {'x': x0, 'n': jnp.zeros(4, jnp.int32)}
    for fn in (physics._line_search_loop, physics._mjx_while_loop_scan):
        out = jax.jit(jax.vmap(lambda v, fn=fn: fn(cond, body, v, 12)))(init)
        assert out['n'].tolist() == [10, 0, 9, 12]
    ours = jax.vmap(lambda v: physics._line_search_loop(cond, body, v, 12))(init)
    theirs = jax.vmap(lambda v: physics._mjx_while_loop_scan(cond, body, v, 12))(init)
    np.testing.assert_array_equal(np.asarray(ours['x']), np.asarray(theirs['x']))
    from mujoco.mjx._src import solver
    assert solver._while_loop_scan is physics._line_search_loop


def _ordered(rows):
    """Contact rows (dist, pos..., normal...) sorted by depth, then point, with rounding-level ties made equal."""
    return np.array(sorted(rows, key=lambda r: tuple(np.round(r, 9))))


def _random_box_pairs(rng, n: int, margin: float):
    """C MuJoCo's contacts for n random poses of two boxes, a third each: nearly stacked and nearly aligned,
    stacked and tilted up to about 30 degrees, anywhere in any orientation."""
    xml = f"""<mujoco><worldbody>
    <body><freejoint/><geom type="box" size=".02 .03 .015" margin="{margin}"/></body>
    <body><freejoint/><geom type="box" size=".025 .02 .02"/></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)

    def quat(tilt):
        if tilt is None:
            q = rng.normal(size=4)
            return q / np.linalg.norm(q)
        axis = rng.normal(size=3)
        angle = rng.normal() * tilt
        q = np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis / np.linalg.norm(axis)]
        yaw = rng.choice([0.0, np.pi / 4, np.pi / 2, rng.uniform(0, 2 * np.pi)])
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, np.r_[np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], q)
        return out
    poses, contacts = [], []
    for k in range(n):
        kind = k % 3
        d.qpos[:3] = [0, 0, 0.035] + rng.normal(size=3) * [0.005, 0.005, 0.003] if kind < 2 else rng.normal(size=3) * 0.03
        d.qpos[3:7] = quat([0.03, 0.5, None][kind])
        d.qpos[7:10] = 0
        d.qpos[10:14] = quat(0.02 if kind == 0 else None)
        mujoco.mj_forward(m, d)
        poses.append((d.geom_xpos[0].copy(), d.geom_xmat[0].reshape(3, 3).copy(), m.geom_size[0].copy(),
                      d.geom_xpos[1].copy(), d.geom_xmat[1].reshape(3, 3).copy(), m.geom_size[1].copy()))
        contacts.append([(c.dist, *c.pos, *c.frame[:3]) for c in d.contact[:d.ncon]])
    return [np.stack(x) for x in zip(*poses)], contacts


def test_box_box_contacts_are_c_mujoco_s():
    """envs.physics.box_box_c against C MuJoCo's mjc_BoxBox on 600 random box pairs with and without a
    margin: the same contacts (0 to 8 of them: face clipping, edge-edge, the face preference rules), each at
    C's depth, point and normal to 1e-12 in float64. MJX's own box_box keeps at most 4 and chooses edge
    contacts differently, which changed stacked cubes' contact set in 328 of 865 states (finding 49)."""
    rng = np.random.default_rng(0)
    seen = set()
    with jax.enable_x64(True):
        collide = jax.jit(jax.vmap(physics.box_box_c))
        for margin in (0.0, 0.005):
            poses, contacts = _random_box_pairs(rng, 300, margin)
            dist, pos, normal = (np.asarray(x) for x in collide(*map(jnp.asarray, poses), jnp.full(300, margin)))
            for k, c in enumerate(contacts):
                used = dist[k] != 1.0
                mine = [(dd, *p, *nn) for dd, p, nn in zip(dist[k][used], pos[k][used], normal[k][used])]
                assert len(mine) == len(c), (margin, k, len(mine), len(c))
                if c:
                    np.testing.assert_allclose(_ordered(mine), _ordered(c), atol=1e-12, rtol=0)
                seen.add(len(c))
    assert seen == set(range(9)), seen  # every contact count C makes, 0 to 8, was compared


def test_mjx_collision_driver_uses_c_mujoco_s_box_box():
    """Through mjx.forward (envs.physics registers the collider): a tilted pad pressing a corner or an edge
    into a cube face gives C's 1 or 2 contacts (MJX's own manifold repeated them to 4 active rows, a stiffer
    contact), and a cube resting yawed on another C's 8, at C's depths and points."""
    cases = [(".011 .004 .0185", "0.005 0.003 0.0375", "12 9 0", 2), (".011 .004 .0185", "0.005 0.003 0.039", "12 9 0", 1),
             (".011 .004 .0185", "0.005 0.003 0.040", "12 9 0", 1), (".02 .02 .02", "0.003 0.002 0.0395", "0 0 20", 8)]
    for size, pos, euler, n_c in cases:
        xml = f"""<mujoco><worldbody>
        <body><freejoint/><geom type="box" size=".02 .02 .02"/></body>
        <body pos="{pos}" euler="{euler}"><freejoint/><geom type="box" size="{size}"/></body>
        </worldbody></mujoco>"""
        m = mujoco.MjModel.from_xml_string(xml)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        assert d.ncon == n_c
        with jax.enable_x64(True):
            mx = mjx.put_model(m, impl='jax')
            dx = jax.jit(mjx.forward)(mx, mjx.make_data(mx))
            dist = np.asarray(dx._impl.contact.dist)
        on = dist < 0
        assert on.sum() == n_c, (pos, dist)
        mine = _ordered([(dd, *p) for dd, p in zip(dist[on], np.asarray(dx._impl.contact.pos)[on])])
        np.testing.assert_allclose(mine, _ordered([(c.dist, *c.pos) for c in d.contact[:d.ncon]]), atol=1e-12, rtol=0)


def test_plane_box_contacts_are_c_mujoco_s():
    """Through mjx.forward: 400 random poses of a box on a floor, with and without a margin, give C MuJoCo's
    plane-box contacts (every corner below the centre within the margin, the first 4 in C's corner order) at
    C's depths and points. MJX's own plane_convex kept only corners within 1 mm of the deepest, so a cube
    pressed tilted into the table lost contacts (finding 49)."""
    rng = np.random.default_rng(1)
    counts = set()
    for margin in (0.0, 0.005):
        xml = f"""<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
        <body><freejoint/><geom type="box" size=".02 .03 .015" margin="{margin}"/></body>
        </worldbody></mujoco>"""
        m = mujoco.MjModel.from_xml_string(xml)
        d = mujoco.MjData(m)
        qpos, contacts = [], []
        for k in range(200):
            q = rng.normal(size=4) if k % 4 == 0 else np.r_[1.0, rng.normal(size=3) * 0.15]
            d.qpos[:] = np.r_[rng.normal(size=2) * 0.1, 0.015 + rng.normal() * 0.01, q / np.linalg.norm(q)]
            mujoco.mj_forward(m, d)
            qpos.append(d.qpos.copy())
            contacts.append([(c.dist, *c.pos) for c in d.contact[:d.ncon]])
            counts.add(d.ncon)
        with jax.enable_x64(True):
            mx = mjx.put_model(m, impl='jax')
            dx = jax.jit(jax.vmap(lambda q: mjx.forward(mx, mjx.make_data(mx).replace(qpos=q))))(jnp.asarray(np.stack(qpos)))
            dist, pos = np.asarray(dx._impl.contact.dist), np.asarray(dx._impl.contact.pos)
        for k, c in enumerate(contacts):
            used = dist[k] <= margin  # C keeps corners at dist <= margin; unused slots hold 1
            assert used.sum() == len(c), (margin, k, dist[k], c)
            if c:
                np.testing.assert_allclose(_ordered([(dd, *p) for dd, p in zip(dist[k][used], pos[k][used])]), _ordered(c),
                                           atol=1e-12, rtol=0)
    assert counts >= {0, 1, 2, 4}, counts


def test_kinematics_has_barriers_between_tree_levels_and_mjx_values():
    """Forward kinematics of the manipulation arm with envs.physics' barriers: the barrier is in the
    program (so a renamed MJX function cannot silently drop it), only in kinematics, and on random joint
    positions the poses are those of MJX's own fused kinematics, and C MuJoCo's body and site positions."""
    from mujoco.mjx._src import scan

    env = ogbench.make_env_and_datasets('cube-single-play-singletask-task2-v0', env_only=True)
    env.reset(seed=0)
    model = prepare_model(env.unwrapped._model, 'jax')
    assert scan.body_tree is physics._body_tree_with_barriers
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        mx = mjx.put_model(model, impl='jax')
        d0 = mjx.make_data(mx)
        kin = jax.jit(jax.vmap(lambda q: mjx.kinematics(mx, d0.replace(qpos=q))))
        assert 'optimization_barrier' in kin.lower(jnp.zeros((2, model.nq))).as_text()
        com = jax.jit(lambda d: mjx.com_pos(mx, d))
        assert 'optimization_barrier' not in com.lower(d0).as_text()
        qpos = np.tile(model.qpos0, (4, 1))
        qpos[:, :6] += rng.uniform(-1.0, 1.0, (4, 6))  # arm joints
        qpos[:, -7:-4] += rng.uniform(-0.1, 0.1, (4, 3))  # the cube's free joint position
        out = kin(jnp.asarray(qpos))
        try:
            scan.body_tree = physics._mjx_body_tree
            # at the suite's level 0, MJX's fused kinematics of 4 worlds ran 229 s on this CPU, against 0.2 s
            fused = jax.jit(jax.vmap(lambda q: mjx.kinematics(mx, d0.replace(qpos=q))),
                            compiler_options=FULL_OPTIMISATION)(jnp.asarray(qpos))
        finally:
            scan.body_tree = physics._body_tree_with_barriers
        for name in ('xpos', 'xquat', 'xmat', 'geom_xpos', 'geom_xmat', 'site_xpos', 'site_xmat'):
            np.testing.assert_allclose(np.asarray(getattr(out, name)), np.asarray(getattr(fused, name)), atol=1e-13)
        for i in range(4):
            d = mujoco.MjData(model)
            d.qpos[:] = qpos[i]
            mujoco.mj_kinematics(model, d)
            np.testing.assert_allclose(np.asarray(out.xpos[i]), d.xpos, atol=1e-12)
            np.testing.assert_allclose(np.asarray(out.site_xpos[i]), d.site_xpos, atol=1e-12)


def test_line_search_runs_only_for_worlds_still_solving():
    """The flag `_linesearch_of_active_worlds` gives MJX's line search is MJX's own stopping test of the Newton
    solve (iteration cap, improvement, gradient), and the loop does no iteration for a world that is done.
    (Skipping converged worlds cannot change results: batched, MJX discards their body's output.)"""
    from mujoco.mjx._src import solver

    xml = '''<mujoco><option cone="elliptic" solver="Newton"/>
      <worldbody><geom type="plane" size="2 2 0.1"/>
        <body pos="0 0 0.04"><freejoint/><geom type="box" size="0.05 0.05 0.05"/></body></worldbody></mujoco>'''
    model = mujoco.MjModel.from_xml_string(xml)
    with jax.enable_x64(True):
        mx = mjx.put_model(model, impl='jax')
        # jitted: MJX's forward pass run eagerly takes several times its compile time on the CPU
        d = jax.jit(mjx.forward)(mx, mjx.make_data(mx).replace(qvel=jnp.array([0.3, 0.0, -0.5, 0.0, 0.2, 0.0])))
        ctx = jax.jit(solver.Context.create)(mx, d.replace(qacc=d.qacc_smooth))  # where MJX's solve starts (no warm start)
        flags = []
        real = physics._mjx_linesearch

        def spy(m, d, ctx):
            flags.append(bool(physics._active_worlds[-1]))
            return real(m, d, ctx)

        try:
            physics._mjx_linesearch = spy
            physics._linesearch_of_active_worlds(mx, d, ctx)  # a box pressed into the floor: still solving
            physics._linesearch_of_active_worlds(mx, d, ctx.replace(solver_niter=jnp.int32(model.opt.iterations)))
            physics._linesearch_of_active_worlds(mx, d, ctx.replace(prev_cost=ctx.cost))  # no improvement
            physics._linesearch_of_active_worlds(mx, d, ctx.replace(grad=jnp.zeros_like(ctx.grad)))
        finally:
            physics._mjx_linesearch = real
        assert flags == [True, False, False, False]
        assert physics._active_worlds == []

        def count(v):
            return {'x': v['x'] * 0.5, 'n': v['n'] + 1}

        init = {'x': jnp.array(1.0), 'n': jnp.int32(0)}
        for active, n in ((jnp.bool_(True), 10), (jnp.bool_(False), 0)):
            physics._active_worlds.append(active)
            try:
                out = physics._line_search_loop(lambda v: v['x'] > 1e-3, count, init, 12)
            finally:
                physics._active_worlds.pop()
            assert int(out['n']) == n
    assert solver._linesearch is physics._linesearch_of_active_worlds


def _gripper_link_boxes(m, body):
    """The boxes standing in for a Robotiq link's mesh: on its body and, for a follower, on its pads' bodies."""
    name = m.body(body).name
    bodies = {body} | ({m.body(name.replace('follower', p)).id for p in ('pad', 'silicone_pad')} if 'follower' in name else set())
    return [h for h in range(m.ngeom) if m.geom_bodyid[h] in bodies and m.geom_type[h] == mujoco.mjtGeom.mjGEOM_BOX
            and m.geom_conaffinity[h] == 0 and m.geom_contype[h]]


def test_model_edits_persist_across_ogbench_resets_and_match_prepare_model():
    """The CPU ablation (--cpu-model-edits) edits OGBench's compiled model in place after the first reset; later
    seeded resets must keep the edits and give the same start as an unedited env. The gripper boxes contain the
    meshes' hulls and collide with the cubes and the floor but not with the robot."""
    from envs import model_edits

    edited, plain = (ogbench.make_env_and_datasets('cube-double-play-singletask-task4-v0', env_only=True)
                     for _ in range(2))
    edited.reset(seed=0)
    m = model_edits.apply(edited.unwrapped._model)
    ob_edited, _ = edited.reset(seed=7)
    ob_plain, _ = plain.reset(seed=7)
    assert edited.unwrapped._model is m  # not recompiled
    np.testing.assert_array_equal(ob_edited, ob_plain)
    ref = prepare_model(plain.unwrapped._model, 'jax')
    for field in ('geom_type', 'geom_size', 'geom_pos', 'geom_contype', 'geom_conaffinity', 'geom_rbound', 'geom_aabb'):
        np.testing.assert_array_equal(getattr(m, field), getattr(ref, field), err_msg=field)

    pm, pd = plain.unwrapped._model, plain.unwrapped._data
    collides = (m.geom_contype | m.geom_conaffinity) > 0
    assert not (collides & (m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)).any()
    boxed = [g for g in range(pm.ngeom) if pm.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
             and 'robotiq' in pm.body(pm.geom_bodyid[g]).name and (pm.geom_contype[g] or pm.geom_conaffinity[g])]
    assert len(boxed) == 10 and (m.geom_type[boxed] == mujoco.mjtGeom.mjGEOM_BOX).all()
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:] = pd.qpos, pd.mocap_pos
    mujoco.mj_forward(m, d)
    for g in boxed:  # every hull vertex, placed by OGBench's model, lies in a box of its link, placed by the edited one
        world = pd.geom_xpos[g] + model_edits.hull_vertices(pm, pm.geom_dataid[g]) @ pd.geom_xmat[g].reshape(3, 3).T
        inside = np.zeros(len(world), bool)
        name = pm.body(pm.geom_bodyid[g]).name
        pads = [h for h in range(pm.ngeom) if 'follower' in name and pm.geom_contype[h]
                and pm.body(pm.geom_bodyid[h]).name == name.replace('follower', 'pad')]
        for h in _gripper_link_boxes(m, m.geom_bodyid[g]) + pads:  # a fingertip's boxes leave out its pads (finding 50)
            local = (world - d.geom_xpos[h]) @ d.geom_xmat[h].reshape(3, 3)
            inside |= (np.abs(local) <= m.geom_size[h] + 1e-7).all(axis=1)
        assert inside.all(), pm.body(pm.geom_bodyid[g]).name

    def pairs_with(g):
        return {m.body(m.geom_bodyid[o]).name for o in range(m.ngeom)
                if (m.geom_contype[g] & m.geom_conaffinity[o]) or (m.geom_contype[o] & m.geom_conaffinity[g])}

    assert pairs_with(boxed[0]) == {'world', 'object_0', 'object_1'}  # the floor and the cubes, not the robot

    def bit_filter(model):
        ct, ca = model.geom_contype[:, None], model.geom_conaffinity[None, :]
        return ((ct & ca) | (ct.T & ca.T)) > 0

    others = np.flatnonzero(m.geom_contype != m.geom_contype[boxed[0]])  # every pair without a box collides as in OGBench
    np.testing.assert_array_equal(bit_filter(m)[np.ix_(others, others)], bit_filter(pm)[np.ix_(others, others)])
    with pytest.raises(ValueError, match='known'):
        model_edits.apply(m, ('no_such_edit',))
    # the diagnostic model of bench/oracle_one_step.py --keep-meshes: the named links keep OGBench's meshes, which
    # collide as in OGBench (not with the boxes' bit), and only their spare visual geoms stay visual
    kept = model_edits.apply(copy.deepcopy(pm), keep_meshes=('base', 'left_spring_link'))
    names = {g: pm.body(pm.geom_bodyid[g]).name.split('/')[-1] for g in boxed}
    for g in boxed:
        if names[g] in ('base', 'left_spring_link'):
            for field in ('geom_type', 'geom_dataid', 'geom_size', 'geom_contype', 'geom_conaffinity'):
                np.testing.assert_array_equal(getattr(kept, field)[g], getattr(pm, field)[g], err_msg=field)
            spare = [h for h in range(pm.ngeom) if pm.geom_bodyid[h] == pm.geom_bodyid[g] and h != g]
            assert (kept.geom_type[spare] == pm.geom_type[spare]).all() and not kept.geom_contype[spare].any()
        else:
            assert kept.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX and kept.geom_contype[g] == m.geom_contype[g]
    with pytest.raises(ValueError, match='not gripper bodies with meshes'):
        model_edits.apply(copy.deepcopy(pm), keep_meshes=('left_pad',))


def test_hull_boxes_contain_the_hull_and_shrink_with_more_boxes():
    """Every point of the hull (convex combinations of vertices, many across the cut planes) lies in a box; one
    box is the bounding box; more boxes never add volume and here remove some."""
    from envs.model_edits import hull_boxes

    rng = np.random.default_rng(0)
    vert = rng.normal(size=(300, 3)) * (0.03, 0.01, 0.02)
    vert = vert[np.linalg.norm(vert / (0.03, 0.01, 0.02), axis=1) < 2] @ np.array([[1, 0.4, 0], [0, 1, 0], [0.3, 0, 1]])
    picks = rng.integers(0, len(vert), size=(20000, 4))
    points = np.einsum('nk,nkd->nd', rng.dirichlet(np.ones(4), size=20000), vert[picks])
    volumes = []
    for n in (1, 2, 4):
        boxes = hull_boxes(vert, n, cuts=24)
        assert len(boxes) <= n
        inside = np.zeros(len(points), bool)
        for lo, hi in boxes:
            inside |= ((points >= lo - 1e-12) & (points <= hi + 1e-12)).all(axis=1)
        assert inside.all(), (n, (~inside).sum())
        volumes.append(sum(np.prod(hi - lo) for lo, hi in boxes))
    np.testing.assert_allclose(volumes[0], np.prod(vert.max(axis=0) - vert.min(axis=0)))
    assert volumes[0] > volumes[1] >= volumes[2]


def test_gripper_slab_boxes_contain_the_hulls_collide_in_c_mujoco_and_stay_behind_the_pads():
    """gripper_meshes_to_slab_boxes: each Robotiq link's mesh becomes boxes (its own geom and the visual geoms
    of its body, and for the followers of their pads) that together contain MuJoCo's hull of the mesh; C MuJoCo finds contacts with every box (the
    visual geoms are missing from the compile-time BVH, so the edit turns the mid phase off); the fingertip
    boxes reach no closer to the other finger than the pads do (finding 34)."""
    from envs import model_edits

    env = ogbench.make_env_and_datasets('cube-single-play-singletask-task2-v0', env_only=True)
    env.reset(seed=0)
    pm = copy.deepcopy(env.unwrapped._model)
    m = model_edits.apply(env.unwrapped._model, (model_edits.CYLINDERS_TO_BOXES, model_edits.GRIPPER_MESHES_TO_SLAB_BOXES))
    links = [g for g in range(pm.ngeom) if pm.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
             and 'robotiq' in pm.body(pm.geom_bodyid[g]).name and (pm.geom_contype[g] or pm.geom_conaffinity[g])]
    boxes = {g: _gripper_link_boxes(m, pm.geom_bodyid[g]) for g in links}
    assert len(links) == 10  # a follower also takes its pads' visual geoms, the other links their own one
    assert {pm.body(pm.geom_bodyid[g]).name.split('/')[-1]: len(b) for g, b in boxes.items()} == {
        f'{side}_{link}': 4 if link == 'follower' else 2 for side in ('left', 'right')
        for link in ('driver', 'coupler', 'spring_link', 'follower')} | {'base_mount': 2, 'base': 2}
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    pd, d = mujoco.MjData(pm), mujoco.MjData(m)
    mujoco.mj_kinematics(pm, pd)
    mujoco.mj_kinematics(m, d)
    for g, own in boxes.items():
        world = pd.geom_xpos[g] + model_edits.hull_vertices(pm, pm.geom_dataid[g]) @ pd.geom_xmat[g].reshape(3, 3).T
        inside = np.zeros(len(world), bool)
        for h in own:
            local = (world - d.geom_xpos[h]) @ d.geom_xmat[h].reshape(3, 3)
            inside |= (np.abs(local) <= m.geom_size[h] + 1e-7).all(axis=1)
        assert inside.all(), pm.body(pm.geom_bodyid[g]).name

    cube = m.body('object_0').id
    qadr = m.jnt_qposadr[m.body_jntadr[cube]]
    for h in sum(boxes.values(), []):  # the cube at a box's centre touches that box
        mujoco.mj_resetData(m, d)
        mujoco.mj_kinematics(m, d)
        d.qpos[qadr:qadr + 3] = d.geom_xpos[h]
        mujoco.mj_forward(m, d)
        assert any(h in (c.geom1, c.geom2) for c in d.contact[:d.ncon]), m.geom(h)

    mujoco.mj_kinematics(m, d)
    for side, other in (('right', 'left'), ('left', 'right')):
        pads = [h for h in range(m.ngeom) if m.body(m.geom_bodyid[h]).name == f'ur5e/robotiq/{side}_pad'
                and m.geom_contype[h]]
        inward = d.xpos[m.body(f'ur5e/robotiq/{other}_pad').id] - d.xpos[m.body(f'ur5e/robotiq/{side}_pad').id]
        inward /= np.linalg.norm(inward)

        def reach(h):
            corners = np.array(np.meshgrid(*[(-1, 1)] * 3)).reshape(3, -1).T * m.geom_size[h]
            return ((d.geom_xpos[h] + corners @ d.geom_xmat[h].reshape(3, 3).T) @ inward).max()

        follower = next(g for g in links if pm.body(pm.geom_bodyid[g]).name == f'ur5e/robotiq/{side}_follower')
        assert max(reach(h) for h in boxes[follower]) < max(reach(h) for h in pads)


def test_fitted_fingertip_boxes_cover_the_hull_outside_the_pads_and_reach_less_past_it():
    """gripper_meshes_to_fitted_slab_boxes (the JAX model since finding 50): each follower's four boxes contain
    every point of its hull that its pads do not, no box reaches closer to the other finger than the hull does,
    and over the pads' span and beyond the tip the boxes reach at most 1.5 mm past hull and pads, where the slab
    boxes of finding 34 reached 4.2 mm (and touched cubes that OGBench's meshes do not)."""
    from scipy.spatial import ConvexHull

    from envs import model_edits

    assert model_edits.GRIPPER_MESHES_TO_FITTED_SLAB_BOXES in model_edits.JAX_EDITS
    env = ogbench.make_env_and_datasets('cube-single-play-singletask-task2-v0', env_only=True)
    env.reset(seed=0)
    pm = copy.deepcopy(env.unwrapped._model)
    models = {e: model_edits.apply(copy.deepcopy(pm), (model_edits.CYLINDERS_TO_BOXES, e))
              for e in (model_edits.GRIPPER_MESHES_TO_SLAB_BOXES, model_edits.GRIPPER_MESHES_TO_FITTED_SLAB_BOXES)}
    rng = np.random.default_rng(0)
    pd = mujoco.MjData(pm)
    mujoco.mj_kinematics(pm, pd)
    corners = np.array(np.meshgrid(*[(-1, 1)] * 3)).reshape(3, -1).T
    for side in ('left', 'right'):
        g = next(h for h in range(pm.ngeom) if pm.body(pm.geom_bodyid[h]).name == f'ur5e/robotiq/{side}_follower'
                 and pm.geom_type[h] == mujoco.mjtGeom.mjGEOM_MESH and pm.geom_contype[h])
        world = pd.geom_xpos[g] + model_edits.hull_vertices(pm, pm.geom_dataid[g]) @ pd.geom_xmat[g].reshape(3, 3).T
        hull = ConvexHull(world)
        points = np.einsum('nk,nkd->nd', rng.dirichlet(np.ones(4), 20000), world[rng.integers(0, len(world), (20000, 4))])
        pads = [h for h in range(pm.ngeom) if pm.body(pm.geom_bodyid[h]).name == f'ur5e/robotiq/{side}_pad'
                and pm.geom_contype[h]]

        def local(x, h, d):
            return (x - d.geom_xpos[h]) @ d.geom_xmat[h].reshape(3, 3)

        in_pads = np.any([(np.abs(local(points, h, pd)) <= pm.geom_size[h]).all(axis=1) for h in pads], axis=0)
        other = pd.xpos[pm.body(f'ur5e/robotiq/{"left" if side == "right" else "right"}_pad').id]
        inward = (other - pd.xpos[pm.body(f'ur5e/robotiq/{side}_pad').id])
        inward /= np.linalg.norm(inward)
        along = pd.geom_xpos[pads[0]] - pd.geom_xpos[pads[1]]  # the finger: the two pads lie along it
        along *= np.sign(along @ (pd.geom_xpos[pads].mean(axis=0) - world.mean(axis=0)))  # towards the tip
        start = min(((pd.geom_xpos[h] + corners * pm.geom_size[h] @ pd.geom_xmat[h].reshape(3, 3).T) @ along).min()
                    for h in pads)
        worst = {}
        for edit, m in models.items():
            d = mujoco.MjData(m)
            mujoco.mj_kinematics(m, d)
            boxes = _gripper_link_boxes(m, pm.geom_bodyid[g])
            assert len(boxes) == 4
            inside = np.any([(np.abs(local(points, h, d)) <= m.geom_size[h] + 1e-7).all(axis=1) for h in boxes], axis=0)
            covered = inside | in_pads if edit == model_edits.GRIPPER_MESHES_TO_FITTED_SLAB_BOXES else inside
            assert covered.all(), (side, edit, (~covered).sum())
            box_corners = np.concatenate([d.geom_xpos[h] + (corners * m.geom_size[h]) @ d.geom_xmat[h].reshape(3, 3).T
                                          for h in boxes])
            assert (box_corners @ inward).max() <= (world @ inward).max() + 1e-7, (side, edit)
            near_tip = box_corners[box_corners @ along >= start - 1e-9]
            past_hull = np.maximum((near_tip @ hull.equations[:, :3].T + hull.equations[:, 3]).max(axis=1), 0)
            past_pads = np.min([np.linalg.norm(np.maximum(np.abs(local(near_tip, h, pd)) - pm.geom_size[h], 0), axis=1)
                                for h in pads], axis=0)
            worst[edit] = np.minimum(past_hull, past_pads).max()
        assert worst[model_edits.GRIPPER_MESHES_TO_FITTED_SLAB_BOXES] < 1.5e-3 < 4e-3 < worst[model_edits.GRIPPER_MESHES_TO_SLAB_BOXES], worst


def test_mjx_jax_cube_env_pairs_every_gripper_box_with_the_cube():
    """MJX pairs geoms by their bits, not by a compile-time BVH: the port pairs every gripper box (both of each
    link) with the cube, and none with the robot."""
    from envs import registry

    env = registry.make('cube-single-play-singletask-task2-v0', impl='jax')
    m = env.mj_model
    boxes = [g for g in range(m.ngeom) if 'robotiq' in m.body(m.geom_bodyid[g]).name
             and m.geom_contype[g] and not m.geom_conaffinity[g]]
    assert len(boxes) == 24 and (m.geom_type[boxes] == mujoco.mjtGeom.mjGEOM_BOX).all()
    cube = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name == 'object_0' and m.geom_contype[g]]
    from mujoco.mjx._src.collision_driver import geom_pairs  # what MJX collides (mujoco-mjx is pinned < 3.18)

    pairs = {tuple(sorted((int(g1), int(g2)))) for g1, g2, _ in geom_pairs(env.model)}
    assert all(tuple(sorted((g, c))) in pairs for g in boxes for c in cube)
    assert not any(tuple(sorted((g, h))) in pairs for g in boxes for h in range(m.ngeom)  # nor the robot
                   if m.body(m.geom_bodyid[h]).name.startswith('ur5e/'))
