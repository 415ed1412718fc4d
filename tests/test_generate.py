"""Offline regeneration of OGBench manipulation datasets with OGBench's own plan oracles."""

import hashlib
import os

import numpy as np
import ogbench
import pytest

from vgfm_mjx.data.__main__ import main as data_main
from vgfm_mjx.data.generate import PLAY_DATASETS, generate

SINGLETASK = {
    'cube-single-play-v0': 'cube-single-play-singletask-task2-v0',
    'cube-double-play-v0': 'cube-double-play-singletask-task2-v0',
    'scene-play-v0': 'scene-play-singletask-task2-v0',
    'puzzle-3x3-play-v0': 'puzzle-3x3-play-singletask-task4-v0',
    'puzzle-4x4-play-v0': 'puzzle-4x4-play-singletask-task4-v0',
}


@pytest.mark.parametrize('name', sorted(PLAY_DATASETS))
def test_generated_files_load_through_ogbench(name, tmp_path):
    steps = 120  # long enough for the first oracle plan to finish
    summary = generate(name, episodes=2, steps=steps, seed=3, workers=1, dataset_dir=str(tmp_path), progress=False)
    train_path, val_path = summary['files']
    raw = np.load(train_path)
    assert set(raw.files) >= {'observations', 'actions', 'terminals', 'qpos', 'qvel'}
    assert ('button_states' in raw.files) == (not name.startswith('cube'))
    assert raw['observations'].dtype == np.float32 and raw['actions'].dtype == np.float32
    assert raw['terminals'].dtype == bool and raw['qpos'].dtype == np.float32
    if 'button_states' in raw.files:
        assert raw['button_states'].dtype == np.int64
    assert len(raw['observations']) == 2 * steps and len(np.load(val_path)['observations']) == steps  # >= 1 val episode
    assert np.flatnonzero(raw['terminals']).tolist() == [steps - 1, 2 * steps - 1]  # one terminal, at each episode end
    assert np.abs(raw['actions']).max() <= 1.0

    env, train, val = ogbench.make_env_and_datasets(SINGLETASK[name], dataset_path=train_path, add_info=True)
    assert train['observations'].shape == (2 * (steps - 1), env.observation_space.shape[0])
    assert val['observations'].shape[0] == steps - 1
    # relabelled rewards agree with the task's success test: reward 0 exactly where every subtask holds
    np.testing.assert_array_equal(train['rewards'] == 0, train['masks'] == 0)
    n_subtasks = {'cube-single': 1, 'cube-double': 2, 'scene': 5}.get(name.rsplit('-play', 1)[0])
    if n_subtasks:
        assert train['rewards'].min() >= -n_subtasks and train['rewards'].max() <= 0
    if name.startswith('cube-single'):  # recompute the single cube's success from qpos
        env.reset()
        goal = env.unwrapped._data.mocap_pos[0]
        ok = np.linalg.norm(train['qpos'][:, 14:17] - goal, axis=-1) <= 0.04
        np.testing.assert_array_equal(train['rewards'], ok.astype(np.float32) - 1)
    if name.startswith('cube-single'):
        assert summary['oracle_plans_per_episode'] >= 1 and summary['oracle_plans_reaching_target'] > 0


def _digest(paths):
    return [hashlib.sha256(open(p, 'rb').read()).hexdigest() for p in paths]


def test_same_seed_same_bytes_for_any_worker_count(tmp_path):
    one = generate('cube-double-play-v0', episodes=3, steps=40, seed=11, workers=1, dataset_dir=str(tmp_path / 'a'), progress=False)
    two = generate('cube-double-play-v0', episodes=3, steps=40, seed=11, workers=2, dataset_dir=str(tmp_path / 'b'), progress=False)
    other = generate('cube-double-play-v0', episodes=3, steps=40, seed=12, workers=2, dataset_dir=str(tmp_path / 'c'), progress=False)
    assert _digest(one['files']) == _digest(two['files'])
    assert _digest(one['files']) != _digest(other['files'])


def test_existing_files_are_not_overwritten_without_force(tmp_path, capsys):
    args = ['generate', 'cube-single-play-v0', '--episodes', '1', '--steps', '20', '--workers', '1',
            '--dataset-dir', str(tmp_path), '--no-progress']
    assert data_main(args) == 0
    before = _digest([tmp_path / 'cube-single-play-v0.npz'])
    assert data_main(args + ['--seed', '5']) == 2
    err = capsys.readouterr().err
    assert 'already exist' in err and '--force' in err
    assert _digest([tmp_path / 'cube-single-play-v0.npz']) == before
    assert data_main(args + ['--seed', '5', '--force']) == 0
    assert _digest([tmp_path / 'cube-single-play-v0.npz']) != before
    assert not [f for f in os.listdir(tmp_path) if 'partial' in f]
    assert data_main(['generate', 'antmaze-large-navigate-v0', '--dataset-dir', str(tmp_path)]) == 2


def test_interrupted_write_leaves_no_complete_looking_file(tmp_path, monkeypatch):
    import vgfm_mjx.data.generate as gen

    def broken_savez(f, **arrays):
        f.write(b'PK partial')
        raise KeyboardInterrupt

    monkeypatch.setattr(gen.np, 'savez_compressed', broken_savez)
    with pytest.raises(KeyboardInterrupt):
        generate('cube-single-play-v0', episodes=1, steps=20, workers=1, dataset_dir=str(tmp_path), progress=False)
    assert sorted(os.listdir(tmp_path)) == []


def test_train_generates_a_missing_dataset(tmp_path, monkeypatch):
    import vgfm_mjx.data.generate as gen
    from vgfm_mjx.presets import parse_env_id

    calls = []
    real = gen.generate
    monkeypatch.setattr(gen, 'generate', lambda name, **kw: calls.append(name) or real(name, episodes=1, steps=20, workers=1, progress=False, **kw))
    gen.generate_if_missing(parse_env_id('cube-single-play-singletask-task1-v0'), str(tmp_path))
    assert calls == ['cube-single-play-v0'] and (tmp_path / 'cube-single-play-v0-val.npz').exists()
    gen.generate_if_missing(parse_env_id('cube-single-play-singletask-task3-v0'), str(tmp_path))  # present: no-op
    assert calls == ['cube-single-play-v0']
