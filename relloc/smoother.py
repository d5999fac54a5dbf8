"""The factor-graph smoother (GTSAM): both vehicles' trajectories, seeded by an MHEKF hypothesis.

Pose2 variables for vehicle 2 (X) and vehicle 1 (Y) in vehicle 2's initial frame, at every time a
vehicle-2 odometry message or a range arrives (so each range sits on its own variables); each
vehicle's odometry integrated between neighbouring times into a BetweenFactorPose2 with the
propagated covariance; a RangeFactorPose2 per range; the relative-heading prior from the heading
rows; a gauge prior on vehicle 2's first pose. The frame is (north, east, heading): the algebra
of Pose2 is the same, and X^-1 Y is exactly the contract's [px, py, dpsi].
"""

from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass, replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Y

from . import odometry, polar
from .log import HEADING, ODOM, RANGE, Log, check_log, write_estimates
from .marginals import ChainMarginals
from .mhekf import BankResult
from .model import absolute_pose, interp_pose, relative_pose, wrap
from .progress import bar as progress_bar
from .settings import Settings, check_choice

GAUGE_SIGMA = 0.01  # vehicle 2's first pose; the relative poses do not depend on it
RESTART_GAIN = 1e-3  # graph cost a restart must save to be kept (LM stops within about this)
RESTART_TOLERANCE = 1e-3  # the restarts' LM stops at this relative decrease (the one kept is then polished)


@dataclass(frozen=True)
class SmoothResult:
    t: np.ndarray  # (K,) output times: vehicle-2 odometry messages
    x: np.ndarray  # (K, 3) vehicle 1's pose in vehicle 2's frame
    P: np.ndarray | None  # (K, 3, 3) its covariance in that frame (None: not computed)
    hypothesis: int  # the MHEKF hypothesis that seeded it
    cost: float  # final graph error (negative log-likelihood up to a constant)
    initial_cost: float
    iterations: int
    seconds: dict  # build, optimise, marginals
    regularised: bool = False  # the ranges left the answer undetermined: a weak prior was added for the covariances
    values: object = None  # the optimum (gtsam.Values), for diagnostics such as the noise estimate
    restarts: tuple = ()  # restarts across range gaps that lowered the cost (Problem.restarted)

    def write_csv(self, path) -> None:
        write_estimates(self.t, self.x, self.P, path)


@dataclass(frozen=True)
class Choice:
    """The smoothed top hypotheses, the one with the least cost, and whether it stands out."""

    best: SmoothResult
    candidates: tuple[SmoothResult, ...]
    ambiguous: bool
    failed: tuple[int, ...] = ()  # hypotheses whose graph could not be solved from their start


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


def release_free_memory() -> None:
    """Hand the heap's free pages back to the system (glibc's malloc_trim): an optimisation leaves
    hundreds of MB of small freed blocks that the next phase's large arrays would not reuse, so
    they would stack on the peak (an hour at 50 Hz: about 0.4 GB). Nothing where there is no glibc."""
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (AttributeError, OSError, TypeError):
        return
    trim(0)


