"""MJX ports: registry, the mjx evaluation backend, and OGBench's success/termination timing (CPU)."""

import numpy as np
import pytest

from envs import registry


def test_registry_lists_ports_and_rejects_unknown_ids():
    ids = registry.known_env_ids()
    assert 'cube-single-play-singletask-task2-v0' in ids and 'cube-double-play-singletask-v0' in ids
    assert registry.has_port('cube-single-play-singletask-task5-v0')
    assert not registry.has_port('cube-single-play-singletask-task6-v0')
    assert registry.has_port('scene-play-singletask-v0') and registry.has_port('antmaze-giant-navigate-singletask-task3-v0')
    assert registry.has_port('humanoidmaze-large-navigate-singletask-task5-v0')
    assert registry.has_port('antsoccer-arena-navigate-singletask-v0')
    assert not registry.has_port('puzzle-3x3-play-singletask-task1-v0')  # not one of the paper's groups
    with pytest.raises(registry.UnknownEnvError, match='cube-single-play-singletask-task1-v0'):
        registry.make('cube-triple-play-singletask-task1-v0')


def test_resolve_backend():
    from vgfm_mjx.evaluation import make_backend, resolve_backend

    assert resolve_backend('cpu', 'cube-single-play-singletask-task2-v0') == 'cpu'
    assert resolve_backend('auto', 'cube-single-play-singletask-task2-v0') == 'cpu'  # no GPU here
    assert resolve_backend('auto', 'antmaze-large-navigate-singletask-v0') == 'cpu'
    with pytest.raises(ValueError, match='unknown eval backend'):
        resolve_backend('gpu', 'cube-single-play-singletask-task2-v0')
    with pytest.raises(ValueError, match='no MJX port'):
        make_backend('mjx', ['puzzle-3x3-play-singletask-task1-v0'], 1)


def test_auto_picks_warp_on_a_gpu_only_where_its_parity_is_measured(monkeypatch):
    import importlib.util

    from vgfm_mjx import evaluation

    monkeypatch.setattr(evaluation.jax, 'default_backend', lambda: 'gpu')
    monkeypatch.setattr(registry, 'DEFAULT_READY', {'cube-single-play': ('warp',)})
    real_find_spec = importlib.util.find_spec
    for warp_installed in (True, False):
        monkeypatch.setattr(importlib.util, 'find_spec',
                            lambda name, *a: (object() if warp_installed else None) if name == 'warp' else real_find_spec(name, *a))
        impl = 'warp' if warp_installed else 'jax'
        assert evaluation.resolve_mjx_impl('auto') == impl
        assert evaluation.resolve_mjx_impl('jax') == 'jax'
        expected = 'mjx' if warp_installed else 'cpu'  # default-ready on Warp only
        assert evaluation.resolve_backend('auto', 'cube-single-play-singletask-task2-v0') == expected
        assert evaluation.resolve_backend('auto', 'cube-single-play-singletask-task2-v0', 'jax') == 'cpu'
        assert evaluation.resolve_backend('auto', 'scene-play-singletask-task2-v0', 'warp') == 'cpu'
        assert evaluation.resolve_backend('auto', 'antmaze-large-navigate-singletask-v0') == 'cpu'
    with pytest.raises(ValueError, match='unknown MJX impl'):
        evaluation.resolve_mjx_impl('cuda')


def test_default_ready_ports_have_their_closed_loop_parity_on_record():
    """Every (port, impl) that 'auto' evaluates in MJX has, for each of its five tasks, envs.parity closed-loop
    JSONs in docs/runs/ with that impl and the model it uses now, which pooled over independent seeds
    (envs.parity_record) hold >= 200 episodes (issue 4's bar) and success rates within 2 standard errors of
    OGBench's."""
    from envs import model_edits, parity_record

    ok = {(r.env_id, r.impl) for r in parity_record.on_record()
          if r.model_edits is not None and list(r.model_edits) == model_edits.recorded(r.impl)
          and r.episodes >= 200 and r.within_2se}
    for dataset, impls in registry.DEFAULT_READY.items():
        for impl in impls:
            missing = [t for t in range(1, registry.NUM_TASKS + 1) if (f'{dataset}-singletask-task{t}-v0', impl) not in ok]
            assert not missing, f'{dataset} on {impl}: no 200-episode closed-loop parity on record for tasks {missing}'


