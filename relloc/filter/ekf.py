"""The EKF bank: propagation and the range update with a partial heading update.

A bank holds x (N, 3) and P (N, 3, 3); every step acts on all N hypotheses at once,
so the single EKF is the bank with N = 1.

The steps are compiled (numba) one hypothesis at a time, on x (3,) and P's six distinct entries
(ENTRIES): at a bank of 36 the work of a step is a few hundred flops, which numpy's per-call cost
would multiply a hundredfold. propagate and range_update apply them to a whole bank; the MHEKF's
event loop (relloc.filter.bank.run_bank) calls the same compiled steps.

The state is the paper's [px, py, dpsi], or, with polar=True, [range, bearing, dpsi] (relloc.filter.polar):
there the range is a state, its update linear and exact, and the posterior of a weakly observed
bearing stays on the range circle instead of on its tangent (not in the paper).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
from numba import njit

from relloc.io.log import COV_ENTRIES as ENTRIES  # a symmetric 3 x 3's distinct entries, as the estimate files

JIT = dict(cache=True, error_model="numpy")  # compiled once per machine; x / 0 gives inf, as numpy does


def drop_stale_cache(dispatchers, sources, name: str) -> None:
    """Empty the compiled cache of `dispatchers` (numba functions) where a file of `sources` that
    they call into changed since it was made (a digest of them, `name`, beside the cache, wherever
    numba keeps it): numba keys a cached function on its own file alone (numba issue 1833), so
    bank.py's event loop kept ekf.py's old propagation after ekf.py was edited."""
    try:
        digest = hashlib.sha256(b"".join(Path(s).read_bytes() for s in sources)).hexdigest()
    except OSError:  # a source not there to read: nothing to compare
        return
    for where in {Path(d._cache.cache_path) for d in dispatchers}:
        stamp = where / name
        try:
            if stamp.read_text() == digest:
                continue
        except OSError:  # no stamp yet
            pass
        try:
            for d in dispatchers:
                if Path(d._cache.cache_path) == where:
                    d._cache.flush()
            stamp.write_text(digest)
        except OSError:  # a cache not to be written: numba compiles without one
            pass


def expand(entries) -> np.ndarray:
    """Symmetric 3 x 3 matrices (..., 3, 3) from their distinct entries in ENTRIES' order: an array
    (..., 6), or six arrays (...)."""
    parts = [entries[..., n] for n in range(len(ENTRIES))] if isinstance(entries, np.ndarray) else list(entries)
    out = np.empty(np.shape(parts[0]) + (3, 3))
    for (i, j), value in zip(ENTRIES, parts):
        out[..., i, j] = out[..., j, i] = value
    return out


def entries(P) -> np.ndarray:
    """P (..., 3, 3)'s distinct entries (..., 6), the upper triangle in ENTRIES' order."""
    rows, cols = (list(a) for a in zip(*ENTRIES))
    return np.ascontiguousarray(np.asarray(P, dtype=float)[..., rows, cols])


@njit(**JIT)
def wrap1(a):
    """One angle wrapped to (-pi, pi], as relloc.geometry.wrap (one already there as it is)."""
    if -math.pi < a <= math.pi:
        return a
    a = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if a == -math.pi else a


@njit(**JIT)
def propagate1(x, p, u, q, dt, steps, x_out, p_out):
    """One hypothesis: Euler-integrate x (3,) and P (6 entries) over dt in `steps` sub-steps with
    input u = (v1, v2, omega1, omega2) held and Qu = diag(q), into x_out, p_out.

    Each sub-step is x += h f(x, u) and P = F P F^T + h B Qu B^T with F = I + h A (model.f, model.A,
    model.Q written out): the paper's P += h (A P + P A^T + Q) (docs/model.md) plus the h^2 A P A^T term that keeps P
    positive definite (the plain Euler step loses definiteness once P grows thin, as it does after
    an hour far apart)."""
    v1, v2, w1, w2 = u[0], u[1], u[2], u[3]
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    px, py, dpsi = x[0], x[1], x[2]
    p00, p01, p02, p11, p12, p22 = p[0], p[1], p[2], p[3], p[4], p[5]
    h = dt / steps
    a = h * w2
    for _ in range(steps):
        c, s = math.cos(dpsi), math.sin(dpsi)
        b, d = -h * v1 * s, h * v1 * c  # F = [[1, a, b], [-a, 1, d], [0, 0, 1]]
        m00, m01, m02 = p00 + a * p01 + b * p02, p01 + a * p11 + b * p12, p02 + a * p12 + b * p22  # (F P) row 0
        m10, m11, m12 = -a * p00 + p01 + d * p02, -a * p01 + p11 + d * p12, -a * p02 + p12 + d * p22  # row 1
        n00, n01, n11 = m00 + a * m01 + b * m02, -a * m00 + m01 + d * m02, -a * m10 + m11 + d * m12
        # h B Qu B^T with B = [[c, -1, 0, py], [s, 0, 0, -px], [0, 0, 1, -1]]
        p00 = n00 + h * (q1 * c * c + q2 + q4 * py * py)
        p01 = n01 + h * (q1 * c * s - q4 * py * px)
        p02 = m02 + h * (-q4 * py)
        p11 = n11 + h * (q1 * s * s + q4 * px * px)
        p12 = m12 + h * (q4 * px)
        p22 = p22 + h * (q3 + q4)
        px, py, dpsi = px + h * (w2 * py + v1 * c - v2), py + h * (-w2 * px + v1 * s), dpsi + h * (w1 - w2)
    x_out[0], x_out[1], x_out[2] = px, py, wrap1(dpsi)  # wrapped: between ranges it turns past pi
    p_out[0], p_out[1], p_out[2], p_out[3], p_out[4], p_out[5] = p00, p01, p02, p11, p12, p22


@njit(**JIT)
def propagate1_polar(x, p, u, q, dt, steps, x_out, p_out):
    """propagate1 for a state [range, bearing, dpsi]: each sub-step is propagate1's Cartesian step,
    its mean taken in x and y (no derivative of the bearing, which a close pass makes steep) and its
    Jacobians carried through the change of coordinates at both ends (F = J' (I + h A) J^-1, noise
    h J' B Qu B^T J'^T); the bearing's variance grows as 1 / range^2 near a pass, as it should."""
    v1, v2, w1, w2 = u[0], u[1], u[2], u[3]
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    h = dt / steps
    rho, th, dpsi = x[0], x[1], x[2]
    p00, p01, p02, p11, p12, p22 = p[0], p[1], p[2], p[3], p[4], p[5]
    a = h * w2
    ct, st = math.cos(th), math.sin(th)
    px, py = rho * ct, rho * st  # the mean is stepped in x and y, its bearing taken once at the end
    for _ in range(steps):
        c, s = math.cos(dpsi), math.sin(dpsi)
        nx, ny = px + h * (w2 * py + v1 * c - v2), py + h * (-w2 * px + v1 * s)
        nrho = math.sqrt(nx * nx + ny * ny)
        inv = 1.0 / nrho
        nc, ns = nx * inv, ny * inv
        # rows 0 and 1 of (I + h A) J^-1, J^-1 = d(px, py, dpsi) / d(range, bearing, dpsi)
        b, d = -h * v1 * s, h * v1 * c
        m00, m01 = ct + a * st, -rho * st + a * rho * ct
        m10, m11 = -a * ct + st, a * rho * st + rho * ct
        # F = J' (I + h A) J^-1 with J' = d(range, bearing) / d(px, py) at the new point; row 2 is [0, 0, 1]
        f00, f01, f02 = nc * m00 + ns * m10, nc * m01 + ns * m11, nc * b + ns * d
        f10, f11, f12 = (nc * m10 - ns * m00) * inv, (nc * m11 - ns * m01) * inv, (nc * d - ns * b) * inv
        # J' B with B = [[c, -1, 0, py], [s, 0, 0, -px], [0, 0, 1, -1]]; its row 2 is [0, 0, 1, -1]
        g00, g01, g03 = nc * c + ns * s, -nc, nc * py - ns * px
        g10, g11, g13 = (nc * s - ns * c) * inv, ns * inv, (-nc * px - ns * py) * inv
        # F P F^T + h J' B Qu B^T J'^T on P's six entries
        r00, r01, r02 = f00 * p00 + f01 * p01 + f02 * p02, f00 * p01 + f01 * p11 + f02 * p12, f00 * p02 + f01 * p12 + f02 * p22
        r10, r11, r12 = f10 * p00 + f11 * p01 + f12 * p02, f10 * p01 + f11 * p11 + f12 * p12, f10 * p02 + f11 * p12 + f12 * p22
        p00 = r00 * f00 + r01 * f01 + r02 * f02 + h * (q0 * g00 * g00 + q1 * g01 * g01 + q3 * g03 * g03)
        p01 = r00 * f10 + r01 * f11 + r02 * f12 + h * (q0 * g00 * g10 + q1 * g01 * g11 + q3 * g03 * g13)
        p11 = r10 * f10 + r11 * f11 + r12 * f12 + h * (q0 * g10 * g10 + q1 * g11 * g11 + q3 * g13 * g13)
        p02, p12, p22 = r02 - h * q3 * g03, r12 - h * q3 * g13, p22 + h * (q2 + q3)
        px, py, rho, ct, st, dpsi = nx, ny, nrho, nc, ns, dpsi + h * (w1 - w2)
    x_out[0], x_out[1], x_out[2] = rho, math.atan2(py, px), wrap1(dpsi)
    p_out[0], p_out[1], p_out[2], p_out[3], p_out[4], p_out[5] = p00, p01, p02, p11, p12, p22


