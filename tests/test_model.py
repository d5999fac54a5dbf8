"""Model functions: Jacobians against central finite differences, shapes, wrapping."""

import numpy as np
import pytest

from relloc.filter import ekf, model
from relloc.geometry import wrap

RNG = np.random.default_rng(7)


def central_diff(fn, x, eps):
    cols = []
    for i in range(x.shape[-1]):
        d = np.zeros_like(x)
        d[..., i] = eps
        cols.append((fn(x + d) - fn(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def random_states(n, near_wrap=False):
    x = np.column_stack([RNG.uniform(-200, 200, n), RNG.uniform(-200, 200, n), RNG.uniform(-np.pi, np.pi, n)])
    if near_wrap:
        x[:, 2] = np.pi - RNG.uniform(-1e-4, 1e-4, n)
    return x


def random_inputs(n):
    return np.column_stack([RNG.uniform(0, 8, n), RNG.uniform(0, 8, n), RNG.uniform(-0.3, 0.3, n), RNG.uniform(-0.3, 0.3, n)])


def assert_rel_close(a, b, rel=1e-6):
    scale = np.maximum(np.abs(b), 1.0)
    assert np.all(np.abs(a - b) <= rel * scale), np.max(np.abs(a - b) / scale)


@pytest.mark.parametrize("near_wrap", [False, True])
def test_A_is_df_dx(near_wrap):
    x, u = random_states(50, near_wrap), random_inputs(50)
    fd = central_diff(lambda xx: model.f(xx, u), x, 1e-6)
    assert_rel_close(model.A(x, u), fd)


@pytest.mark.parametrize("near_wrap", [False, True])
def test_B_is_df_du(near_wrap):
    x, u = random_states(50, near_wrap), random_inputs(50)
    fd = central_diff(lambda uu: model.f(x, uu), u, 1e-6)
    assert_rel_close(model.B(x), fd)


@pytest.mark.parametrize("near_wrap", [False, True])
def test_H_is_dh_dx(near_wrap):
    x = random_states(50, near_wrap)
    fd = central_diff(model.h, x, 1e-6)
    assert_rel_close(model.H(x), fd)


def test_Q_is_symmetric_psd_and_BQuBt():
    x = random_states(20)
    qu = model.Qu(0.1, 0.2, 0.01, 0.02)
    q = model.Q(x, qu)
    assert np.allclose(q, np.swapaxes(q, -1, -2))
    assert np.all(np.linalg.eigvalsh(q) > -1e-12)
    b = model.B(x[3])
    assert np.allclose(q[3], b @ qu @ b.T)


def test_functions_broadcast_over_a_leading_axis():
    x, u = random_states(5), random_inputs(1)[0]
    assert model.f(x, u).shape == (5, 3)
    assert model.A(x, u).shape == (5, 3, 3)
    assert model.B(x).shape == (5, 3, 4)
    assert model.h(x).shape == (5,)
    assert model.H(x).shape == (5, 3)
    assert np.allclose(model.f(x, u)[2], model.f(x[2], u))


def test_wrap_range_and_identity():
    a = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi + 1e-3, 0.5, 7.0])
    w = wrap(a)
    assert np.all((w > -np.pi) & (w <= np.pi))
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert w[0] == np.pi


def test_propagate_matches_the_model_functions():
    """The written-out sub-step equals x += h f, P = F P F^T + h B Qu B^T with F = I + h A."""
    x, u = random_states(10), random_inputs(1)[0]
    P = np.einsum("nij,nkj->nik", *(2 * [RNG.normal(size=(10, 3, 3))])) + np.eye(3)
    qu = model.Qu(0.1, 0.1, 0.01, 0.01)
    h = 0.01
    F = np.eye(3) + h * model.A(x, u)
    want_P = F @ P @ np.swapaxes(F, -1, -2) + h * model.Q(x, qu)
    want_x = x + h * model.f(x, u)
    got_x, got_P = ekf.propagate(x, P, u, h, qu, 1)
    assert np.allclose(got_x, want_x, rtol=1e-13, atol=1e-12)
    assert np.allclose(got_P, want_P, rtol=1e-13, atol=1e-12)


def test_propagate_sub_steps_compose():
    """Ten sub-steps over dt equal ten single steps of dt / 10 done one after another."""
    x, u = random_states(6), random_inputs(1)[0]
    P = np.tile(np.diag([4.0, 9.0, 0.01]), (6, 1, 1))
    qu = model.Qu(0.1, 0.1, 0.01, 0.01)
    want_x, want_P = x, P
    for _ in range(10):
        want_x, want_P = ekf.propagate(want_x, want_P, u, 0.01, qu, 1)
    got_x, got_P = ekf.propagate(x, P, u, 0.1, qu, 10)
    assert np.allclose(got_x, want_x, rtol=1e-12, atol=1e-12)
    assert np.allclose(got_P, want_P, rtol=1e-12, atol=1e-12)


def test_propagate_equals_the_sub_step_loop_written_from_the_model():
    """The compiled propagation over S sub-steps against S explicit Euler steps of model.f, model.A and
    model.Q, for random states, covariances, inputs, noise, intervals and S."""
    rng = np.random.default_rng(7)
    for _ in range(40):
        n, steps, dt = int(rng.integers(1, 40)), int(rng.integers(1, 25)), float(rng.uniform(1e-3, 2.0))
        x = np.column_stack([rng.normal(0, 100, n), rng.normal(0, 100, n), rng.uniform(-np.pi, np.pi, n)])
        a = rng.normal(size=(n, 3, 3))
        P = a @ np.swapaxes(a, -1, -2) * rng.uniform(0.01, 100) + 1e-3 * np.eye(3)
        u = np.array([rng.uniform(0, 6), rng.uniform(0, 6), rng.normal(0, 0.3), rng.normal(0, 0.3)])
        qu = model.Qu(*rng.uniform(1e-3, 0.5, 4))
        want_x, want_P, h = x, P, dt / steps
        for _ in range(steps):
            F = np.eye(3) + h * model.A(want_x, u)
            want_P = F @ want_P @ np.swapaxes(F, -1, -2) + h * model.Q(want_x, qu)
            want_x = want_x + h * model.f(want_x, u)
        got_x, got_P = ekf.propagate(x, P, u, dt, qu, steps)
        assert np.all(np.abs(got_x[:, 2]) <= np.pi)  # wrapped, the loop's not
        diff = np.column_stack([got_x[:, :2] - want_x[:, :2], wrap(got_x[:, 2] - want_x[:, 2])])
        assert np.abs(diff).max() <= 1e-13 * np.abs(want_x).max()
        assert np.abs(got_P - want_P).max() <= 1e-13 * np.abs(want_P).max()
        assert np.array_equal(got_P, np.swapaxes(got_P, -1, -2))


def test_wrapping_a_wrapped_angle_changes_nothing():
    """geometry.wrap and the filter's wrap1 give an angle in (-pi, pi] back as it is (the sum and
    difference with pi moved 0.1 to 0.10000000000000009), and agree on every other."""
    rng = np.random.default_rng(3)
    inside = np.concatenate([rng.uniform(-np.pi, np.pi, 1000), [np.pi, np.nextafter(-np.pi, 0), 0.1, 1e-300, 0.0]])
    assert np.array_equal(wrap(inside), inside) and np.array_equal(wrap(wrap(inside)), inside)
    outside = np.concatenate([rng.uniform(-50, 50, 1000), [-np.pi, 3 * np.pi, -3 * np.pi, -3.1416]])
    got = wrap(outside)
    assert np.all((got > -np.pi) & (got <= np.pi)) and np.allclose(np.cos(got), np.cos(outside))
    assert [ekf.wrap1(a) for a in np.concatenate([inside, outside])] == list(wrap(np.concatenate([inside, outside])))
