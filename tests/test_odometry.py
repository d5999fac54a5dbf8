"""Odometry increments: exact arcs, and a covariance that matches a Monte Carlo of noisy odometry."""

import math

import gtsam
import numpy as np
import pytest

from relloc import Settings
from relloc.geometry import compose
from relloc.io.log import ODOM, Log
from relloc.odometry import arc, dead_reckoning, integrate
from relloc.smoother.graph import Problem
from relloc.smoother.solve import solve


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


@pytest.mark.slow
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


def test_a_grid_that_cuts_every_message_composes_to_the_uncut_covariance():
    """Each message one draw, cut by the grid's steps into pieces: the pieces' covariances composed
    over the steps equal the uncut interval's (checked against a Monte Carlo above); taken as
    independent draws of their own length the pieces composed to 0.72-0.77 of its sigmas."""
    from relloc.odometry import adjoint_inverse

    times = np.arange(0.0, 2.0, 0.1)
    log = odom_log(times, 3.0 + 0.5 * np.sin(times), 0.4 * np.cos(times))
    settings = Settings(sigma_v=0.1, sigma_omega=0.02)
    (whole,), (uncut,) = integrate(log, 1, np.array([0.05, 1.25]), settings)
    for share in (0.5, 0.3):  # where in each message the grid cuts it
        deltas, covs = integrate(log, 1, np.sort(np.r_[0.05, 1.25, np.arange(0.1 + share * 0.1, 1.2, 0.1)]), settings)
        pose, cov = np.zeros(3), np.zeros((3, 3))
        for d, c in zip(deltas, covs):
            a = adjoint_inverse(d)
            pose, cov = compose(pose, d), a @ cov @ a.T + c
        assert np.allclose(pose, whole, atol=1e-12)
        np.testing.assert_allclose(np.sqrt(np.diag(cov)), np.sqrt(np.diag(uncut)), rtol=5e-3)


def test_dead_reckoning_composes_increments():
    deltas = np.array([[1.0, 0.0, math.pi / 2], [1.0, 0.0, 0.0]])
    poses = dead_reckoning(deltas)
    assert np.allclose(poses[-1], [1.0, 1.0, math.pi / 2])
    assert np.array_equal(compose((0, 0, 0), (1, 2, 3)), (1, 2, 3))


def test_odometry_scales_undo_a_known_miscalibration():
    """Odometry that overstates speed by 1/0.9 and turns by 1/0.95, run with speed_scale 0.9 and
    turn_scale 0.95: the filter and the smoother give what they give on the true odometry."""
    from dataclasses import replace

    from relloc import SimConfig, run_mhekf, simulate

    log = simulate(SimConfig(duration=30.0), seed=2).log
    off = replace(log, v=log.v / 0.9, omega=log.omega / 0.95)
    plain, fixed = Settings(n_eta=12), Settings(n_eta=12, speed_scale=0.9, turn_scale=0.95)
    ref, got, uncorrected = run_mhekf(log, plain), run_mhekf(off, fixed), run_mhekf(off, plain)
    assert np.allclose(got.x, ref.x, atol=1e-8) and np.allclose(got.P, ref.P, atol=1e-8)
    assert np.abs(uncorrected.x - ref.x).max() > 1.0
    k = ref.winner("chi")
    a = solve(Problem(log, plain), ref.t, ref.x[:, k], covariance=False)
    b = solve(Problem(off, fixed), ref.t, ref.x[:, k], covariance=False)
    assert np.allclose(a.x, b.x, atol=1e-6) and abs(a.cost - b.cost) < 1e-6 * a.cost


def _integrate_one_segment_at_a_time(log, vehicle, grid, settings):
    """The reference: each held segment's arc composed in a plain loop, as the model says."""
    from relloc.odometry import adjoint_inverse, messages, stale_sigmas

    tm, vm, wm, period = messages(log, vehicle)
    deltas, covs = np.zeros((len(grid) - 1, 3)), np.zeros((len(grid) - 1, 3, 3))
    j = np.searchsorted(tm, grid[0], side="right") - 1
    for k in range(len(grid) - 1):
        t, end, pose, cov = grid[k], grid[k + 1], np.zeros(3), np.zeros((3, 3))
        while t < end:
            nxt = tm[j + 1] if j + 1 < len(tm) else math.inf
            stop = min(end, nxt)
            v, w, age = (vm[j], wm[j], stop - tm[j]) if j >= 0 else (0.0, 0.0, tm[0] - t)
            sv, sw = stale_sigmas(age, period, settings)
            seg, jac = arc(v, w, stop - t)
            ad = adjoint_inverse(seg)
            # a fresh message's span within the grid over this piece's length (its pieces sum to its
            # whole), a stale one's period (a draw per period)
            span = min(nxt, grid[-1]) - max(tm[j], grid[0]) if j >= 0 else math.inf
            share = (span if span <= 2 * period else period) / (stop - t) if stop > t else 0.0  # stop == t: 0 s
            cov = ad @ cov @ ad.T + jac @ np.diag([sv * sv, sw * sw]) @ jac.T * share
            pose = compose(pose, seg)
            t = stop
            j += stop == nxt
        deltas[k], covs[k] = pose, cov
    return deltas, covs