def test_closed_loop_runs_pool_over_seeds_and_count_a_seed_once(tmp_path):
    """Runs of other seeds add their episodes; of runs sharing a seed (the same reset states) only the longest
    counts; a pooled gap outside 2 standard errors fails however the single runs look."""
    import json

    from envs import parity_record

    def write(name, seed, n, cpu, mjx):
        task = {'env_id': 'scene-play-singletask-task5-v0', 'cpu_success': cpu / n, 'mjx_success': mjx / n}
        run = {'policy': 'oracle, noise 0.1', 'sides': ['cpu', 'mjx'], 'episodes_per_task': n, 'tasks': [task]}
        (tmp_path / name).write_text(json.dumps({'impl': 'warp', 'mjx_model_edits': [], 'seed': seed,
                                                 'closed_loop': [run]}))

    write('a.json', 0, 100, 90, 81)   # z -1.82: within 2 SE alone
    write('b.json', 0, 50, 45, 45)    # the first 50 episodes of a.json: not counted again
    write('c.json', 1, 100, 90, 81)   # independent: pooled z -2.58
    (r,) = parity_record.on_record([tmp_path])
    assert (r.episodes, r.seeds, r.cpu_successes, r.mjx_successes) == (200, [0, 1], 180, 162)
    assert abs(r.z + 2.58) < 0.01 and not r.within_2se
    assert r.length_z is None  # these runs carry no per-episode lengths
    table = parity_record.markdown_table([r]).splitlines()  # docs/parity.md's pooled table
    assert len(table) == 3 and table[2].split(' | ')[3:9] == ['200', '0,1', '0.900', '0.810', '-2.58', '**no**']
    runs = {}
    for seed, (cpu, mjx) in enumerate([([10, 20, 30], [12, 22, 35]), ([40, 50], [41, 52])]):
        task = {'env_id': 'cube-double-play-singletask-task4-v0', 'cpu_success': 1.0, 'mjx_success': 1.0,
                'per_episode': {'cpu': {'length': cpu}, 'mjx': {'length': mjx}}}
        runs[f'l{seed}.json'] = {'impl': 'warp', 'mjx_model_edits': [], 'seed': seed, 'closed_loop': [
            {'policy': 'oracle', 'episodes_per_task': len(cpu), 'tasks': [task]}]}
    (tmp_path / 'lengths').mkdir()
    for name, result in runs.items():
        (tmp_path / 'lengths' / name).write_text(json.dumps(result))
    (r,) = parity_record.on_record([tmp_path / 'lengths'])
    lc, lm = np.array([10, 20, 30, 40, 50.]), np.array([12, 22, 35, 41, 52.])
    assert r.episodes == 5 and abs(r.length_z - (lm.mean() - lc.mean()) / np.sqrt(lc.var(ddof=1) / 5 + lm.var(ddof=1) / 5)) < 1e-9
    # one run pooled alone gives the figures envs.parity wrote for it
    from envs.parity import _success_rows

    results = {'cpu': {'success': np.array([[1, 1, 0, 1, 1, 0]], np.float32), 'length': np.array([[9, 7, 20, 8, 6, 20]])},
               'mjx': {'success': np.array([[1, 0, 0, 0, 1, 0]], np.float32), 'length': np.array([[5, 20, 20, 20, 9, 20]])}}
    row = _success_rows(['scene-play-singletask-task5-v0'], results, 6)[0]
    (tmp_path / 'one').mkdir()
    (tmp_path / 'one' / 'r.json').write_text(json.dumps({'impl': 'warp', 'mjx_model_edits': [], 'seed': 0, 'closed_loop': [
        {'policy': 'oracle', 'episodes_per_task': 6, 'tasks': [row]}]}))
    (r,) = parity_record.on_record([tmp_path / 'one'])
    assert r.within_2se == row['within_2se'] and r.z != 0  # z: the row's rates are float32 means
    np.testing.assert_allclose([r.z, r.length_z], [row['z'], row['length_z']], rtol=1e-6)
    (tmp_path / 'd.json').write_text(json.dumps({'impl': 'warp', 'closed_loop': []}))
    with pytest.raises(ValueError, match='no "seed" field'):
        parity_record.on_record([tmp_path])


