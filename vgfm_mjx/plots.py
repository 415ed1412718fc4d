"""PNG plots: learning curves (the paper's Fig. 3) and success vs Euler steps T (Fig. 4)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use('Agg')
import matplotlib.ticker  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _group_label(task, alpha) -> str:
    return f'task{task} α={alpha:g}'


def _mean_std_by_group(rows, x_key, y_key):
    """{(task, alpha): (xs, mean, std)} over members (seeds) that share task and alpha."""
    groups: dict = {}
    for r in rows:
        if y_key in r and r[y_key] is not None:
            groups.setdefault((r['task'], r['alpha']), {}).setdefault(r[x_key], []).append(r[y_key])
    out = {}
    for g, by_x in groups.items():
        xs = np.array(sorted(by_x))
        vals = [np.asarray(by_x[x], float) for x in xs]
        out[g] = (xs, np.array([v.mean() for v in vals]), np.array([v.std() for v in vals]))
    return out


_LINESTYLES = ('-', '--', ':', '-.')  # groups whose curves coincide (paired seeds early on) stay visible


def _band(ax, xs, mean, std, label, marker=None, linestyle='-'):
    ax.plot(xs, mean, label=label, marker=marker, linestyle=linestyle)
    ax.fill_between(xs, mean - std, mean + std, alpha=0.2)


def plot_learning_curves(train_rows, eval_rows, path: str, title: str) -> None:
    """Success and losses vs gradient steps, mean ± std over seeds."""
    panels = [('success', eval_rows, 'success rate'), ('critic/loss', train_rows, 'critic loss'),
              ('actor/fm_loss', train_rows, 'flow-matching loss'), ('actor/q', train_rows, 'Q(s, â)')]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
    for ax, (key, rows, label) in zip(axes, panels):
        for i, (g, (xs, mean, std)) in enumerate(_mean_std_by_group(rows, 'step', key).items()):
            _band(ax, xs, mean, std, _group_label(*g), marker='o' if key == 'success' else None,
                  linestyle=_LINESTYLES[i % len(_LINESTYLES)])
        ax.set_xlabel('gradient steps')
        ax.set_ylabel(label)
        if key == 'success':
            ax.set_ylim(-0.02, 1.02)
        elif key == 'critic/loss':
            ax.set_yscale('log')
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f'{title} (mean ± std over seeds)')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_run_learning_curves(run_dir: str, path: str, title: str) -> None:
    """plot_learning_curves from a run directory's logs so far. The PNG is written beside `path` and then
    renamed onto it, so a viewer of a run in progress never reads half a file."""
    from vgfm_mjx import logs

    partial = os.path.splitext(path)[0] + '.partial.png'  # savefig picks the format by the extension
    plot_learning_curves(logs.read_rows(os.path.join(run_dir, logs.TRAIN_LOG)),
                         logs.read_rows(os.path.join(run_dir, logs.EVAL_LOG)), partial, title)
    os.replace(partial, path)


def success_vs_flow_steps_figure(rows, title: str):
    """The figure of plot_success_vs_flow_steps: T on a log axis labelled with the evaluated T values only."""
    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    for g, (xs, mean, std) in _mean_std_by_group(rows, 'flow_steps', 'success').items():
        ax.errorbar(xs, mean, yerr=std, marker='o', capsize=3, label=_group_label(*g))
    ax.set_xscale('log')
    ts = sorted({r['flow_steps'] for r in rows})
    ax.set_xticks(ts, [str(t) for t in ts])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())  # else the log axis adds labels like 3x10^0
    ax.set_xlabel('Euler steps T at inference')
    ax.set_ylabel('success rate')
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_success_vs_flow_steps(rows, path: str, title: str) -> None:
    """rows: one per member and T with 'flow_steps' and 'success' (already averaged over checkpoints)."""
    fig = success_vs_flow_steps_figure(rows, title)
    fig.savefig(path, dpi=120)
    plt.close(fig)
