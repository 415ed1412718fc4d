"""Batched MJX physics of OGBench's cube-single model: control steps/s (25 substeps of 2 ms each).

  python bench/mjx_cube_physics.py export DIR    # on a machine with ogbench: save the models and a state
  python bench/mjx_cube_physics.py run DIR       # anywhere with mujoco-mjx: time batched stepping

`run` compares MJX's own `mjx.step` with `envs.physics.step`, the clamp-aware implicitfast step. Both use
impl='jax' and the modified model of envs.manipspace.MJX_MODEL_CHANGES. Controls are random joint targets
near the current pose, the same for every world; IK is not included.
"""

from __future__ import annotations

import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def export(out_dir: str) -> None:
    import mujoco

    from envs.manipspace import make_ogbench_env, prepare_model

    os.makedirs(out_dir, exist_ok=True)
    env = make_ogbench_env('cube-single-play-singletask-task2-v0')
    u = env.unwrapped
    mujoco.mj_saveModel(prepare_model(u._model, 'jax'), os.path.join(out_dir, 'cube_single_jax.mjb'))
    state = {'qpos': u._data.qpos.tolist(), 'qvel': u._data.qvel.tolist(), 'ctrl': u._data.ctrl.tolist()}
    with open(os.path.join(out_dir, 'state.json'), 'w') as f:
        json.dump(state, f)


def run(in_dir: str, worlds: list[int], steps: int) -> None:
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import mjx

    from envs import physics

    m = mujoco.MjModel.from_binary_path(os.path.join(in_dir, 'cube_single_jax.mjb'))
    with open(os.path.join(in_dir, 'state.json')) as f:
        state = json.load(f)
    mx = mjx.put_model(m, impl='jax')
    print(f'device: {jax.devices()[0].device_kind}, jax {jax.__version__}, nq {m.nq}, nv {m.nv}', flush=True)
    base = mjx.make_data(mx).replace(qpos=jnp.asarray(state['qpos'], jnp.float32), qvel=jnp.asarray(state['qvel'], jnp.float32))
    ctrl0 = np.asarray(state['qpos'][:6] + [0.0])
    rows = []
    for name, step_fn in [('mjx.step', mjx.step), ('envs.physics.step', physics.step)]:
        def control_step(d, ctrl, step_fn=step_fn):
            d = d.replace(ctrl=ctrl)
            return jax.lax.fori_loop(0, 25, lambda _, x: step_fn(mx, x), d)

        for n in worlds:
            batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), base)
            rng = np.random.default_rng(0)
            ctrls = jnp.asarray(ctrl0 + np.r_[rng.uniform(-0.3, 0.3, 6), 0.0] + np.zeros((n, 7)), jnp.float32)
            ctrls = ctrls.at[:, 6].set(rng.uniform(0, 255, n))
            fn = jax.jit(jax.vmap(control_step))
            t0 = time.perf_counter()
            out = fn(batch, ctrls)
            jax.block_until_ready(out.qpos)
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in range(steps):
                out = fn(out, ctrls)
            jax.block_until_ready(out.qpos)
            dt = (time.perf_counter() - t0) / steps
            finite = bool(np.isfinite(np.asarray(out.qpos)).all())
            rows.append((name, n, dt * 1e3, n / dt, compile_s, finite))
            print(rows[-1], flush=True)
    print(f"\n{'step':<20}{'worlds':>7}{'ms/ctrl step':>14}{'world-steps/s':>15}{'compile s':>11}{'finite':>8}")
    for name, n, ms, rate, c, fin in rows:
        print(f'{name:<20}{n:>7}{ms:>14.2f}{rate:>15.0f}{c:>11.1f}{str(fin):>8}')


if __name__ == '__main__':
    if sys.argv[1] == 'export':
        export(sys.argv[2])
    else:
        run(sys.argv[2], [int(x) for x in (sys.argv[3:] or ['256', '1024', '4096'])], steps=5)
