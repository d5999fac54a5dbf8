"""Joint marginal covariances of the smoother's graph at every grid step at once.

The smoother's graph is a chain: every factor joins variables of one grid step, or of two
neighbouring steps (odometry), so its information matrix is block tridiagonal in z_k, every
vehicle's pose at step k ((X_k, Y_k) for a pair). A square-root smoother over the steps gives
every joint marginal in one pass:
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

from relloc.settings import MOST_VEHICLES

D = 3  # a Pose2's tangent dimension
INDEX_BITS = 56  # a gtsam.Symbol key: its character above 56 bits of index


class Layout:
    """The keys of m vehicles' trajectories on one time grid: member j's pose at step k is a
    gtsam.Symbol of the j-th character code and index k (members in increasing code order)."""

    def __init__(self, codes):
        self.codes = tuple(int(c) for c in codes)
        if list(self.codes) != sorted(set(self.codes)) or not 0 < self.codes[0] <= self.codes[-1] < 256:
            raise ValueError("a layout's character codes rise from 1 to at most 255")
        self.m = len(self.codes)
        self._who = np.full(256, -1, np.int64)
        self._who[list(self.codes)] = np.arange(self.m)

    def key(self, member: int, k: int) -> int:
        return (self.codes[member] << INDEX_BITS) | int(k)

    def decode(self, keys: np.ndarray, n: int):
        """Grid steps and members of an array of keys; ValueError for any other variable."""
        keys = np.asarray(keys, np.uint64)
        who = self._who[(keys >> np.uint64(INDEX_BITS)).astype(np.int64)]
        steps = (keys & np.uint64((1 << INDEX_BITS) - 1)).astype(np.int64)
        if np.any(who < 0) or np.any(steps >= n):
            raise ValueError("the graph has variables other than its members' poses at the grid's steps")
        return steps, who


PAIR = Layout((ord("x"), ord("y")))  # gtsam.symbol_shorthand's X(k) (vehicle 2) and Y(k) (vehicle 1)


def fleet_layout(m: int) -> Layout:
    """m members' keys (codes 1..m: no clash with the pair's letters)."""
    if not 2 <= m <= MOST_VEHICLES:
        raise ValueError(f"a fleet of 2 to {MOST_VEHICLES} vehicles, got {m}")
    return Layout(range(1, m + 1))


class ChainMarginals:
    """Covariances of the graph linearised at `values`, whose variables are the layout's members'
    poses at steps k < n (the pair's X(k) and Y(k) by default). Raises ValueError for a graph that
    is not such a chain, RuntimeError where the system cannot be solved (as gtsam.Marginals does)."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int, layout: Layout = PAIR):
        self.n, self.layout = n, layout
        width = layout.m * D  # z_k: every member's pose at step k
        # own[k] = R_k^-1 R_k^-T and gain[k] = G_k, then in place Sigma(z_k) and Sigma(z_k, z_(k+1)):
        # these two stacks are all that an hour at 50 Hz (180,000 steps) holds at once
        own, gain = np.empty((n, width, width)), np.zeros((n, width, width))
        head = np.zeros((width, 2 * width))  # the information left on the next step
        for first, last, A, offsets in _step_chunks(graph, values, n, layout):
            R, S = _eliminate(A, offsets, head, last == n)
            try:
                r_inv = np.linalg.inv(R)
            except np.linalg.LinAlgError:
                raise RuntimeError("Indeterminate linear system: a grid step's information is singular") from None
            gain[first:last] = -r_inv @ S
            own[first:last] = r_inv @ np.swapaxes(r_inv, 1, 2)
        sigma = own[n - 1]
        for k in range(n - 2, -1, -1):
            c = gain[k] @ sigma
            own[k] += c @ gain[k].T
            gain[k] = c
            sigma = own[k]
        self.blocks = own  # (n, 3m, 3m): Sigma(z_k), z_k = (X_k, Y_k) for the pair
        self.cross = gain[: n - 1]  # (n - 1, 3m, 3m): Sigma(z_k, z_(k+1))
        if not np.all(np.isfinite(self.blocks)):
            raise RuntimeError("Indeterminate linear system: the covariances are not finite")

    def joint(self, keys) -> np.ndarray:
        """Covariance of the stacked tangent vectors of `keys` (members' keys of one step or of two
        neighbouring steps), in that order."""
        where = list(zip(*(a.tolist() for a in self.layout.decode(np.array(keys, np.uint64), self.n))))
        k0 = min(step for step, _ in where)
        if max(step for step, _ in where) > k0 + 1:
            raise ValueError("a joint marginal of steps that are not neighbours")
        if k0 + 1 < self.n:
            c = self.cross[k0]
            pair = np.block([[self.blocks[k0], c], [c.T, self.blocks[k0 + 1]]])
        else:
            pair = self.blocks[k0]
        index = np.concatenate([np.arange(D) + D * (self.layout.m * (step - k0) + who) for step, who in where])
        return pair[np.ix_(index, index)]


CHUNK = 50_000  # factors linearised at a time: the Jacobian is never held whole


def _step_chunks(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int, layout: Layout):
    """For consecutive ranges of grid steps [first, last) that together cover all n: the whitened
    Jacobian's rows of the factors whose earliest step is in the range (GTSAM's linearisation),
    each as 6m columns (z_k then z_(k+1), k that step), sorted by k, and where each step's rows
    start (last - first + 1 offsets)."""
    width = layout.m * D
    size = graph.size()
    factors = [graph.at(i) for i in range(size)]
    keys_of = [list(f.keys()) for f in factors]
    dims = np.array([f.dim() for f in factors], np.int64)
    del factors
    steps, _ = layout.decode(np.array([k for keys in keys_of for k in keys], np.uint64), n)
    base = np.minimum.reduceat(steps, np.cumsum([0] + [len(keys) for keys in keys_of[:-1]]))  # earliest step
    del keys_of, steps
    order = np.argsort(base, kind="stable")
    base, dims = base[order], dims[order]
    cuts = [0]
    while cuts[-1] + CHUNK < size:  # cut where the step changes, so no step's rows are split
        at = int(np.searchsorted(base, base[cuts[-1] + CHUNK], "left"))
        cuts.append(at if at > cuts[-1] else int(np.searchsorted(base, base[cuts[-1] + CHUNK], "right")))
    cuts.append(size)
    for c, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        first = 0 if c == 0 else int(base[a])
        last = n if b == size else int(base[b])
        chunk = gtsam.NonlinearFactorGraph()
        for i in order[a:b]:
            chunk.add(graph.at(int(i)))
        linear = chunk.linearize(values)
        keys = np.fromiter(linear.keys(), np.uint64, count=len(linear.keys()))  # the columns' order
        triplets = linear.sparseJacobian_()  # (row, column, value), 1-based; the last column is b
        del linear
        keep = triplets[1] <= D * len(keys)
        row = triplets[0, keep].astype(np.int64) - 1
        col = triplets[1, keep].astype(np.int64) - 1
        value = triplets[2, keep]
        del triplets, keep
        steps, who = layout.decode(keys[col // D], n)
        row_base = np.repeat(base[a:b], dims[a:b])  # a factor's rows all sit at its earliest step
        local = (steps - row_base[row]) * width + who * D + col % D
        if local.size and (local.min() < 0 or local.max() >= 2 * width):
            raise ValueError("a factor joins grid steps that are not neighbours: the graph is not a chain")
        A = np.zeros((len(row_base), 2 * width))
        A[row, local] = value
        offsets = np.concatenate([[0], np.cumsum(np.bincount(row_base - first, minlength=last - first))])
        yield first, last, A, offsets


def _eliminate(A: np.ndarray, offsets: np.ndarray, head: np.ndarray, ends: bool):
    """R_k and S_k (each (m, 3w, 3w), w vehicles) of the conditionals R_k z_k + S_k z_(k+1) of m consecutive
    steps whose rows A starts at `offsets`, from `head`, the information the step before left on
    the first; `head` is updated to what the last leaves on the next. `ends`: the last is the
    grid's last step."""
    width = head.shape[0]
    m_steps = len(offsets) - 1
    R, S = np.zeros((m_steps, width, width)), np.zeros((m_steps, width, width))
    for k in range(m_steps):
        stacked = np.concatenate((head, A[offsets[k]:offsets[k + 1]]))
        final = ends and k == m_steps - 1
        if final:
            stacked = stacked[:, :width]
        r = np.linalg.qr(stacked, mode="r")
        m = min(len(r), width)
        R[k, :m] = r[:m, :width]
        if not final:
            S[k, :m] = r[:m, width:]
            head[:] = 0.0
            head[: len(r) - m, :width] = r[m:, width:]
    return R, S
