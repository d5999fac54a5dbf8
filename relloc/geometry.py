"""Planar poses [north, east, heading]: angle wrapping, interpolation, relative and composed poses."""

from __future__ import annotations

import numpy as np


def wrap(angle):
    """Wrap angles to (-pi, pi]; one already there is given back as it is (the sum and difference
    with pi would move it by a rounding: wrapping a wrapped angle changes nothing)."""
    angle = np.asarray(angle, dtype=float)
    a = np.mod(angle + np.pi, 2.0 * np.pi) - np.pi
    a = np.where(a == -np.pi, np.pi, a)
    return np.where((angle > -np.pi) & (angle <= np.pi), angle, a)


def interp_pose(t_to, t_from, x_from):
    """Poses (..., 3) interpolated at times t_to, the heading unwrapped first (not wrapped after)."""
    t_to = np.asarray(t_to, dtype=float)
    out = np.empty(t_to.shape + (3,))
    for c in range(2):
        out[..., c] = np.interp(t_to, t_from, x_from[:, c])
    out[..., 2] = np.interp(t_to, t_from, np.unwrap(x_from[:, 2]))
    return out


def relative_pose(world):
    """Vehicle 1's pose in vehicle 2's body frame from world poses (..., 2, 3)."""
    dn = world[..., 0, 0] - world[..., 1, 0]
    de = world[..., 0, 1] - world[..., 1, 1]
    psi2 = world[..., 1, 2]
    px = np.cos(psi2) * dn + np.sin(psi2) * de
    py = -np.sin(psi2) * dn + np.cos(psi2) * de
    return np.stack([px, py, wrap(world[..., 0, 2] - psi2)], axis=-1)


def compose(a, b):
    """a * b for Pose2s (..., 3): vehicle 1's world pose from vehicle 2's and vehicle 1's in its
    frame, the inverse of relative_pose (the heading is not wrapped)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1], a[..., 1] + s * b[..., 0] + c * b[..., 1],
                     a[..., 2] + b[..., 2]], axis=-1)
