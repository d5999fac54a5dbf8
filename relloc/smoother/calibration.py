"""Calibration from the log (--calibrate): each vehicle's speed scale, turn-rate scale and turn bias,
a range bias and the odometry's time offset, estimated with the trajectories, each kept only where
the log determines it.

The parameters change the odometry factors' measurements (the log re-integrated: graph.calibrated)
or the ranges, which GTSAM's Python factors cannot take as variables; so they are found by
Gauss-Newton on the graph's cost minimised over the trajectories (variable projection): at the
optimum, the residuals' change with each parameter (the graph rebuilt with its step), less what the
trajectories' move absorbs (the projection off the graph's Jacobian, one factorisation per round),
is the parameter's column of the projected Jacobian. Its normal matrix, with a prior of plausible
sizes (PRIOR), gives the step and the parameters' covariance. A parameter is determined where its
posterior standard deviation is under DETERMINED of its prior's; the others stay nominal (reported,
off). Rounds, each from the last optimum, until no step exceeds STOP of its standard deviation. The
calibration is kept only if the rounds converge and it lowers the cost by more than fitting noise
would with as many parameters (the likelihood-ratio test at 1 %): on the paper's simulated case,
which has nothing to calibrate, every parameter looked determined (the scales 5-6 % off at 3-4 %
sigmas) while the rounds walked for all six along a nearly flat direction, the cost falling by 5,
and moved the answer from 2.9 to 37 m RMSE; on MR.CLAM pair 2-3 with its measured settings they
walked to speed scales of 1.13 and 1.17 and a range bias of -0.44 m (the cost falling by 15.7, RMSE
1.22 to 1.57 m).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from relloc.progress import bar as progress_bar
from relloc.smoother.graph import EACH, ESTIMATE_STEP, SHARED, Chain, nominal
from relloc.smoother.solve import optimise

PRIOR = {"speed_scale": 0.1, "turn_scale": 0.1, "turn_bias": 0.01, "range_bias": 0.5, "time_offset": 0.5}
# finite-difference steps: the optimum's Gauss-Newton move is accurate at these (a 10 ms time offset
# already bends it: its cost off by 15 %)
STEP = {"speed_scale": 1e-3, "turn_scale": 1e-3, "turn_bias": 1e-4, "range_bias": 1e-3, "time_offset": 1e-3}
DETERMINED = 0.5  # a parameter is estimated where the log narrows its prior's sigma at least this much
STOP = 0.25  # the last round: no step larger than this share of its standard deviation
ROUNDS = 6  # at most
Z_LEVEL = 2.3263  # the likelihood-ratio test's level: 1 % (the standard normal's 0.99 quantile)
HALVINGS = 3  # of a step that raises the cost, before the rounds stop


@dataclass(frozen=True)
class CalibrationEstimate:
    """The parameters (graph.nominal's layout), their standard deviations, which were estimated,
    and each round's graph cost and wall time."""

    names: tuple  # vehicle ids, in member order
    theta: np.ndarray
    sigma: np.ndarray  # posterior standard deviations (of the last round where estimated, else of the first)
    on: np.ndarray  # bool: determined by the log, so estimated
    costs: list  # graph cost at nominal, then after each round
    seconds: list  # each round's
    kept: bool = False  # the rounds converged and the cost fell by more than `needed`: theta is applied
    converged: bool = False  # the last round's step was under STOP of its standard deviations
    needed: float = 0.0  # the fall that fitting noise with as many parameters exceeds at 1 %

    @property
    def fall(self) -> float:
        """The graph cost's fall, less the prior's share at theta."""
        return self.costs[0] - self.costs[-1] - _prior_cost(self.theta, _priors(len(self.names)))

    def to_json(self) -> dict:
        def entry(i, kind):
            return {"value": float(self.theta[i]), "sigma": float(self.sigma[i]), "on": bool(self.on[i]),
                    "prior_sigma": PRIOR[kind]}
        out = {"vehicles": {name: {kind: entry(3 * j + e, kind) for e, kind in enumerate(EACH)}
                            for j, name in enumerate(self.names)}}
        m = len(self.names)
        out.update({kind: entry(3 * m + e, kind) for e, kind in enumerate(SHARED)})
        out["costs"], out["seconds"] = list(self.costs), list(self.seconds)
        out.update(kept=self.kept, converged=self.converged, cost_fall=self.fall, needed=self.needed)
        return out

    def line(self, scales: tuple[float, float] = (1.0, 1.0)) -> str:
        """What was estimated, in a line; `scales`: the settings' speed_scale and turn_scale, which
        the vehicles' scales multiply."""
        labels = [f"vehicle {name} {kind}" for name in self.names for kind in EACH] + list(SHARED)
        on = [f"{k} {v:.4g} ± {s:.2g}" for k, v, s, o in zip(labels, self.theta, self.sigma, self.on) if o]
        off = [k for k, o in zip(labels, self.on) if not o]
        if not on:
            return "calibration: nothing determined by the log (left nominal)"
        verdict = ("kept: smoother.csv is calibrated (the filter's answer is not)" if self.kept else
                   f"NOT kept (left nominal): not converged in {ROUNDS} rounds (a direction the log leaves flat)"
                   if not self.converged else f"NOT kept (left nominal): it lowers the cost by {self.fall:.2f} (its "
                   f"priors' share taken off), where fitting pure noise with {len(on)} parameters lowers it by "
                   f"{self.needed:.2f} one time in a hundred")
        base = (f" (the scales on top of the settings' speed_scale {scales[0]:g} and turn_scale {scales[1]:g})"
                if tuple(scales) != (1.0, 1.0) else "")
        return (f"calibration: {', '.join(on)}{base}" + (f"; not determined (left nominal): {', '.join(off)}" if off else "")
                + f"; graph cost {self.costs[0]:.2f} -> {self.costs[-1]:.2f} in {len(self.seconds)} rounds "
                f"({sum(self.seconds):.1f} s), {verdict}")


def kinds(m: int) -> list[str]:
    """Each parameter's kind, in nominal(m)'s layout."""
    return list(EACH) * m + list(SHARED)


def _priors(m: int) -> np.ndarray:
    """Each parameter's prior standard deviation, in nominal(m)'s layout."""
    return np.array([PRIOR[k] for k in kinds(m)])


def residuals(chain: Chain, values, root_weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Every factor's whitened residual at `values`, stacked in graph order, the ranges' times the
    square root of their robust kernel's weight (`root_weights`, or the kernel's at these values:
    iteratively reweighted least squares); and those root weights."""
    ranges = {id(f) for f in chain.range_factors}
    sigma, out, rows = chain.settings.sigma_rho, [], []
    for factor in (f for step in chain.steps for f in step):
        if id(factor) in ranges:
            rows.append(len(out))
            out.append(factor.unwhitenedError(values) / sigma)
        else:
            out.append(factor.whitenedError(values))
    if root_weights is None:
        noise = chain.range_factors[0].noiseModel() if chain.range_factors else None
        robust = noise.robust() if isinstance(noise, gtsam.noiseModel.Robust) else None
        root_weights = np.array([np.sqrt(robust.weight(float(out[i][0]))) if robust else 1.0 for i in rows])
    for i, w in zip(rows, root_weights):
        out[i] = out[i] * w
    return np.concatenate(out), root_weights


def chance_fall(p: int) -> float:
    """The cost fall (half a chi-square) that fitting noise with p parameters exceeds with
    probability 1 % (Wilson-Hilferty's approximation of the quantile)."""
    if p < 1:
        return 0.0
    a = 2.0 / (9.0 * p)
    return 0.5 * p * (1.0 - a + Z_LEVEL * np.sqrt(a)) ** 3


def _prior_cost(theta, prior) -> float:
    """The prior's share of the cost (GTSAM's: half the squared whitened error)."""
    m = (len(theta) - len(SHARED)) // len(EACH)
    return 0.5 * float(np.sum(((theta - nominal(m)) / prior) ** 2))


class _Projection:
    """The residuals' projection off the trajectories' moves at `values`: a vector d of residual
    changes becomes (I - A A+) d, the part no move of the poses absorbs (A: the whitened Jacobian of
    the chain's core, Part; its rows first in `residuals`' order). The rows after the last range
    are their poses' dead reckoning alone, which absorbs any change: zero. One factorisation for
    every parameter's column (GTSAM's elimination, then its back-substitutions per column)."""

    def __init__(self, chain, values):
        graph, ordering = chain.core
        linear = graph.linearize(chain.core_values(values))
        for eliminate in (lambda: linear.eliminateSequential(ordering),  # Cholesky, then QR where that fails
                          lambda: linear.eliminateSequential(ordering, gtsam.EliminateQR)):
            try:
                self.bayes = eliminate()
                break
            except RuntimeError:  # GTSAM's indeterminate system
                continue
        else:
            raise ValueError("the graph is undetermined at this optimum")
        i, j, a = linear.sparseJacobian_()  # 1-based triplets of [A | b], columns by sorted key
        self.rows = sum(graph.at(f).dim() for f in range(graph.size()))  # a last row of zeros has no triplet
        self.keys = sorted(graph.keyVector())  # every one a Pose2: three columns each
        of_a = j <= 3 * len(self.keys)
        self.i, self.j, self.a = i[of_a].astype(np.int64) - 1, j[of_a].astype(np.int64) - 1, a[of_a]

    def __call__(self, d: np.ndarray) -> np.ndarray:
        out = np.zeros_like(d)
        head = d[:self.rows]
        g = np.bincount(self.j, self.a * head[self.i], minlength=3 * len(self.keys))  # A^T d
        gradient = gtsam.VectorValues()
        for n, key in enumerate(self.keys):
            gradient.insert(key, g[3 * n:3 * n + 3])
        # (A^T A)^-1 A^T d, by sorted key as the triplets' columns
        x = self.bayes.backSubstitute(self.bayes.backSubstituteTranspose(gradient)).vector()
        out[:self.rows] = head - np.bincount(self.i, self.a * x[self.j], minlength=self.rows)
        return out


def _projected_columns(build, chain, values, theta, free) -> tuple[np.ndarray, np.ndarray]:
    """The residuals at `values` and their derivatives along the optimum's move with each free
    parameter (columns in `free`'s order): each parameter's change of the residuals at `values`,
    projected off what the trajectories' move absorbs (_Projection)."""
    r0, roots = residuals(chain, values)
    project = _Projection(chain, values)
    columns = np.empty((len(r0), len(free)))
    for col, i in enumerate(free):
        step = STEP[kinds(len(chain.members))[i]]
        moved = theta.copy()
        moved[i] += step
        columns[:, col] = project((residuals(build(moved), values, roots)[0] - r0) / step)
    return r0, columns


def estimate_calibration(build, chain: Chain, values, progress: bool | None = False) -> tuple:
    """The calibration of the graph `build(theta)` (a Chain with calibration theta) from `chain`,
    that graph at its own calibration (relloc process: nominal), and its optimum `values`:
    (CalibrationEstimate, the calibrated chain, its optimum; `chain` and `values` where it is not
    kept). progress: a bar of the rounds on stderr."""
    names = chain.names
    m = len(names)
    theta, prior = np.array(chain.calibration, float), _priors(m)
    start = chain, values
    free = np.arange(len(theta))
    sigma, on, converged = prior.copy(), np.zeros(len(theta), bool), False
    costs, seconds = [float(chain.graph.error(values))], []
    if chain.dof < 1:  # nothing overdetermined (one range: the relative poses regularised): none determined
        return CalibrationEstimate(tuple(names), theta, sigma, on, costs, seconds, needed=0.0), *start
    bar = progress_bar(ROUNDS, "round", "calibration", progress)
    for round_ in range(ROUNDS):
        begin = time.perf_counter()
        try:
            r0, columns = _projected_columns(build, chain, values, theta, free)
        except ValueError:  # an undetermined graph: the rounds so far stand
            seconds.append(time.perf_counter() - begin)
            break
        normal = columns.T @ columns + np.diag(prior[free] ** -2.0)
        gradient = columns.T @ r0 + (theta - nominal(m))[free] / prior[free] ** 2
        cov = np.linalg.inv(normal)
        sd = np.sqrt(np.diag(cov))
        sigma[free] = sd
        keep = sd < DETERMINED * prior[free]  # which the log determines: those alone from here on
        on[free] = keep
        if not keep.any():  # none left: all nominal, as reported
            theta = nominal(m)
            seconds.append(time.perf_counter() - begin)
            bar.update()
            break
        if not keep.all():
            free = free[keep]
            if round_ > 0:  # one no longer determined at this optimum: back to nominal, the rest re-solved
                theta = np.where(on, theta, nominal(m))
                chain = build(theta)
                try:
                    values, _ = optimise(chain, values)
                except ValueError:
                    seconds.append(time.perf_counter() - begin)
                    break
                costs.append(float(chain.graph.error(values)))
                seconds.append(time.perf_counter() - begin)
                bar.update()
                continue
            cov = np.linalg.inv(normal[np.ix_(keep, keep)])
            gradient = gradient[keep]
        step = -cov @ gradient
        for _ in range(HALVINGS + 1):  # a step that raises the cost (with the prior's) is halved
            trial = theta.copy()
            trial[free] += step
            trial_chain = build(trial)
            try:
                trial_values, _ = optimise(trial_chain, values)
            except ValueError:
                cost = np.inf
            else:
                cost = float(trial_chain.graph.error(trial_values))
            if cost + _prior_cost(trial, prior) < costs[-1] + _prior_cost(theta, prior):
                break
            step = step / 2
        else:  # no step lowers the cost: at its least along the Gauss-Newton direction
            converged = round_ > 0
            seconds.append(time.perf_counter() - begin)
            bar.update()
            break
        theta, chain, values = trial, trial_chain, trial_values
        costs.append(cost)
        seconds.append(time.perf_counter() - begin)
        bar.update()
        bar.set_postfix(cost=f"{costs[-1]:.2f}")
        if np.max(np.abs(step) / np.sqrt(np.diag(cov))) < STOP:
            converged = True
            break
    bar.close()
    estimate = CalibrationEstimate(tuple(names), theta, sigma, on, costs, seconds, converged=converged,
                                   needed=chance_fall(int(on.sum())))
    if converged and estimate.fall > estimate.needed:
        return replace(estimate, kept=True), chain, values
    return estimate, *start


def calibrate_thinned(build, chain: Chain, values, progress: bool | None = False) -> tuple:
    """estimate_calibration on the graph thinned to ESTIMATE_STEP, `build(theta, grid_step)`, from
    `values` carried there and solved (where the thinned grid is at most half the full one: the
    ranges sparser than the odometry); where kept, the full graph `build(theta, 0)` then solved from
    its optimum carried back. The same returns as estimate_calibration's; the estimate's costs are
    the thinned graph's. On MR.CLAM pairs with no settings: the same decisions, theta within 0.2 of
    its sigmas, in 6-10 s against 13-65 s."""
    if not chain.thins(ESTIMATE_STEP):
        return estimate_calibration(lambda theta: build(theta, 0.0), chain, values, progress)
    thinned = build(chain.calibration, ESTIMATE_STEP)
    start, _ = optimise(thinned, thinned.carried(chain, values))
    estimate, there, optimum = estimate_calibration(lambda theta: build(theta, ESTIMATE_STEP), thinned, start,
                                                    progress)
    if not estimate.kept:
        return estimate, chain, values
    full = build(estimate.theta, 0.0)
    optimum, _ = optimise(full, full.carried(there, optimum))
    return estimate, full, optimum
