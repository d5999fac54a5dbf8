"""Accuracy and consistency measures of an estimate against the truth."""

from __future__ import annotations

import math

import numpy as np

from . import polar
from .log import Truth
from .model import wrap

BASIN_M = 5.0  # a filter run "ends in the right basin" when its final position error is within this


def errors(t, x, truth: Truth) -> np.ndarray:
    """Estimate minus truth at times t, heading wrapped: (T, 3)."""
    e = np.asarray(x, dtype=float) - truth.at(t)
    e[..., 2] = wrap(e[..., 2])
    return e


def position_error(t, x, truth: Truth) -> np.ndarray:
    e = errors(t, x, truth)
    return np.hypot(e[..., 0], e[..., 1])


def rmse(e: np.ndarray) -> tuple[float, float]:
    """(position RMSE [m], heading RMSE [rad]) of an error array (T, 3)."""
    return (float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))), float(np.sqrt(np.mean(e[:, 2] ** 2))))


def rms_sigmas(P: np.ndarray) -> tuple[float, float]:
    """(position [m], heading [rad]) RMS standard deviations of covariances P (T, 3, 3): what an
    RMSE is compared with (a bound's or an estimate's own)."""
    P = np.asarray(P, dtype=float)
    return float(np.sqrt(np.mean(P[:, 0, 0] + P[:, 1, 1]))), float(np.sqrt(np.mean(P[:, 2, 2])))


def rmse_over_time(e: np.ndarray) -> np.ndarray:
    """Position and heading RMSE at each time over runs: errors (runs, T, 3) -> (T, 2)."""
    e = np.asarray(e, dtype=float)
    return np.stack([np.sqrt(np.mean(e[..., 0] ** 2 + e[..., 1] ** 2, axis=0)), np.sqrt(np.mean(e[..., 2] ** 2, axis=0))], axis=-1)


def seconds_from(events, t) -> np.ndarray:
    """Each time's distance [s] to the nearest of the sorted `events` (inf when there are none)."""
    events, t = np.asarray(events, dtype=float), np.asarray(t, dtype=float)
    if not events.size:
        return np.full(t.shape, np.inf)
    j = np.searchsorted(events, t)
    before = np.abs(t - events[np.maximum(j - 1, 0)])
    after = np.abs(events[np.minimum(j, events.size - 1)] - t)
    return np.minimum(before, after)


def cramer_rao(log, settings, t_world, world) -> np.ndarray:
    """Cramer-Rao bound of the batch problem of `log` (K, 3, 3) at its vehicle-2 odometry times:
    the smoother's graph linearised at the true world trajectories (t_world, world (T, 2, 3))."""
    from .smoother import Problem

    return Problem(log, settings).bound(t_world, world)


def nees(e: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared e^T P^-1 e at each time."""
    return np.einsum("...i,...i->...", e, np.linalg.solve(P, e[..., None])[..., 0])


def polar_nees(x, e, P) -> np.ndarray:
    """NEES in range, bearing and heading at each time: the error e (T, 3) of an estimate x (T, 3)
    (metrics.errors) and its covariance P (T, 3, 3), mapped to the relative polar coordinates by
    their Jacobian at x (relloc.polar).

    A range-only posterior is curved along the range circle; a Gaussian in Cartesian coordinates
    is over-confident across that curve where the bearing is uncertain, one in range and bearing
    is not. This says whether the size of P is right where its Cartesian shape cannot be."""
    J = polar.jacobian(x)
    return nees(polar.error(x, e), J @ np.asarray(P) @ J.transpose(0, 2, 1))


def chi2_quantile(p: float, dof: float) -> float:
    """Chi-square quantile by the Wilson-Hilferty approximation (well under 1 % off for dof >= 10)."""
    z = _normal_quantile(p)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3


def _normal_quantile(p: float) -> float:
    """Inverse standard normal CDF by bisection on math.erf (exact to 1e-12)."""
    lo, hi = -12.0, 12.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 0.5 * (1.0 + math.erf(mid / math.sqrt(2.0))) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def nees_band(runs: int, dim: int = 3, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the NEES averaged over `runs` independent runs of a `dim`-state filter."""
    tail = 0.5 * (1.0 - confidence)
    dof = runs * dim
    return chi2_quantile(tail, dof) / runs, chi2_quantile(1.0 - tail, dof) / runs


def same_basin(a, b) -> bool:
    """Two smoothed trajectories are the same optimum: never apart by more than one position sigma of b."""
    sigma = np.sqrt(b.P[:, 0, 0] + b.P[:, 1, 1])
    return bool(np.all(np.hypot(*(a.x[:, :2] - b.x[:, :2]).T) < sigma))