def test_warp_backend_without_warp_lang_says_how_to_install_it():
    import importlib.util

    from vgfm_mjx.evaluation import make_backend

    if importlib.util.find_spec('warp') is not None:
        pytest.skip('warp-lang is installed here')
    with pytest.raises(ValueError, match=r"warp-lang.*pip install -e '\.\[warp\]'"):
        make_backend('mjx', ['cube-single-play-singletask-task2-v0'], 1, mjx_impl='warp')


@pytest.fixture(scope='module')
def cube_env():
    from envs.cube import CubeMjx

    return CubeMjx('cube-single-play-singletask-task2-v0')


def test_success_timing_matches_ogbench_with_cube_on_goal(cube_env):
    """Cube put on its goal by hand: OGBench (>= 1.2, 'pre' timing) reports success one step late and then
    terminates; the MJX env must report the same reward/success/termination on each step."""
    import jax
    import jax.numpy as jnp
    import mujoco

    env, ref = cube_env, cube_env.reference
    u = ref.unwrapped
    ref.reset(seed=5)
    adr = env.cube_qpos[0]
    u._data.qpos[adr:adr + 3] = u._data.mocap_pos[env.target_mocap[0]]
    u._data.qvel[:] = 0
    mujoco.mj_forward(u._model, u._data)
    state = jax.jit(env.state_from_arrays)(env.reference_arrays(ref))
    step = jax.jit(env.step)
    timeline = []
    for _ in range(3):
        state = step(state, jnp.zeros(5))
        _, reward, terminated, _, info = ref.step(np.zeros(5))
        assert float(state.reward) == reward
        assert bool(state.success) == info['success'] and bool(state.terminated) == terminated
        timeline.append(bool(info['success']))
        if terminated:
            break
    assert terminated and bool(state.done)
    assert timeline == [False, True]  # 'pre': the first step still reports the cached (reset) success


def test_task_number():
    assert registry.task_number('cube-double-play-singletask-task3-v0') == 3
    assert registry.task_number('cube-double-play-singletask-v0') is None


@pytest.mark.slow
def test_plan_oracle_solves_cube_single_in_mjx_and_in_ogbench():
    """OGBench's plan oracle, driven from observations, solves task 2 without plan noise in both the CPU
    reference and the MJX port, through each backend's host-policy rollout (grasping works in MJX physics)."""
    import jax

    from envs.oracles import CubeOraclePolicy
    from vgfm_mjx.evaluation import episode_seeds
    from vgfm_mjx.evaluation.cpu import CPUBackend
    from vgfm_mjx.evaluation.mjx import MJXBackend

    ids = ['cube-single-play-singletask-task2-v0']
    seeds = episode_seeds([0], 1, eval_round=0)
    mjx_backend = MJXBackend(ids, 1, progress=False)
    goals = mjx_backend.env.task_goal_xyzs[mjx_backend.task_index]
    lengths = {}
    for kind, backend in (('cpu', CPUBackend(ids, 1, workers=1)), ('mjx', mjx_backend)):  # MJX's name has its impl
        try:
            res = backend.run(CubeOraclePolicy(mjx_backend.env.reference, goals, 1, noise=0.0),
                              seeds, jax.random.PRNGKey(0))
        finally:
            backend.close()
        assert res['success'].tolist() == [[1.0]], backend.name
        lengths[kind] = int(res['length'][0, 0])
    assert 30 < lengths['cpu'] < 120 and abs(lengths['mjx'] - lengths['cpu']) <= 10, lengths


