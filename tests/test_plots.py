"""The success-vs-T plot: one line per (task, alpha) group, mean and std over seeds, labelled only at the evaluated T."""

import numpy as np

from vgfm_mjx import plots


def test_success_vs_flow_steps_plot_shows_group_means_at_the_evaluated_t_only():
    rows = [{'task': 2, 'alpha': a, 'seed': s, 'flow_steps': t, 'success': v}
            for a, per_seed in ((50.0, [[0.2, 0.4, 0.6], [0.4, 0.6, 1.0]]), (500.0, [[0.0, 0.1, 0.1], [0.2, 0.1, 0.3]]))
            for s, vals in enumerate(per_seed) for t, v in zip((1, 2, 5), vals)]
    fig = plots.success_vs_flow_steps_figure(rows, 'title')
    ax = fig.axes[0]
    lines = {c.get_label(): c.lines[0] for c in ax.containers}  # errorbar containers: (data line, caps, bars)
    assert set(lines) == {'task2 α=50', 'task2 α=500'}
    np.testing.assert_allclose(lines['task2 α=50'].get_xdata(), [1, 2, 5])
    np.testing.assert_allclose(lines['task2 α=50'].get_ydata(), [0.3, 0.5, 0.8])
    np.testing.assert_allclose(lines['task2 α=500'].get_ydata(), [0.1, 0.1, 0.2])
    fig.canvas.draw()
    labels = [t.get_text() for t in ax.get_xticklabels(minor=False) + ax.get_xticklabels(minor=True) if t.get_text()]
    assert labels == ['1', '2', '5']
    plots.plt.close(fig)
