"""Noise levels from the log itself (--auto-noise): the odometry sigmas chosen by how well the
graph predicts ranges it was not given, sigma_rho by how far off those predictions are.

Users of real logs rarely know sigma_rho or their odometry's noise. The smoother's answer depends
on the ratios of its sigmas, not on their scale, so the ratios are chosen first: blocks of ranges
(HELD_BLOCK seconds each, every fourth; two such folds) are left out, the graph solved without
them, and sigma_v and sigma_omega (against the given sigma_rho) moved by factors of 2 while that
predicts the left-out ranges better (median absolute error) by over IMPROVE. Then sigma_rho is the
left-out errors' robust spread (1.4826 times their median absolute value), an odometry sigma the
search moved keeps its ratio to it, one it did not move is kept as given.

Variance components from the residuals (each group's whitened residuals matched to its
redundancy) were used before: on MR.CLAM, whose range errors are correlated over seconds, they
let a loose odometry absorb those errors and found sigma_rho = 0.01-0.04 m where the errors
against Vicon spread 0.1 m (docs/real-data.md). A left-out block is longer than that correlation,
so its errors cannot be absorbed by a trajectory that never saw them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import gtsam
import numpy as np

from relloc.filter.mhekf import run_mhekf
from relloc.io.log import RANGE
from relloc.settings import Settings
from relloc.smoother.graph import Chain, Problem
from relloc.smoother.solve import RESTART_TOLERANCE, choose, levenberg_marquardt

HELD_BLOCK = 20.0  # [s] ranges left out together (at most an eighth of the ranges' span)
FOLDS = (0, 2)  # of every four blocks, the one left out in each fold
IMPROVE = 0.02  # a move of the odometry sigmas is kept where the left-out error falls by more than this share
MOVES = 4  # at most this many factors of 2 from the given odometry sigmas, either way (beyond, on MR.CLAM 1-5,
# the search followed the criterion's noise to sigma_v = 0.001 m/s)
MIN_HELD = 30  # left-out ranges fewer than this say too little to choose by
ROUNDS = 4  # searches at most, each at the last one's sigma_rho
SCALE_TOLERANCE = 0.05  # a round that moves no odometry sigma and sigma_rho by less than this share is the last


@dataclass(frozen=True)
class NoiseTrial:
    """One trial of the odometry sigmas against a sigma_rho: the left-out ranges' median absolute
    error at it, and whether the search moved there."""

    sigma_rho: float
    sigma_v: float
    sigma_omega: float
    held_out_error: float
    kept: bool


@dataclass(frozen=True)
class NoiseEstimate:
    settings: Settings  # the input settings with sigma_rho, sigma_v, sigma_omega replaced
    trials: list  # NoiseTrial, in the order tried
    held_out: int  # ranges left out over the folds
    scale: float  # sigma_rho estimated over sigma_rho given

    def to_json(self) -> dict:
        s = self.settings
        return {"sigma_rho": s.sigma_rho, "sigma_v": s.sigma_v, "sigma_omega": s.sigma_omega,
                "held_out": self.held_out, "scale": self.scale, "trials": [asdict(r) for r in self.trials]}


def held_out_folds(range_t: np.ndarray) -> list[np.ndarray]:
    """The range rows (of the ranges at times `range_t`, in order) each fold leaves out: every
    fourth block of their span; an error where they are under MIN_HELD in all."""
    t = np.asarray(range_t, float)
    block = min(HELD_BLOCK, float(t[-1] - t[0]) / 8.0) if len(t) > 1 else 0.0
    folds = []
    if block > 0:
        blocks = np.floor((t - t[0]) / block).astype(np.int64)
        folds = [np.flatnonzero(blocks % 4 == f) for f in FOLDS]
    held = sum(len(f) for f in folds)
    if held < MIN_HELD:
        raise ValueError(f"too few ranges to estimate the noise from the log ({held} to leave out, "
                         f"{MIN_HELD} needed)")
    return folds


def _without(chain: Chain, held: np.ndarray) -> gtsam.NonlinearFactorGraph:
    """The chain's graph less the range factors of rows `held`."""
    skip = {id(chain.range_factors[i]) for i in held}
    graph = gtsam.NonlinearFactorGraph()
    for factors in chain.steps:
        for f in factors:
            if id(f) not in skip:
                graph.add(f)
    return graph


