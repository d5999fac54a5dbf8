"""The relative pose in range, bearing and heading: Jacobian, errors and the curved covariance."""

import numpy as np

from relloc.filter.polar import coordinates, curved_covariance, error, jacobian
from relloc.geometry import wrap


def test_jacobian_equals_central_differences():
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(-200, 200, 20), rng.uniform(-200, 200, 20), rng.uniform(-np.pi, np.pi, 20)])
    x[0, :2] = [-50.0, 1e-7]  # bearing next to its wrap
    h = 1e-4
    for xi, J in zip(x, jacobian(x)):
        fd = np.empty((3, 3))
        for j in range(3):
            d = np.zeros(3)
            d[j] = h
            diff = coordinates(xi + d) - coordinates(xi - d)
            diff[1] = wrap(diff[1])
            fd[:, j] = diff / (2 * h)
        assert np.allclose(J, fd, rtol=1e-6, atol=1e-9)


def test_error_in_range_and_bearing_wraps():
    x = np.array([[-100.0, 1.0, 0.0]])
    truth = np.array([[-100.0, -1.0, 0.0]])  # bearings either side of pi
    e = error(x, x - truth)
    assert np.allclose(e[0], [0.0, -0.02, 0.0], atol=1e-5)


def _weak_bearing_case():
    """150 m out, 5 m sigma along the circle, 0.25 m across, heading correlated with the bearing."""
    x = np.array([[120.0, 90.0, 0.4]])
    J = jacobian(x)[0]
    S = np.array([[0.25**2, 0.0, 0.0], [0.0, (5.0 / 150) ** 2, 0.02 * 5.0 / 150], [0.0, 0.02 * 5.0 / 150, 0.05**2]])
    Jinv = np.linalg.inv(J)
    return x, (Jinv @ S @ Jinv.T)[None], S


def test_curved_covariance_is_the_second_moment_of_the_polar_gaussian():
    x, P, S = _weak_bearing_case()
    rng = np.random.default_rng(7)
    z = rng.multivariate_normal(coordinates(x)[0], S, size=1_000_000)
    d = np.column_stack([z[:, 0] * np.cos(z[:, 1]), z[:, 0] * np.sin(z[:, 1]), z[:, 2]]) - x[0]
    sampled = d.T @ d / len(d)
    C = curved_covariance(x, P)[0]
    # each entry within five standard errors of its sample estimate
    se = np.sqrt((np.einsum("ni,nj->ij", d**2, d**2) / len(d) - sampled**2) / len(d))
    assert np.all(np.abs(C - sampled) < 5 * se + 1e-12)
    # across the line of sight the arc's bend widens it: the linear map keeps 0.25 m
    u = x[0, :2] / np.hypot(*x[0, :2])
    assert u @ P[0, :2, :2] @ u < 0.0626 and u @ C[:2, :2] @ u > 0.0626 * 1.2


def test_curved_covariance_holds_range_and_bearing_correlated():
    """The second moment where range and bearing are strongly correlated (-0.98), as the range-
    bearing cross terms of `moments` matter there (a review's find: the case above has none, and
    two mutants of those terms passed it): each entry within five standard errors of a Monte Carlo."""
    rng = np.random.default_rng(5)
    x = np.array([[30.0, 20.0, 0.3]])
    a = rng.normal(size=(3, 3)) * [[2.0], [0.3], [0.4]]
    S = a @ a.T
    assert S[0, 1] / np.sqrt(S[0, 0] * S[1, 1]) < -0.9
    J = jacobian(x)[0]
    Jinv = np.linalg.inv(J)
    z = rng.multivariate_normal(coordinates(x)[0], S, size=2_000_000)
    d = np.column_stack([z[:, 0] * np.cos(z[:, 1]), z[:, 0] * np.sin(z[:, 1]), z[:, 2]]) - x[0]
    sampled = d.T @ d / len(d)
    se = np.sqrt((np.einsum("ni,nj->ij", d**2, d**2) / len(d) - sampled**2) / len(d))
    C = curved_covariance(x, (Jinv @ S @ Jinv.T)[None])[0]
    assert np.all(np.abs(C - sampled) < 5 * se), np.abs(C - sampled) / se


def test_curved_covariance_is_the_plain_one_when_the_bearing_is_well_known():
    x, P, _ = _weak_bearing_case()
    small = P * 1e-6
    assert np.allclose(curved_covariance(x, small), small, rtol=1e-5, atol=0)


def test_curved_covariance_is_symmetric_positive_definite_and_finite_at_zero_range():
    rng = np.random.default_rng(11)
    x = np.column_stack([rng.uniform(-5, 5, 200), rng.uniform(-5, 5, 200), rng.uniform(-3, 3, 200)])
    x[0] = [0.0, 0.0, 1.0]
    A = rng.normal(size=(200, 3, 3))
    P = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(3)  # sigmas of a metre about points a few metres out
    C = curved_covariance(x, P)
    assert np.allclose(C, C.transpose(0, 2, 1))
    assert np.all(np.linalg.eigvalsh(C) > 0)
    assert np.array_equal(C[0], P[0])
