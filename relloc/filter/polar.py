"""The relative pose in range, bearing and heading, where a range-only posterior is near Gaussian.

Ranges pin vehicle 1 to a circle; where the bearing is weakly observed the posterior is an arc
of it, which a Gaussian in x and y cannot hold (its tangent leaves the circle). In (range,
bearing, heading) the same posterior is near Gaussian, so the smoother's covariance is given as
the Cartesian second moment of that Gaussian about the estimate.
"""

from __future__ import annotations

import numpy as np

from relloc.geometry import wrap


def coordinates(x) -> np.ndarray:
    """[px, py, dpsi] (..., 3) -> [range, bearing, dpsi]."""
    x = np.asarray(x, dtype=float)
    return np.stack([np.hypot(x[..., 0], x[..., 1]), np.arctan2(x[..., 1], x[..., 0]), x[..., 2]], axis=-1)


def cartesian(s) -> np.ndarray:
    """[range, bearing, dpsi] (..., 3) -> [px, py, dpsi]: the inverse of coordinates."""
    s = np.asarray(s, dtype=float)
    return np.stack([s[..., 0] * np.cos(s[..., 1]), s[..., 0] * np.sin(s[..., 1]), s[..., 2]], axis=-1)


def jacobian(x) -> np.ndarray:
    """d[range, bearing, dpsi] / d[px, py, dpsi] at relative poses x (T, 3): (T, 3, 3)."""
    x = np.asarray(x, dtype=float)
    r2 = x[:, 0] ** 2 + x[:, 1] ** 2
    r = np.sqrt(r2)
    J = np.zeros((len(x), 3, 3))
    J[:, 0, 0], J[:, 0, 1] = x[:, 0] / r, x[:, 1] / r
    J[:, 1, 0], J[:, 1, 1] = -x[:, 1] / r2, x[:, 0] / r2
    J[:, 2, 2] = 1.0
    return J


def error(x, e) -> np.ndarray:
    """The error e (T, 3) of estimates x (metrics.errors) in range, bearing and heading, wrapped."""
    x, e = np.asarray(x, dtype=float), np.asarray(e, dtype=float)
    d = coordinates(x) - coordinates(x - e)
    d[:, 1] = wrap(d[:, 1])
    d[:, 2] = e[:, 2]
    return d


def curved_covariance(x, P) -> np.ndarray:
    """Covariances (T, 3, 3) in [px, py, dpsi]: E[(z - x)(z - x)^T] for z whose range, bearing and
    heading are Gaussian about those of x with the covariance J P J^T (J = jacobian(x)).

    Exact moments of that Gaussian (the bearing's enter through its characteristic function; the
    heading's cross terms by Stein's lemma), so where the bearing is well known this is P, and
    where it is not, P widened across the circle by the arc's bend. At zero range (no bearing) P."""
    x, P = np.asarray(x, dtype=float), np.asarray(P, dtype=float)
    at_origin = np.hypot(x[:, 0], x[:, 1]) < 1e-9
    safe = np.where(at_origin[:, None], [1.0, 0.0, 0.0], x)  # any bearing: its rows are replaced by P
    J = jacobian(safe)
    return np.where(at_origin[:, None, None], P, moments(safe, J @ P @ np.swapaxes(J, -1, -2)))


def moments(x, S) -> np.ndarray:
    """Covariances (T, 3, 3) in [px, py, dpsi]: E[(z - x)(z - x)^T] for z whose range, bearing and
    heading are Gaussian about those of x (T, 3) with covariance S (T, 3, 3) (see curved_covariance)."""
    x, S = np.asarray(x, dtype=float), np.asarray(S, dtype=float)
    r, th = coordinates(x)[:, :2].T
    srr, srt, stt, spr, spt, spp = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1], S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    # w = (z - x) e^{-i bearing}: the error along (real) and across (imaginary) the line of sight,
    # written with expm1 so that small bearing variances lose nothing to cancellation
    decay = np.exp(-stt / 2)
    mean_w2 = -2 * r**2 * np.expm1(-stt / 2) + srr  # E[|w|^2]
    w_sq = (r**2 * (np.expm1(-2 * stt) - 2 * np.expm1(-stt / 2)) + (srr - 4 * srt**2) * np.exp(-2 * stt)
            + 2j * r * srt * (2 * np.exp(-2 * stt) - decay))  # E[w^2]
    M = np.empty((len(x), 2, 2))
    M[:, 0, 0], M[:, 1, 1] = 0.5 * (mean_w2 + w_sq.real), 0.5 * (mean_w2 - w_sq.real)
    M[:, 0, 1] = M[:, 1, 0] = 0.5 * w_sq.imag
    heading_w = decay * (spr - spt * srt + 1j * spt * r)  # E[(dpsi - its estimate) w], Stein's lemma
    c, s = np.cos(th), np.sin(th)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    C = np.empty_like(S)
    C[:, :2, :2] = R @ M @ np.swapaxes(R, -1, -2)
    C[:, :2, 2] = C[:, 2, :2] = (R @ np.stack([heading_w.real, heading_w.imag], -1)[..., None])[..., 0]
    C[:, 2, 2] = spp
    return C