@pytest.mark.slow  # two cube programs to compile: about 3 minutes on 2 CPU cores
def test_host_policy_rollout_in_world_groups_equals_one_program(cube_env):
    """MJXBackend.run with worlds stepped in groups (the last one padded) gives what one program of all
    worlds gives: the same observations reach the policy, the same results (2 members x 2 episodes)."""
    import jax

    from vgfm_mjx.evaluation import episode_seeds
    from vgfm_mjx.evaluation.mjx import MJXBackend

    w = np.random.default_rng(0).normal(size=(cube_env.observation_size, 5)) * 0.3
    ids = ['cube-single-play-singletask-task2-v0', 'cube-single-play-singletask-task4-v0']
    seeds = episode_seeds([0, 1], 2, eval_round=0)
    seen, results = {}, {}
    for batch in (0, 3):
        backend = MJXBackend(ids, 2, max_steps=2, progress=False, world_batch=batch)
        seen[batch] = []

        def policy(obs, key, seen=seen[batch]):  # deterministic in obs: the groups must not change it
            seen.append(obs)
            return np.tanh(obs @ w)

        results[batch] = backend.run(policy, seeds, jax.random.PRNGKey(0))
    assert len(seen[0]) == len(seen[3]) == 2 and seen[0][0].shape == (2, 2, cube_env.observation_size)
    np.testing.assert_allclose(np.stack(seen[3]), np.stack(seen[0]), rtol=0, atol=1e-9)
    assert not np.allclose(seen[0][0][0, 0], seen[0][0][1, 1])  # distinct episodes, not one state repeated
    for k in ('success', 'length'):
        np.testing.assert_array_equal(results[3][k], results[0][k])
    assert (results[0]['length'] == 2).all()


def _toy_env(steps_per_task=0):
    """An MjxEnv with no physics to compile: an episode lasts `limit` steps, drawn at reset (1..12, plus
    `steps_per_task` times the task index); x sums the first action component; success when an episode ends
    with x > 0. obs: (x, limit, task)."""
    import flax.struct
    import jax
    import jax.numpy as jnp

    from envs.interface import EnvState, MjxEnv

    class Data(flax.struct.PyTreeNode):
        x: jax.Array
        limit: jax.Array
        qpos: jax.Array  # MjxEnv reads its batch shape

        def where(self, keep_old, old):
            return jax.tree.map(lambda n, o: jnp.where(keep_old, o, n), self, old)

    class ToyEnv(MjxEnv):
        observation_size, action_size = 3, 5

        def __init__(self):
            self.sizes = []  # the batch sizes programs were traced for

        def size_for_batch(self, worlds):
            self.sizes.append(worlds)

        def reset_task(self, key, task):
            limit = jax.random.randint(key, (), 1, 13) + steps_per_task * task
            return EnvState.initial(Data(jnp.zeros(()), limit, jnp.zeros(1)), jnp.stack([0.0, limit, task]).astype(jnp.float32), {})

        def step(self, state, action):
            data = state.data.replace(x=state.data.x + action[0])
            step = state.step + 1
            done = step >= data.limit
            return state.replace(data=data, obs=jnp.stack([data.x, data.limit, state.obs[2]]), step=step, done=done,
                                 success=done & (data.x > 0))

    return ToyEnv()


