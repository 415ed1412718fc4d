"""One markdown row per task from `envs.parity --json` files: reset statistics, one-step and open-loop
agreement, rollout KS tests and closed-loop success, as in docs/parity.md's per-task table. Files of the
same task (e.g. a parity sweep and a rollouts sweep) are merged into its row, later files adding their parts;
a closed-loop run (all tasks of a dataset in one file) adds a cell to every task's row.

  python bench/parity_table.py docs/runs/sweep/*.json docs/runs/sweep_rollouts/*.json
"""

import json
import sys


def _jax_model(r: dict) -> str:
    """Which MJX-JAX manipulation model a run used: files from before docs/parity.md finding 31 have no
    'mjx_model_edits' and ran with the gripper's mesh links not colliding; 'gripper boxes' (one per link) is the
    model of findings 31-33, 'gripper slab boxes' (two per link) that of finding 34, with 'C box contacts' that of
    finding 49, 'gripper fitted slab boxes' (the fingertips' boxes fitted to the hull outside the pads) that of
    finding 50."""
    if r.get('impl', 'jax') != 'jax' or not r['env_id'].startswith(('cube-', 'scene-')):
        return ''
    edits = r.get('mjx_model_edits', ['gripper_meshes_off'])
    if 'gripper_meshes_to_fitted_slab_boxes' in edits:
        return ', gripper fitted slab boxes' + (', C box contacts' if 'c_box_box' in edits else '')
    if 'gripper_meshes_to_slab_boxes' in edits:  # finding 49 added C MuJoCo's box contacts
        return ', gripper slab boxes' + (', C box contacts' if 'c_box_box' in edits else '')
    return ', gripper boxes' if 'gripper_meshes_to_boxes' in edits else ', gripper meshes off (before finding 31)'


def row(r: dict) -> str:
    impl = '' if r.get('impl', 'jax') == 'jax' else f" {r['impl']}"  # MJX-JAX unless said (MuJoCo Warp: 'warp')
    cells = [r['env_id'].replace('-singletask', '').replace('-v0', ''), f"{r.get('device', '?')} {r['dtype']}{impl}"]
    res = r.get('reset')
    cells.append(f"{res['resets']}: {res['max_abs_z']:.2f} / {res['std_ratio_range'][0]:.2f}–"
                 f"{res['std_ratio_range'][1]:.2f}" if res else '–')
    step = r.get('step')
    if step:
        first, last = step['open_loop'][0], step['open_loop'][-1]
        bad = sum(step['one_step_mismatches'].values())
        cells += [f"{step['states']}: {first['median_max_err']:.1g} / {first['max_err']:.1g}",
                  f"{last['step']}: {last['median_max_err']:.1g}", str(bad)]
    else:
        cells += ['–', '–', '–']
    roll = r.get('rollouts')
    if roll:
        tests = {k: v for k, v in roll.items() if isinstance(v, dict) and 'ks' in v}
        worst = min(tests, key=lambda k: tests[k]['p'])
        cells.append(f"{roll['episodes']}×{roll['steps']}: min p {tests[worst]['p']:.2f} ({worst})")
    else:
        cells.append('–')
    loops = r.get('closed_loop_tasks') or []  # this task's rows of closed-loop runs (from any task's file)

    def success(t):  # success rates outside 2 standard errors (the acceptance) are marked
        cell = f"{t['cpu_success']:.3f}/{t['mjx_success']:.3f} (z {t['z']:+.2f})"
        return cell if t['within_2se'] else f'**{cell}: fails**'
    cells.append('; '.join(f"{success(t)}; length {t['cpu_mean_length']:.1f}/{t['mjx_mean_length']:.1f} "
                           f"(z {t['length_z']:+.2f}); {t['episodes']} ep., {t['policy']}{t['model']}" for t in loops) or '–')
    return '| ' + ' | '.join(cells) + ' |'


print('| task | device, dtype | resets: max abs z / std ratios | one step: median / max err | open loop: '
      'step: median err | reward/success/term. mismatches | rollouts (KS) | closed-loop success cpu/mjx |')
print('|' + '---|' * 8)
merged: dict[str, dict] = {}
for path in sys.argv[1:]:
    with open(path) as f:
        r = json.load(f)
    merged.setdefault(r['env_id'], {}).update({k: v for k, v in r.items() if v is not None and k != 'closed_loop'})
    for run in r.get('closed_loop') or []:  # one closed-loop run covers every task of the dataset
        policy = run['policy'].replace('OGBench ', '').replace(' from observations', '')
        for t in run['tasks']:
            merged.setdefault(t['env_id'], {'env_id': t['env_id'], 'dtype': r['dtype'], 'device': r.get('device'),
                                            'impl': r.get('impl', 'jax')})
            merged[t['env_id']].setdefault('closed_loop_tasks', []).append(
                {**t, 'policy': policy, 'episodes': run['episodes_per_task'], 'model': _jax_model(r)})
for env_id in sorted(merged):
    print(row(merged[env_id]))
