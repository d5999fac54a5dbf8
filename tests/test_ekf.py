"""The EKF bank: the partial update, covariance health, and bank == N single filters."""

import math

import numpy as np

from relloc import Settings, SimConfig, ekf, model, run_bank, simulate
from relloc.mhekf import initial_guesses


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
    assert np.allclose(model.wrap(xp[:, 2] - (alpha * x[:, 2] + (1 - alpha) * xf[:, 2])), 0)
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
    assert np.all(np.abs(res.x[..., 2]) <= np.pi)


def test_bank_equals_separate_single_runs():
    sim = simulate(SimConfig(duration=30.0), seed=4)
    settings = Settings(n_eta=5, n_psi=2)
    x0, P0 = initial_guesses(sim.log, settings)
    bank = run_bank(sim.log, x0, P0, settings)
    for i in range(len(x0)):
        one = run_bank(sim.log, x0[i], P0[i], settings)
        np.testing.assert_allclose(one.x[:, 0], bank.x[:, i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(one.P[:, 0], bank.P[:, i], rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(one.chi[:, 0], bank.chi[:, i])
        np.testing.assert_allclose(one.loglik[:, 0], bank.loglik[:, i], rtol=1e-12)
