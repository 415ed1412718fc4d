"""The plan oracles' per-episode noise streams (envs.oracles): an episode's plan noise depends on its seeds alone."""

import warnings

import numpy as np
import pytest

warnings.filterwarnings('ignore')


def test_episode_noise_depends_on_its_seeds_alone():
    """Episode seed 7's first plan is the same alone, beside another episode, and after unrelated draws from
    NumPy's global generator (the env's reset draws from it too); another seed plans differently; and the
    oracles leave the global generator as they found it."""
    import gymnasium
    import ogbench.manipspace  # noqa: F401

    from envs.oracles import CubeOraclePolicy

    env = gymnasium.make('cube-single-v0', mode='task', max_episode_steps=200)
    goals = np.asarray(env.unwrapped.task_infos[0]['goal_xyzs'])[None]
    ob, _ = env.reset(seed=0, options={'task_id': 1})

    def first_plans(episode_seeds, draws_before=0):
        policy = CubeOraclePolicy(env, goals, len(episode_seeds), seed=3, episode_seeds=np.array([episode_seeds]))
        np.random.seed(11)
        np.random.uniform(size=draws_before)
        outside = np.random.get_state()[1].copy(), np.random.get_state()[2]
        policy(np.tile(ob, (1, len(episode_seeds), 1)))
        after = np.random.get_state()
        assert (after[1] == outside[0]).all() and after[2] == outside[1]
        return [o._plan for o in policy.oracles]

    alone = first_plans([7])[0]
    beside = first_plans([5, 7])
    np.testing.assert_array_equal(alone, beside[1])
    np.testing.assert_array_equal(alone, first_plans([7], draws_before=13)[0])
    assert beside[0].shape != alone.shape or np.abs(beside[0] - alone).max() > 1e-3


def test_paired_closed_loop_measures_cube_distances_in_metres_and_ogbench_against_itself(tmp_path):
    """bench/paired_closed_loop.py: observation traces hold cube positions x XYZ_SCALE, and its distances are
    metres (a 2 mm offset from step 5 passes 0.1 mm and 1 mm there, never 1 cm; it read 2 cm before finding 49).
    OGBench against itself from an unperturbed start gives the same episode; from a start 1e-4 m off, the
    first step is already 0.1 mm apart by construction but not 1 mm."""
    import json
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'bench'))
    import paired_closed_loop as pcl

    from envs.manipspace import XYZ_SCALE
    a = np.zeros((10, 6))
    b = a.copy()
    b[5:, 3] = 0.002 * XYZ_SCALE  # cube 1, x: 2 mm from step 5
    out = pcl.parting(a, b)
    assert (out['cube_apart_0.1mm_step'], out['cube_apart_1mm_step'], out['cube_apart_1cm_step']) == (5, 5, None)
    assert out['cube_apart_1cm_first'] is None and abs(out['max_cube_apart_m'] - 0.002) < 1e-12
    for eps, expect in ((0.0, None), (1e-4 * 1.01, 0)):
        f = tmp_path / f'p{eps}.json'
        assert pcl.main(['cube-single-play-singletask-task1-v0', '--against', 'ogbench', '--perturb', str(eps),
                         '--episodes', '1', '--json', str(f)]) == 0
        row = json.loads(f.read_text())['episodes'][0]
        assert row['cube_apart_0.1mm_step'] == expect, row
        assert abs(row['start_cube_err_m'] - eps) < 1e-9 if eps else row['start_cube_err_m'] == 0.0
        if not eps:
            assert row['cpu_length'] == row['perturbed_length'] and row['max_cube_apart_m'] == 0.0


@pytest.mark.slow
def test_box_overreach_compares_the_same_states_in_both_models(tmp_path):
    """bench/box_overreach.py: along one OGBench cube-double episode copied into both models, the pads (boxes in
    both) touch the cubes in exactly the same states, and wherever a gripper box touches a cube that its link's mesh
    does not touch in OGBench, the mesh is apart from that cube (a positive gap) while the box is in it (a negative
    depth): the box reaches past the mesh (docs/parity.md finding 50)."""
    import json
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'bench'))
    import box_overreach

    f = tmp_path / 'o.json'
    assert box_overreach.main(['cube-double-play-singletask-task4-v0', '--episodes', '1', '--json', str(f)]) == 0
    out = json.loads(f.read_text())
    assert sum(out['states_per_phase'].values()) == out['episodes'][0]['length']
    held = out['touching']['held']
    assert held['ogbench']['right_pad'] > 0
    for ph in out['touching'].values():
        for pad in ('left_pad', 'right_pad'):
            assert ph['ogbench'].get(pad, 0) == ph['edited'].get(pad, 0), ph
    extra = out['edited_only_contacts']
    assert extra, 'the first episode of seed 0 presses a gripper box onto a cube (step 69)'
    for e in extra:
        assert e['box_depth_m'] <= 0 and e['ogbench_gap_m'] > 0, e


