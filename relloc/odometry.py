"""One vehicle's odometry integrated between the times of a grid: Pose2 increments and their covariance.

A message (v, omega) holds until the vehicle's next one; each message's error is one draw of
(sigma_v, sigma_omega) held for that time (the noise model of SPEC.md and the simulator). Within
an interval the held segments are exact unicycle arcs, composed in order; the covariance is
propagated through the same composition with Pose2's adjoint (GTSAM's right-perturbation convention).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .log import ODOM, Log


def arc(v: float, w: float, d: float):
    """Pose2 increment (x, y, theta) of a unicycle at (v, w) for d seconds, and the 3x2 Jacobian
    of its local (tangent) perturbation with respect to (v, w)."""
    th = w * d
    if abs(th) < 1e-6:
        x, y = v * d * (1 - th * th / 6), v * d * th / 2
        jv = (d * (1 - th * th / 6), d * th / 2, 0.0)
        jw = (-v * d * d * th / 3, v * d * d / 2, d)
    else:
        s, c = math.sin(th), math.cos(th)
        x, y = v * s / w, v * (1 - c) / w
        jv = (s / w, (1 - c) / w, 0.0)
        jw = (v * (th * c - s) / (w * w), v * (th * s - 1 + c) / (w * w), d)
    jac = np.array([jv, jw]).T  # of the coordinates (x, y, theta)
    c, s = math.cos(th), math.sin(th)
    return (x, y, th), np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ jac


def compose(a, b):
    """a * b for Pose2 tuples."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


def adjoint_inverse(p) -> np.ndarray:
    """Ad(p^-1) for a Pose2 p = (x, y, theta): moves a right perturbation of a through b = p."""
    x, y, th = p
    c, s = math.cos(th), math.sin(th)
    # p^-1 = (R^T (-t), -theta); Ad(q) = [[R_q, [y_q, -x_q]^T], [0, 0, 1]]
    xi, yi = -(c * x + s * y), -(-s * x + c * y)
    return np.array([[c, s, yi], [-s, c, -xi], [0.0, 0.0, 1.0]])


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


def stale_sigmas(age: float, period: float, settings) -> tuple[float, float]:
    """Noise of odometry `age` seconds old: the message's own sigmas, growing linearly once the
    message is more than two periods old (a dropout), so a gap widens the uncertainty with its length."""
    extra = max(0.0, age - 2.0 * period)
    return settings.sigma_v + settings.gap_accel * extra, settings.sigma_omega + settings.gap_turn_accel * extra


def integrate(log: Log, vehicle: int, grid: np.ndarray, settings):
    """Increments (K-1, 3) and covariances (K-1, 3, 3) of `vehicle` between consecutive grid times.

    A message holds until the next; once stale its noise grows (stale_sigmas). Before the vehicle's
    first message it is taken to stand still, with the noise of a message that old.
    """
    tm, vm, wm, period = messages(log, vehicle)
    n = len(grid) - 1
    deltas = np.zeros((n, 3))
    covs = np.zeros((n, 3, 3))
    j = np.searchsorted(tm, grid[0], side="right") - 1  # message in force at grid[0]
    for k in range(n):
        t, end = grid[k], grid[k + 1]
        pose, cov = (0.0, 0.0, 0.0), np.zeros((3, 3))
        while t < end:
            nxt = tm[j + 1] if j + 1 < len(tm) else math.inf
            stop = min(end, nxt)
            v, w, age = (vm[j], wm[j], stop - tm[j]) if j >= 0 else (0.0, 0.0, tm[0] - t)
            sv, sw = stale_sigmas(age, period, settings)
            seg, jac = arc(v, w, stop - t)
            ad = adjoint_inverse(seg)
            cov = ad @ cov @ ad.T + jac @ np.diag([sv * sv, sw * sw]) @ jac.T
            pose = compose(pose, seg)
            t = stop
            if stop == nxt:
                j += 1
        deltas[k], covs[k] = pose, cov
    return deltas, covs


def dead_reckoning(deltas: np.ndarray, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses (K, 3) from a start pose and consecutive increments."""
    out = np.empty((len(deltas) + 1, 3))
    out[0] = pose = tuple(start)
    for k, d in enumerate(deltas, start=1):
        pose = compose(pose, d)
        out[k] = pose
    return out