@njit(**JIT)
def range_update1(x, p, z, sigma_rho, alpha, second_order, polar, x_out, p_out):
    """One hypothesis's range update, Joseph form, heading gain scaled by (1 - alpha), into x_out,
    p_out; returns the innovation and its variance. A predicted range of zero leaves x and P as
    they are (the innovation is still returned, with variance sigma_rho^2). polar: x is [range,
    bearing, dpsi] (H = [1, 0, 0], no second-order terms; the bearing is wrapped too).

    With gain L' = diag(1, 1, 1 - alpha) L the Joseph form gives exactly the paper's partial update (docs/model.md):
    x3 = alpha x3- + (1 - alpha) x3+, P33 = alpha^2 P33- + (1 - alpha^2) P33+, the rest of P the
    full update, and P stays symmetric positive definite."""
    r2 = sigma_rho * sigma_rho
    rho = x[0] if polar else math.hypot(x[0], x[1])
    nu = z - rho
    for i in range(3):
        x_out[i] = x[i]
    for i in range(6):
        p_out[i] = p[i]
    if not rho > 1e-9:
        return nu, r2
    h0, h1 = (1.0, 0.0) if polar else (x[0] / rho, x[1] / rho)
    p00, p01, p02, p11, p12, p22 = p[0], p[1], p[2], p[3], p[4], p[5]
    ph0, ph1, ph2 = p00 * h0 + p01 * h1, p01 * h0 + p11 * h1, p02 * h0 + p12 * h1  # P H^T
    hph = h0 * ph0 + h1 * ph1
    s = hph + r2
    if second_order and not polar:
        # second-order terms of h: the tangential variance bends the expected range outwards
        var_t = h1 * h1 * p00 - 2.0 * h0 * h1 * p01 + h0 * h0 * p11
        nu -= 0.5 * var_t / rho
        s += 0.5 * var_t * var_t / (rho * rho)
    g0, g1, g2 = ph0 / s, ph1 / s, ph2 / s * (1.0 - alpha)
    x_out[0] = x[0] + g0 * nu
    x_out[1] = wrap1(x[1] + g1 * nu) if polar else x[1] + g1 * nu
    x_out[2] = wrap1(x[2] + g2 * nu)
    # (I - g H) P (I - g H)^T + R g g^T = P - g (P H^T)^T - (P H^T) g^T + (H P H^T + R) g g^T
    w = hph + r2
    p_out[0] = p00 - 2.0 * g0 * ph0 + w * g0 * g0
    p_out[1] = p01 - g0 * ph1 - ph0 * g1 + w * g0 * g1
    p_out[2] = p02 - g0 * ph2 - ph0 * g2 + w * g0 * g2
    p_out[3] = p11 - 2.0 * g1 * ph1 + w * g1 * g1
    p_out[4] = p12 - g1 * ph2 - ph1 * g2 + w * g1 * g2
    p_out[5] = p22 - 2.0 * g2 * ph2 + w * g2 * g2
    if polar and x_out[0] < 0.0:  # a range below zero can carry the state past the origin:
        # the same point as (-range, bearing + pi), the range's cross terms turned (J = diag(-1, 1, 1)),
        # as polar.moments and the next update read a state (a review's find: their signs were wrong)
        x_out[0], x_out[1] = -x_out[0], wrap1(x_out[1] + math.pi)
        p_out[1], p_out[2] = -p_out[1], -p_out[2]
    return nu, s


