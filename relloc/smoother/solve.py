"""Solving the smoother's graph: Levenberg-Marquardt from a hypothesis, restarts across long gaps
between ranges, and the choice among the top hypotheses by graph cost."""

from __future__ import annotations

import ctypes
import math
import time
import warnings
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from relloc.filter.bank import BankResult
from relloc.io.log import Log, write_estimates
from relloc.progress import bar as progress_bar
from relloc.settings import Settings
from relloc.smoother.covariance import with_covariance
from relloc.smoother.graph import Chain, Problem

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
    restarts: tuple = ()  # restarts across range gaps that lowered the cost (restarted)

    def write_csv(self, path) -> None:
        write_estimates(self.t, self.x, self.P, path)


@dataclass(frozen=True)
class Choice:
    """The smoothed top hypotheses, the one with the least cost, and whether it stands out."""

    best: SmoothResult
    candidates: tuple[SmoothResult, ...]
    ambiguous: bool
    failed: tuple[int, ...] = ()  # hypotheses whose graph could not be solved from their start


def release_free_memory() -> None:
    """Hand the heap's free pages back to the system (glibc's malloc_trim): an optimisation leaves
    hundreds of MB of small freed blocks that the next phase's large arrays would not reuse, so
    they would stack on the peak (an hour at 50 Hz: about 0.4 GB). Nothing where there is no glibc."""
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (AttributeError, OSError, TypeError):
        return
    trim(0)


def solve(problem: Problem, t_rel, x_rel, hypothesis: int = -1, covariance: bool = True) -> SmoothResult:
    """Levenberg-Marquardt from a relative trajectory; the covariances too unless not asked for."""
    initial = problem.initial(t_rel, x_rel)
    start = time.perf_counter()
    values, iterations = optimise(problem, initial)
    seconds = {"build": problem.build_seconds, "optimise": time.perf_counter() - start, "marginals": 0.0}
    result = SmoothResult(problem.grid[problem.out_index], problem.estimate(values), None, hypothesis,
                          float(problem.graph.error(values)), float(problem.graph.error(initial)),
                          iterations, seconds, False, values)
    return with_covariance(problem, result) if covariance else result


def optimise(problem: Chain, initial, tolerance: float | None = None, method=None) -> tuple:
    """Levenberg-Marquardt from `initial` (or `method`: gauss_newton): (the optimum, iterations);
    `tolerance`: a relative decrease of the cost under which it stops (GTSAM's default 1e-5 if None)."""
    # the chain in time order: on long logs (MR.CLAM, 15 000 poses) COLAMD's ordering left LM at
    # its 100-iteration limit where METIS's converged in 12 to a lower cost, 7 times faster; time
    # order takes METIS's iterations to its optimum 15-20 % faster (simulated, paper case to 600 s
    # at 50 Hz; MR.CLAM 1-4 and 3-4 the same but one candidate of 3-4, which stopped 0.035 higher)
    graph, ordering = problem.core  # after the last range: dead reckoning from it (Problem.core)
    values, iterations = (method or levenberg_marquardt)(graph, problem.core_values(initial), ordering, tolerance)
    return problem.completed(values), iterations


def _params(params, ordering, tolerance: float | None):
    """`params` (either optimiser's) for the chain: at most 100 iterations, `tolerance` the
    relative decrease to stop at (GTSAM's 1e-5 if None), the given elimination order."""
    params.setMaxIterations(100)
    if tolerance is not None:
        params.setRelativeErrorTol(tolerance)
    params.setOrdering(ordering)
    # sequential elimination: the same optimum, 12 % faster and a third less memory than the
    # multifrontal default on 600 s at 50 Hz (three rounds each, alternating); on a poorly
    # conditioned graph (equal circles) it goes on to the lower cost QR finds where that stops
    params.setLinearSolverType("SEQUENTIAL_CHOLESKY")
    return params


LM_ROUNDS = 5  # rounds of LM's 100 iterations, each from the last, while one ends at that cap