def predicted_errors(chain: Chain, values, rows: np.ndarray) -> np.ndarray:
    """Measured less predicted range at each of the rows, from `values`."""
    out = np.empty(len(rows))
    for n, i in enumerate(rows):
        k = chain.index[chain.range_t[i]]
        a, b = (values.atPose2(chain.key(int(j), k)).translation() for j in chain.range_ends[i])
        out[n] = chain.range_r[i] - np.hypot(*(a - b))
    return out


def held_out_error(chain: Chain, values, folds: list[np.ndarray]) -> tuple[np.ndarray, object]:
    """Each left-out range's error predicted by the graph solved without its fold (from the whole
    graph's optimum), and that optimum: (errors, values)."""
    values, _ = levenberg_marquardt(chain.graph, values, chain.ordering, RESTART_TOLERANCE)
    errors = []
    for held in folds:
        without, _ = levenberg_marquardt(_without(chain, held), values, chain.ordering, RESTART_TOLERANCE)
        errors.append(predicted_errors(chain, without, held))
    return np.concatenate(errors), values


def estimate_noise(log, settings: Settings = Settings(), progress: bool | None = False) -> NoiseEstimate:
    """The pair's noise levels from its log: the MHEKF and the smoother's choice with `settings`,
    then validated() from that optimum."""
    held_out_folds(log.t[log.kind == RANGE])  # enough ranges, before the work
    bank = run_mhekf(log, settings, progress)
    values = choose(log, bank, settings, progress=progress).best.values
    return validated(lambda s: Problem(log, s), values, settings)


def _search(build, values, settings: Settings, folds) -> tuple:
    """sigma_v and sigma_omega moved by factors of 2 (against settings.sigma_rho) while the left-out
    ranges are predicted better by over IMPROVE: (moves, median absolute error there, the optimum
    there, the trials)."""
    def sigmas(moves: tuple[int, int]) -> Settings:
        return settings.replace(sigma_v=settings.sigma_v * 2.0 ** moves[0],
                                sigma_omega=settings.sigma_omega * 2.0 ** moves[1])

    tried = {}  # moves -> (median absolute error, the optimum or None once not needed), in the order tried

    def trial(moves: tuple[int, int], start):
        if moves not in tried:
            errors, solved = held_out_error(build(sigmas(moves)), start, folds)
            tried[moves] = (float(np.median(np.abs(errors))), solved)
        return tried[moves]

    at = (0, 0)
    best, kept = trial(at, values), {at}
    moved = True
    while moved:  # one factor of 2 at a time, sigma_v then sigma_omega, while it improves
        moved = False
        for axis in (0, 1):
            for step in (1, -1):
                while abs(at[axis] + step) <= MOVES:
                    nxt = (at[0] + step, at[1]) if axis == 0 else (at[0], at[1] + step)
                    got = trial(nxt, best[1])
                    if got[0] >= best[0] * (1.0 - IMPROVE):
                        tried[nxt] = (got[0], None)  # not kept: its optimum is not needed again
                        break
                    at, best, moved = nxt, got, True
                    kept.add(at)
    trials = [NoiseTrial(settings.sigma_rho, sigmas(m).sigma_v, sigmas(m).sigma_omega, r[0], m in kept)
              for m, r in tried.items()]
    return at, best[0], best[1], trials


def validated(build, values, settings: Settings) -> NoiseEstimate:
    """The noise levels from an optimum `values` of the graph `build(settings)` (a Chain: the pair's
    Problem or a fleet's; its keys do not change with its noise): rounds of _search, each followed
    by sigma_rho set to the left-out errors' robust spread, until a round moves nothing and
    changes sigma_rho by under SCALE_TOLERANCE (at most ROUNDS)."""
    folds = held_out_folds(build(settings).range_t)
    held = sum(len(f) for f in folds)
    s, trials, scale = settings, [], 1.0
    for _ in range(ROUNDS):
        at, error, values, tried = _search(build, values, s, folds)
        trials += tried
        k = 1.4826 * error / s.sigma_rho  # the left-out errors' robust spread over sigma_rho
        # an odometry sigma the search moved keeps its ratio to sigma_rho; one it did not move (no
        # factor of 2 predicted better) is kept as it was: the next round checks it at the new sigma_rho
        s = s.replace(sigma_rho=s.sigma_rho * k, sigma_v=s.sigma_v * 2.0 ** at[0] * (k if at[0] else 1.0),
                      sigma_omega=s.sigma_omega * 2.0 ** at[1] * (k if at[1] else 1.0))
        scale *= k
        if at == (0, 0) and abs(k - 1.0) < SCALE_TOLERANCE:
            break
    return NoiseEstimate(s, trials, held, scale)
