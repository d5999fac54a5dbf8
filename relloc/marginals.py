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
        rows = _step_rows(graph.linearize(values), n)
        R, S = _eliminate(*rows, n)
        try:
            r_inv = np.linalg.inv(R)
        except np.linalg.LinAlgError:
            raise RuntimeError("Indeterminate linear system: a grid step's information is singular") from None
        gain = -r_inv @ S
        own = r_inv @ np.swapaxes(r_inv, 1, 2)
        self.blocks = np.empty((n, 2 * D, 2 * D))  # Sigma(z_k), z_k = (X_k, Y_k)
        self.cross = np.empty((max(n - 1, 0), 2 * D, 2 * D))  # Sigma(z_k, z_(k+1))
        self.blocks[n - 1] = sigma = own[n - 1]
        for k in range(n - 2, -1, -1):
            self.cross[k] = c = gain[k] @ sigma
            self.blocks[k] = sigma = own[k] + c @ gain[k].T
        if not np.all(np.isfinite(self.blocks)):
            raise RuntimeError("Indeterminate linear system: the covariances are not finite")

    def joint(self, keys) -> np.ndarray:
        """Covariance of the stacked tangent vectors of `keys` (X or Y keys of one step or of two
        neighbouring steps), in that order."""
        where = [_decode(key, self.n) for key in keys]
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


def _decode(key: int, n: int) -> tuple[int, int]:
    """(grid step, 0 for X or 1 for Y) of a key."""
    for who, symbol in enumerate((X, Y)):
        step = key - symbol(0)
        if 0 <= step < n:
            return int(step), who
    raise ValueError(f"{gtsam.DefaultKeyFormatter(key)} is not a variable of the smoother's grid")


def _step_rows(linear: gtsam.GaussianFactorGraph, n: int):
    """The whitened Jacobian's rows, each as 12 columns (z_k then z_(k+1), k its earliest step),
    sorted by k; and where each step's rows start (n + 1 offsets)."""
    keys = np.fromiter(linear.keys(), np.uint64)
    expected = np.concatenate([np.arange(n, dtype=np.uint64) + np.uint64(symbol(0)) for symbol in (X, Y)])
    if len(keys) != 2 * n or np.any(np.sort(keys) != expected):
        raise ValueError("the graph's variables are not X(k) and Y(k) for every grid step")
    triplets = linear.sparseJacobian_()  # (row, column, value), 1-based, columns in key order, then b
    row = triplets[0].astype(np.int64) - 1
    col = triplets[1].astype(np.int64) - 1
    value = triplets[2]
    del triplets
    keep = col < 2 * D * n  # not the right-hand side
    row, col, value = row[keep], col[keep], value[keep]
    var = col // D
    who = (var >= n).astype(np.int64)
    step = var - n * who
    count = int(row.max()) + 1 if row.size else 0
    base = np.full(count, n, np.int64)
    np.minimum.at(base, row, step)
    local = (step - base[row]) * 2 * D + who * D + col % D
    if local.size and local.max() >= 4 * D:
        raise ValueError("a factor joins grid steps that are not neighbours: the graph is not a chain")
    A = np.zeros((count, 4 * D))
    A[row, local] = value
    order = np.argsort(base, kind="stable")
    order = order[base[order] < n]  # rows whose entries were all dropped (zero weight)
    offsets = np.concatenate([[0], np.cumsum(np.bincount(base[order], minlength=n))])
    return A[order], offsets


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
