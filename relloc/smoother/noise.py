"""Noise levels from the log itself (--auto-noise): sigma_rho from how far off the graph's
predictions of ranges it was not given are.

Users of real logs rarely know sigma_rho. Blocks of ranges (HELD_BLOCK seconds each, every fourth;
two such folds) are left out, the graph solved without them from its optimum, and sigma_rho set to
the left-out errors' robust spread (1.4826 times their median absolute value); in rounds, each at
the last round's sigma_rho, until it changes by under TOLERANCE. A left-out block is longer than
the range errors' correlation on MR.CLAM (seconds), so a trajectory that never saw its ranges
cannot absorb their errors, where the variance components from the residuals used before (each
group's whitened residuals matched to its redundancy) let a loose odometry absorb them: they found
sigma_rho = 0.01-0.04 m there, where the errors against Vicon spread 0.1 m (docs/real-data.md).

The odometry sigmas are kept as given. Choosing them by the same prediction was tried: the left-out
solves of a loose odometry converge slowly (20-55 s each on an MR.CLAM pair, against 1-2 s), and
stopped early they fit the left-out ranges from the optimum that saw them, which made ever looser
odometry look better; converged, and by variance components of the odometry alone, MR.CLAM's
ranges do not tell its turn-rate noise (docs/smoother.md, "Noise from the log").

`relloc process` runs this by default when given no settings (cli._auto_noise).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass

import gtsam
import numpy as np

from relloc.filter.arrival import on_time
from relloc.filter.mhekf import run_mhekf
from relloc.io.log import RANGE
from relloc.progress import bar as progress_bar
from relloc.settings import CEILING, SIGMA_FLOOR, Settings
from relloc.smoother.graph import ESTIMATE_STEP, Chain, Problem
from relloc.smoother.solve import choose, levenberg_marquardt

HELD_BLOCK = 20.0  # [s] ranges left out together (at most an eighth of the ranges' span)
FOLDS = (0, 2)  # of every four blocks, the one left out in each fold
MIN_HELD = 30  # left-out ranges fewer than this say too little to estimate from
ROUNDS = 6  # at most
TOLERANCE = 0.02  # a round that changes sigma_rho by less than this share is the last
SOLVE_TOLERANCE = 1e-5  # the left-out solves' relative cost decrease (stopped earlier, they keep what they left out)


@dataclass(frozen=True)
class NoiseRound:
    """One round: sigma_rho as it was, the left-out ranges' median absolute error there [m], and
    the round's wall time [s]."""

    sigma_rho: float
    held_out_error: float
    seconds: float


@dataclass(frozen=True)
class NoiseEstimate:
    settings: Settings  # the input settings with sigma_rho replaced
    rounds: list  # NoiseRound, in order
    held_out: int  # ranges left out over the folds
    converged: bool = True  # the last round changed sigma_rho by under TOLERANCE (else ROUNDS ran out: warned)

    def to_json(self) -> dict:
        s = self.settings
        return {"sigma_rho": s.sigma_rho, "sigma_v": s.sigma_v, "sigma_omega": s.sigma_omega,
                "held_out": self.held_out, "converged": self.converged, "rounds": [asdict(r) for r in self.rounds]}


def held_out_folds(range_t: np.ndarray) -> list[np.ndarray]:
    """The range rows (of the ranges at times `range_t`, in order) each fold leaves out: every
    fourth block of their span; an error where they are under MIN_HELD in all, or where a fold
    leaves out some, but under half as many within HELD_BLOCK of a range it keeps: the others are
    predicted by dead reckoning across a gap, their errors its drift (a review's log of two bursts
    of ranges 280 s apart, each left out whole by its fold: sigma_rho 1.67 m for 0.1; on MR.CLAM's
    pairs 36-189 a fold). A fold with many such beside enough near ones passes, and its estimate is
    too high (a review's: ranges only in 0-60, 200-220 and 280-300 s, 0.244 m for 0.102)."""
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
    for f in folds:
        if len(f) and (near := int(np.count_nonzero(_near_kept(t, f, HELD_BLOCK)))) < MIN_HELD // 2:
            raise ValueError(f"the ranges are too far apart to estimate the noise from the log: of {len(f)} "
                             f"ranges it leaves out together (every fourth {block:.3g} s, in turn), {near} lie "
                             f"within {HELD_BLOCK:g} s of a range it keeps ({MIN_HELD // 2} needed)")
    return folds


