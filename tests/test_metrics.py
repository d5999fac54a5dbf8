"""Metrics: RMSE overall and over time, NEES, the chi-square band, and the bound."""

import math

import numpy as np
import pytest

from relloc import Settings, process, simulate
from relloc.evaluation.agreement import agreement
from relloc.evaluation.bound import cramer_rao
from relloc.evaluation.metrics import (
    blind_at,
    blind_stretches,
    chi2_quantile,
    errors,
    nees,
    nees_band,
    polar_nees,
    rmse,
    rmse_over_time,
    seconds_from,
)
from relloc.io.log import Truth
from relloc.sim.scenario import load_scenario
from relloc.smoother.graph import Problem


def test_rmse_and_nees_on_known_numbers():
    e = np.array([[3.0, 4.0, 0.1], [0.0, 0.0, -0.1]])
    pos, hdg = rmse(e)
    assert math.isclose(pos, math.sqrt(12.5)) and math.isclose(hdg, 0.1)
    P = np.tile(np.diag([4.0, 4.0, 0.01]), (2, 1, 1))
    assert np.allclose(nees(e, P), [25 / 4 + 1, 1])
    three = np.vstack([e, [0.0, 0.0, 0.0]])  # of two rows a median is the mean: a third tells them apart
    assert np.allclose(rmse(three), (math.sqrt(25 / 3), math.sqrt(0.02 / 3)))
    runs = np.stack([e, -e, e])
    over = rmse_over_time(runs)
    assert over.shape == (2, 2) and np.allclose(over[0], [5.0, 0.1]) and np.allclose(over[1], [0.0, 0.1])


def test_seconds_from_the_nearest_event():
    d = seconds_from([1.0, 5.0, 6.0], [0.0, 1.0, 2.5, 3.5, 5.8, 9.0])
    assert np.allclose(d, [1.0, 0.0, 1.5, 1.5, 0.2, 3.0])
    assert np.all(np.isinf(seconds_from([], [0.0, 1.0])))


def test_polar_nees_on_known_numbers():
    """Range, bearing and heading errors against the covariance mapped at the estimate: a point
    off the truth along the circle is far off in Cartesian NEES, near in polar; bearings wrap."""
    truth = Truth(np.array([0.0, 1.0, 2.0]), np.array([[10.0, 0.0, 0.0], [10.0, 0.0, 0.0], [-10.0, 1e-9, 3.1]]))
    t = np.array([0.0, 1.0, 2.0])
    x = np.array([[11.0, 0.0, 0.1],  # 1 m long in range, 0.1 rad in heading
                  [10.0 * math.cos(0.3), 10.0 * math.sin(0.3), 0.0],  # 0.3 rad along the circle
                  [-10.0, -1e-9, -3.1]])  # across the bearing's and the heading's wrap
    c, s = math.cos(0.3), math.sin(0.3)
    along = np.eye(3)
    along[:2, :2] = [[c, -s], [s, c]]  # the estimate's radial and tangential axes
    P = np.stack([np.diag([1.0, 1.0, 0.01]),
                  along @ np.diag([0.01, 9.0, 0.01]) @ along.T,  # radial sigma 0.1 m, tangential 3 m
                  np.diag([1.0, 1.0, 0.01])])
    got = polar_nees(x, errors(t, x, truth), P)
    assert math.isclose(got[0], 1.0 + 1.0)
    assert math.isclose(got[1], 1.0)  # 0.3 rad of bearing against its sigma of 3 m / 10 m
    assert math.isclose(nees(x[1] - truth.x[1], P[1]), 20.9, rel_tol=0.01)  # the chord leaves the circle
    heading = 2 * math.pi - 6.2
    assert math.isclose(got[2], heading**2 / 0.01, rel_tol=1e-9)


def test_chi_square_quantiles_and_band():
    # reference values of the chi-square distribution
    assert abs(chi2_quantile(0.975, 150) - 185.800) < 0.1
    assert abs(chi2_quantile(0.025, 150) - 117.985) < 0.1
    assert abs(chi2_quantile(0.5, 30) - 29.336) < 0.02
    lo, hi = nees_band(50)
    assert abs(lo - 117.985 / 50) < 0.005 and abs(hi - 185.800 / 50) < 0.005


def test_cramer_rao_is_positive_definite_and_shrinks_with_better_ranges():
    sim = simulate(seed=1)
    coarse = cramer_rao(Problem(sim.log, Settings(sigma_rho=1.0)), sim.t, sim.world)
    fine = cramer_rao(Problem(sim.log, Settings(sigma_rho=0.1)), sim.t, sim.world)
    assert np.all(np.linalg.eigvalsh(coarse) > 0)
    assert np.all(np.trace(fine[:, :2, :2], axis1=1, axis2=2) < np.trace(coarse[:, :2, :2], axis1=1, axis2=2))