def levenberg_marquardt(graph, initial, ordering, tolerance: float | None = None) -> tuple:
    """GTSAM's Levenberg-Marquardt in the given elimination order: (the optimum, iterations); an
    undetermined system is a ValueError. Where it stops at its iteration cap it goes on from there,
    up to LM_ROUNDS times (a review's find: a pair's LM stopped at 100 iterations, cost 43.61 and
    34 m from the optimum that 50 more reach, 42.36, which the same log as a fleet found)."""
    params = _params(gtsam.LevenbergMarquardtParams(), ordering, tolerance)
    values, total = initial, 0
    for _ in range(LM_ROUNDS):
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        try:
            values, iterations = optimizer.optimize(), int(optimizer.iterations())
        except RuntimeError:
            raise ValueError("the optimisation met an undetermined system from this starting point") from None
        finally:
            del optimizer
            release_free_memory()
        total += iterations
        if iterations < params.getMaxIterations():
            break
    return values, total


def gauss_newton(graph, initial, ordering, tolerance: float | None = None) -> tuple:
    """Gauss-Newton's full steps while each lowers the cost, then Levenberg-Marquardt from the last
    point where one does not, or where the undamped system cannot be solved (a bearing the ranges
    leave loose: LM's damping still solves it): (the optimum, iterations). Where LM's every step is
    taken at its first lambda (a fleet search's solves from the pairwise candidates) this is its
    path without the damped system it builds each iteration: about 0.7 of LM's time (ten simulated
    vehicles for 600 s, the search's solves from the same starts, in turn), to the same optimum or
    a little further. Stops as GTSAM's optimisers do: a relative decrease under the tolerance or an
    absolute one under GTSAM's 1e-5."""
    params = _params(gtsam.GaussNewtonParams(), ordering, tolerance)
    relative, absolute = params.getRelativeErrorTol(), params.getAbsoluteErrorTol()
    optimizer = gtsam.GaussNewtonOptimizer(graph, initial, params)
    error, values, iteration = optimizer.error(), initial, 0
    try:
        for iteration in range(1, params.getMaxIterations() + 1):
            try:
                optimizer.iterate()
            except RuntimeError:  # an undetermined system
                break
            new = optimizer.error()
            if not new <= error:  # the full step raised the cost (or it is not finite)
                break
            values = gtsam.Values(optimizer.values())  # a copy: values() is the optimiser's own, replaced by a step
            if error - new <= max(relative * error, absolute):
                return values, iteration
            error = new
        else:
            return values, iteration
    finally:
        del optimizer
        release_free_memory()
    solved, more = levenberg_marquardt(graph, values, ordering, tolerance)
    return solved, iteration - 1 + more


def restarted(problem: Chain, result: SmoothResult, move=None) -> SmoothResult:
    """The result re-optimised across long gaps between ranges, kept where the cost falls.

    Across a gap only odometry ties a vehicle to its other side, so one side can settle where
    the other does not fit it: a local optimum (three of MR.CLAM's ten pairs). For each vehicle
    but the frame (the pair's vehicle 1) and each gap in its ranges, the vehicle on all of one
    side is re-placed by its dead reckoning held to its pose at the gap's other end, and
    optimised again: the side before from the side after, then the reverse. `move(values, member)`:
    how a move is solved, (values, iterations) (default: the whole graph to RESTART_TOLERANCE); the
    ones kept are polished together at the end."""
    move = move or (lambda values, member: optimise(problem, values, RESTART_TOLERANCE))
    values, cost, iterations, kept = result.values, result.cost, result.iterations, []
    start = time.perf_counter()
    n = len(problem.grid)
    for member in range(1, problem.layout.m):
        for before, after in problem.range_gaps(member):
            for side, anchor, moved in (("before", after, range(0, after)), ("after", before, range(before + 1, n))):
                try:
                    candidate, steps = move(problem.replaced(values, anchor, moved, member), member)
                except ValueError:
                    continue
                iterations += steps
                c = float(problem.graph.error(candidate))
                if c < cost - RESTART_GAIN:
                    kept.append({"gap_start": float(problem.grid[before]),
                                 "gap_seconds": float(problem.grid[after] - problem.grid[before]), "moved": side,
                                 "cost": c, "vehicle": problem.names[member]})
                    values, cost = candidate, c
    if kept:  # to the full tolerance from the last one kept
        values, steps = optimise(problem, values)
        iterations += steps
        cost = float(problem.graph.error(values))
    seconds = {**result.seconds, "optimise": result.seconds["optimise"] + time.perf_counter() - start}
    if not kept:
        return replace(result, iterations=iterations, seconds=seconds)
    return replace(result, x=problem.estimate(values), P=None, cost=cost, iterations=iterations,
                   seconds=seconds, values=values, restarts=result.restarts + tuple(kept))


