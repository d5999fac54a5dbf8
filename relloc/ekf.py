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
    on the six distinct entries of P for the sparsity of A and B, and with the heading's cos and sin
    taken for all sub-steps at once (dpsi moves by h (omega1 - omega2) a step); a test checks it
    against model.f, model.A and model.Q.
    """
    if dt <= 0:
        return x, P
    h = dt / steps
    v1, v2, w1, w2 = (float(c) for c in np.broadcast_to(u, (4,)))
    q1, q2, q3, q4 = np.diag(qu)
    e = h * w2
    px, py = x[:, 0], x[:, 1]
    dpsi = x[:, 2] + h * (w1 - w2) * np.arange(steps + 1)[:, None]
    cos, sin = np.cos(dpsi), np.sin(dpsi)
    b_all, c_all = -h * v1 * sin, h * v1 * cos  # h A[0, 2], h A[1, 2] at each sub-step
    fx_all, fy_all = c_all - h * v2, -b_all  # h f[0], h f[1] less the omega2 terms
    qa_all = h * q1 * cos * cos + h * q2  # the parts of h B Qu B^T that depend on dpsi only
    qb_all = h * q1 * cos * sin
    qc_all = h * q1 * sin * sin
    p00, p01, p02, p11, p12, p22 = (P[:, i, j] for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
    hq4, q22 = h * q4, h * (q3 + q4)
    for k in range(steps):
        b, c = b_all[k], c_all[k]
        # G = F P (rows 0 and 1; row 2 of F is [0, 0, 1])
        g00 = p00 + e * p01 + b * p02
        g01 = p01 + e * p11 + b * p12
        g02 = p02 + e * p12 + b * p22
        g10 = p01 - e * p00 + c * p02
        g11 = p11 - e * p01 + c * p12
        g12 = p12 - e * p02 + c * p22
        qpx, qpy = hq4 * px, hq4 * py
        p00 = g00 + e * g01 + b * g02 + qa_all[k] + qpy * py
        p01 = g01 - e * g00 + c * g02 + qb_all[k] - qpy * px
        p11 = g11 - e * g10 + c * g12 + qc_all[k] + qpx * px
        p02 = g02 - qpy
        p12 = g12 + qpx
        p22 = p22 + q22
        px, py = px + (e * py + fx_all[k]), py + (fy_all[k] - e * px)
    x_new = np.empty_like(x)
    x_new[:, 0], x_new[:, 1], x_new[:, 2] = px, py, dpsi[-1]
    P_new = np.empty_like(P)
    for (i, j), value in zip(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), (p00, p01, p02, p11, p12, p22)):
        P_new[:, i, j] = P_new[:, j, i] = value
    return x_new, P_new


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
