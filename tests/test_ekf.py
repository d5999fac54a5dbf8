"""The EKF bank: the partial update, covariance health, and bank == N single filters."""

import math
from pathlib import Path

import numpy as np
import pytest

from relloc import Settings, SimConfig, odometry, run_bank, simulate
from relloc.filter import ekf, model, polar
from relloc.filter.mhekf import initial_guesses
from relloc.geometry import wrap
from relloc.settings import PAPER_FILTER


def spd(n, rng):
    m = rng.normal(size=(n, 3, 3))
    return m @ np.swapaxes(m, -1, -2) + 0.5 * np.eye(3)


def test_partial_update_is_the_spec_formula():
    """x3 = a x3- + (1-a) x3+, P33 = a^2 P33- + (1-a^2) P33+, the rest the full update."""
    rng = np.random.default_rng(1)
    x = np.column_stack([rng.uniform(20, 80, 8), rng.uniform(-50, 50, 8), rng.uniform(-1, 1, 8)])
    scale = np.diag([5.0, 5.0, 0.05])  # metres and a few degrees, as in the filter
    P = scale @ spd(8, rng) @ scale
    z, sr, alpha = 60.0, 1.0, 0.7
    xf, Pf, _, _ = ekf.range_update(x, P, z, sr, 0.0)
    xp, Pp, _, _ = ekf.range_update(x, P, z, sr, alpha)
    assert np.allclose(xp[:, :2], xf[:, :2])
    assert np.allclose(wrap(xp[:, 2] - (alpha * x[:, 2] + (1 - alpha) * xf[:, 2])), 0)
    assert np.allclose(Pp[:, 2, 2], alpha**2 * P[:, 2, 2] + (1 - alpha**2) * Pf[:, 2, 2])
    mask = np.ones((3, 3), bool)
    mask[2, 2] = False
    assert np.allclose(Pp[:, mask], Pf[:, mask])


def test_alpha_zero_is_the_standard_ekf_update():
    rng = np.random.default_rng(2)
    x = np.array([[30.0, 40.0, 0.2]])
    P = spd(1, rng)
    z, sr = 52.0, 0.5
    Hm = model.H(x[0])
    S = Hm @ P[0] @ Hm + sr**2
    L = P[0] @ Hm / S
    want_x = x[0] + L * (z - model.h(x[0]))
    want_P = (np.eye(3) - np.outer(L, Hm)) @ P[0]
    got_x, got_P, nu, s = ekf.range_update(x, P, z, sr, 0.0)
    assert np.allclose(got_x[0], want_x) and np.allclose(got_P[0], want_P)
    assert math.isclose(s[0], S) and math.isclose(nu[0], z - 50.0)


def test_the_second_order_update_takes_the_ranges_curvature_from_finite_differences():
    """second_order (no test ran it: a flipped sign in its cross term passed): the expected range
    is rho + tr(D P) / 2 and its variance H P H^T + R + tr(D P D P) / 2, with D the Hessian of the
    range in px, py, here taken by finite differences."""
    rng = np.random.default_rng(7)
    x = np.array([[30.0, 40.0, 0.2]])
    P = spd(1, rng) * 20.0  # large and correlated: p01 matters
    z, sr, e = 52.0, 0.5, 1e-3

    def rho(px, py):
        return math.hypot(px, py)

    px, py = x[0, :2]
    D = np.array([[rho(px + e, py) - 2 * rho(px, py) + rho(px - e, py),
                   (rho(px + e, py + e) - rho(px + e, py - e) - rho(px - e, py + e) + rho(px - e, py - e)) / 4],
                  [0.0, rho(px, py + e) - 2 * rho(px, py) + rho(px, py - e)]]) / e**2
    D[1, 0] = D[0, 1]
    Pxy = P[0, :2, :2]
    Hm = model.H(x[0])
    _, _, nu, s = ekf.range_update(x, P, z, sr, 0.0, second_order=True)
    assert nu[0] == pytest.approx(z - 50.0 - 0.5 * np.trace(D @ Pxy), rel=1e-6)
    assert s[0] == pytest.approx(Hm @ P[0] @ Hm + sr**2 + 0.5 * np.trace(D @ Pxy @ D @ Pxy), rel=1e-6)
    _, _, nu1, _ = ekf.range_update(x, P, z, sr, 0.0)
    assert abs(nu[0] - nu1[0]) > 0.1  # the curvature's share is not lost in the tolerance