def _toy_backend(task_index, episodes, max_steps, chunk_steps=25, world_batch=0, min_world_batch=0, steps_per_task=0):
    from vgfm_mjx.evaluation.mjx import MJXBackend

    b = MJXBackend.__new__(MJXBackend)  # what __init__ sets, with the toy env instead of a registry port
    b.env, b.precision, b._compiled, b.progress, b.last_compile_s = _toy_env(steps_per_task), 'float32', {}, False, 0.0
    b.num_members, b.episodes, b.task_index = len(task_index), episodes, np.asarray(task_index, np.int32)
    b.max_episode_steps, b.chunk_steps = max_steps, chunk_steps
    b.world_batch, b.min_world_batch = world_batch, min_world_batch
    return b


def test_mjx_backend_rolls_out_members_and_flow_steps():
    """evaluate() through MJXBackend.run_many, on the toy env: two members on different tasks, two T values, one
    jitted rollout. Episodes end at their own steps and stay frozen (length = the reset's limit, capped by the time
    limit), every T starts from the same resets, and results do not depend on the chunk size (a last chunk's
    padding steps change nothing). The cube port's version is the slow test below."""
    import jax

    from vgfm_mjx.agents.vgfm import VGFM, VGFMConfig
    from vgfm_mjx.evaluation import episode_seeds, evaluate

    task_index, episodes, limit = [1, 3], 6, 12
    agent = VGFM(VGFMConfig(hidden_dims=(16,)), 3, 5)
    params = jax.jit(jax.vmap(lambda k: agent.init(k, 1.0, 1).actor_params))(jax.random.split(jax.random.PRNGKey(0), 2))
    seeds = episode_seeds([0, 1], episodes, eval_round=0)
    results = {}
    for chunk in (5, 12):  # 12 = 5 + 5 + 2: the last chunk pads 3 steps
        backend = _toy_backend(task_index, episodes, limit, chunk_steps=chunk, steps_per_task=2)
        results[chunk] = evaluate(backend, agent, params, [1, 2], jax.random.PRNGKey(0), seeds)
        assert backend.env.sizes == [2 * 2 * episodes]  # one program for all T x members x episodes
    env = _toy_env(steps_per_task=2)
    reset_limit = np.array([[int(env.reset_task(jax.random.PRNGKey(int(s)), t).data.limit) for s in row]
                            for row, t in zip(seeds, task_index)])
    for res in results.values():
        assert set(res) == {1, 2}
        for r in res.values():
            assert r['success'].shape == r['length'].shape == (2, episodes)
            np.testing.assert_array_equal(r['length'], np.minimum(reset_limit, limit))
    assert (reset_limit > limit).any() and len(set(reset_limit.ravel().tolist())) > 4  # capped and varied
    for t in (1, 2):
        for k in ('success', 'length'):
            np.testing.assert_array_equal(results[5][t][k], results[12][t][k])
    success = np.stack([results[5][t]['success'] for t in (1, 2)])
    assert 0 < success.mean() < 1  # the policies' actions decide success


@pytest.mark.slow  # compiling the cube port's reset: about 4 minutes on 2 busy CPU cores
def test_cube_resets_are_ogbench_s(cube_env, assert_same_reset_distribution):
    """The cube port's resets against as many of OGBench's: the same distribution in every observation component
    (means, stds and KS tests), and the components OGBench leaves constant equal to its values up to float64
    rounding (1.6e-12 seen)."""
    import jax

    with jax.enable_x64(True):
        obs = np.asarray(jax.jit(jax.vmap(cube_env.reset))(jax.random.split(jax.random.PRNGKey(2), 256)).obs)
    assert obs.shape == (256, cube_env.observation_size) and obs.dtype == np.float64
    stats = assert_same_reset_distribution(cube_env, obs, constant_tol=1e-10)
    assert stats['varying_components'] >= 12  # arm, effector and cube components vary from reset to reset


