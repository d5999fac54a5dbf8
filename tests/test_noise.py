"""--auto-noise: the range noise recovered from the log; the odometry's left alone where the log
cannot tell it."""

import json

from relloc import Settings, simulate
from relloc.cli import main
from relloc.smoother.noise import estimate_noise


def test_sigma_rho_is_recovered_from_a_wrong_start():
    sim = simulate(seed=3)  # simulated with sigma_rho = 1 m
    for wrong in (3.0, 0.5):
        est = estimate_noise(sim.log, Settings(n_eta=36, sigma_rho=wrong))
        assert abs(est.settings.sigma_rho - 1.0) < 0.05, est.rounds  # measured 1.014 from both
        last = est.rounds[-1]
        assert last.range_redundancy > 900
        # each interval's increment absorbs its own error: the ranges check the odometry on ~7 dof
        assert last.odometry_redundancy < 30 and not last.odometry_estimated
        assert (est.settings.sigma_v, est.settings.sigma_omega) == (0.1, 0.01)


def test_process_reports_the_estimate(tmp_path):
    assert main(["simulate", "paper-mhekf", "--seed", "3", "--out", str(tmp_path / "sim")]) == 0
    (tmp_path / "s.toml").write_text(
        'name = "wrong"\n[simulation]\nkind = "random"\nduration = 100.0\nrate = 10.0\nsigma_v = 0.1\n'
        'sigma_omega = 0.01\nsigma_rho = 1.0\n[estimator]\nsigma_rho = 2.5\nsigma_v = 0.1\nsigma_omega = 0.01\n'
        'p0_sigma_xy = 10.0\np0_sigma_dpsi = 0.05\nn_eta = 36\n')
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--settings", str(tmp_path / "s.toml"),
                 "--auto-noise", "--out", str(tmp_path / "out")]) == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert abs(s["auto_noise"]["sigma_rho"] - 1.0) < 0.05
    assert abs(s["settings"]["sigma_rho"] - s["auto_noise"]["sigma_rho"]) < 1e-12  # the run used it
    assert s["seconds"]["auto_noise"] > 0
