"""The factor-graph smoother (GTSAM): both vehicles' trajectories, seeded by an MHEKF hypothesis.

Pose2 variables for vehicle 2 (X) and vehicle 1 (Y) in vehicle 2's initial frame, at every time a
vehicle-2 odometry message or a range arrives (so each range sits on its own variables); each
vehicle's odometry integrated between neighbouring times into a BetweenFactorPose2 with the
propagated covariance; a RangeFactorPose2 per range; the relative-heading prior from the heading
rows; a gauge prior on vehicle 2's first pose. The frame is (north, east, heading): the algebra
of Pose2 is the same, and X^-1 Y is exactly the contract's [px, py, dpsi].
"""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Y

from relloc import odometry
from relloc.geometry import compose, interp_pose, relative_pose
from relloc.io.log import ODOM, RANGE, Log, check_log
from relloc.settings import Settings, check_choice

GAUGE_SIGMA = 0.01  # vehicle 2's first pose; the relative poses do not depend on it


def relative_jacobian(rel: np.ndarray) -> np.ndarray:
    """d[px, py, dpsi] / d[local X perturbation, local Y perturbation] at relative poses (K, 3): (K, 3, 6)."""
    px, py, dpsi = rel[:, 0], rel[:, 1], rel[:, 2]
    c, s = np.cos(dpsi), np.sin(dpsi)
    J = np.zeros((len(rel), 3, 6))
    J[:, 0, 0] = J[:, 1, 1] = J[:, 2, 2] = -1.0
    J[:, 0, 2], J[:, 1, 2] = py, -px
    J[:, 0, 3], J[:, 0, 4], J[:, 1, 3], J[:, 1, 4] = c, -s, s, c
    J[:, 2, 5] = 1.0
    return J


KERNELS = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}


def range_noise_model(settings: Settings):
    """sigma_rho, optionally behind a Huber or Cauchy kernel (outliers: non-line-of-sight ranges)."""
    base = gtsam.noiseModel.Isotropic.Sigma(1, settings.sigma_rho)
    if check_choice(settings, "range_kernel") == "none":
        return base
    return gtsam.noiseModel.Robust.Create(KERNELS[settings.range_kernel].Create(settings.range_kernel_k), base)


def _grid(log: Log) -> np.ndarray:
    use = ((log.kind == ODOM) & (log.vehicle == 2)) | (log.kind == RANGE)
    return np.unique(log.t[use])


def _odometry_factors(log, vehicle, grid, settings, key):
    """Between factors of one vehicle, and its dead reckoning from the origin."""
    deltas, covs = odometry.integrate(log, vehicle, grid, settings)
    dt = np.diff(grid)
    covs = covs.copy()
    covs[:, 1, 1] += (settings.slip * settings.sigma_v * dt) ** 2  # lateral slip: keeps each covariance full rank
    factors = [gtsam.BetweenFactorPose2(key(k), key(k + 1), gtsam.Pose2(*deltas[k]),
                                        gtsam.noiseModel.Gaussian.Covariance(covs[k]))
               for k in range(len(deltas))]
    return factors, odometry.dead_reckoning(deltas)