def _relative(pose2: gtsam.Pose2, pose1: gtsam.Pose2) -> tuple[float, float, float]:
    """pose2^-1 pose1 as the contract's (px, py, dpsi)."""
    r = pose2.between(pose1)
    return r.x(), r.y(), r.theta()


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
        if log.has_headings:
            psi = {v: log.psi[np.argmax((log.kind == HEADING) & (log.vehicle == v))] for v in (1, 2)}
            prior = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, settings.p0_sigma_dpsi**-2]))
            self.steps[self.k0].append(
                gtsam.BetweenFactorPose2(X(self.k0), Y(self.k0), gtsam.Pose2(0, 0, float(wrap(psi[1] - psi[2]))), prior))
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

    def initial(self, t_rel, x_rel) -> gtsam.Values:
        """Vehicle 2 dead-reckoned, vehicle 1 placed from a relative trajectory."""
        if self._vehicle2 is None:  # the same for every hypothesis: built once
            self._vehicle2 = gtsam.Values()
            for k, p2 in enumerate(self.dead_reckoning2):
                self._vehicle2.insert(X(k), gtsam.Pose2(*p2))
        values = gtsam.Values(self._vehicle2)
        for k, p1 in enumerate(absolute_pose(self.dead_reckoning2, interp_pose(self.grid, t_rel, x_rel))):
            values.insert(Y(k), gtsam.Pose2(*p1))
        return values

    def solve(self, t_rel, x_rel, hypothesis: int = -1, covariance: bool = True) -> SmoothResult:
        """Levenberg-Marquardt from a relative trajectory; the covariances too unless not asked for."""
        initial = self.initial(t_rel, x_rel)
        start = time.perf_counter()
        values, iterations = self._optimise(initial)
        seconds = {"build": self.build_seconds, "optimise": time.perf_counter() - start, "marginals": 0.0}
        result = SmoothResult(self.grid[self.out_index], self.relative_poses(values), None, hypothesis,
                              float(self.graph.error(values)), float(self.graph.error(initial)),
                              iterations, seconds, False, values)
        return self.with_covariance(result) if covariance else result

    def _optimise(self, initial, tolerance: float | None = None) -> tuple:
        """Levenberg-Marquardt from `initial`: (the optimum, iterations); `tolerance`: a relative
        decrease of the cost under which it stops (GTSAM's default 1e-5 if None)."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        if tolerance is not None:
            params.setRelativeErrorTol(tolerance)
        # the chain in time order: on long logs (MR.CLAM, 15 000 poses) COLAMD's ordering left LM at
        # its 100-iteration limit where METIS's converged in 12 to a lower cost, 7 times faster; time
        # order takes METIS's iterations to its optimum 15-20 % faster (simulated, paper case to 600 s
        # at 50 Hz; MR.CLAM 1-4 and 3-4 the same but one candidate of 3-4, which stopped 0.035 higher)
        params.setOrdering(self.ordering)
        # sequential elimination: the same optimum, 12 % faster and a third less memory than the
        # multifrontal default on 600 s at 50 Hz (three rounds each, alternating); on a poorly
        # conditioned graph (equal circles) it goes on to the lower cost QR finds where that stops
        params.setLinearSolverType("SEQUENTIAL_CHOLESKY")
        optimizer = gtsam.LevenbergMarquardtOptimizer(self.graph, initial, params)
        try:
            return optimizer.optimize(), int(optimizer.iterations())
        except RuntimeError:
            raise ValueError("the optimisation met an undetermined system from this starting point") from None
        finally:
            del optimizer
            release_free_memory()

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

    def restarted(self, result: SmoothResult) -> SmoothResult:
        """The result re-optimised across long gaps between ranges, kept where the cost falls.

        Across a gap only odometry ties vehicle 1 to its other side, so one side can settle where
        the other does not fit it: a local optimum (three of MR.CLAM's ten pairs). For each gap,
        vehicle 1 on all of one side is re-placed by its dead reckoning held to its pose at the gap's
        other end, and optimised again: the side before from the side after, then the reverse."""
        values, cost, iterations, kept = result.values, result.cost, result.iterations, []
        start = time.perf_counter()
        n = len(self.grid)
        for before, after in self.range_gaps():
            for side, anchor, moved in (("before", after, range(0, after)), ("after", before, range(before + 1, n))):
                try:
                    candidate, steps = self._optimise(self.replaced(values, anchor, moved), RESTART_TOLERANCE)
                except ValueError:
                    continue
                iterations += steps
                c = float(self.graph.error(candidate))
                if c < cost - RESTART_GAIN:
                    kept.append({"gap_start": float(self.grid[before]),
                                 "gap_seconds": float(self.grid[after] - self.grid[before]), "moved": side, "cost": c})
                    values, cost = candidate, c
        if kept:  # to the full tolerance from the last one kept
            values, steps = self._optimise(values)
            iterations += steps
            cost = float(self.graph.error(values))
        seconds = {**result.seconds, "optimise": result.seconds["optimise"] + time.perf_counter() - start}
        if not kept:
            return replace(result, iterations=iterations, seconds=seconds)
        return replace(result, x=self.relative_poses(values), P=None, cost=cost, iterations=iterations,
                       seconds=seconds, values=values, restarts=result.restarts + tuple(kept))

    def with_covariance(self, result: SmoothResult) -> SmoothResult:
        """The result with its covariances: the joint marginals at its optimum, mapped to vehicle 2's
        frame, as the second moment of the Gaussian they give in range, bearing and heading
        (relloc.polar: the posterior along a weakly observed bearing is an arc, not an ellipse)."""
        start = time.perf_counter()
        P, regularised = self.covariances(result.values, result.x)
        P = polar.curved_covariance(result.x, P)
        seconds = {**result.seconds, "marginals": time.perf_counter() - start}
        return replace(result, P=P, regularised=regularised, seconds=seconds)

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

    def covariances(self, values, rel):
        """Covariances (K, 3, 3) of the relative poses `rel` in vehicle 2's frame, from the joint
        marginals of the graph linearised at `values`; and whether it was regularised."""
        for marginals, regularised in self._marginals(values):
            P = self._mapped(marginals, rel)
            # QR answers even for a truly undetermined bearing: take its answer only if somewhere it
            # places vehicle 1 better than anywhere on the first range's circle (a bearing left
            # undetermined leaves every row wider than that; a long blind spell widens only its own)
            if not regularised and not np.min(P[:, 0, 0] + P[:, 1, 1]) < self.first_range**2:
                continue
            return P, regularised
        raise ValueError("the ranges and odometry leave vehicle 1's pose undetermined: no covariance can be given")

    def _mapped(self, marginals, rel) -> np.ndarray:
        """The joint marginals at the output times mapped to the relative poses `rel`, symmetric."""
        J = relative_jacobian(rel)
        P = J @ marginals.blocks[self.out_index] @ np.swapaxes(J, -1, -2)
        return 0.5 * (P + np.swapaxes(P, -1, -2))

    def bound(self, t_world, world) -> np.ndarray:
        """Cramer-Rao bound of the relative pose at the output times (K, 3, 3): the graph linearised at
        the true trajectories. `world` (T, 2, 3) holds [north, east, heading] of vehicles 1 and 2 at t_world.

        The graph's own marginals however wide (where the data leave the bearing undetermined the
        bound says so), never covariances' regularised fallback; inf where the graph cannot be solved."""
        values = gtsam.Values()
        poses = [interp_pose(self.grid, t_world, world[:, v]) for v in range(2)]
        origin = gtsam.Pose2(*poses[1][0]).inverse()
        for k in range(len(self.grid)):
            values.insert(X(k), origin.compose(gtsam.Pose2(*poses[1][k])))
            values.insert(Y(k), origin.compose(gtsam.Pose2(*poses[0][k])))
        marginals = self._eliminated(self.graph, values)
        if marginals is None:
            return np.full((len(self.out_index), 3, 3), np.inf)
        return self._mapped(marginals, self.relative_poses(values))

    def _eliminated(self, graph, values):
        """The chain marginals of `graph` at `values`, or None where it cannot be solved."""
        try:
            return ChainMarginals(graph, values, len(self.grid))
        except RuntimeError:
            return None

    def _marginals(self, values):
        """Marginals of the graph, then, where the ranges leave the relative pose undetermined (a
        singular or too poorly conditioned system), those of the graph with a prior that holds
        the optimum's relative pose at the first range, ever tighter (from one first range down to
        sigma_rho): the covariances then say how little is known, and the result is flagged.
        Yields (marginals, regularised) for each that can be solved."""
        plain = self._eliminated(self.graph, values)
        if plain is not None:
            yield plain, False
        k0 = self.k0
        rel = values.atPose2(X(k0)).between(values.atPose2(Y(k0)))
        wide = max(self.first_range, 1.0)
        while wide >= self.settings.sigma_rho:
            graph = gtsam.NonlinearFactorGraph(self.graph)
            graph.add(gtsam.BetweenFactorPose2(X(k0), Y(k0), rel,
                                               gtsam.noiseModel.Diagonal.Sigmas(np.array([wide, wide, math.pi]))))
            held = self._eliminated(graph, values)
            if held is not None:
                yield held, True
            wide /= 10.0


