"""Relative motion and range models (docs/model.md), broadcasting over leading axes.

State x = [px, py, dpsi]: vehicle 1's pose in vehicle 2's body frame.
Input u = [v1, v2, omega1, omega2]. Every function accepts x of shape (..., 3)
and u of shape (..., 4) (or (4,) shared by a whole bank).
"""

from __future__ import annotations

import numpy as np


def f(x, u):
    """Time derivative of the relative state (docs/model.md, the paper's eq. 3)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    px, py, dpsi = x[..., 0], x[..., 1], x[..., 2]
    v1, v2, w1, w2 = u[..., 0], u[..., 1], u[..., 2], u[..., 3]
    return np.stack(
        np.broadcast_arrays(w2 * py + v1 * np.cos(dpsi) - v2, -w2 * px + v1 * np.sin(dpsi), w1 - w2),
        axis=-1,
    )


def A(x, u):
    """Jacobian df/dx, shape (..., 3, 3)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    dpsi = x[..., 2]
    v1, w2 = u[..., 0], u[..., 3]
    dpsi, v1, w2 = np.broadcast_arrays(dpsi, v1, w2)
    out = np.zeros(dpsi.shape + (3, 3))
    out[..., 0, 1] = w2
    out[..., 0, 2] = -v1 * np.sin(dpsi)
    out[..., 1, 0] = -w2
    out[..., 1, 2] = v1 * np.cos(dpsi)
    return out


def B(x, u=None):
    """Jacobian df/du, shape (..., 3, 4); it depends on x only."""
    x = np.asarray(x, dtype=float)
    px, py, dpsi = x[..., 0], x[..., 1], x[..., 2]
    out = np.zeros(px.shape + (3, 4))
    out[..., 0, 0] = np.cos(dpsi)
    out[..., 0, 1] = -1.0
    out[..., 0, 3] = py
    out[..., 1, 0] = np.sin(dpsi)
    out[..., 1, 3] = -px
    out[..., 2, 2] = 1.0
    out[..., 2, 3] = -1.0
    return out


def Qu(sigma_v1, sigma_v2, sigma_w1, sigma_w2):
    """Input noise covariance diag(sigma_v1^2, sigma_v2^2, sigma_w1^2, sigma_w2^2)."""
    return np.diag(np.square([sigma_v1, sigma_v2, sigma_w1, sigma_w2]).astype(float))


def Q(x, qu):
    """Process noise in the state, B Qu B^T, shape (..., 3, 3)."""
    b = B(x)
    return b @ np.asarray(qu, dtype=float) @ np.swapaxes(b, -1, -2)


def h(x):
    """Predicted range sqrt(px^2 + py^2)."""
    x = np.asarray(x, dtype=float)
    return np.hypot(x[..., 0], x[..., 1])


def H(x):
    """Range Jacobian [px/rho, py/rho, 0], shape (..., 3)."""
    x = np.asarray(x, dtype=float)
    rho = h(x)[..., None]
    out = np.zeros(x.shape)
    out[..., :2] = x[..., :2] / rho
    return out
