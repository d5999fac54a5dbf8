"""The figures' content: what a reader is told beyond the lines."""

import numpy as np

from relloc.evaluation import plots
from relloc.io.log import Truth


def _texts(monkeypatch, filt, smooth, truth):
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, rect=None: figures.append(fig))
    plots.filter_vs_smoother(filt, smooth, truth, "unused.png")
    return [[t.get_text() for t in ax.texts] for ax in figures[0].axes]


def test_errors_png_says_where_the_filter_runs_off_the_smoothers_axis(monkeypatch):
    """The axes are scaled to the smoother's errors; a filter far off them was clipped without a
    mark (a review's find): its panel now says for how long and how far."""
    t = np.linspace(0.0, 100.0, 1001)
    truth = Truth(t, np.zeros((len(t), 3)))
    P = np.broadcast_to(np.diag([0.01, 0.01, 1e-4]), (len(t), 3, 3)).copy()
    smooth = (t, np.full((len(t), 3), 0.05), P)
    x = np.zeros((len(t), 3))
    x[:250, 0] = 40.0  # px: 40 m off for the first quarter, inside the axis after
    filt = (t, x, P)
    px, py, dpsi = _texts(monkeypatch, filt, smooth, truth)
    assert px == ["filter off the axis 25 % of the time, up to 40 m"]
    assert py == [] and dpsi == []  # on the axis there: nothing said
    assert _texts(monkeypatch, None, smooth, truth) == [[], [], []]  # a fleet's vehicle without a filter