@pytest.mark.slow  # the cube port's rollout programs: about 4 minutes to compile on 2 CPU cores
def test_mjx_backend_rolls_out_the_cube_port(cube_env):
    """Two members on different tasks, two T values, one jitted rollout of the cube port (shortened time limit,
    run in chunks of 2 steps, so the last chunk's padding step must change nothing)."""
    import jax

    from vgfm_mjx.agents.vgfm import VGFM, VGFMConfig
    from vgfm_mjx.evaluation import episode_seeds, evaluate
    from vgfm_mjx.evaluation.mjx import MJXBackend

    backend = MJXBackend(['cube-single-play-singletask-task2-v0', 'cube-single-play-singletask-task4-v0'], 2,
                         max_steps=3, chunk_steps=2, progress=False)
    assert backend.task_index.tolist() == [1, 3]
    agent = VGFM(VGFMConfig(hidden_dims=(16,)), cube_env.observation_size, 5)
    params = jax.jit(jax.vmap(lambda k: agent.init(k, 1.0, 1).actor_params))(jax.random.split(jax.random.PRNGKey(0), 2))
    seeds = episode_seeds([0, 1], 2, eval_round=0)
    res = evaluate(backend, agent, params, [1, 2], jax.random.PRNGKey(0), seeds)
    assert set(res) == {1, 2}
    for r in res.values():
        assert r['success'].shape == (2, 2) and r['length'].shape == (2, 2)
        assert (r['length'] == 3).all() and (r['success'] == 0).all()


def test_host_policy_rollout_repacks_running_worlds_without_changing_results():
    """MJXBackend.run repacks running worlds into fewer (and halved) groups as episodes end at different
    times: every step the policy sees the same observations, and the episodes end with the same results, as
    in one program of all worlds (the toy env, with random episode lengths, so no physics to compile)."""
    import jax

    seeds = np.arange(14).reshape(2, 7) * 7919
    seen, results, sizes = {}, {}, {}
    for config in ((0, 0), (4, 0), (4, 1)):
        seen[config] = []

        def policy(obs, key, seen=seen[config]):  # deterministic in obs
            seen.append(obs.copy())
            return np.sin(3 * obs[..., :1] + obs[..., 1:2] + obs[..., 2:3]) * np.ones((1, 1, 5))

        backend = _toy_backend([0, 3], 7, 12, world_batch=config[0], min_world_batch=config[1])
        results[config] = backend.run(policy, seeds, jax.random.PRNGKey(0))
        sizes[config] = backend.env.sizes
    lengths = results[(0, 0)]['length']
    assert len(set(lengths.ravel().tolist())) > 4  # episodes end at many different steps
    assert 0 < results[(0, 0)]['success'].mean() < 1
    assert sizes[(0, 0)] == [14] and set(sizes[(4, 0)]) == {4} and {4, 2} <= set(sizes[(4, 1)]), sizes
    for config in ((4, 0), (4, 1)):
        assert len(seen[config]) == len(seen[(0, 0)]) == lengths.max()
        np.testing.assert_array_equal(np.stack(seen[config]), np.stack(seen[(0, 0)]))
        for k in ('success', 'length'):
            np.testing.assert_array_equal(results[config][k], results[(0, 0)][k])


def test_closed_loop_parity_rejects_bad_tasks_and_non_manipulation_ids():
    """envs.parity --closed-loop --tasks: task numbers outside 1..5 and envs without plan oracles fail before
    any backend is built."""
    from envs.parity import closed_loop_success

    with pytest.raises(ValueError, match='tasks must be numbers 1..5'):
        closed_loop_success('cube-double-play-singletask-task2-v0', 2, 0, tasks=(2, 6))
    with pytest.raises(ValueError, match='tasks must be numbers'):
        closed_loop_success('cube-double-play-singletask-task2-v0', 2, 0, tasks=())
    with pytest.raises(NotImplementedError, match='plan oracles'):
        closed_loop_success('antmaze-large-navigate-singletask-task1-v0', 2, 0)
