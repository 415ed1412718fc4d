"""The compiled multi-member loop: member independence, chunking, resume == uninterrupted."""

import dataclasses
import os

import jax
import numpy as np
import pytest

from vgfm_mjx import logs
from vgfm_mjx.agents.vgfm import VGFMConfig
from vgfm_mjx.checkpointing import Checkpointer
from vgfm_mjx.data.ogbench_data import OfflineData
from vgfm_mjx.runner import train
from vgfm_mjx.training import (DeviceData, RunConfig, build_agent, chunk_plan, config_differences, init_members,
                               make_train_chunk, ogbench_score)

SMALL = VGFMConfig(hidden_dims=(32, 32), batch_size=32, target_flow_steps=2, flow_steps=2)


def _data(n=500, tasks=(1, 2)):
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((n, 6)).astype(np.float32)
    rewards = -(rng.random((len(tasks), n)) < 0.8).astype(np.float32)
    return OfflineData(observations=obs, actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                       next_observations=np.roll(obs, -1, 0), rewards=rewards, masks=-rewards,
                       terminals=np.zeros(n, np.float32), tasks=tasks)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_member_of_a_vmapped_run_equals_a_single_member_run():
    agent = build_agent(SMALL, 6, 2)
    data = DeviceData.from_offline(_data())
    members = [dict(member=i, seed=s, alpha=a, task=t) for i, (s, a, t) in enumerate([(0, 1.0, 1), (3, 10.0, 2), (5, 1.0, 1)])]
    chunk = make_train_chunk(agent)
    many, many_metrics = chunk(init_members(agent, members, (1, 2)), data, 25)
    single, single_metrics = chunk(init_members(agent, [dict(members[1], member=0)], (1, 2)), data, 25)
    for a, b in zip(_leaves(jax.tree_util.tree_map(lambda x: x[1], many)), _leaves(jax.tree_util.tree_map(lambda x: x[0], single))):
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6)
    np.testing.assert_allclose(many_metrics['critic/loss'][1], single_metrics['critic/loss'][0], rtol=1e-5)
    # members really differ (own seed, alpha and task row)
    assert not np.allclose(_leaves(many.actor_params)[0][0], _leaves(many.actor_params)[0][1])


def test_members_sharing_a_seed_share_initialisation_and_batches():
    agent = build_agent(SMALL, 6, 2)
    members = [dict(member=0, seed=7, alpha=1.0, task=1), dict(member=1, seed=7, alpha=100.0, task=1)]
    states = init_members(agent, members, (1,))
    for leaf in _leaves(states.actor_params):
        np.testing.assert_array_equal(leaf[0], leaf[1])
    np.testing.assert_array_equal(np.asarray(states.alpha), [1.0, 100.0])


def test_chunk_plan_depends_only_on_step_numbers():
    full = chunk_plan(0, 1000, 300, 500)
    assert full == [(300, False), (200, True), (300, False), (200, True)]
    assert chunk_plan(500, 1000, 300, 500) == full[2:]
    assert sum(n for n, _ in chunk_plan(0, 1050, 100, 500)) == 1050
    assert chunk_plan(0, 1050, 100, 500)[-1] == (50, True)


def test_ogbench_score_is_mean_of_last_three_evaluations():
    s = {100: np.array([0.0, 0.0]), 200: np.array([0.2, 0.4]), 300: np.array([0.4, 0.4]), 400: np.array([0.6, 1.0])}
    np.testing.assert_allclose(ogbench_score(s), [0.4, 0.6])


def test_config_differences_ignore_run_length_only():
    a = RunConfig(agent=SMALL)
    assert config_differences(a, dataclasses.replace(a, steps=5)) == {}
    d = config_differences(a, dataclasses.replace(a, alphas=(1.0,), agent=SMALL.replace(lr=1.0)))
    assert set(d) == {'alphas', 'agent.lr'}
    assert RunConfig.from_json(a.to_json()) == a