def _near_kept(t: np.ndarray, held: np.ndarray, span: float) -> np.ndarray:
    """For each row of `held` (rows of the sorted times `t`), whether a row not held lies within `span` of it."""
    kept = np.delete(t, held)
    if not len(kept):
        return np.zeros(len(held), bool)
    after = np.searchsorted(kept, t[held])
    before = np.abs(t[held] - kept[np.maximum(after - 1, 0)])
    later = np.abs(kept[np.minimum(after, len(kept) - 1)] - t[held])
    return np.minimum(before, later) <= span


def unestimable(range_t: np.ndarray) -> str | None:
    """Why ranges at times `range_t` leave out too little to estimate the noise from (held_out_folds),
    None where they do not."""
    try:
        held_out_folds(range_t)
    except ValueError as e:
        return str(e)
    return None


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
    return np.array([-chain.range_factors[i].unwhitenedError(values)[0] for i in rows])


def held_out_error(chain: Chain, values, folds: list[np.ndarray]) -> tuple[np.ndarray, object]:
    """Each left-out range's error predicted by the graph solved without its fold (from the whole
    graph's optimum), and that optimum: (errors, values)."""
    values, _ = levenberg_marquardt(chain.graph, values, chain.ordering, SOLVE_TOLERANCE)
    errors = []
    for held in folds:
        without, _ = levenberg_marquardt(_without(chain, held), values, chain.ordering, SOLVE_TOLERANCE)
        errors.append(predicted_errors(chain, without, held))
    return np.concatenate(errors), values


def estimate_noise(log, settings: Settings = Settings(), progress: bool | None = False, rule: str = "chi") -> NoiseEstimate:
    """The pair's noise levels from its log: the MHEKF and the smoother's choice with `settings`
    (its candidates by `rule`), then validated() from that optimum, both on the graph of ESTIMATE_STEP."""
    held_out_folds(log.t[log.kind == RANGE])  # enough ranges, before the work
    log = on_time(log)  # offline: every message at its time (the smoother's starts, filter.mhekf.offline_bank)
    bank = run_mhekf(log, settings, progress)
    values = choose(log, bank, settings, Problem(log, settings, grid_step=ESTIMATE_STEP), rule, progress).best.values
    return validated(lambda s: Problem(log, s, grid_step=ESTIMATE_STEP), values, settings, progress)


def validated(build, values, settings: Settings, progress: bool | None = False) -> NoiseEstimate:
    """sigma_rho from an optimum `values` of the graph `build(settings)` (a Chain: the pair's Problem
    or a fleet's; its keys do not change with its noise): rounds of the left-out ranges' robust
    spread, each from the last round's optimum. progress: a bar of the rounds on stderr."""
    chain = build(settings)
    folds = held_out_folds(chain.range_t)
    s, rounds, done = settings, [], False
    bar = progress_bar(ROUNDS, "round", "noise from the log", progress)
    for _ in range(ROUNDS):
        begin = time.perf_counter()
        errors, values = held_out_error(chain, values, folds)
        rounds.append(NoiseRound(s.sigma_rho, float(np.median(np.abs(errors))), time.perf_counter() - begin))
        sigma = min(max(1.4826 * rounds[-1].held_out_error, SIGMA_FLOOR), CEILING)  # a sigma Settings holds
        done = abs(sigma / s.sigma_rho - 1.0) < TOLERANCE
        s = s.replace(sigma_rho=sigma)
        bar.update()
        bar.set_postfix(sigma_rho=f"{sigma:.4g} m")
        if done:
            break
        chain = build(s)
    bar.close()
    if not done:
        warnings.warn(f"the noise estimate did not settle in {ROUNDS} rounds (sigma_rho "
                      f"{' -> '.join(f'{r.sigma_rho:.4g}' for r in rounds)} -> {s.sigma_rho:.4g} m): its last is "
                      "used; gross outliers among the ranges, or a log that does not determine it", stacklevel=2)
    return NoiseEstimate(s, rounds, sum(len(f) for f in folds), done)
