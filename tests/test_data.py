"""Dataset loading and relabelling on small OGBench-format files made by the tests."""

import numpy as np
import ogbench
import pytest

from vgfm_mjx.data.ogbench_data import ACTION_CLIP_EPS, DatasetMissingError, load_offline_dataset
from vgfm_mjx.presets import parse_env_id


def test_loads_and_relabels_every_task_like_ogbench(cube_dataset_dir):
    task_id = parse_env_id('cube-single-play-singletask-task2-v0')
    data = load_offline_dataset(task_id, (1, 2, 5), cube_dataset_dir)
    raw = np.load(f'{cube_dataset_dir}/cube-single-play-v0.npz')
    n_episodes = int(raw['terminals'].sum())
    assert data.size == len(raw['observations']) - n_episodes  # the last state of each episode is dropped
    assert data.observations.shape == (data.size, 28) and data.actions.shape == (data.size, 5)
    assert data.rewards.shape == data.masks.shape == (3, data.size)
    assert data.observations.dtype == data.rewards.dtype == np.float32
    assert np.abs(data.actions).max() <= 1 - ACTION_CLIP_EPS + 1e-7
    # next_observations[t] == observations[t + 1] inside an episode
    same_ep = data.terminals[:-1] == 0
    np.testing.assert_array_equal(data.next_observations[:-1][same_ep], data.observations[1:][same_ep])
    for row, task in enumerate((1, 2, 5)):
        _, ref, _ = ogbench.make_env_and_datasets(f'cube-single-play-singletask-task{task}-v0',
                                                  dataset_path=f'{cube_dataset_dir}/cube-single-play-v0.npz')
        np.testing.assert_array_equal(data.rewards[row], ref['rewards'])
        np.testing.assert_array_equal(data.masks[row], ref['masks'])
        # cube-single: reward 0 exactly where the task is complete, and bootstrapping stops there
        np.testing.assert_array_equal(data.rewards[row] == 0, data.masks[row] == 0)
        assert set(np.unique(data.rewards[row])) <= {-1.0, 0.0}


def test_missing_dataset_says_how_to_get_it(tmp_path, monkeypatch):
    def no_network(*args, **kwargs):
        raise OSError('network unreachable')

    monkeypatch.setattr(ogbench, 'download_datasets', no_network)
    with pytest.raises(DatasetMissingError) as e:
        load_offline_dataset(parse_env_id('scene-play-singletask-task2-v0'), (2,), str(tmp_path))
    message = str(e.value)
    assert 'scene-play-v0' in message and 'python -m vgfm_mjx.data generate scene-play-v0' in message
    assert '--generate-missing' in message
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(DatasetMissingError, match='cannot be regenerated here'):
        load_offline_dataset(parse_env_id('antmaze-large-navigate-singletask-task1-v0'), (1,), str(tmp_path))


def test_env_id_parsing_and_presets():
    from vgfm_mjx.presets import group_preset

    t = parse_env_id('antsoccer-arena-navigate-singletask-v0')
    assert (t.dataset, t.task, t.gym_id) == ('antsoccer-arena-navigate', 4, 'antsoccer-arena-singletask-task4-v0')
    assert parse_env_id('cube-double-play-singletask-v0').task == 2
    assert group_preset(parse_env_id('cube-single-play-singletask-task1-v0')) == dict(alpha=500.0, discount=0.99, flow_steps=2)
    assert group_preset(parse_env_id('humanoidmaze-large-navigate-singletask-task3-v0'))['discount'] == 0.995
    with pytest.raises(ValueError, match='expected an OGBench singletask id'):
        parse_env_id('HalfCheetah-v4')
