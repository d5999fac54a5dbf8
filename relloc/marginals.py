"""Joint marginal covariances of the smoother's graph at every grid step at once.

The smoother's graph is a chain: every factor joins variables of one grid step, or of two
neighbouring steps (odometry), so its information matrix is block tridiagonal in
z_k = (X_k, Y_k). A square-root smoother over the steps gives every joint marginal in one pass:
forwards, a QR of each step's whitened Jacobian rows (GTSAM's own linearisation, robust kernels
and all) stacked under what the previous step left on it, which yields the conditional
R_k z_k + S_k z_(k+1) and the information left on z_(k+1); backwards, the covariances
Sigma_k = R_k^-1 R_k^-T + G_k Sigma_(k+1) G_k^T with G_k = -R_k^-1 S_k. Against one Bayes-tree
query per output row this is the difference between minutes and seconds on an hour at 50 Hz,
and QR keeps the error near cond * eps where a Cholesky elimination gets cond^2 * eps.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Y

D = 3  # a Pose2's tangent dimension


class ChainMarginals:
    """Covariances of the graph linearised at `values`, whose variables are X(k) and Y(k) for
    k < n. Raises ValueError for a graph that is not such a chain, RuntimeError where the system
    cannot be solved (as gtsam.Marginals does)."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int):
        self.n = n
        R, S = _eliminate(*_step_rows(graph, values, n), n)
        try:
            r_inv = np.linalg.inv(R)
        except np.linalg.LinAlgError:
            raise RuntimeError("Indeterminate linear system: a grid step's information is singular") from None
        del R  # an hour at 50 Hz holds 180,000 of each of these 6 x 6 stacks: no more at once than needed
        gain = -r_inv @ S
        del S
        own = r_inv @ np.swapaxes(r_inv, 1, 2)
        del r_inv
        # backwards, in place: own[k] becomes Sigma(z_k), gain[k] Sigma(z_k, z_(k+1)) once used
        sigma = own[n - 1]
        for k in range(n - 2, -1, -1):
            c = gain[k] @ sigma
            own[k] += c @ gain[k].T
            gain[k] = c
            sigma = own[k]
        self.blocks = own  # (n, 6, 6): Sigma(z_k), z_k = (X_k, Y_k)
        self.cross = gain[: n - 1]  # (n - 1, 6, 6): Sigma(z_k, z_(k+1))
        if not np.all(np.isfinite(self.blocks)):
            raise RuntimeError("Indeterminate linear system: the covariances are not finite")

    def joint(self, keys) -> np.ndarray:
        """Covariance of the stacked tangent vectors of `keys` (X or Y keys of one step or of two
        neighbouring steps), in that order."""
        where = list(zip(*(a.tolist() for a in _decode_all(np.array(keys, np.uint64), self.n))))
        k0 = min(step for step, _ in where)
        if max(step for step, _ in where) > k0 + 1:
            raise ValueError("a joint marginal of steps that are not neighbours")
        if k0 + 1 < self.n:
            c = self.cross[k0]
            pair = np.block([[self.blocks[k0], c], [c.T, self.blocks[k0 + 1]]])
        else:
            pair = self.blocks[k0]
        index = np.concatenate([np.arange(D) + D * (2 * (step - k0) + who) for step, who in where])
        return pair[np.ix_(index, index)]


CHUNK = 50_000  # factors linearised at a time: the whole Jacobian's (row, column, value) triplets are not held at once


def _step_rows(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int):
    """The whitened Jacobian's rows (GTSAM's linearisation), each as 12 columns (z_k then z_(k+1),
    k its earliest step), sorted by k; and where each step's rows start (n + 1 offsets)."""
    blocks, bases = [], []
    for first in range(0, graph.size(), CHUNK):
        chunk = gtsam.NonlinearFactorGraph()
        for i in range(first, min(first + CHUNK, graph.size())):
            chunk.add(graph.at(i))
        linear = chunk.linearize(values)
        keys = np.fromiter(linear.keys(), np.uint64, count=len(linear.keys()))  # the columns' order
        triplets = linear.sparseJacobian_()  # (row, column, value), 1-based; the last column is b
        del linear
        keep = triplets[1] <= D * len(keys)
        row = triplets[0, keep].astype(np.int64) - 1
        col = triplets[1, keep].astype(np.int64) - 1
        value = triplets[2, keep]
        del triplets, keep
        steps, who = _decode_all(keys[col // D], n)
        count = int(row.max()) + 1 if row.size else 0
        base = np.full(count, n, np.int64)
        np.minimum.at(base, row, steps)
        local = (steps - base[row]) * 2 * D + who * D + col % D
        if local.size and local.max() >= 4 * D:
            raise ValueError("a factor joins grid steps that are not neighbours: the graph is not a chain")
        A = np.zeros((count, 4 * D))
        A[row, local] = value
        used = base < n  # rows whose every entry was dropped (a zero weight) are left out
        blocks.append(A[used])
        bases.append(base[used])
    A, base = np.concatenate(blocks), np.concatenate(bases)
    del blocks, bases
    if np.any(np.diff(base) < 0):  # the smoother adds factors step by step: sorted but for extra priors
        order = np.argsort(base, kind="stable")
        A, base = A[order], base[order]
    return A, np.concatenate([[0], np.cumsum(np.bincount(base, minlength=n))])


def _decode_all(keys: np.ndarray, n: int):
    """Grid steps and 0 (X) or 1 (Y) of an array of keys; ValueError for any other variable."""
    who = (keys >= np.uint64(Y(0))).astype(np.int64)
    steps = (keys - np.where(who == 1, np.uint64(Y(0)), np.uint64(X(0)))).astype(np.int64)
    if np.any((steps < 0) | (steps >= n)) or np.any(keys < np.uint64(X(0))):
        raise ValueError("the graph has variables other than X(k) and Y(k) for the grid's steps")
    return steps, who


def _eliminate(A: np.ndarray, offsets: np.ndarray, n: int):
    """R_k (n, 6, 6) and S_k (n, 6, 6) of the conditionals R_k z_k + S_k z_(k+1), step by step."""
    width = 2 * D
    R, S = np.zeros((n, width, width)), np.zeros((n, width, width))
    head = np.zeros((width, 2 * width))  # the information left on z_k by the steps before it
    for k in range(n):
        stacked = np.concatenate((head, A[offsets[k]:offsets[k + 1]]))
        if k == n - 1:
            stacked = stacked[:, :width]
        r = np.linalg.qr(stacked, mode="r")
        m = min(len(r), width)
        R[k, :m] = r[:m, :width]
        if k < n - 1:
            S[k, :m] = r[:m, width:]
            head[:] = 0.0
            head[: len(r) - m, :width] = r[m:, width:]
    return R, S
