"""Monte Carlo checks of the paper's claims, with fixed seeds; docs/validation.md and
docs/estimator.md quote these figures (written by `python -m relloc.studies.validation --markdown`).

A share measured over N runs is checked against the figure the docs quote with the binomial
(Wilson) 95 % interval of N runs, the NEES against the chi-square band: a change larger than the
Monte Carlo's own noise fails, a benign reshuffle of a run or two does not.
"""

import numpy as np
import pytest

from relloc.evaluation.basin import BASIN_M
from relloc.evaluation.metrics import nees_band, share_interval
from relloc.studies.validation import (
    mhekf_basin_share,
    nees_monte_carlo,
    no_settings_study,
    single_divergence_rate,
    smoother_study,
)

pytestmark = pytest.mark.slow


def documented(figure: float, share: float, runs: int) -> bool:
    """The docs' figure lies inside the 95 % interval of the share measured over `runs` runs."""
    lo, hi = share_interval(share, runs)
    return lo <= figure <= hi


def test_share_interval_is_wilsons():
    lo, hi = share_interval(0.5, 100)  # Wilson, z = 1.96: 0.404..0.596
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    assert share_interval(0.0, 50)[0] == pytest.approx(0.0, abs=1e-12) and share_interval(0.0, 50)[1] > 0.05


def test_mhekf_right_basin_share_over_100_seeds():
    share = mhekf_basin_share(range(100))
    assert share.runs == 100 and np.isfinite(share.final_errors).all()
    assert documented(0.49, share.chi, 100), share.chi  # measured 0.49
    assert documented(0.52, share.likelihood, 100), share.likelihood  # measured 0.52
    assert documented(0.69, np.mean(share.final_errors[:, 0] <= 2 * BASIN_M), 100)  # measured 0.69 within 10 m


def test_single_filter_with_the_papers_large_p0_diverges_more_often_than_not():
    rate = single_divergence_rate(range(100))
    assert documented(0.68, rate, 100), rate  # measured 0.68: the paper's figs. 5, 6


def test_nees_of_a_single_filter_from_the_mhekf_p0():
    """The paper's EKF, started at truth plus a draw from P0 = (10 m, 10 m, 3 deg), 50 runs.

    A typical run is consistent, but the run average lies above the two-sided 95 % band:
    a fifth of the runs are over-confident (docs/estimator.md, "Consistency of the filter", says why).
    """
    result = nees_monte_carlo(50)
    lo, hi = result.band
    assert 2.3 < lo < 2.4 and 3.7 < hi < 3.75  # chi-square(150) / 50
    assert lo <= np.median(result.run_nees) <= hi  # measured 2.99
    assert result.overall > hi  # measured 17.8: over-confident on average
    assert documented(9 / 50, np.mean(result.run_nees > 10), 50)  # measured 9 of 50
    assert result.polar.overall > hi  # measured 6.92 in range, bearing and heading: still over-confident
    assert np.median(result.polar.run_nees) < lo  # measured 1.74: a typical run is conservative there
    assert np.isfinite(result.mean_nees).all()


CONSISTENT = {"coordinates": "polar", "input_noise": "held"}  # relloc's default filter; the paper case's file names the paper's


def test_nees_of_the_polar_filter_with_held_noise_is_inside_the_band():
    """The same 50 runs with the state in range, bearing and heading and each odometry message's
    noise held for its period (as simulated): the run average inside the two-sided 95 % band."""
    result = nees_monte_carlo(50, **CONSISTENT)
    lo, hi = result.band
    assert lo <= result.overall <= hi  # measured 3.26
    assert 2.4 <= np.median(result.run_nees) <= 3.0  # measured 2.72
    assert np.sum(result.run_nees > 10) <= 2  # measured 1 (10.6)
    assert np.isfinite(result.mean_nees).all()
    plain = nees_monte_carlo(50, alpha=0.0, **CONSISTENT)  # the full heading update: still inside
    assert lo <= plain.overall <= hi  # measured 3.55