def test_pooled_over_bound_counts_only_finite_pairs():
    """RMSE over bound pooled over vehicles or runs: an inf bound (the graph at the truth unsolved) or
    a NaN is left out, not counted as a perfect estimator (0) or a NaN for the whole group."""
    from relloc.evaluation.metrics import pooled_over_bound

    assert pooled_over_bound([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 1.0
    assert pooled_over_bound([1.0, 2.0, float("nan")], [2.0, float("inf"), 1.0]) == 0.5
    assert math.isnan(pooled_over_bound([1.0], [float("inf")]))


def test_blind_stretches_are_the_times_further_than_ten_seconds_from_every_range():
    ranges = np.array([5.0, 6.0, 40.0, 41.0])
    spans = blind_stretches(ranges, 0.0, 100.0)
    np.testing.assert_allclose(spans, [[16.0, 30.0], [51.0, 100.0]])  # the log's start is within 10 s of 5
    t = np.linspace(0.0, 100.0, 10_001)
    inside = np.any((t[:, None] > spans[:, 0]) & (t[:, None] < spans[:, 1]), axis=1)
    edge = np.any(np.isclose(t[:, None], spans.ravel()), axis=1)
    assert np.array_equal(inside[~edge], blind_at(ranges, t)[~edge])
    np.testing.assert_allclose(blind_stretches([], 2.0, 9.0), [[2.0, 9.0]])  # no range: all of it
    assert blind_stretches(np.arange(0.0, 101.0, 5.0), 0.0, 100.0).shape == (0, 2)


def test_the_right_basin_is_within_one_position_sigma_at_every_time():
    """evaluation.basin's tests on known numbers (a mutation loosening one sigma to three passed
    every fast test): a trajectory apart from the reference by less than its position sigma
    (sqrt(P_xx + P_yy)) at every time is its basin; apart by more at any one time, not."""
    from types import SimpleNamespace

    from relloc.evaluation.basin import BASIN_M, ends_in_basin, same_basin, same_fleet_basin

    K = 5
    P = np.tile(np.diag([4.0, 4.0, 0.01]), (K, 1, 1))  # a position sigma of sqrt(8) = 2.83 m
    ref = SimpleNamespace(x=np.zeros((K, 3)), P=P)
    near = np.zeros((K, 3))
    near[:, 0] = 2.8
    far = near.copy()
    far[3, :2] = 2.1  # 2.97 m at one time
    assert same_basin(SimpleNamespace(x=near), ref) and not same_basin(SimpleNamespace(x=far), ref)
    fleet_ref = SimpleNamespace(x=np.zeros((2, K, 3)), P=np.stack([P, P]))
    assert same_fleet_basin(SimpleNamespace(x=np.stack([near, near])), fleet_ref)
    assert not same_fleet_basin(SimpleNamespace(x=np.stack([near, far])), fleet_ref)
    assert ends_in_basin([BASIN_M, BASIN_M + 0.01]).tolist() == [True, False]


def test_the_filter_against_the_smoother_on_known_numbers():
    """Agreement: the filter's answer less the smoother's (interpolated at the filter's times, the
    heading wrapped), its NEES under the filter's covariance and the share outside its 99 % region."""
    t = np.arange(5.0)
    smoothed = np.column_stack([t, np.zeros(5), np.full(5, 3.1)])
    filtered = smoothed + np.array([3.0, 4.0, 0.0])
    filtered[:, 2] = -3.1  # 0.083 rad from 3.1 across the wrap
    P = np.broadcast_to(np.diag([1.0, 4.0, 0.01]), (5, 3, 3))
    got = agreement((t, filtered, P), (t[::2], smoothed[::2]))  # every other time: interpolated
    assert math.isclose(got.position_rms_apart, 5.0) and math.isclose(got.final_position_apart, 5.0)
    gap = 2 * math.pi - 6.2
    assert math.isclose(got.heading_rms_apart, gap) and math.isclose(got.final_heading_apart, gap)
    assert math.isclose(got.filter_nees, 9.0 + 4.0 + gap**2 / 0.01)
    assert got.outside_share == 1.0  # 13.7 > chi-square(3)'s 11.345
    near = agreement((t, smoothed + [0.3, 0.0, 0.0], P), (t, smoothed))
    assert math.isclose(near.filter_nees, 0.09) and near.outside_share == 0.0
    assert agreement((t + 10.0, filtered, P), (t, smoothed)) is None  # no time in common
    # each time its own difference and covariance, the last time's the final (a review's: constant ones hid both)
    turned = smoothed.copy()
    turned[:, 2] = [0.0, 0.1, 0.2, 0.3, 0.4]
    moved = turned + np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.1], [2.0, 0.0, -0.2]])
    scales = np.array([1.0, 2.0, 4.0, 1.0, 0.5])
    got = agreement((t, moved, P * scales[:, None, None]), (t, turned))
    assert math.isclose(got.final_position_apart, 2.0) and math.isclose(got.final_heading_apart, 0.2)
    each = np.array([0.0, 1.0 / 2.0, 4.0 / (4.0 * 4.0), 0.01 / 0.01, 4.0 / 0.5 + 0.04 / 0.005])
    assert math.isclose(got.filter_nees, each.mean()) and math.isclose(got.outside_share, 0.2)  # 16 > 11.345


@pytest.mark.slow
def test_the_filter_nees_against_the_smoother_follows_its_nees_against_the_truth():
    """What summary.json's filter_vs_smoother.filter_nees is for: on a log without truth, the
    filter's NEES with the smoother's answer for the truth. Paper case seeds 0-9 (NEES against the
    truth 1.3-1,890) and the hardware case seeds 0-9 (6.1-110): within a factor of 2 in every run
    (measured: 0.56-1.64 of it)."""
    for name in ("paper-mhekf", "paper-hardware"):
        scenario = load_scenario(name)
        for seed in range(10):
            sim = simulate(scenario.sim, seed)
            s = process(sim.log, scenario.settings, sim.truth).summary
            ratio = s.filter_vs_smoother.filter_nees / s.filter.accuracy.mean_nees
            assert 0.5 < ratio < 2.0, (name, seed, ratio)
