"""Dropout transformations, and both estimators carrying on through them."""

import warnings

import numpy as np
import pytest

from relloc import Settings, simulate
from relloc import dropouts as D
from relloc.log import ODOM, RANGE
from relloc.metrics import errors, rmse
from relloc.process import process


def test_range_loss_is_seeded_pure_and_keeps_the_first_range():
    log = simulate(seed=0).log
    a, b = D.lose_ranges(log, 0.5, 7), D.lose_ranges(log, 0.5, 7)
    assert np.array_equal(a.t, b.t) and len(log) == 3005  # input untouched
    kept = np.count_nonzero(a.kind == RANGE) / np.count_nonzero(log.kind == RANGE)
    assert 0.45 < kept < 0.55
    assert a.t[np.argmax(a.kind == RANGE)] == log.t[np.argmax(log.kind == RANGE)]
    assert np.count_nonzero(a.kind == ODOM) == np.count_nonzero(log.kind == ODOM)
    with pytest.raises(ValueError):
        D.lose_ranges(log, 1.0, 0)


def test_bursts_remove_what_they_say_and_gaps_find_them():
    log = simulate(seed=0).log
    spans = D.burst_spans(log, 3, 10.0, seed=1)
    assert spans.shape == (3, 2) and np.allclose(spans[:, 1] - spans[:, 0], 10.0)
    assert np.all(spans[1:, 0] >= spans[:-1, 1])  # no overlap
    out = D.lose_bursts(log, spans, "both")
    for start, end in spans:
        inside = (out.t > start) & (out.t < end)
        assert not np.any(inside & (out.kind == RANGE))
        assert not np.any(inside & (out.kind == ODOM) & (out.vehicle == 1))
        assert np.any(inside & (out.kind == ODOM) & (out.vehicle == 2))
    found = D.gaps(out.t[out.kind == RANGE])
    assert len(found) == 3 and np.allclose(found[:, 0], spans[:, 0], atol=0.11)
    with pytest.raises(ValueError):
        D.burst_spans(log, 11, 10.0, seed=0)


def test_estimators_carry_on_through_dropouts():
    """Half the ranges lost plus three 10 s bursts of lost ranges and vehicle-1 odometry."""
    sim = simulate(seed=3)
    log = D.lose_bursts(D.lose_ranges(sim.log, 0.5, 3), D.burst_spans(sim.log, 3, 10.0, 3), "both")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = process(log, Settings(n_eta=36), sim.truth)
    best = result.choice.best
    assert np.all(np.isfinite(best.P)) and np.all(np.linalg.eigvalsh(best.P) > 0)
    v2 = np.unique(log.t[(log.kind == ODOM) & (log.vehicle == 2)])
    assert np.array_equal(best.t, v2)  # every output row, through the gaps too
    pos, _ = rmse(errors(best.t, best.x, sim.truth))
    assert pos < 3.0  # measured 2.10 m (no dropouts: 1.00 m)
    # inside a burst the covariance is wider than at the same time without the dropouts
    full = process(sim.log, Settings(n_eta=36)).choice.best
    spans = D.gaps(log.t[(log.kind == ODOM) & (log.vehicle == 1)])
    mid = np.searchsorted(best.t, spans.mean(axis=1))
    assert np.array_equal(full.t, best.t)
    assert np.all(np.linalg.det(best.P[mid]) > 2 * np.linalg.det(full.P[mid]))