def test_integration_equals_a_segment_by_segment_loop():
    """Messages between the grid's times, two at one time, one before the grid, a long gap (stale
    noise), straight and turning arcs."""
    rng = np.random.default_rng(5)
    times = np.sort(np.concatenate([[-0.3, 2.0, 2.0], rng.uniform(0.0, 8.0, 40), rng.uniform(14.0, 20.0, 30)]))
    v, w = rng.uniform(0.0, 3.0, len(times)), rng.choice([0.0, 1e-9, 0.4, -1.1], len(times))
    log = odom_log(times, v, w)
    grid = np.unique(np.concatenate([np.linspace(0.0, 20.0, 57), times[5:9]]))
    settings = Settings(gap_accel=0.05, gap_turn_accel=0.01)
    got, want = integrate(log, 1, grid, settings), _integrate_one_segment_at_a_time(log, 1, grid, settings)
    assert np.abs(got[0] - want[0]).max() <= 1e-12 * np.abs(want[0]).max()
    assert np.abs(got[1] - want[1]).max() <= 1e-12 * np.abs(want[1]).max()
    poses = dead_reckoning(got[0], start=(1.0, -2.0, 0.5))
    pose = np.array([1.0, -2.0, 0.5])
    for k, d in enumerate(got[0], start=1):
        pose = compose(pose, d)
        assert np.allclose(poses[k], pose, rtol=0, atol=1e-12)


def test_time_offset_applies_each_message_later():
    """integrate's offset: the same increments as the log with every odometry time moved by it."""
    times = np.arange(0.0, 5.0, 0.1)
    v, w = 1.0 + 0.5 * np.sin(times), 0.3 * np.cos(2 * times)
    grid = np.array([0.0, 0.37, 1.0, 2.55, 4.0])
    settings = Settings()
    got = integrate(odom_log(times, v, w), 1, grid, settings, offset=0.23)
    want = integrate(odom_log(times + 0.23, v, w), 1, grid, settings)
    assert np.allclose(got[0], want[0], atol=1e-12) and np.allclose(got[1], want[1], atol=1e-12)
    assert np.abs(got[0] - integrate(odom_log(times, v, w), 1, grid, settings)[0]).max() > 1e-3


def test_graph_calibration_is_the_log_calibrated_by_hand():
    """A Problem's calibration (each vehicle's speed and turn scales and turn bias, a range bias, a
    time offset) builds the graph of the log changed so: the same cost at any values; the nominal
    calibration changes nothing."""
    from dataclasses import replace

    from relloc import SimConfig, simulate
    from relloc.io.log import RANGE
    from relloc.smoother.graph import nominal

    log = simulate(SimConfig(duration=20.0), seed=3).log
    settings = Settings(speed_scale=0.95)
    plain = Problem(log, settings)
    values = plain.initial(np.array([0.0, 20.0]), np.array([[60.0, 80.0, 0.1], [50.0, 85.0, 0.2]]))
    assert Problem(log, settings, calibration=nominal(2)).graph.error(values) == plain.graph.error(values)
    theta = np.array([1.02, 0.97, 0.001, 0.99, 1.03, -0.002, 0.05, 0.0])  # vehicle 2, vehicle 1, range bias
    odom2, odom1 = (log.kind == ODOM) & (log.vehicle == 2), (log.kind == ODOM) & (log.vehicle == 1)
    by_hand = replace(log, v=np.where(odom2, log.v * 1.02, np.where(odom1, log.v * 0.99, log.v)),
                      omega=np.where(odom2, log.omega * 0.97 + 0.001, np.where(odom1, log.omega * 1.03 - 0.002, log.omega)),
                      range=np.where(log.kind == RANGE, log.range - 0.05, log.range))
    calibrated = Problem(log, settings, calibration=theta).graph.error(values)
    assert calibrated == pytest.approx(Problem(by_hand, settings).graph.error(values), rel=1e-12)
    assert abs(calibrated - plain.graph.error(values)) > 1.0


@pytest.mark.parametrize("th", [0.0, 1e-8, 9.99e-7, 1.001e-6, 2e-6, 1e-5, 1e-3, 2e-2, 0.0999, 0.1001, 0.3])
def test_arc_keeps_its_digits_near_a_straight_line(th):
    """Against the Taylor series (to the term that leaves less than 1e-16 out at 0.3): 1 - cos th lost 4
    of 16 digits at th = 1e-6 (the increment's y, 8.6e-5 relative; d(x, y)/d omega 6e-4), just
    above the straight-line series' old cutoff (a review's find)."""
    v, d = 1.3, 0.7
    w = th / d
    t2 = th * th
    x = v * d * (1 - t2 / 6 + t2 * t2 / 120 - t2**3 / 5040 + t2**4 / 362880 - t2**5 / 39916800)
    y = v * d * th * (1 / 2 - t2 / 24 + t2 * t2 / 720 - t2**3 / 40320 + t2**4 / 3628800 - t2**5 / 479001600)
    dx_dw = v * d * d * th * (-1 / 3 + t2 / 30 - t2 * t2 / 840 + t2**3 / 45360 - t2**4 / 3991680
                              + t2**5 / 518918400)
    dy_dw = v * d * d * (1 / 2 - t2 / 8 + t2 * t2 / 144 - t2**3 / 5760 + t2**4 / 403200 - t2**5 / 43545600)
    pose, jac = arc(v, w, d)
    np.testing.assert_allclose(pose, [x, y, th], rtol=1e-14, atol=1e-300)
    c, s = math.cos(th), math.sin(th)  # the Jacobians are of the coordinates in the increment's frame
    np.testing.assert_allclose(jac[:2, 1], [c * dx_dw + s * dy_dw, -s * dx_dw + c * dy_dw], rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(jac[:2, 0], [c * x / v + s * y / v, -s * x / v + c * y / v], rtol=1e-14, atol=1e-300)