def restarted_coarse(problem: Problem, result: SmoothResult) -> SmoothResult:
    """restarted(), its moves on the problem's search grid (Problem.coarse) where it has one: the
    answer carried there and solved, the moves tried from it, and where one is kept the full graph
    solved from the coarse answer, kept where its cost falls. On MR.CLAM pair 1-5 the moves took
    22 s on the full grid (14 whole-graph solves, none kept)."""
    coarse = problem.coarse()
    if coarse is None:
        return restarted(problem, result)
    start = time.perf_counter()
    values, iterations = optimise(coarse, coarse.carried(problem, result.values))
    found = restarted(coarse, replace(result, values=values, cost=float(coarse.graph.error(values)),
                                      iterations=iterations, restarts=()))
    iterations = result.iterations + found.iterations
    if found.restarts:
        values, steps = optimise(problem, problem.carried(coarse, found.values))
        iterations += steps
        cost = float(problem.graph.error(values))
        if cost < result.cost - RESTART_GAIN:
            result = replace(result, x=problem.estimate(values), P=None, cost=cost, values=values,
                             restarts=result.restarts + found.restarts)
    seconds = {**result.seconds, "optimise": result.seconds["optimise"] + time.perf_counter() - start}
    return replace(result, iterations=iterations, seconds=seconds)


def final_sigma(P) -> float:
    """The larger position standard deviation of the last of covariances P (K, 3, 3)."""
    return math.sqrt(max(P[-1, 0, 0], P[-1, 1, 1]))


# [sigmas] how far above its mean (half the graph's residual degrees of freedom) an optimum's cost
# may be before it is taken to be another basin's, or the sigmas too small (cost_limit). The cost is
# a nonlinear least squares', only near a chi-square, and heavier-tailed: of 170 simulated fleets'
# right optima (fleet-size 3-8 vehicles, fleet-loss) two cost 3.6 and 3.9 sigma above the mean
# (with each heading prior counted as a dof: up to 0.4 more), which a chi-square exceeds with
# probability 7e-4 and 1.3e-4; the other basin met there cost 31 sigma above it (six vehicles:
# 1498 against 678)
FIT_SIGMAS = 6.0


def cost_limit(dof: int) -> float | None:
    """The graph cost (GTSAM's: half a chi-square of `dof`, the graph's residual degrees of
    freedom, where the noise model holds; a robust kernel's is less) FIT_SIGMAS of its standard
    deviations above its mean; None where nothing is overdetermined. An optimum above it is
    another basin's, or the data's errors are beyond the sigmas (outliers, or sigmas too small)."""
    return 0.5 * (dof + FIT_SIGMAS * math.sqrt(2.0 * dof)) if dof >= 1 else None


def above_limit(cost: float, dof: int) -> bool:
    """Whether an optimum costs more than cost_limit (False where nothing is overdetermined)."""
    limit = cost_limit(dof)
    return limit is not None and cost > limit


def fit(cost: float, dof: int, what: str = "the optimum", hint: str = "") -> dict:
    """How an optimum's cost compares with what its noise model expects (summary.json's `fit`),
    with a warning where it costs more than cost_limit (`hint` added to it)."""
    limit = cost_limit(dof)
    fits = None if limit is None else not above_limit(cost, dof)
    if fits is False:
        warnings.warn(f"{what} costs {cost:.1f}, above the {limit:.1f} its noise model allows (expected "
                      f"{0.5 * dof:.1f}): another basin, or errors beyond the settings' sigmas (outliers, or sigmas "
                      "too small for these data)" + hint,
                      stacklevel=2)
    return {"dof": dof, "expected": None if limit is None else 0.5 * dof, "limit": limit, "fits": fits}


# [rad] a heading standard deviation above a uniform angle's (pi / sqrt(3)) says nothing of the
# heading: the linearised answer is then one of every heading that fits as well
UNIFORM_HEADING_SIGMA = math.pi / math.sqrt(3.0)


