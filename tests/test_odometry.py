"""Odometry increments: exact arcs, and a covariance that matches a Monte Carlo of noisy odometry."""

import math

import gtsam
import numpy as np

from relloc import Settings
from relloc.log import ODOM, Log
from relloc.odometry import arc, compose, dead_reckoning, integrate


def odom_log(times, v, w, vehicle=1):
    n = len(times)
    return Log.from_rows(times, [ODOM] * n, [vehicle] * n, v, w, [np.nan] * n, [np.nan] * n)


def test_arc_is_a_circle_and_straight_line_limit():
    (x, y, th), _ = arc(2.0, 0.5, math.pi)  # half a turn of radius 4
    assert math.isclose(th, math.pi / 2) and math.isclose(x, 4.0) and math.isclose(y, 4.0)
    (x, y, th), _ = arc(2.0, 0.0, 3.0)
    assert (x, y, th) == (6.0, 0.0, 0.0)


def test_arc_jacobian_against_finite_differences():
    for v, w, d in ((1.5, 0.3, 0.7), (2.0, 1e-8, 0.5), (0.4, -2.0, 0.2)):
        pose, jac = arc(v, w, d)
        p = gtsam.Pose2(*pose)
        for col, (dv, dw) in enumerate(((1e-6, 0), (0, 1e-6))):
            plus, _ = arc(v + dv, w + dw, d)
            minus, _ = arc(v - dv, w - dw, d)
            local = (p.localCoordinates(gtsam.Pose2(*plus)) - p.localCoordinates(gtsam.Pose2(*minus))) / 2e-6
            assert np.allclose(local, jac[:, col], rtol=1e-5, atol=1e-7)


def test_increment_covariance_matches_monte_carlo():
    """Held messages with noise drawn once each: the propagated covariance equals the sample one."""
    times = np.arange(0.0, 2.0, 0.1)
    v = 3.0 + 0.5 * np.sin(times)
    w = 0.4 * np.cos(times)
    grid = np.array([0.05, 1.23])  # starts and ends inside a message's hold
    sv, sw = 0.1, 0.02
    settings = Settings(sigma_v=sv, sigma_omega=sw)
    (delta,), (cov,) = integrate(odom_log(times, v, w), 1, grid, settings)
    rng = np.random.default_rng(0)
    mean = gtsam.Pose2(*delta)
    samples = []
    for _ in range(4000):
        (d,), _ = integrate(odom_log(times, v + rng.normal(0, sv, v.shape), w + rng.normal(0, sw, w.shape)), 1, grid, settings)
        samples.append(mean.localCoordinates(gtsam.Pose2(*d)))
    mc = np.cov(np.array(samples).T)
    sd = np.sqrt(np.diag(cov))
    assert np.allclose(mc / np.outer(sd, sd), cov / np.outer(sd, sd), atol=0.06)  # correlations
    assert np.allclose(np.sqrt(np.diag(mc)), sd, rtol=0.05)  # 4000 samples: ~2 % sigma spread


def test_dead_reckoning_composes_increments():
    deltas = np.array([[1.0, 0.0, math.pi / 2], [1.0, 0.0, 0.0]])
    poses = dead_reckoning(deltas)
    assert np.allclose(poses[-1], [1.0, 1.0, math.pi / 2])
    assert compose((0, 0, 0), (1, 2, 3)) == (1, 2, 3)


def test_odometry_scales_undo_a_known_miscalibration():
    """Odometry that overstates speed by 1/0.9 and turns by 1/0.95, run with speed_scale 0.9 and
    turn_scale 0.95: the filter and the smoother give what they give on the true odometry."""
    from dataclasses import replace

    from relloc import SimConfig, run_mhekf, simulate
    from relloc.smoother import Problem

    log = simulate(SimConfig(duration=30.0), seed=2).log
    off = replace(log, v=log.v / 0.9, omega=log.omega / 0.95)
    plain, fixed = Settings(n_eta=12), Settings(n_eta=12, speed_scale=0.9, turn_scale=0.95)
    ref, got, uncorrected = run_mhekf(log, plain), run_mhekf(off, fixed), run_mhekf(off, plain)
    assert np.allclose(got.x, ref.x, atol=1e-8) and np.allclose(got.P, ref.P, atol=1e-8)
    assert np.abs(uncorrected.x - ref.x).max() > 1.0
    k = ref.winner("chi")
    a = Problem(log, plain).solve(ref.t, ref.x[:, k], covariance=False)
    b = Problem(off, fixed).solve(ref.t, ref.x[:, k], covariance=False)
    assert np.allclose(a.x, b.x, atol=1e-6) and abs(a.cost - b.cost) < 1e-6 * a.cost