def test_the_default_filter_finds_the_right_basin_more_often():
    share = mhekf_basin_share(range(100), **CONSISTENT)
    assert documented(0.70, share.chi, 100), share.chi  # measured 0.70 (the paper's EKF: 0.49)
    assert documented(0.73, share.likelihood, 100), share.likelihood  # measured 0.73 (0.52)
    assert share_interval(share.chi, 100)[0] > 0.49  # more often than the paper's EKF, beyond the noise
    rate = single_divergence_rate(range(100), **CONSISTENT)
    assert documented(0.36, rate, 100), rate  # measured 0.36 (the paper's EKF: 0.68)
    cartesian = single_divergence_rate(range(100), **{**CONSISTENT, "coordinates": "cartesian"})
    assert documented(0.68, cartesian, 100), cartesian  # measured 0.68: the polar state is what slides to the truth
    assert share_interval(cartesian, 100)[0] > share_interval(rate, 100)[1]  # apart beyond the noise


def test_smoother_over_100_seeds():
    """The paper MHEKF case through the smoother: basin, accuracy against the bound, consistency,
    and the same seeds with half the ranges lost plus three 10 s bursts of lost ranges and
    vehicle-1 odometry (every seed completes: smoother_study would raise otherwise)."""
    study = smoother_study(range(100))
    c = study.column
    assert study.share("right_basin_graph") >= 0.99  # the goal; measured 1.00
    assert documented(0.99, study.share("right_basin_chi"), 100)  # measured 0.99
    ratio = c("smoother_position_rmse") / c("bound_position_rms")
    assert np.median(ratio) <= 1.0  # measured 0.90 (goal <= 1.2)
    assert np.median(c("smoother_heading_rmse") / c("bound_heading_rms")) <= 1.05  # measured 0.93
    assert np.median(c("smoother_position_rmse")) < 0.35 * np.median(c("filter_position_rmse"))  # 1.54 vs 5.96 m
    lo, hi = nees_band(100)  # 2.54..3.50
    assert 2.5 <= np.median(c("smoother_nees")) <= 3.3  # measured 2.89
    assert lo <= c("smoother_nees").mean() <= hi  # measured 3.33 (with the linear map to x, y: 4.32)
    assert documented(0.01, np.mean(c("smoother_nees") > 9), 100)  # measured 1 (seed 25, weak bearing geometry: 31.4)
    assert lo <= c("smoother_polar_nees").mean() <= hi  # measured 3.01 in range, bearing and heading
    drop = np.median(c("dropout_smoother_position_rmse") / c("smoother_position_rmse"))
    assert 1.6 <= drop <= 2.3  # measured 1.92
    assert np.median(c("dropout_smoother_position_rmse")) < 0.4 * np.median(c("dropout_filter_position_rmse"))  # 3.09 vs 11.56
    # what a running MHEKF shows (each time's leader) is far worse early on than the end choice seen throughout
    assert np.median(c("filter_online_position_rmse")) > 3 * np.median(c("filter_position_rmse"))  # 30.73 vs 5.96 m
    assert np.median(c("dropout_filter_online_position_rmse")) > 2 * np.median(c("dropout_filter_position_rmse"))  # 38.69 vs 11.35


def test_the_paper_case_with_no_settings_does_as_well_as_with_its_own():
    """Issue 20's goal: the paper case without heading rows processed with no settings, as `relloc
    process LOG` does (the log's: relloc.settings.for_log: each guess's sigma a tenth of the first
    range, a Huber kernel, relloc's filter; then sigma_rho from the log) against the scenario's own,
    50 seeds, paired: the right-basin share within the scenario's 95 % interval, and the mean
    difference of position RMSE over the bound within 0.05 of zero at 95 %."""
    study = no_settings_study(range(50))
    lo, hi = share_interval(study.share("scenario_right_basin"), 50)
    assert lo <= study.share("log_right_basin") <= hi, (study.share("log_right_basin"), lo, hi)  # 50 and 50 of 50
    d = study.column("log_over_bound") - study.column("scenario_over_bound")
    half = 1.96 * d.std(ddof=1) / np.sqrt(len(d))
    assert -0.05 <= d.mean() - half and d.mean() + half <= 0.05, (d.mean(), half)  # measured -0.031 +- 0.011
    # (median RMSE over the bound 0.88 with no settings, 0.92 with the scenario's)
