"""One vehicle's odometry integrated between the times of a grid: Pose2 increments and their covariance.

A message (v, omega) holds until the vehicle's next one; each message's error is one draw of
(sigma_v, sigma_omega) held for that time (the noise model of docs/model.md and the simulator). Within
an interval the held segments are exact unicycle arcs, composed in order; the covariance is
propagated through the same composition with Pose2's adjoint (GTSAM's right-perturbation convention).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from relloc.geometry import compose
from relloc.io.log import ODOM, Log


def arc(v, w, d):
    """Pose2 increments (..., 3) = (x, y, theta) of a unicycle at (v, w) for d seconds, and the
    (..., 3, 2) Jacobians of their local (tangent) perturbation with respect to (v, w); v, w and d
    scalars or arrays."""
    v, w, d = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (v, w, d)))
    th = w * d
    s, c = np.sin(th), np.cos(th)
    sinc, half = np.sinc(th / np.pi), np.sinc(th / (2 * np.pi))  # sin(th) / th, sin(th/2) / (th/2)
    vers = np.sin(th / 2) * half  # (1 - cos th) / th, without 1 - cos th's cancellation (a review's
    # find: it lost 4 of 16 digits at th = 1e-6, the old series' cutoff)
    x, y = v * d * sinc, v * d * vers
    jv = (d * sinc, d * vers)
    small = np.abs(th) < 0.1  # (th cos th - sin th) / th^2 by its series, which has no cancellation
    safe, t2 = np.where(small, 1.0, th), th * th
    series = th * (-1 / 3 + t2 / 30 - t2 * t2 / 840 + t2**3 / 45360)  # to 1e-14 of it at th = 0.1
    jw = (v * d * d * np.where(small, series, (th * c - s) / (safe * safe)),
          v * d * d * (sinc - 0.5 * half * half))  # (th sin th - 1 + cos th) / th^2
    jac = np.empty(th.shape + (3, 2))  # of the coordinates, turned into the increment's own frame
    for col, (j0, j1) in enumerate((jv, jw)):
        jac[..., 0, col] = c * j0 + s * j1
        jac[..., 1, col] = -s * j0 + c * j1
    jac[..., 2, 0], jac[..., 2, 1] = 0.0, d
    return np.stack([x, y, th], axis=-1), jac


def adjoint_inverse(p) -> np.ndarray:
    """Ad(p^-1) (..., 3, 3) for Pose2s p (..., 3): moves a right perturbation of a through b = p."""
    x, y, th = p[..., 0], p[..., 1], p[..., 2]
    c, s = np.cos(th), np.sin(th)
    # p^-1 = (R^T (-t), -theta); Ad(q) = [[R_q, [y_q, -x_q]^T], [0, 0, 1]]
    xi, yi = -(c * x + s * y), -(-s * x + c * y)
    out = np.zeros(th.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = c, s, yi
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = -s, c, -xi
    out[..., 2, 2] = 1.0
    return out


def calibrated(log: Log, settings) -> Log:
    """The log with its odometry scaled by settings.speed_scale and turn_scale, for odometry known to
    over- or under-state the motion; the log itself when both are 1."""
    if settings.speed_scale == 1.0 and settings.turn_scale == 1.0:
        return log
    return replace(log, v=log.v * settings.speed_scale, omega=log.omega * settings.turn_scale)


def messages(log: Log, vehicle: int):
    """A vehicle's odometry: times, v, omega, and its nominal period (median interval)."""
    rows = np.flatnonzero((log.kind == ODOM) & (log.vehicle == vehicle))
    tm = log.t[rows]
    gaps = np.diff(tm)
    gaps = gaps[gaps > 0]
    return tm, log.v[rows], log.omega[rows], float(np.median(gaps)) if gaps.size else math.inf


def stale_sigmas(age, period: float, settings):
    """Noise of odometry `age` seconds old (a scalar or an array): the message's own sigmas, growing
    linearly once the message is more than two periods old (a dropout), so a gap widens the
    uncertainty with its length."""
    extra = np.maximum(0.0, age - 2.0 * period)
    return settings.sigma_v + settings.gap_accel * extra, settings.sigma_omega + settings.gap_turn_accel * extra


def integrate(log: Log, vehicle: int, grid: np.ndarray, settings, offset: float = 0.0):
    """Increments (K-1, 3) and covariances (K-1, 3, 3) of `vehicle` between consecutive grid times;
    `offset` [s]: the odometry's clock behind the grid's, each message applied that much later.

    A message holds until the next; once stale its noise grows (stale_sigmas). Before the vehicle's
    first message it is taken to stand still, with the noise of a message that old. The held
    segments (cut at the grid's times and the messages') are all computed at once, then composed
    in order within each interval, one position in the interval at a time.
    """
    tm, vm, wm, period = messages(log, vehicle)
    tm = tm + offset
    n = len(grid) - 1
    cuts = np.union1d(grid, tm[(tm > grid[0]) & (tm < grid[-1])])
    start, stop = cuts[:-1], cuts[1:]
    interval = np.searchsorted(grid, start, side="right") - 1
    j = np.searchsorted(tm, start, side="right") - 1  # the message in force over each segment
    held = j >= 0
    jj = np.maximum(j, 0)
    v, w = np.where(held, vm[jj], 0.0), np.where(held, wm[jj], 0.0)
    age = np.where(held, stop - tm[jj], tm[0] - start)
    sv, sw = stale_sigmas(age, period, settings)
    seg, jac = arc(v, w, stop - start)
    # a message cut by the grid is one draw in every piece: each piece's variance is its length
    # times the message's span, so the pieces sum to the uncut message's (d^2); taken as
    # independent they would sum to less, the more so the finer the grid. A stale one (a dropout,
    # and the time before the first message) is a draw per period T, as the filter's rate
    # (sigma^2 T per second): its pieces, of growing noise (stale_sigmas), sum to the same on any grid
    span = np.where(held, np.where(jj + 1 < len(tm), tm[np.minimum(jj + 1, len(tm) - 1)], np.inf), tm[0])
    span = np.minimum(span, grid[-1]) - np.maximum(np.where(held, tm[jj], -np.inf), grid[0])
    fresh = held & (span <= 2.0 * period)
    share = np.where(fresh, span, period if math.isfinite(period) else stop - start) / (stop - start)
    noise = np.einsum("sik,sk,sjk->sij", jac, np.stack([sv * sv, sw * sw], axis=-1), jac) * share[:, None, None]
    ad = adjoint_inverse(seg)
    first = np.searchsorted(interval, np.arange(n), side="left")
    place = np.arange(len(start)) - first[interval]  # a segment's position within its interval
    deltas, covs = np.zeros((n, 3)), np.zeros((n, 3, 3))
    for p in range(int(place.max()) + 1 if len(place) else 0):
        at = place == p
        k = interval[at]
        a = ad[at]
        covs[k] = a @ covs[k] @ np.swapaxes(a, -1, -2) + noise[at]
        deltas[k] = compose(deltas[k], seg[at])
    return deltas, covs


def dead_reckoning(deltas: np.ndarray, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses (K, 3) from a start pose and consecutive increments."""
    start = np.asarray(start, dtype=float)
    heading = np.cumsum(np.concatenate([[start[2]], deltas[:, 2]]))
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    out = np.empty((len(deltas) + 1, 3))
    out[:, 0] = np.cumsum(np.concatenate([[start[0]], c * deltas[:, 0] - s * deltas[:, 1]]))
    out[:, 1] = np.cumsum(np.concatenate([[start[1]], s * deltas[:, 0] + c * deltas[:, 1]]))
    out[:, 2] = heading
    return out
