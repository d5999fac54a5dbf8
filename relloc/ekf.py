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
    Euler step loses definiteness once P grows thin, as it does after an hour far apart).

    The sub-steps are not looped: with u held, dpsi moves by h (omega1 - omega2) a step, and the
    rest is linear with known coefficients. Written with z = px + i py, the position's step is
    z' = r z + h v1 e^(i dpsi) - h v2 with r = 1 - i h omega2, and each F is [[R, g], [0, 1]] with
    R multiplication by r and g = i h v1 e^(i dpsi); so the product of the F's after sub-step j
    is [[r^(S-j), gamma_j], [0, 1]], gamma_j summed over the later sub-steps, and P after all S is
    Phi_0 P Phi_0^T + sum_j Phi_(j+1) Q_j Phi_(j+1)^T. A 2 x 2 symmetric block is carried as its
    half trace t and complex deviator d ((p00 - p11) / 2 + i p01), on which R acts as d -> r^2 d.
    It equals the sub-step loop to rounding (a test checks it against model.f, model.A and
    model.Q, and against the steps done one at a time) at a tenth of the numpy calls.
    """
    if dt <= 0:
        return x, P
    h = dt / steps
    v1, v2, w1, w2 = (float(c) for c in np.broadcast_to(u, (4,)))
    q1, q2, q3, q4 = np.diag(qu)
    k = np.arange(steps + 1)
    turn = h * (w1 - w2)  # dpsi's change a sub-step
    dpsi = x[:, 2] + turn * k[:, None]  # (S + 1, N)
    rot = np.exp(1j * turn * k[:-1, None]) * np.exp(1j * x[:, 2])  # e^(i dpsi) at each sub-step's start, (S, N)
    powers = complex(1.0, -h * w2) ** k  # r^0 .. r^S
    zero = np.zeros((1, x.shape[0]), complex)
    # z_k = r^k (z_0 + sum_{j<k} r^-(j+1) step_j)
    steps_z = np.cumsum((h * v1 * rot - h * v2) * (1.0 / powers[1:, None]), axis=0)
    z = powers[:, None] * ((x[:, 0] + 1j * x[:, 1]) + np.concatenate([zero, steps_z]))
    m = powers[-2::-1, None]  # r^(S-1-j): R's power in Phi_(j+1)
    gamma = np.concatenate([np.cumsum((rot * ((1j * h * v1) * m))[::-1], axis=0)[::-1], zero])  # gamma_0 .. gamma_S
    zj, g = z[:-1], gamma[1:]
    s_q = h * (q3 + q4)
    # Q_j = h B Qu B^T at the start of sub-step j: t = h (q1 + q2 + q4 |z|^2) / 2,
    # d = h (q1 e^(2 i dpsi) + q2 - q4 z^2) / 2, column i h q4 z, corner s_q; then Phi Q Phi^T
    mc = zj * ((1j * h * q4) * m)
    gr, gi = g.real, g.imag
    t = _total((m.real**2 + m.imag**2) * (0.5 * h) * (q1 + q2 + q4 * (zj.real**2 + zj.imag**2))
               + mc.real * gr + mc.imag * gi + (0.5 * s_q) * (gr * gr + gi * gi))
    d = _total((0.5 * h) * (m * m) * (q1 * (rot * rot) - q4 * (zj * zj) + q2) + (mc + (0.5 * s_q) * g) * g)
    c = _total(mc + s_q * g)
    # plus Phi_0 P Phi_0^T
    m0, g0 = powers[-1], gamma[0]
    p00, p01, p02, p11, p12, p22 = (P[:, i, j] for i, j in ENTRIES)
    mc0 = m0 * (p02 + 1j * p12)
    t = t + abs(m0) ** 2 * 0.5 * (p00 + p11) + (mc0 * g0.conj()).real + 0.5 * p22 * (g0.real**2 + g0.imag**2)
    d = d + m0 * m0 * (0.5 * (p00 - p11) + 1j * p01) + mc0 * g0 + 0.5 * p22 * g0 * g0
    c = c + mc0 + p22 * g0
    x_new = np.empty_like(x)
    x_new[:, 0], x_new[:, 1], x_new[:, 2] = z[-1].real, z[-1].imag, dpsi[-1]
    return x_new, expand((t + d.real, d.imag, c.real, t - d.real, c.imag, p22 + steps * s_q))


ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # a symmetric 3 x 3's distinct entries


def expand(entries) -> np.ndarray:
    """Symmetric 3 x 3 matrices (..., 3, 3) from their distinct entries in ENTRIES' order: an array
    (..., 6), or six arrays (...)."""
    parts = [entries[..., n] for n in range(len(ENTRIES))] if isinstance(entries, np.ndarray) else list(entries)
    out = np.empty(np.shape(parts[0]) + (3, 3))
    for (i, j), value in zip(ENTRIES, parts):
        out[..., i, j] = out[..., j, i] = value
    return out


def _total(a):
    """Sum over the sub-steps (axis 0) in order, whatever the bank's size: np.sum adds a single
    column pairwise but many columns row by row, and a hypothesis must not depend on its bank."""
    return np.cumsum(a, axis=0)[-1]


def range_update(x, P, z, sigma_rho, alpha, active=None, second_order=False):
    """Range update, Joseph form, heading gain scaled by (1 - alpha).

    With gain L' = diag(1, 1, 1 - alpha) L the Joseph form gives exactly SPEC.md's partial update:
    x3 = alpha x3- + (1 - alpha) x3+, P33 = alpha^2 P33- + (1 - alpha^2) P33+, the rest of P the
    full update, and P stays symmetric positive definite. Returns x, P, the innovation and its variance.
    Hypotheses with a predicted range of zero, or not `active`, are left as they are.
    """
    rho = model.h(x)
    ok = rho > 1e-9 if active is None else active & (rho > 1e-9)
    every = ok.all()  # the usual case: no masks to apply
    hx = np.zeros_like(x)
    if every:
        hx[:, :2] = x[:, :2] / rho[:, None]
    else:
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
    if not every:
        gain[~ok] = 0.0
    x = x + gain * nu[:, None]
    ikh = np.eye(3) - gain[:, :, None] * hx[:, None, :]
    P = ikh @ P @ np.swapaxes(ikh, -1, -2) + sigma_rho**2 * gain[:, :, None] * gain[:, None, :]
    P = 0.5 * (P + np.swapaxes(P, -1, -2))
    x[:, 2] = model.wrap(x[:, 2])
    return x, P, nu, s