def test_a_range_update_wraps_the_heading_it_moves_past_pi():
    """The heading's gain can carry it across +-pi: the update wraps it (a mutation leaving it
    unwrapped passed, as the simulated logs' relative headings stayed within 1.05 rad)."""
    x = np.array([[30.0, 40.0, math.pi - 1e-3]])
    P = np.array([[[4.0, 0.0, 1.0], [0.0, 4.0, 1.0], [1.0, 1.0, 1.0]]])  # the heading correlated with the range
    got, _, nu, s = ekf.range_update(x, P, 55.0, 0.5, 0.0)
    moved = x[0, 2] + 1.4 / s[0] * nu[0]  # P H^T's heading entry: (30 + 40) / 50 = 1.4
    assert moved > math.pi and got[0, 2] == pytest.approx(moved - 2 * math.pi)


def test_covariances_stay_symmetric_positive_definite():
    sim = simulate(seed=3)
    x0, P0 = initial_guesses(sim.log, Settings(n_eta=12))
    settings = Settings(n_eta=12)
    res = run_bank(sim.log, x0, P0, settings)
    assert np.all(np.linalg.eigvalsh(res.P) > 0)
    # the record holds each covariance's distinct entries: the steps themselves must give symmetric ones
    for k in range(0, len(res.t), 97):
        x, P = ekf.propagate(res.x[k], res.P[k], np.array([5.0, 4.0, 0.1, -0.2]), 0.1, model.Qu(0.1, 0.1, 0.01, 0.01), 10)
        _, P_up, _, _ = ekf.range_update(x, P, 80.0, settings.sigma_rho, settings.alpha)
        for m in (P, P_up):
            assert np.array_equal(m, np.swapaxes(m, -1, -2)) and np.all(np.linalg.eigvalsh(m) > 0)


