"""Noise from the log (--auto-noise): sigma_rho from ranges left out of the graph, recovered where
the range errors are white and where they are correlated over seconds; the odometry's kept."""

import json
from dataclasses import replace

import numpy as np
import pytest

from relloc import Settings, simulate
from relloc.cli import main
from relloc.io.log import RANGE, write_log
from relloc.sim.simulator import SimConfig
from relloc.smoother.noise import HELD_BLOCK, MIN_HELD, estimate_noise, held_out_folds, unestimable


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


def test_ranges_in_bursts_too_far_apart_are_not_used_to_estimate_the_noise(tmp_path, capsys):
    """A review's log: ranges only in the first and last 20 s of 300, each burst left out whole by
    its fold and predicted by dead reckoning across the gap (sigma_rho 1.67 m was found for 0.1).
    Too few left-out ranges with a kept one near them: no estimate, and `relloc process` with no
    settings says why and keeps the paper's sigma_rho."""
    bursts = np.concatenate([np.arange(0.0, 20.0, 0.1), np.arange(280.0, 300.0, 0.1)])
    with pytest.raises(ValueError, match=r"too far apart .*: of 200 ranges it leaves out together \(every fourth "
                                         r"20 s, in turn\), 0 lie within 20 s of a range it keeps \(15 needed\)"):
        held_out_folds(bursts)
    gapped = np.arange(0.0, 320.0, 0.1)  # every fourth block missing: one fold leaves out none (as before)
    gapped = gapped[np.floor(gapped / 20.0) % 4 != 2]
    assert unestimable(gapped) is None and [len(f) for f in held_out_folds(gapped)][1] == 0
    steady = np.arange(0.0, 300.0, 0.1)  # 8 of its 15 blocks of 20 s left out
    assert unestimable(steady) is None and sum(len(f) for f in held_out_folds(steady)) == 1600
    # bursts of 2 s, 30 s apart: each left-out one 28 s from the nearest kept (refused); 10 s apart: 8 s
    sparse = np.concatenate([np.arange(30.0 * i, 30.0 * i + 2.0, 0.1) for i in range(10)])
    assert HELD_BLOCK < 28.0 and "too far apart" in unestimable(sparse)
    dense = np.concatenate([np.arange(10.0 * i, 10.0 * i + 2.0, 0.1) for i in range(30)])
    assert unestimable(dense) is None and sum(len(f) for f in held_out_folds(dense)) >= MIN_HELD

    sim = simulate(SimConfig(duration=300.0, separation=10.0, speed=1.0, speed_variation=0.2, sigma_rho=0.1,
                             headings=False), seed=3)
    t = sim.log.t
    log = sim.log.select((sim.log.kind != RANGE) | (t < 20.0) | (t > t[-1] - 20.0))
    write_log(log, tmp_path / "bursts.csv")
    capsys.readouterr()
    assert main(["process", str(tmp_path / "bursts.csv"), "--out", str(tmp_path / "out"), "--no-progress",
                 "--no-calibrate"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "the paper's sigma_rho (the ranges are too far apart to estimate the noise from the log" in first, first
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert "auto_noise" not in s and s["settings"]["sigma_rho"] == Settings().sigma_rho
    assert main(["process", str(tmp_path / "bursts.csv"), "--out", str(tmp_path / "asked"), "--no-progress",
                 "--auto-noise", "--no-calibrate"]) == 2  # asked for, it is an error naming the reason, first
    out = capsys.readouterr()
    assert out.err.startswith("relloc: error: --auto-noise: the ranges are too far apart") and out.out == ""
    assert not (tmp_path / "asked").exists()
    (tmp_path / "s.toml").write_text("[estimator]\nsigma_rho = 0.1\n")  # with settings: it says why it stays off
    assert main(["process", str(tmp_path / "bursts.csv"), "--out", str(tmp_path / "given"), "--no-progress",
                 "--settings", str(tmp_path / "s.toml")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.endswith("; off: auto-noise (the ranges are too far apart to estimate the noise from the log: "
                          "of 200 ranges it leaves out together (every fourth 20 s, in turn), 0 lie within 20 s of a "
                          "range it keeps (15 needed)), calibrate (--calibrate to turn on)"), first
