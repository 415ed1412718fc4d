"""End-to-end CLI: a tiny training run with evaluation, the T sweep, and clear errors for bad input."""

import json
import os
import subprocess
import sys

import ogbench
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ['--hidden-dims', '32', '32', '--batch-size', '32', '--no-progress', '--eval-workers', '2']


def _run(args, **kw):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=600, **kw)


@pytest.fixture(scope='module')
def smoke_run(cube_dataset_dir, tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp('runs') / 'smoke')
    proc = _run(['train.py', '--dataset-dir', cube_dataset_dir, '--seeds', '2', '--steps', '300',
                 '--eval-interval', '150', '--eval-episodes', '2', '--log-interval', '50', '--run-dir', run_dir, *TINY])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir, proc


def test_train_smoke_writes_logs_checkpoints_and_summary(smoke_run):
    run_dir, proc = smoke_run
    assert 'OGBench score' in proc.stdout
    assert sorted(os.listdir(os.path.join(run_dir, 'checkpoints'))) == ['150', '300']
    with open(os.path.join(run_dir, 'eval.jsonl')) as f:
        rows = [json.loads(line) for line in f]
    assert [(r['step'], r['seed']) for r in rows] == [(150, 0), (150, 1), (300, 0), (300, 1)]
    assert all(r['episodes'] == 2 and r['flow_steps'] == 2 and 0 <= r['success'] <= 1 for r in rows)
    with open(os.path.join(run_dir, 'train_metrics.jsonl')) as f:
        train_rows = [json.loads(line) for line in f]
    assert len(train_rows) == 2 * 6 and {'critic/loss', 'actor/fm_loss', 'actor/q'} <= set(train_rows[0])
    with open(os.path.join(run_dir, 'train_results.json')) as f:
        summary = json.load(f)
    assert summary['groups'][0]['seeds'] == 2 and summary['eval_steps'] == [150, 300]
    # six chunks of 50 steps: the first compiles, the other five give the throughput of the 2 members
    timing = summary['timing']
    assert timing['members'] == 2 and timing['timed_steps'] == 250
    assert timing['pallas_layers'] == 'off'  # the default, auto, on a CPU
    assert timing['seed_steps_per_s'] == pytest.approx(2 * 250 / timing['train_chunks_s'])
    parts = ('train_chunks_s', 'compile_chunks_s', 'eval_setup_s', 'eval_wait_s', 'checkpoint_s')
    assert timing['wall_s'] >= sum(timing[k] for k in parts)
    assert timing['eval_wait_s'] > 0 and 'seed-steps/s' in proc.stdout
    with open(os.path.join(run_dir, 'learning_curves.png'), 'rb') as f:  # drawn by train.py after each evaluation
        assert f.read(8) == b'\x89PNG\r\n\x1a\n'


def test_eval_sweep_over_flow_steps(smoke_run):
    run_dir, _ = smoke_run
    out = os.path.join(run_dir, 'sweep1')
    proc = _run(['eval.py', '--run-dir', run_dir, '--flow-steps', '1', '3', '--checkpoint', 'all',
                 '--episodes', '2', '--eval-workers', '2', '--out-dir', out])
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(os.path.join(out, 'results.json')) as f:
        result = json.load(f)
    assert result['checkpoints'] == [150, 300] and result['flow_steps'] == [1, 3]
    assert {(g['flow_steps'], g['seeds']) for g in result['summary']} == {(1, 2), (3, 2)}
    assert len(result['per_checkpoint']) == 2 * 2 * 2
    for png in ('success_vs_T.png', 'learning_curves.png'):
        with open(os.path.join(out, png), 'rb') as f:
            assert f.read(8) == b'\x89PNG\r\n\x1a\n'
    # results are never overwritten
    again = _run(['eval.py', '--run-dir', run_dir, '--flow-steps', '1', '--out-dir', out])
    assert again.returncode == 2 and 'exists' in again.stderr


def _main(argv, capsys):
    import train

    code = train.main(argv)
    return code, capsys.readouterr().err


