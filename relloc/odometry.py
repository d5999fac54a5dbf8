"""One vehicle's odometry integrated between the times of a grid: Pose2 increments and their covariance.

A message (v, omega) holds until the vehicle's next one; each message's error is one draw of
(sigma_v, sigma_omega) held for that time (the noise model of SPEC.md and the simulator). Within
an interval the held segments are exact unicycle arcs, composed in order; the covariance is
propagated through the same composition with Pose2's adjoint (GTSAM's right-perturbation convention).
"""

from __future__ import annotations

import math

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


def integrate(log: Log, vehicle: int, grid: np.ndarray, sigma_v: float, sigma_omega: float):
    """Increments (K-1, 3) and covariances (K-1, 3, 3) of `vehicle` between consecutive grid times.

    Before the vehicle's first message it is taken to stand still, with no added uncertainty.
    """
    rows = np.flatnonzero((log.kind == ODOM) & (log.vehicle == vehicle))
    tm, vm, wm = log.t[rows], log.v[rows], log.omega[rows]
    qn = np.diag([sigma_v**2, sigma_omega**2])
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
            if j >= 0:
                seg, jac = arc(vm[j], wm[j], stop - t)
                ad = adjoint_inverse(seg)
                cov = ad @ cov @ ad.T + jac @ qn @ jac.T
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