def heading_undetermined(P) -> bool:
    """Whether covariances (K, 3, 3) leave the heading undetermined somewhere, a variance that is
    not a finite positive number too (a review's find: vehicle 1 standing still, no heading rows:
    a sigma of 2.75 rad, a heading RMSE of 115 deg, nothing flagged)."""
    var = np.asarray(P, dtype=float)[:, 2, 2]
    return bool(np.any(~(np.isfinite(var) & (var >= 0) & (var <= UNIFORM_HEADING_SIGMA**2))))


def rivals(cost: float, other_cost: float, distance: float, sigma: float, settings: Settings) -> bool:
    """Whether another answer makes one ambiguous: it costs less than settings.ambiguity_cost more
    and ends elsewhere, `distance` away: over 1 m and 3 of the answer's final sigmas."""
    return other_cost - cost < settings.ambiguity_cost and distance > max(1.0, 3.0 * sigma)


def smooth(log: Log, bank: BankResult, settings: Settings = Settings(), hypothesis: int | None = None) -> SmoothResult:
    """Smooth the log from one hypothesis's filtered trajectory (default: the chi-count winner)."""
    k = bank.winner("chi") if hypothesis is None else hypothesis
    return solve(Problem(log, settings), bank.t, bank.x[:, k], k)


def choose(log: Log, bank: BankResult, settings: Settings = Settings(), problem: Problem | None = None,
           rule: str = "chi", progress: bool | None = False) -> Choice:
    """Smooth the top settings.top_k hypotheses by `rule` (chi-count or likelihood), and those the
    filter's scores cannot tell from them in other places (BankResult.unresolved), and keep the
    one of least cost, re-optimised across long gaps between ranges (restarted_coarse). `bank`:
    the MHEKF's; where messages arrived late, relloc.filter.mhekf.offline_bank's, as process passes.

    Only the best gets covariances. A candidate whose graph cannot be solved from its start is
    left out (Choice.failed).
    Ambiguous: another candidate that ends somewhere else (more than 3 sigma and 1 m away)
    costs less than settings.ambiguity_cost more than the best, or the best is undetermined.
    progress: a bar of the candidates solved and the covariances on stderr (None: only on a terminal).
    """
    problem = problem or Problem(log, settings)
    order = bank.candidates(settings.top_k, rule, settings.candidate_spacing, tied=True)
    bar = progress_bar(len(order) + 2, "step", "smoother", progress)
    candidates, failed = [], []
    for i in order:
        bar.set_postfix_str(f"hypothesis {i}")
        try:
            candidates.append(solve(problem, bank.t, bank.x[:, i], i, covariance=False))
            # only the least cost so far keeps its optimum (an hour at 50 Hz holds 44 MB of poses in each)
            least = min(candidates, key=lambda r: r.cost)
            candidates = [c if c is least else replace(c, values=None) for c in candidates]
        except ValueError:
            failed.append(i)
        bar.update()
    if candidates:  # the least cost re-optimised across long gaps between ranges
        bar.set_postfix_str(f"restarts across {len(problem.range_gaps())} gaps")
        least = min(candidates, key=lambda r: r.cost)
        candidates = [restarted_coarse(problem, c) if c is least else c for c in candidates]
    bar.update()
    best = None
    bar.set_postfix_str("covariances")
    for c in sorted(candidates, key=lambda r: r.cost):  # covariances for the best only
        try:
            if c.values is None:  # the best's covariances failed: this one is solved again
                c = solve(problem, bank.t, bank.x[:, c.hypothesis], c.hypothesis, covariance=False)
            best = with_covariance(problem, c)
            break
        except ValueError:
            failed.append(c.hypothesis)
    bar.update()
    bar.close()
    if best is None:
        raise ValueError(f"the smoother could not solve the graph from any of hypotheses {order}")
    candidates = [best if c.hypothesis == best.hypothesis else c for c in candidates]
    ambiguous = best.regularised or heading_undetermined(best.P) or any(
        c is not best and rivals(best.cost, c.cost, math.hypot(*(c.x[-1, :2] - best.x[-1, :2])), final_sigma(best.P),
                                 settings)
        for c in candidates)
    return Choice(best, tuple(candidates), ambiguous, tuple(failed))