@njit(**JIT)
def propagate_step(x, p, u, q, dt, steps, polar, x_out, p_out):
    """propagate1 or, polar, propagate1_polar."""
    if polar:
        propagate1_polar(x, p, u, q, dt, steps, x_out, p_out)
    else:
        propagate1(x, p, u, q, dt, steps, x_out, p_out)


@njit(**JIT)
def _propagate_bank(x, p, u, q, dt, steps, polar):
    x_out, p_out = np.empty_like(x), np.empty_like(p)
    for i in range(x.shape[0]):
        propagate_step(x[i], p[i], u, q, dt, steps, polar, x_out[i], p_out[i])
    return x_out, p_out


@njit(**JIT)
def _update_bank(x, p, z, sigma_rho, alpha, second_order, polar):
    n = x.shape[0]
    x_out, p_out, nu, s = np.empty_like(x), np.empty_like(p), np.empty(n), np.empty(n)
    for i in range(n):
        nu[i], s[i] = range_update1(x[i], p[i], z, sigma_rho, alpha, second_order, polar, x_out[i], p_out[i])
    return x_out, p_out, nu, s


def propagate(x, P, u, dt, qu, steps, polar=False):
    """The bank x (N, 3), P (N, 3, 3) propagated over dt in `steps` sub-steps with u held and
    input noise Qu (4, 4, diagonal): see propagate1 (polar: propagate1_polar)."""
    if dt <= 0:
        return x, P
    u = np.ascontiguousarray(np.broadcast_to(np.asarray(u, dtype=float), (4,)))
    x_out, p_out = _propagate_bank(np.ascontiguousarray(x, dtype=float), entries(P), u,
                                   np.ascontiguousarray(np.diag(qu), dtype=float), float(dt), int(steps),
                                   bool(polar))
    return x_out, expand(p_out)


def range_update(x, P, z, sigma_rho, alpha, second_order=False, polar=False):
    """The bank's range update (see range_update1): x, P, the innovations and their variances."""
    x = np.ascontiguousarray(x, dtype=float)
    x_out, p_out, nu, s = _update_bank(x, entries(P), float(z), float(sigma_rho), float(alpha), bool(second_order),
                                       bool(polar))
    return x_out, expand(p_out), nu, s
