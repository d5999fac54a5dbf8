"""Noise from the log (--auto-noise): sigma_rho from ranges left out of the graph, recovered where
the range errors are white and where they are correlated over seconds; the odometry's kept."""

import json
from dataclasses import replace

import numpy as np

from relloc import Settings, simulate
from relloc.cli import main
from relloc.io.log import RANGE
from relloc.smoother.noise import estimate_noise


def test_sigma_rho_is_recovered_from_a_wrong_start():
    sim = simulate(seed=3)  # simulated with sigma_rho = 1 m
    for wrong in (3.0, 0.5):
        est = estimate_noise(sim.log, Settings(n_eta=36, sigma_rho=wrong))
        # measured 1.048 and 1.049: a left-out range's error holds the prediction's own too
        assert 1.0 <= est.settings.sigma_rho < 1.08, est.rounds
        assert est.held_out > 400 and len(est.rounds) >= 2
        assert (est.settings.sigma_v, est.settings.sigma_omega) == (0.1, 0.01)


def test_correlated_range_errors_are_not_absorbed():
    """Range errors of 0.88 m correlated over 5 s (the kind MR.CLAM's cameras make): the left-out
    blocks are longer, so their errors are seen. Variance components from the residuals found
    0.48 m here (a fit absorbs what is correlated); this finds 0.79 m."""
    sim = simulate(seed=3)
    rows = sim.log.kind == RANGE
    t = sim.log.t[rows]
    rng = np.random.default_rng(0)
    e = np.zeros(len(t))
    for i in range(1, len(t)):  # a first-order Gauss-Markov error, 5 s correlation, 1 m sigma
        a = np.exp(-(t[i] - t[i - 1]) / 5.0)
        e[i] = a * e[i - 1] + np.sqrt(1 - a * a) * rng.standard_normal()
    truth = sim.truth.at(t)
    r = sim.log.range.copy()
    r[rows] = np.hypot(truth[:, 0], truth[:, 1]) + e + 0.1 * rng.standard_normal(len(t))
    spread = float(np.std(r[rows] - np.hypot(truth[:, 0], truth[:, 1])))
    est = estimate_noise(replace(sim.log, range=r), Settings(n_eta=36, sigma_rho=3.0))
    assert 0.8 * spread < est.settings.sigma_rho < 1.1 * spread, (est.settings.sigma_rho, spread)


def test_process_reports_the_estimate(tmp_path):
    assert main(["simulate", "paper-mhekf", "--seed", "3", "--out", str(tmp_path / "sim")]) == 0
    (tmp_path / "s.toml").write_text(
        'name = "wrong"\n[simulation]\nkind = "random"\nduration = 100.0\nrate = 10.0\nsigma_v = 0.1\n'
        'sigma_omega = 0.01\nsigma_rho = 1.0\n[estimator]\nsigma_rho = 2.5\nsigma_v = 0.1\nsigma_omega = 0.01\n'
        'p0_sigma_xy = 10.0\np0_sigma_dpsi = 0.05\nn_eta = 36\n')
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--settings", str(tmp_path / "s.toml"),
                 "--auto-noise", "--out", str(tmp_path / "out")]) == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert 1.0 <= s["auto_noise"]["sigma_rho"] < 1.08
    assert abs(s["settings"]["sigma_rho"] - s["auto_noise"]["sigma_rho"]) < 1e-12  # the run used it
    assert s["seconds"]["auto_noise"] > 0 and s["auto_noise"]["held_out"] > 400
    assert s["settings_source"].endswith("s.toml")
