"""Metrics: RMSE overall and over time, NEES, the chi-square band, and the bound."""

import math

import numpy as np

from relloc import Settings, simulate
from relloc.metrics import chi2_quantile, cramer_rao, nees, nees_band, rmse, rmse_over_time


def test_rmse_and_nees_on_known_numbers():
    e = np.array([[3.0, 4.0, 0.1], [0.0, 0.0, -0.1]])
    pos, hdg = rmse(e)
    assert math.isclose(pos, math.sqrt(12.5)) and math.isclose(hdg, 0.1)
    P = np.tile(np.diag([4.0, 4.0, 0.01]), (2, 1, 1))
    assert np.allclose(nees(e, P), [25 / 4 + 1, 1])
    runs = np.stack([e, -e, e])
    over = rmse_over_time(runs)
    assert over.shape == (2, 2) and np.allclose(over[0], [5.0, 0.1]) and np.allclose(over[1], [0.0, 0.1])


def test_chi_square_quantiles_and_band():
    # reference values of the chi-square distribution
    assert abs(chi2_quantile(0.975, 150) - 185.800) < 0.1
    assert abs(chi2_quantile(0.025, 150) - 117.985) < 0.1
    assert abs(chi2_quantile(0.5, 30) - 29.336) < 0.02
    lo, hi = nees_band(50)
    assert abs(lo - 117.985 / 50) < 0.005 and abs(hi - 185.800 / 50) < 0.005


def test_cramer_rao_is_positive_definite_and_shrinks_with_better_ranges():
    sim = simulate(seed=1)
    coarse = cramer_rao(sim.log, Settings(sigma_rho=1.0), sim.t, sim.world)
    fine = cramer_rao(sim.log, Settings(sigma_rho=0.1), sim.t, sim.world)
    assert np.all(np.linalg.eigvalsh(coarse) > 0)
    assert np.all(np.trace(fine[:, :2, :2], axis1=1, axis2=2) < np.trace(coarse[:, :2, :2], axis1=1, axis2=2))
