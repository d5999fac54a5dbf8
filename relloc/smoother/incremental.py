"""The smoother's graph through ISAM2 one grid step at a time, optionally with a fixed lag."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Y

from relloc.smoother.graph import Problem


def _relative(pose2: gtsam.Pose2, pose1: gtsam.Pose2) -> tuple[float, float, float]:
    """pose2^-1 pose1 as the contract's (px, py, dpsi)."""
    r = pose2.between(pose1)
    return r.x(), r.y(), r.theta()


@dataclass(frozen=True)
class IncrementalResult:
    t: np.ndarray  # (K,) grid times
    x: np.ndarray  # (K, 3) the relative pose at each time as known then (causal)
    final: np.ndarray  # (K, 3) each time's relative pose as last estimated: after the last update, or
    # with a lag, when it left the window (a fixed-lag smoothed estimate)
    latency: np.ndarray  # (K,) seconds each update took
    held: int  # variables held by the smoother at the end (with a lag: the window's)


def incremental(problem: Problem, t_rel, x_rel, relinearize: float = 0.01, lag: float = math.inf) -> IncrementalResult:
    """The same graph through ISAM2, one grid step at a time: new variables start from vehicle 2's
    dead reckoning and the given (causal) relative trajectory.

    `lag` (seconds): variables older than this are marginalised out (GTSAM's
    IncrementalFixedLagSmoother), so each update's cost stays bounded on long logs; with the
    default, the whole history is kept and the end agrees with the batch.
    """
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize)
    params.relinearizeSkip = 1
    params.setFactorization("QR")  # Cholesky meets pivots too small on thin early posteriors
    # reuse the slots of marginalised factors: else they accumulate and each update slows with the
    # log (measured over 600 s at 50 Hz, 2 s lag: 99th percentile 5.4 -> 8.0 ms, flat 4 ms with it)
    params.findUnusedFactorSlots = math.isfinite(lag)
    isam = gtsam.IncrementalFixedLagSmoother(min(lag, 1e300), params)
    initial = problem.initial(t_rel, x_rel)
    grid = problem.grid
    n = len(grid)
    causal, final, latency = np.empty((n, 3)), np.empty((n, 3)), np.empty(n)
    relative = lambda k: _relative(isam.calculateEstimatePose2(X(k)), isam.calculateEstimatePose2(Y(k)))  # noqa: E731
    left = 0  # the times before this one have left the window
    for k in range(n):
        start = time.perf_counter()
        while left < k and grid[left] < grid[k] - lag:  # about to be marginalised: their last estimate
            final[left] = relative(left)
            left += 1
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for f in problem.steps[k]:
            graph.add(f)
        if k == 0:
            values.insert(X(0), initial.atPose2(X(0)))
            values.insert(Y(0), initial.atPose2(Y(0)))
        else:  # vehicle 2 by its odometry from the current estimate, vehicle 1 by the relative trajectory
            x_prev = isam.calculateEstimatePose2(X(k - 1))
            x_new = x_prev.compose(initial.atPose2(X(k - 1)).between(initial.atPose2(X(k))))
            values.insert(X(k), x_new)
            values.insert(Y(k), x_new.compose(initial.atPose2(X(k)).between(initial.atPose2(Y(k)))))
        isam.update(graph, values, {X(k): float(grid[k]), Y(k): float(grid[k])})
        causal[k] = relative(k)
        latency[k] = time.perf_counter() - start
    for _ in range(3):  # let the last relinearisations settle
        isam.update()
    for k in range(left, n):
        final[k] = relative(k)
    return IncrementalResult(grid, causal, final, latency, isam.calculateEstimate().size())