def test_resume_equals_uninterrupted(tmp_path):
    data = _data()
    cfg = RunConfig(env_id='cube-single-play-singletask-task1-v0', seeds=(0, 1), alphas=(3.0,), tasks=(1, 2),
                    steps=60, eval_interval=20, eval_episodes=0, log_interval=7, agent=SMALL)
    train(cfg, str(tmp_path / 'full'), data=data, progress=False)

    part = str(tmp_path / 'part')
    train(dataclasses.replace(cfg, steps=40), part, data=data, progress=False)
    # an interruption after the checkpoint at 40 leaves log rows beyond it; resuming must drop them
    logs.append_rows(os.path.join(part, logs.TRAIN_LOG), [{'step': 47, 'member': 0, 'junk': True}])
    train(cfg, part, resume=True, data=data, progress=False)

    agent = build_agent(SMALL, 6, 2)
    abstract = jax.eval_shape(lambda: init_members(agent, cfg.members(), cfg.tasks))
    full_state = Checkpointer(str(tmp_path / 'full'), create=False).restore(60, abstract)
    part_state = Checkpointer(part, create=False).restore(60, abstract)
    for a, b in zip(_leaves(full_state), _leaves(part_state)):
        np.testing.assert_array_equal(a, b)
    assert Checkpointer(part, create=False).steps() == [20, 40, 60]
    rows = logs.read_rows(os.path.join(part, logs.TRAIN_LOG))
    full_rows = logs.read_rows(os.path.join(str(tmp_path / 'full'), logs.TRAIN_LOG))
    assert not any(r.get('junk') for r in rows)
    assert [(r['step'], r['member']) for r in rows] == [(r['step'], r['member']) for r in full_rows]
    np.testing.assert_allclose([r['critic/loss'] for r in rows], [r['critic/loss'] for r in full_rows], rtol=0, atol=0)


def test_nan_stops_training_without_saving(tmp_path):
    from vgfm_mjx.training import TrainingDivergedError

    data = _data()
    data.rewards[:] = np.nan
    cfg = RunConfig(env_id='cube-single-play-singletask-task1-v0', seeds=(0,), alphas=(3.0,), tasks=(1, 2),
                    steps=20, eval_interval=10, eval_episodes=0, log_interval=10, agent=SMALL)
    with pytest.raises(TrainingDivergedError, match='NaN'):
        train(cfg, str(tmp_path / 'nan'), data=data, progress=False)
    assert Checkpointer(str(tmp_path / 'nan'), create=False).steps() == []


def test_bfloat16_compute_trains_with_float32_parameters():
    agent = build_agent(SMALL.replace(compute_dtype='bfloat16'), 6, 2)
    data = DeviceData.from_offline(_data())
    states = init_members(agent, [dict(member=0, seed=0, alpha=1.0, task=1)], (1, 2))
    new, metrics = make_train_chunk(agent)(states, data, 10)
    assert all(leaf.dtype == np.float32 for leaf in _leaves(new.actor_params) + _leaves(new.critic_params))
    assert all(np.isfinite(v).all() for v in jax.device_get(metrics).values())
    assert not np.allclose(_leaves(new.actor_params)[0], _leaves(states.actor_params)[0])


def test_train_chunk_compiler_options_concurrent_on_gpu_only_and_yield_to_xla_flags(monkeypatch):
    from vgfm_mjx import training

    monkeypatch.delenv('XLA_FLAGS', raising=False)
    assert training.gpu_chunk_compiler_options() == {}  # this CPU: XLA's defaults
    monkeypatch.setattr(training.jax, 'default_backend', lambda: 'gpu')
    assert training.gpu_chunk_compiler_options() == {training.SCHEDULING_FLAG: 'CONCURRENT'}
    monkeypatch.setenv('XLA_FLAGS', f'--{training.SCHEDULING_FLAG}=LHS')  # the user's choice wins
    assert training.gpu_chunk_compiler_options() == {}