def smooth(log: Log, bank: BankResult, settings: Settings = Settings(), hypothesis: int | None = None) -> SmoothResult:
    """Smooth the log from one hypothesis's filtered trajectory (default: the chi-count winner)."""
    k = bank.winner("chi") if hypothesis is None else hypothesis
    return Problem(log, settings).solve(bank.t, bank.x[:, k], k)


def choose(log: Log, bank: BankResult, settings: Settings = Settings(), problem: Problem | None = None,
           rule: str = "chi", progress: bool | None = False) -> Choice:
    """Smooth the top settings.top_k hypotheses by `rule` (chi-count or likelihood) and keep the
    one of least cost, re-optimised across long gaps between ranges (Problem.restarted).

    Only the best gets covariances. A candidate whose graph cannot be solved from its start is
    left out (Choice.failed).
    Ambiguous: another candidate that ends somewhere else (more than 3 sigma and 1 m away)
    costs less than settings.ambiguity_cost more than the best, or the best is undetermined.
    progress: a bar of the candidates solved and the covariances on stderr (None: only on a terminal).
    """
    problem = problem or Problem(log, settings)
    order = bank.candidates(settings.top_k, rule, settings.candidate_spacing)
    bar = progress_bar(len(order) + 2, "step", "smoother", progress)
    candidates, failed = [], []
    for i in order:
        bar.set_postfix_str(f"hypothesis {i}")
        try:
            candidates.append(problem.solve(bank.t, bank.x[:, i], i, covariance=False))
            # only the least cost so far keeps its optimum (an hour at 50 Hz holds 44 MB of poses in each)
            least = min(candidates, key=lambda r: r.cost)
            candidates = [c if c is least else replace(c, values=None) for c in candidates]
        except ValueError:
            failed.append(i)
        bar.update()
    if candidates:  # the least cost re-optimised across long gaps between ranges
        bar.set_postfix_str(f"restarts across {len(problem.range_gaps())} gaps")
        least = min(candidates, key=lambda r: r.cost)
        candidates = [problem.restarted(c) if c is least else c for c in candidates]
    bar.update()
    best = None
    bar.set_postfix_str("covariances")
    for c in sorted(candidates, key=lambda r: r.cost):  # covariances for the best only
        try:
            if c.values is None:  # the best's covariances failed: this one is solved again
                c = problem.solve(bank.t, bank.x[:, c.hypothesis], c.hypothesis, covariance=False)
            best = problem.with_covariance(c)
            break
        except ValueError:
            failed.append(c.hypothesis)
    bar.update()
    bar.close()
    if best is None:
        raise ValueError(f"the smoother could not solve the graph from any of hypotheses {order}")
    candidates = [best if c.hypothesis == best.hypothesis else c for c in candidates]
    sigma = math.sqrt(max(best.P[-1, 0, 0], best.P[-1, 1, 1]))
    ambiguous = best.regularised or any(
        c is not best and c.cost - best.cost < settings.ambiguity_cost
        and math.hypot(*(c.x[-1, :2] - best.x[-1, :2])) > max(1.0, 3.0 * sigma)
        for c in candidates)
    return Choice(best, tuple(candidates), ambiguous, tuple(failed))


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