def test_unknown_env_id(capsys, tmp_path):
    code, err = _main(['--env', 'cube-triangle-play-singletask-task1-v0', '--run-dir', str(tmp_path / 'x')], capsys)
    assert code == 2 and 'unknown env id' in err and 'cube-single' in err
    code, err = _main(['--env', 'HalfCheetah-v4'], capsys)
    assert code == 2 and 'expected an OGBench singletask id' in err


def test_missing_dataset(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(ogbench, 'download_datasets', lambda *a, **k: (_ for _ in ()).throw(OSError('offline')))
    code, err = _main(['--env', 'cube-double-play-singletask-task1-v0', '--dataset-dir', str(tmp_path / 'empty'),
                       '--run-dir', str(tmp_path / 'run'), '--steps', '10'], capsys)
    assert code == 2 and 'python -m vgfm_mjx.data generate cube-double-play-v0' in err


def test_resume_with_nothing_to_resume(capsys, tmp_path):
    code, err = _main(['--run-dir', str(tmp_path / 'nothing'), '--resume'], capsys)
    assert code == 2 and 'nothing to resume' in err


def test_existing_run_is_not_overwritten(smoke_run, capsys, cube_dataset_dir):
    run_dir, _ = smoke_run
    code, err = _main(['--run-dir', run_dir, '--dataset-dir', cube_dataset_dir, '--steps', '10'], capsys)
    assert code == 2 and '--resume' in err and 'nothing was overwritten' in err


def test_resume_with_a_different_config(smoke_run, capsys, cube_dataset_dir):
    run_dir, _ = smoke_run
    code, err = _main(['--run-dir', run_dir, '--resume', '--alpha', '10', '--steps', '600'], capsys)
    assert code == 2 and 'different configuration' in err and 'alphas' in err


def test_eval_of_missing_run(tmp_path):
    proc = _run(['eval.py', '--run-dir', str(tmp_path / 'nope')])
    assert proc.returncode == 2 and 'does not exist' in proc.stderr


def test_pallas_layers_need_a_gpu(capsys, tmp_path, monkeypatch):
    run_dir = tmp_path / 'run'
    code, err = _main(['--run-dir', str(run_dir), '--pallas-layers', 'epilogues', '--steps', '10'], capsys)
    assert code == 2 and 'NVIDIA GPU' in err and 'leave it off' in err and not run_dir.exists()
    import train
    from vgfm_mjx import runner
    from vgfm_mjx.agents.vgfm import VGFMConfig

    assert train.build_parser().parse_args([]).pallas_layers == 'auto'
    monkeypatch.setattr(runner.jax, 'default_backend', lambda: 'gpu')
    assert runner.training_agent_config(VGFMConfig(), 'epilogues') == VGFMConfig(pallas_layers=True, pallas_xla_gemm=True)
    assert runner.training_agent_config(VGFMConfig(), 'fused') == VGFMConfig(pallas_layers=True)
    assert runner.training_agent_config(VGFMConfig(), 'off') == VGFMConfig()
    bf16 = VGFMConfig(compute_dtype='bfloat16')
    with pytest.raises(ValueError, match='computes in float32'):
        runner.training_agent_config(bf16, 'epilogues')
    assert runner.resolve_pallas_layers('auto', VGFMConfig()) == 'epilogues'
    assert runner.resolve_pallas_layers('auto', bf16) == 'off'
    assert runner.resolve_pallas_layers('fused', bf16) == 'fused'
    monkeypatch.setattr(runner.jax, 'default_backend', lambda: 'cpu')
    assert runner.resolve_pallas_layers('auto', VGFMConfig()) == 'off'


def test_devices_beyond_what_jax_sees(capsys, tmp_path):
    run_dir = tmp_path / 'run'
    code, err = _main(['--run-dir', str(run_dir), '--devices', '2', '--steps', '10'], capsys)
    assert code == 2 and 'sees 1 cpu device' in err and 'choose 1 to 1' in err and not run_dir.exists()