def test_train_chunk_accepts_the_gpu_scheduling_option():
    # XLA checks option names and values on every backend, so a misspelt option fails here as it would on a GPU;
    # on the CPU the scheduling of CUDA graphs does not apply and the result is unchanged.
    from vgfm_mjx.training import SCHEDULING_FLAG

    agent = build_agent(SMALL, 6, 2)
    data = DeviceData.from_offline(_data())
    states = init_members(agent, [dict(member=0, seed=0, alpha=1.0, task=1)], (1, 2))
    plain, _ = make_train_chunk(agent)(states, data, 5)
    concurrent, _ = make_train_chunk(agent, compiler_options={SCHEDULING_FLAG: 'CONCURRENT'})(states, data, 5)
    for a, b in zip(_leaves(plain), _leaves(concurrent)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(Exception, match='not a valid enum value'):
        make_train_chunk(agent, compiler_options={SCHEDULING_FLAG: 'CONCURENT'})(states, data, 5)


def test_compiled_step_names_its_sources_and_the_byte_estimate_follows_xla():
    # bench/trace_summary.py splits a profile's time and bytes by the update's named scopes; they must survive
    # into the optimized HLO, and its byte estimate must stay near XLA's own count (its documented caveat).
    from bench.trace_summary import SCOPES, hlo_kernels

    agent = build_agent(SMALL, 6, 2)
    data = DeviceData.from_offline(_data())
    states = init_members(agent, [dict(member=i, seed=i, alpha=1.0, task=1) for i in range(2)], (1, 2))
    compiled = make_train_chunk(agent).lower(states, data, 1).compile()
    kernels = hlo_kernels(compiled.as_text())
    per_scope = {s: sum(k['bytes'] for k in kernels.values() if k['scope'] == s) for s in SCOPES + ('other',)}
    assert all(per_scope[s] > 0 for s in SCOPES), per_scope
    assert per_scope['other'] < 0.2 * sum(per_scope.values()), per_scope
    cost = compiled.cost_analysis()
    xla_bytes = (cost[0] if isinstance(cost, (list, tuple)) else cost)['bytes accessed']
    assert 0.9 < sum(per_scope.values()) / xla_bytes < 1.1  # equal to 0.1% on this CPU


class _FakeBackend:
    """Stands in for an evaluation backend: results are a function of the policy's actions on fixed inputs and
    of the episode seeds, so they tell which parameters were evaluated; each call takes a little while."""

    name = 'fake'

    def __init__(self, obs_dim, fail_at_call=None):
        self.obs_dim, self.fail_at_call, self.calls = obs_dim, fail_at_call, []

    def run_many(self, policies, actor_params, seeds, key):
        import threading
        import time

        self.calls.append(threading.current_thread().name)
        if self.fail_at_call == len(self.calls):
            raise RuntimeError('evaluation failed')
        time.sleep(0.2)
        m, e = seeds.shape
        obs = np.linspace(-1, 1, m * e * self.obs_dim, dtype=np.float32).reshape(m, e, self.obs_dim)
        out = []
        for policy in policies:
            actions = np.asarray(policy(actor_params, obs, jax.random.split(key, m)))
            out.append({'success': (actions[..., 0] > 0).astype(np.float32), 'length': (1 + seeds % 7).astype(np.float32)})
        return out

    def close(self):
        pass


def _eval_cfg(steps):
    return RunConfig(env_id='cube-single-play-singletask-task1-v0', seeds=(0, 1), alphas=(3.0,), tasks=(1,),
                     steps=steps, eval_interval=20, eval_episodes=6, log_interval=10, agent=SMALL)


def _eval_rows(run_dir):
    return [(r['step'], r['member'], r['success'], r['mean_length'])
            for r in logs.read_rows(os.path.join(run_dir, logs.EVAL_LOG))]


def test_evaluation_beside_training_gives_the_results_of_evaluation_in_turn(tmp_path, monkeypatch):
    import vgfm_mjx.runner as runner

    data = _data(tasks=(1,))
    backends = []
    monkeypatch.setattr(runner, 'make_backend', lambda *a, **k: backends.append(_FakeBackend(6)) or backends[-1])
    runs, timing = {}, {}
    for overlap in ('off', 'on'):
        runs[overlap] = str(tmp_path / overlap)
        timing[overlap] = train(_eval_cfg(40), runs[overlap], data=data, progress=False, eval_overlap=overlap)['timing']
    assert [b.calls for b in backends] == [['MainThread'] * 2, ['vgfm-eval_0'] * 2]
    # the fake evaluation sleeps 0.2 s a call: in turn it is all waited for; beside training it is timed in its
    # thread, and the waits for it cannot exceed it
    assert timing['off']['eval_wait_s'] >= 0.4 and timing['off']['eval_beside_s'] == 0
    assert timing['on']['eval_beside_s'] >= 0.4 and timing['on']['eval_wait_s'] <= timing['on']['eval_beside_s']
    rows = {k: _eval_rows(v) for k, v in runs.items()}
    assert [r[0] for r in rows['on']] == [20, 20, 40, 40]
    assert rows['on'] == rows['off']
    for run_dir in runs.values():  # redrawn after each evaluation: in a thread of its own when beside training
        assert sorted(f for f in os.listdir(run_dir) if f.endswith('.png')) == ['learning_curves.png']  # no partial
        with open(os.path.join(run_dir, 'learning_curves.png'), 'rb') as f:
            assert f.read(8) == b'\x89PNG\r\n\x1a\n'
    agent = build_agent(SMALL, 6, 2)
    abstract = jax.eval_shape(lambda: init_members(agent, _eval_cfg(40).members(), (1,)))
    states = [Checkpointer(v, create=False).restore(40, abstract) for v in runs.values()]
    for a, b in zip(_leaves(states[0]), _leaves(states[1])):
        np.testing.assert_array_equal(a, b)

    # A stop after the checkpoint at 20 was saved and before its evaluation ended leaves no rows for 20: resuming
    # evaluates that checkpoint first.
    part = str(tmp_path / 'part')
    train(_eval_cfg(20), part, data=data, progress=False, eval_overlap='on')
    os.remove(os.path.join(part, logs.EVAL_LOG))
    summary = train(_eval_cfg(40), part, resume=True, data=data, progress=False, eval_overlap='on')
    assert _eval_rows(part) == rows['on']
    assert summary['eval_steps'] == [20, 40]
    assert backends[-1].calls == ['MainThread', 'vgfm-eval_0']


def test_a_failed_evaluation_beside_training_stops_the_run(tmp_path, monkeypatch):
    import vgfm_mjx.runner as runner

    monkeypatch.setattr(runner, 'make_backend', lambda *a, **k: _FakeBackend(6, fail_at_call=2))
    run = str(tmp_path / 'run')
    with pytest.raises(RuntimeError, match='evaluation failed'):
        train(_eval_cfg(60), run, data=_data(tasks=(1,)), progress=False, eval_overlap='on')
    assert [r[0] for r in _eval_rows(run)] == [20, 20]  # the one evaluation that ended
    assert Checkpointer(run, create=False).steps() == [20, 40]  # saved before its evaluation began


@pytest.mark.parametrize('xla_gemm', [False, True])
def test_pallas_layers_train_members_as_the_flax_networks_do(xla_gemm):
    """VGFMConfig.pallas_layers inside the compiled loop (the kernels vmapped over members, in Pallas's interpreter
    here; with xla_gemm only the epilogues): after a few updates of two members, the same parameters as the flax
    networks, up to float32 rounding. Adam's first updates hardly depend on the gradients' scale, so that is checked
    in test_agent.py."""
    data = DeviceData.from_offline(_data())
    members = [dict(member=0, seed=0, alpha=1.0, task=1), dict(member=1, seed=4, alpha=10.0, task=2)]
    finals = []
    for config in (SMALL, SMALL.replace(pallas_layers=True, pallas_tiles=(16, 16, 4), pallas_xla_gemm=xla_gemm)):
        agent = build_agent(config, 6, 2)
        finals.append(make_train_chunk(agent)(init_members(agent, members, (1, 2)), data, 3)[0])
    flax_state, pallas_state = finals
    for a, b in zip(_leaves(pallas_state.actor_params) + _leaves(pallas_state.critic_params),
                    _leaves(flax_state.actor_params) + _leaves(flax_state.critic_params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert not np.allclose(_leaves(pallas_state.critic_params)[-1][0], _leaves(pallas_state.critic_params)[-1][1])


_TWO_DEVICES = r'''
import dataclasses, sys
import jax, numpy as np
sys.path.insert(0, sys.argv[1])
from tests.test_training import SMALL, _data, _leaves
from vgfm_mjx.checkpointing import Checkpointer
from vgfm_mjx.runner import train
from vgfm_mjx.training import RunConfig, build_agent, init_members

assert len(jax.local_devices()) == 2, jax.local_devices()
out, data = sys.argv[2], _data()
cfg = RunConfig(env_id='cube-single-play-singletask-task1-v0', seeds=(0, 1), alphas=(3.0,), tasks=(1, 2),
                steps=30, eval_interval=15, eval_episodes=0, log_interval=5, agent=SMALL)
split = train(cfg, out + '/split', data=data, progress=False)  # devices: as many as divide the 4 members
one = train(cfg, out + '/one', data=data, progress=False, devices=1)
train(dataclasses.replace(cfg, steps=15), out + '/part', data=data, progress=False)
train(cfg, out + '/part', resume=True, data=data, progress=False)
abstract = jax.eval_shape(lambda: init_members(build_agent(SMALL, 6, 2), cfg.members(), cfg.tasks))
states = {name: Checkpointer(f'{out}/{name}', create=False).restore(30, abstract) for name in ('split', 'one', 'part')}
for a, b, c in zip(_leaves(states['split']), _leaves(states['one']), _leaves(states['part'])):
    np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6)  # batched shapes differ: equal to rounding
    np.testing.assert_array_equal(a, c)  # resumed on the same devices: exact
assert not np.allclose(_leaves(states['split'].actor_params)[0][0], _leaves(states['split'].actor_params)[0][3])
# the Pallas layers (train.py's GPU default; Pallas's interpreter here) inside the per-device chunks
from vgfm_mjx.training import DeviceData, make_train_chunk, member_mesh, replicate, shard_members
pallas = build_agent(SMALL.replace(pallas_layers=True, pallas_xla_gemm=True), 6, 2)
start, device_data, mesh = init_members(pallas, cfg.members(), cfg.tasks), DeviceData.from_offline(data), member_mesh(4)
split_p, _ = make_train_chunk(pallas, mesh=mesh)(shard_members(start, mesh), replicate(device_data, mesh), 3)
one_p, _ = make_train_chunk(pallas)(start, device_data, 3)
for a, b in zip(_leaves(split_p), _leaves(one_p)):
    np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6)
print('devices', split['timing']['devices'], one['timing']['devices'])
'''


def test_members_split_over_two_devices_train_as_on_one(tmp_path):
    """Two host devices (a fresh process: jax fixes its device count at start): the members split over both train to
    the parameters one device gives (to rounding), a run resumed on both equals the uninterrupted one exactly, their
    checkpoints restore in this one-device process, and the Pallas layers run inside the per-device chunks."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS=os.environ.get('XLA_FLAGS', '') + ' --xla_force_host_platform_device_count=2',
               JAX_PLATFORMS='cpu')
    done = subprocess.run([sys.executable, '-c', _TWO_DEVICES, root, str(tmp_path)], env=env, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert 'devices 2 1' in done.stdout
    # this process has one device: a checkpoint saved from two restores here (eval.py on another machine)
    cfg = RunConfig(seeds=(0, 1), tasks=(1, 2), agent=SMALL)
    abstract = jax.eval_shape(lambda: init_members(build_agent(SMALL, 6, 2), cfg.members(), cfg.tasks))
    split = Checkpointer(str(tmp_path / 'split'), create=False).restore(30, abstract)
    one = Checkpointer(str(tmp_path / 'one'), create=False).restore(30, abstract)
    for a, b in zip(_leaves(split), _leaves(one)):
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6)


def test_devices_that_do_not_fit_are_a_clear_error():
    from vgfm_mjx.training import member_mesh

    assert member_mesh(3) is None  # one CPU device here: nothing to split
    with pytest.raises(ValueError, match='sees 1 cpu device'):
        member_mesh(4, devices=2)