@pytest.mark.slow
def test_oracle_one_step_edits_only_steps_c_mujoco_on_the_chosen_model(tmp_path):
    """bench/oracle_one_step.py --edits-only: C MuJoCo on an edited model from every state of an OGBench episode.
    Where no edited geom touches anything the step is OGBench's to the bit (the median step has no error); the
    slab-box gripper of finding 34 moves the cubes differently where its boxes press on them (over 0.1 mm in a
    step of the first cube-double task-4 episode)."""
    import json
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'bench'))
    import oracle_one_step

    f = tmp_path / 'e.json'
    edits = ['cylinders_to_boxes', 'gripper_meshes_to_slab_boxes']
    assert oracle_one_step.main(['cube-double-play-singletask-task4-v0', '--episodes', '1', '--edits-only',
                                 '--model-edits', *edits, '--json', str(f)]) == 0
    out = json.loads(f.read_text())
    assert out['c_model_edits'] == edits and out['summary']['seconds']['mjx'] == 0.0
    err = np.array(out['episodes'][0]['edited_c_cube_err_m'])
    assert len(err) == out['episodes'][0]['cpu_length'] and np.median(err) == 0.0 and err.max() > 1e-4
    # --keep-meshes with every gripper link: only the wrist's cylinder is a box, which never touches a cube, so the
    # diagnostic model steps exactly as OGBench's does (docs/parity.md finding 51)
    links = ['base_mount', 'base'] + [f'{side}_{link}' for side in ('left', 'right')
                                      for link in ('driver', 'coupler', 'spring_link', 'follower')]
    assert oracle_one_step.main(['cube-double-play-singletask-task4-v0', '--episodes', '1', '--edits-only',
                                 '--keep-meshes', *links, '--json', str(f)]) == 0
    out = json.loads(f.read_text())
    assert out['c_kept_meshes'] == links and max(out['episodes'][0]['edited_c_cube_err_m']) == 0.0


@pytest.mark.slow
@pytest.mark.parametrize('env_id', ['cube-single-play-singletask-task4-v0', 'scene-play-singletask-task3-v0'])
def test_replay_port_starts_puts_ogbench_at_the_ports_reset(tmp_path, env_id):
    """bench/replay_port_starts.py: OGBench's env moved to the port's reset of an episode seed observes what the
    port observes there (the copy is exact, not a re-draw: another seed's start differs; scene: with its button
    states, drawer and window), and a record with another episode count stops with the count to pass."""
    import json
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'bench'))
    import jax
    import replay_port_starts as rps

    from envs import registry

    with jax.enable_x64(True):
        port = registry.make(env_id)
        reset = jax.jit(port.reset_task)
        starts = [rps.port_start(reset, registry.task_number(env_id), s) for s in (11, 12)]
        for s, start in zip((11, 12), starts):
            ob = rps.ogbench_at(port.reference, start, s)
            assert np.abs(ob - start['obs']).max() < 1e-9
            # the contact feature's cfrc_ext is the port's too (a reset leaves its own draw's goal-pass value there)
            np.testing.assert_array_equal(port.reference.unwrapped._data.cfrc_ext, start['cfrc_ext'])
            if 'button_states' in start:  # task 3 starts with [1, 0]: OGBench's locks follow the port's buttons
                from envs.scene import lock_damping

                damping = port.reference.unwrapped._model.dof_damping[[port.drawer_dof, port.window_dof]]
                np.testing.assert_allclose(damping, np.asarray(lock_damping(start['button_states'])))
        assert np.abs(starts[0]['obs'] - starts[1]['obs']).max() > 1e-3
    rec = tmp_path / 'rec.json'
    rows = [{'env_id': env_id,
             'per_episode': {side: {'success': [1, 1], 'length': [64, 70]} for side in ('cpu', 'mjx')}}]
    rec.write_text(json.dumps({'seed': 0, 'closed_loop': [{'policy': 'oracle', 'tasks': rows}]}))
    with pytest.raises(SystemExit, match='pass --episodes 2'):
        rps.recorded_episodes(str(rec), env_id, 3)
    assert rps.recorded_episodes(str(rec), env_id, 2)['mjx']['length'] == [64, 70]