class Problem:
    """The graph of a log without the initial values: shared by every hypothesis smoothed."""

    def __init__(self, log: Log, settings: Settings, seed=None):
        """`seed`: an optional (x0, P0) of one hypothesis, added as a prior on the relative pose at the
        first range (the incremental mode needs it: one range alone does not fix vehicle 1)."""
        check_log(log)
        start = time.perf_counter()
        log = odometry.calibrated(log, settings)
        self.log, self.settings = log, settings
        self.grid = grid = _grid(log)
        index = {t: k for k, t in enumerate(grid)}
        # factors by the grid step at which they become available (for the incremental mode)
        self.steps = [[] for _ in grid]
        self.steps[0].append(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, GAUGE_SIGMA)))
        f2, self.dead_reckoning2 = _odometry_factors(log, 2, grid, settings, X)
        f1, self.dead_reckoning1 = _odometry_factors(log, 1, grid, settings, Y)
        for k, (a, b) in enumerate(zip(f2, f1), start=1):
            self.steps[k] += [a, b]
        self.odometry_factors = f2 + f1
        range_noise = range_noise_model(settings)
        self.range_factors = []
        for i in np.flatnonzero(log.kind == RANGE):
            k = index[log.t[i]]
            self.range_factors.append(gtsam.RangeFactorPose2(X(k), Y(k), float(log.range[i]), range_noise))
            self.steps[k].append(self.range_factors[-1])
        first = int(np.argmax(log.kind == RANGE))
        self.k0 = index[log.t[first]]
        self.k1 = index[log.t[np.flatnonzero(log.kind == RANGE)[-1]]]  # the last range's step
        dpsi0 = log.initial_heading()
        if dpsi0 is not None:  # the relative heading only: zero precision on the translation
            prior = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, settings.p0_sigma_dpsi**-2]))
            self.steps[self.k0].append(
                gtsam.BetweenFactorPose2(X(self.k0), Y(self.k0), gtsam.Pose2(0, 0, dpsi0), prior))
        if seed is not None:
            x0, p0 = np.asarray(seed[0], float), np.asarray(seed[1], float)
            rot = np.eye(3)
            rot[:2, :2] = [[math.cos(x0[2]), -math.sin(x0[2])], [math.sin(x0[2]), math.cos(x0[2])]]
            local = rot.T @ p0 @ rot  # contract coordinates to Pose2's local ones
            self.steps[self.k0].append(gtsam.BetweenFactorPose2(
                X(self.k0), Y(self.k0), gtsam.Pose2(*x0), gtsam.noiseModel.Gaussian.Covariance(local)))
        self.graph = gtsam.NonlinearFactorGraph()
        for factors in self.steps:
            for f in factors:
                self.graph.add(f)
        self.out_index = np.array([index[t] for t in np.unique(log.t[(log.kind == ODOM) & (log.vehicle == 2)])])
        self._vehicle2 = None  # vehicle 2's dead reckoning as gtsam.Values, once asked for
        self._ordering = None
        self._core = None
        self.build_seconds = time.perf_counter() - start

    @property
    def ordering(self) -> gtsam.Ordering:
        """Elimination in time order, X(k) then Y(k): the graph is a chain, so each step's pair is
        eliminated with no fill beyond the next step's."""
        if self._ordering is None:
            self._ordering = gtsam.Ordering()
            for k in range(len(self.grid)):
                self._ordering.push_back(X(k))
                self._ordering.push_back(Y(k))
        return self._ordering

    @property
    def core(self) -> tuple:
        """(graph, ordering) up to the last range. After it only odometry holds either vehicle, so
        their optimum there is dead reckoning from the last range's poses (completed): the same
        optimum, at no cost. Optimising those steps too is not only slower per iteration: a move
        along the bearing the few ranges leave loose swings the whole blind chain, a lever of
        kilometres; LM's full steps then fail and it crawls at a larger lambda (an hour at 50 Hz,
        5 s of it ranged: 26 to 63 iterations and 600 s, against 5 iterations without the tail)."""
        if self.k1 == len(self.grid) - 1:
            return self.graph, self.ordering
        if self._core is None:
            graph, ordering = gtsam.NonlinearFactorGraph(), gtsam.Ordering()
            for k in range(self.k1 + 1):
                for f in self.steps[k]:
                    graph.add(f)
                ordering.push_back(X(k))
                ordering.push_back(Y(k))
            self._core = graph, ordering
        return self._core

    def core_values(self, values) -> gtsam.Values:
        """`values` at the core's steps only."""
        if self.k1 == len(self.grid) - 1:
            return values
        out = gtsam.Values()
        for k in range(self.k1 + 1):
            out.insert(X(k), values.atPose2(X(k)))
            out.insert(Y(k), values.atPose2(Y(k)))
        return out

    def completed(self, core) -> gtsam.Values:
        """The core's values with both vehicles after the last range dead-reckoned from it."""
        if self.k1 == len(self.grid) - 1:
            return core
        out = gtsam.Values(core)
        for key, dead_reckoning in ((X, self.dead_reckoning2), (Y, self.dead_reckoning1)):
            hold = core.atPose2(key(self.k1)).compose(gtsam.Pose2(*dead_reckoning[self.k1]).inverse())
            tail = compose([hold.x(), hold.y(), hold.theta()], dead_reckoning[self.k1 + 1:])
            for k, pose in enumerate(tail, start=self.k1 + 1):
                out.insert(key(k), gtsam.Pose2(*pose))
        return out

    def initial(self, t_rel, x_rel) -> gtsam.Values:
        """Vehicle 2 dead-reckoned, vehicle 1 placed from a relative trajectory."""
        if self._vehicle2 is None:  # the same for every hypothesis: built once
            self._vehicle2 = gtsam.Values()
            for k, p2 in enumerate(self.dead_reckoning2):
                self._vehicle2.insert(X(k), gtsam.Pose2(*p2))
        values = gtsam.Values(self._vehicle2)
        for k, p1 in enumerate(compose(self.dead_reckoning2, interp_pose(self.grid, t_rel, x_rel))):
            values.insert(Y(k), gtsam.Pose2(*p1))
        return values

    def range_gaps(self) -> list[tuple[int, int]]:
        """Grid steps (last range before, first range after) of the gaps between ranges longer than
        settings.restart_gap, latest first."""
        t = np.unique(self.log.t[self.log.kind == RANGE])
        index = {v: k for k, v in enumerate(self.grid)}
        return [(index[t[g]], index[t[g + 1]]) for g in np.flatnonzero(np.diff(t) > self.settings.restart_gap)[::-1]]

    def replaced(self, values, anchor: int, moved) -> gtsam.Values:
        """`values` with vehicle 1 at the grid steps `moved` placed by its dead reckoning, held to
        its pose at step `anchor`."""
        out = gtsam.Values(values)
        hold = values.atPose2(Y(anchor)).compose(gtsam.Pose2(*self.dead_reckoning1[anchor]).inverse())
        for k in moved:
            out.update(Y(k), hold.compose(gtsam.Pose2(*self.dead_reckoning1[k])))
        return out

    def relative_poses(self, values) -> np.ndarray:
        """X^-1 Y at the output times (K, 3): vehicle 1's pose in vehicle 2's frame."""
        poses = gtsam.utilities.extractPose2(values)  # in key order: X(0..n-1), then Y(0..n-1)
        n = len(self.grid)
        if poses.shape != (2 * n, 3):
            raise ValueError("the values are not one X and one Y pose per grid step")
        return relative_pose(np.stack([poses[n:], poses[:n]], axis=-2)[self.out_index])

    @property
    def first_range(self) -> float:
        return float(self.log.range[np.argmax(self.log.kind == RANGE)])

