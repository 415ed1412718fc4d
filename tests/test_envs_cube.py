"""One-step parity of the MJX cube env with OGBench's CubeEnv from copied states (CPU, float64).

Runs in a subprocess with JAX_ENABLE_X64=1: float64 must be on before anything is traced.
"""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r'''
import json, warnings
warnings.filterwarnings('ignore')
import jax, jax.numpy as jnp, numpy as np
from envs.cube import CubeMjx
env = CubeMjx('cube-single-play-singletask-task2-v0', impl='jax')
ref = env.reference
ob, _ = ref.reset(seed=3)
step = jax.jit(env.step)
rng = np.random.default_rng(3)
rows = []
for _ in range(3):
    state = env.state_from_reference(ref)
    copy_err = float(np.abs(np.asarray(state.obs) - ob).max())
    action = rng.uniform(-1, 1, 5)
    new = step(state, jnp.asarray(action))
    ob, reward, terminated, truncated, info = ref.step(action)
    err = np.abs(np.asarray(new.obs) - ob)
    rows.append(dict(copy=copy_err, arm=float(err[:12].max()), effector=float(err[12:17].max()),
                     rest=float(err[17:].max()), reward=[float(new.reward), reward],
                     success=[bool(new.success), bool(info['success'])], terminated=[bool(new.terminated), terminated],
                     done=bool(new.done), dtype=str(new.obs.dtype)))
print(json.dumps({'obs_size': env.observation_size, 'limit': env.max_episode_steps, 'rows': rows}))
'''


# slow and, as found at the end of the session, not deterministic: the same run passed (CI) and failed
# (arm error 0.2) on this machine; the cause is open (docs/parity.md). Run with pytest -m slow.
@pytest.mark.slow
def test_cube_single_one_step_matches_ogbench():
    env = dict(os.environ, JAX_ENABLE_X64='1', PYTHONPATH=ROOT)
    proc = subprocess.run([sys.executable, '-c', SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out['obs_size'] == 28 and out['limit'] == 200
    for r in out['rows']:
        assert r['dtype'] == 'float64' and r['copy'] < 1e-12
        assert r['arm'] < 1e-5 and r['effector'] < 1e-6 and r['rest'] < 1e-3, r
        assert r['reward'][0] == r['reward'][1] and r['success'][0] == r['success'][1]
        assert r['terminated'][0] == r['terminated'][1] and not r['done']
