"""The EKF bank: propagation and the range update with a partial heading update.

A bank holds x (N, 3) and P (N, 3, 3); every step acts on all N hypotheses at once,
so the single EKF is the bank with N = 1.
"""

from __future__ import annotations

import numpy as np

from . import model


def propagate(x, P, u, dt, qu, steps):
    """Euler-integrate x and P over dt in `steps` equal sub-steps with input u held.

    Each sub-step is x += h f(x, u) and P = F P F^T + h B Qu B^T with F = I + h A: SPEC.md's
    P += h (A P + P A^T + Q) plus the h^2 A P A^T term that keeps P positive definite (the plain
    Euler step loses definiteness once P grows thin, as it does after an hour far apart). Written out
    for the sparsity of A and B; a test checks it against model.f, model.A and model.Q.
    """
    if dt <= 0:
        return x, P
    h = dt / steps
    v1, v2, w1, w2 = (float(c) for c in np.broadcast_to(u, (4,)))
    q1, q2, q3, q4 = np.diag(qu)
    P = P.copy()
    for _ in range(steps):
        px, py, dpsi = x[:, 0], x[:, 1], x[:, 2]
        c, s = np.cos(dpsi), np.sin(dpsi)
        a02, a12 = -v1 * s, v1 * c
        # rows 0 and 1 of A P (row 2 of A is zero)
        m0 = w2 * P[:, 1, :] + a02[:, None] * P[:, 2, :]
        m1 = -w2 * P[:, 0, :] + a12[:, None] * P[:, 2, :]
        d = np.zeros_like(P)
        # h A P A^T: rows and columns 0, 1 only
        for i, m in ((0, m0), (1, m1)):
            d[:, i, 0] += h * (w2 * m[:, 1] + a02 * m[:, 2])
            d[:, i, 1] += h * (-w2 * m[:, 0] + a12 * m[:, 2])
        d[:, 0, :] += m0
        d[:, 1, :] += m1
        d[:, :, 0] += m0
        d[:, :, 1] += m1
        d[:, 0, 0] += c * c * q1 + q2 + py * py * q4
        d[:, 1, 1] += s * s * q1 + px * px * q4
        d[:, 2, 2] += q3 + q4
        q01 = c * s * q1 - px * py * q4
        d[:, 0, 1] += q01
        d[:, 1, 0] += q01
        d[:, 0, 2] -= py * q4
        d[:, 2, 0] -= py * q4
        d[:, 1, 2] += px * q4
        d[:, 2, 1] += px * q4
        x = x + h * np.stack([w2 * py + v1 * c - v2, -w2 * px + v1 * s, np.full_like(px, w1 - w2)], axis=1)
        P += h * d
    return x, P


def range_update(x, P, z, sigma_rho, alpha, active=None, second_order=False):
    """Range update, Joseph form, heading gain scaled by (1 - alpha).

    With gain L' = diag(1, 1, 1 - alpha) L the Joseph form gives exactly SPEC.md's partial update:
    x3 = alpha x3- + (1 - alpha) x3+, P33 = alpha^2 P33- + (1 - alpha^2) P33+, the rest of P the
    full update, and P stays symmetric positive definite. Returns x, P, the innovation and its variance.
    Hypotheses with a predicted range of zero, or not `active`, are left as they are.
    """
    rho = model.h(x)
    ok = rho > 1e-9 if active is None else active & (rho > 1e-9)
    hx = np.zeros_like(x)
    hx[ok, :2] = x[ok, :2] / rho[ok, None]
    ph = np.einsum("nij,nj->ni", P, hx)
    s = np.einsum("ni,ni->n", hx, ph) + sigma_rho**2
    nu = z - rho
    if second_order:
        # second-order terms of h: the tangential variance bends the expected range outwards
        tang = np.stack([-hx[:, 1], hx[:, 0]], axis=1)
        var_t = np.einsum("ni,nij,nj->n", tang, P[:, :2, :2], tang)
        safe = np.where(ok, rho, 1.0)
        nu = nu - np.where(ok, 0.5 * var_t / safe, 0.0)
        s = s + np.where(ok, 0.5 * var_t**2 / safe**2, 0.0)
    gain = ph / s[:, None]
    gain[:, 2] *= 1.0 - alpha
    gain[~ok] = 0.0
    x = x + gain * nu[:, None]
    ikh = np.eye(3) - gain[:, :, None] * hx[:, None, :]
    P = ikh @ P @ np.swapaxes(ikh, -1, -2) + sigma_rho**2 * gain[:, :, None] * gain[:, None, :]
    P = 0.5 * (P + np.swapaxes(P, -1, -2))
    x[:, 2] = model.wrap(x[:, 2])
    return x, P, nu, s