@pytest.mark.parametrize("filter_settings", [PAPER_FILTER, {}], ids=["paper EKF", "polar"])
def test_bank_equals_separate_single_runs(filter_settings):
    sim = simulate(SimConfig(duration=30.0), seed=4)
    settings = Settings(n_eta=5, n_psi=2, **filter_settings)
    x0, P0 = initial_guesses(sim.log, settings)
    bank = run_bank(sim.log, x0, P0, settings)
    for i in range(len(x0)):
        one = run_bank(sim.log, x0[i], P0[i], settings)
        np.testing.assert_allclose(one.x[:, 0], bank.x[:, i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(one.P[:, 0], bank.P[:, i], rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(one.chi[:, 0], bank.chi[:, i])
        np.testing.assert_allclose(one.loglik[:, 0], bank.loglik[:, i], rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(bank.P) > 0)


def _polar_bank(n, rng):
    """Random states and covariances in [px, py, dpsi] and the same in [range, bearing, dpsi]."""
    x = np.column_stack([rng.normal(0, 60, n), rng.normal(0, 60, n), rng.uniform(-np.pi, np.pi, n)])
    a = rng.normal(size=(n, 3, 3)) * [[3.0], [3.0], [0.05]]
    P = a @ np.swapaxes(a, -1, -2) + 1e-3 * np.eye(3)
    J = polar.jacobian(x)
    return x, P, polar.coordinates(x), J @ P @ np.swapaxes(J, -1, -2)


def test_polar_propagation_is_the_cartesian_one_in_other_coordinates():
    """The polar state's mean and covariance after S sub-steps equal the Cartesian filter's mapped by
    the change of coordinates (its Jacobians chain through each sub-step)."""
    rng = np.random.default_rng(11)
    x, P, s, S = _polar_bank(20, rng)
    u, qu = np.array([3.0, 5.0, 0.2, -0.1]), model.Qu(0.1, 0.2, 0.01, 0.02)
    xc, Pc = ekf.propagate(x, P, u, 1.5, qu, 37)
    sp, Sp = ekf.propagate(s, S, u, 1.5, qu, 37, polar=True)
    J = polar.jacobian(xc)
    np.testing.assert_allclose(polar.cartesian(sp), xc, rtol=1e-11, atol=1e-11)
    want = J @ Pc @ np.swapaxes(J, -1, -2)
    assert np.abs(Sp - want).max() <= 1e-9 * np.abs(want).max()
    assert np.array_equal(Sp, np.swapaxes(Sp, -1, -2)) and np.all(np.linalg.eigvalsh(Sp) > 0)


def test_polar_sub_step_jacobians_equal_finite_differences():
    """One polar sub-step's F and noise map against central differences of the exact step map
    s -> coordinates(cartesian(s) + h f(cartesian(s), u)), including next to the bearing wrap."""
    rng = np.random.default_rng(12)
    h, u = 0.05, np.array([4.0, 2.0, 0.3, -0.2])
    qu = model.Qu(0.3, 0.2, 0.05, 0.04)

    def step(s, du=np.zeros(4)):
        x = polar.cartesian(s)
        return polar.coordinates(x + h * model.f(x, u + du))

    for s in ([50.0, 0.4, 0.3], [20.0, np.pi - 1e-3, -1.0], [5.0, -2.0, 2.5]):
        s = np.array(s)
        diff = lambda fn, eps, n: np.column_stack([wrap(fn(np.eye(n)[j] * eps) - fn(-np.eye(n)[j] * eps))
                                                   / (2 * eps) for j in range(n)])
        F = diff(lambda d: step(s + d), 1e-6, 3)
        G = diff(lambda d: step(s, d), 1e-6, 4) / h
        a = rng.normal(size=(3, 3))
        P = a @ a.T + np.eye(3)
        _, got = ekf.propagate(s[None], P[None], u, h, qu, 1, polar=True)
        want = F @ P @ F.T + h * G @ qu @ G.T
        np.testing.assert_allclose(got[0], want, rtol=1e-6, atol=1e-8)


def test_polar_range_update_is_the_linear_kalman_update_with_the_partial_heading():
    rng = np.random.default_rng(13)
    _, _, s, S = _polar_bank(6, rng)
    z, sr, alpha = 55.0, 0.8, 0.7
    got_s, got_S, nu, var = ekf.range_update(s, S, z, sr, alpha, polar=True)
    for i in range(len(s)):
        L = S[i, :, 0] / (S[i, 0, 0] + sr**2) * [1.0, 1.0, 1.0 - alpha]
        K = np.eye(3) - np.outer(L, [1.0, 0.0, 0.0])
        want_S = K @ S[i] @ K.T + sr**2 * np.outer(L, L)
        want_s = s[i] + L * (z - s[i, 0])
        assert math.isclose(nu[i], z - s[i, 0]) and math.isclose(var[i], S[i, 0, 0] + sr**2)
        np.testing.assert_allclose(wrap(got_s[i] - want_s), 0, atol=1e-12)
        np.testing.assert_allclose(got_S[i], want_S, rtol=1e-12, atol=1e-12)
        assert abs(got_s[i, 1]) <= np.pi and np.all(np.linalg.eigvalsh(got_S[i]) > 0)


def test_polar_bank_records_cartesian_poses():
    """With a prior small against the range the two coordinate systems are one linear filter: the
    polar bank's records, mapped back to x, y and heading, are the Cartesian bank's."""
    sim = simulate(SimConfig(duration=30.0), seed=4)
    settings = Settings(coordinates="polar", input_noise="held")
    x0, P0 = sim.truth.x[0], np.diag([1e-4, 1e-4, 1e-6])
    cart = run_bank(sim.log, x0, P0, settings.replace(coordinates="cartesian"))
    pol = run_bank(sim.log, x0, P0, settings)
    np.testing.assert_allclose(pol.x[:20], cart.x[:20], rtol=0, atol=1e-4)
    np.testing.assert_allclose(pol.P[:20], cart.P[:20], rtol=1e-2, atol=1e-9)


def test_held_input_noise_is_the_rate_scaled_by_the_odometry_period():
    """With no stale messages, "held" noise equals the paper's rate noise with sigmas times sqrt(period)."""
    sim = simulate(SimConfig(duration=20.0), seed=5)
    period = odometry.messages(sim.log, 1)[3]
    assert period == odometry.messages(sim.log, 2)[3] and 0.09 < period < 0.11
    settings = Settings(n_eta=4)
    x0, P0 = initial_guesses(sim.log, settings)
    held = run_bank(sim.log, x0, P0, settings.replace(input_noise="held"))
    k = math.sqrt(period)
    rate = run_bank(sim.log, x0, P0, settings.replace(input_noise="rate", sigma_v=settings.sigma_v * k,
                                                      sigma_omega=settings.sigma_omega * k))
    np.testing.assert_allclose(held.x, rate.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(held.P, rate.P, rtol=1e-10, atol=1e-14)


def test_unknown_filter_options_are_named():
    sim = simulate(SimConfig(duration=5.0), seed=6)
    # named as the Settings are made, before any run (they were when the bank first used them)
    for change, words in (({"coordinates": "spherical"}, "coordinates must be one of cartesian, polar, got 'spherical'"),
                          ({"input_noise": "pink"}, "input_noise must be one of rate, held, got 'pink'")):
        with pytest.raises(ValueError, match=words):
            run_bank(sim.log, sim.truth.x[0], np.eye(3), Settings(**change))


def test_the_compiled_cache_is_dropped_where_a_jitted_modules_source_changed(tmp_path):
    """numba keys a cached function on its own file alone: bank.py's event loop kept ekf.py's old
    propagation after ekf.py was edited (the wrap of the heading had no effect until the cache was
    removed). The cache of the functions that call into a changed source is emptied, wherever numba
    keeps it (beside the package, or NUMBA_CACHE_DIR's: a review's find), and only then."""
    from types import SimpleNamespace

    from relloc.filter.bank import _run_groups
    from relloc.filter.ekf import drop_stale_cache

    source = tmp_path / "ekf.py"
    source.write_text("# ekf\n")
    flushed = []

    def dispatcher(where):
        where.mkdir(exist_ok=True)
        return SimpleNamespace(_cache=SimpleNamespace(cache_path=str(where), flush=lambda: flushed.append(where)))

    here, there = dispatcher(tmp_path / "beside"), dispatcher(tmp_path / "user-cache")
    drop_stale_cache((here, there), (source,), "stamp")  # no stamp: made with sources unknown
    assert sorted(flushed) == [tmp_path / "beside", tmp_path / "user-cache"]
    assert (tmp_path / "beside" / "stamp").exists() and (tmp_path / "user-cache" / "stamp").exists()
    flushed.clear()
    drop_stale_cache((here, there), (source,), "stamp")  # the same source: kept
    assert flushed == []
    source.write_text("# ekf, edited\n")
    drop_stale_cache((here,), (source,), "stamp")
    assert flushed == [tmp_path / "beside"]
    assert Path(_run_groups._cache.cache_path).is_dir()  # the attribute the real one reads is there


def test_a_polar_update_past_the_origin_keeps_the_range_positive_and_the_same_gaussian():
    """A range at or below zero (used as measured, issue 20) can carry the polar state's range
    below zero: the update gives the same point as (-range, bearing + pi), with the range's cross
    terms turned, so that polar.moments (which reads a state that way) gets the right covariance
    (a review's find: cov(px, dpsi) came out -0.00113 against +0.00116)."""
    s = np.array([[0.05, 0.4, 0.3]])
    a = np.array([[0.03, 0.0, 0.0], [0.01, 0.2, 0.0], [0.02, 0.05, 0.1]])
    S = (a @ a.T)[None]
    z, sigma, alpha = -0.3, 0.05, 0.5
    got, S_got, nu, var = ekf.range_update(s, S, z, sigma, alpha, polar=True)
    # the update by hand, H = [1, 0, 0]: gain S H^T / (S00 + R), the heading's scaled by 1 - alpha
    g = S[0, :, 0] / (S[0, 0, 0] + sigma**2) * [1.0, 1.0, 1.0 - alpha]
    mean = s[0] + g * (z - s[0, 0])
    IK = np.eye(3) - np.outer(g, [1.0, 0.0, 0.0])
    cov = IK @ S[0] @ IK.T + sigma**2 * np.outer(g, g)
    assert mean[0] < 0 and got[0, 0] == pytest.approx(-mean[0]) and abs(got[0, 1]) <= math.pi
    np.testing.assert_allclose(polar.cartesian(got), polar.cartesian(mean[None]), atol=1e-15)
    flip = np.diag([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(S_got[0], flip @ cov @ flip, atol=1e-15)
    # the Cartesian moments the bank records: those of the Gaussian about the by-hand mean
    J = np.array([[math.cos(mean[1]), -mean[0] * math.sin(mean[1]), 0.0],
                  [math.sin(mean[1]), mean[0] * math.cos(mean[1]), 0.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    draws = polar.cartesian(rng.multivariate_normal(mean, cov, 400_000))
    sample = np.cov((draws - polar.cartesian(mean[None])).T, bias=True)
    sample += np.outer(*(2 * [draws.mean(0) - polar.cartesian(mean[None])[0]]))  # about x, as moments
    np.testing.assert_allclose(polar.moments(polar.cartesian(got), S_got)[0], sample, atol=4e-5)
    assert np.sign(polar.moments(polar.cartesian(got), S_got)[0, 0, 2]) == np.sign(sample[0, 2])
    assert np.linalg.norm(J @ cov @ J.T - sample) < 1e-3  # near the linear map too


def test_a_hypothesis_is_sound_where_its_covariance_has_a_cholesky_factor():
    """_sound: positive definite by its Cholesky pivots. A review's find: Sylvester's determinant,
    expanded, came out at or below zero by rounding for P of eigenvalues 1e-7, 1e-6 and 5e3 (which
    Cholesky factors), so a sound hypothesis was frozen as diverged."""
    from relloc.filter import ekf
    from relloc.filter.bank import _sound

    x = np.array([10.0, 0.0, 0.0])
    Q, _ = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
    for small in (1e-3, 1e-5, 1e-7):
        P = (Q * [small, 10 * small, 5e3]) @ Q.T
        P = 0.5 * (P + P.T)
        np.linalg.cholesky(P)
        assert _sound(x, ekf.entries(P), 1e4), small
    # every 2x2 leading minor positive, the whole not: an eigenvalue below zero
    P = np.array([[1.0, 0.9, 0.9], [0.9, 1.0, -0.9], [0.9, -0.9, 1.0]])
    assert np.linalg.eigvalsh(P)[0] < 0 and P[0, 0] * P[1, 1] - P[0, 1] ** 2 > 0
    assert not _sound(x, ekf.entries(P), 1e4)
    assert not _sound(x, ekf.entries(-np.eye(3)), 1e4) and not _sound(x, ekf.entries(np.diag([1.0, -1.0, 1.0])), 1e4)
    assert not _sound(x, ekf.entries(np.diag([1.0, 1.0, np.inf])), 1e4)
    assert not _sound(x, ekf.entries(np.diag([1.0, 1.0, np.nan])), 1e4)
    assert not _sound(np.array([2e4, 0.0, 0.0]), ekf.entries(np.eye(3)), 1e4)  # beyond the limit
    assert _sound(x, ekf.entries(np.eye(3)), 1e4)


def test_a_zero_predicted_range_leaves_the_hypothesis_as_it_is():
    """range_update1's contract (a review's find: untested): at a predicted range of zero there is
    no direction to update along; x and P stay, the innovation is returned with variance sigma_rho^2."""
    for polar_state in (False, True):
        x = np.array([0.0, 0.0 if not polar_state else 0.4, 0.3])
        p = ekf.entries(np.diag([4.0, 4.0, 0.1]))
        x_out, p_out = np.empty(3), np.empty(6)
        nu, s = ekf.range_update1(x, p, 2.5, 0.5, 0.7, False, polar_state, x_out, p_out)
        assert (nu, s) == (2.5, 0.25) and np.array_equal(x_out, x) and np.array_equal(p_out, p), polar_state


def test_a_first_range_at_or_below_zero_puts_the_guesses_on_a_circle_of_one_sigma():
    """initial_guesses: a first range at or below zero (noise on a close pass) gives a circle of
    p0_sigma_xy's radius, the bearing unknown (a review's find: untested)."""
    from dataclasses import replace

    from relloc.io.log import RANGE

    log = simulate(seed=1).log
    first = int(np.flatnonzero(log.kind == RANGE)[0])
    x0, _ = initial_guesses(log, Settings(n_eta=8, p0_sigma_xy=0.7))
    assert np.allclose(np.hypot(x0[:, 0], x0[:, 1]), log.range[first])
    for value in (0.0, -0.003):
        ranges = log.range.copy()
        ranges[first] = value
        x0, _ = initial_guesses(replace(log, range=ranges), Settings(n_eta=8, p0_sigma_xy=0.7))
        assert np.allclose(np.hypot(x0[:, 0], x0[:, 1]), 0.7), value
