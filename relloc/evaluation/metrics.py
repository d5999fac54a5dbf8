"""Accuracy and consistency measures of an estimate against the truth."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from relloc.filter import polar
from relloc.geometry import wrap
from relloc.io.log import Truth
from relloc.settings import RULES

BLIND_S = 10.0  # an estimate further than this from the nearest range is "blind": odometry alone holds it


def errors(t, x, truth: Truth) -> np.ndarray:
    """Estimate minus truth at times t, heading wrapped: (T, 3)."""
    e = np.asarray(x, dtype=float) - truth.at(t)
    e[..., 2] = wrap(e[..., 2])
    return e


def position_error(t, x, truth: Truth) -> np.ndarray:
    e = errors(t, x, truth)
    return np.hypot(e[..., 0], e[..., 1])


def rmse(e: np.ndarray) -> tuple[float, float]:
    """(position RMSE [m], heading RMSE [rad]) of an error array (T, 3)."""
    return (float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))), float(np.sqrt(np.mean(e[:, 2] ** 2))))


def rms_sigmas(P: np.ndarray) -> tuple[float, float]:
    """(position [m], heading [rad]) RMS standard deviations of covariances P (T, 3, 3): what an
    RMSE is compared with (a bound's or an estimate's own)."""
    P = np.asarray(P, dtype=float)
    return float(np.sqrt(np.mean(P[:, 0, 0] + P[:, 1, 1]))), float(np.sqrt(np.mean(P[:, 2, 2])))


def pooled_over_bound(rmse, bound) -> float:
    """sqrt(sum of squared RMSEs / sum of squared bound RMSs) over the (RMSE, bound) pairs where both
    are finite (a bound is inf where the graph at the truth cannot be solved): 1 for an efficient
    estimator (a mean of per-vehicle ratios sits near E|z| = 0.8, a run's error being a few slow
    modes); NaN where no pair is finite."""
    rmse, bound = np.asarray(rmse, dtype=float), np.asarray(bound, dtype=float)
    use = np.isfinite(rmse) & np.isfinite(bound)
    if not use.any() or np.sum(bound[use] ** 2) <= 0:
        return math.nan
    return float(np.sqrt(np.sum(rmse[use] ** 2) / np.sum(bound[use] ** 2)))


def rmse_over_time(e: np.ndarray) -> np.ndarray:
    """Position and heading RMSE at each time over runs: errors (runs, T, 3) -> (T, 2)."""
    e = np.asarray(e, dtype=float)
    return np.stack([np.sqrt(np.mean(e[..., 0] ** 2 + e[..., 1] ** 2, axis=0)), np.sqrt(np.mean(e[..., 2] ** 2, axis=0))], axis=-1)


def seconds_from(events, t) -> np.ndarray:
    """Each time's distance [s] to the nearest of the sorted `events` (inf when there are none)."""
    events, t = np.asarray(events, dtype=float), np.asarray(t, dtype=float)
    if not events.size:
        return np.full(t.shape, np.inf)
    j = np.searchsorted(events, t)
    before = np.abs(t - events[np.maximum(j - 1, 0)])
    after = np.abs(events[np.minimum(j, events.size - 1)] - t)
    return np.minimum(before, after)


def blind_at(range_times, t) -> np.ndarray:
    """Which of the times `t` are blind: further than BLIND_S from every one of the sorted range times."""
    return seconds_from(range_times, t) > BLIND_S


def blind_stretches(range_times, start: float, end: float) -> np.ndarray:
    """(n, 2) the stretches of [start, end] further than BLIND_S from every one of the sorted range
    times (blind_at's times, as spans): all of it where there are none."""
    r = np.asarray(range_times, dtype=float)
    if not r.size:
        return np.array([[start, end]]) if end > start else np.empty((0, 2))
    edges = np.concatenate([[start - BLIND_S], r, [end + BLIND_S]])  # the log's ends as ranges beyond them
    a, b = edges[:-1] + BLIND_S, edges[1:] - BLIND_S
    keep = b > a
    return np.stack([np.maximum(a[keep], start), np.minimum(b[keep], end)], axis=1).reshape(-1, 2)


def nees(e: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared e^T P^-1 e at each time."""
    return np.einsum("...i,...i->...", e, np.linalg.solve(P, e[..., None])[..., 0])


def polar_nees(x, e, P) -> np.ndarray:
    """NEES in range, bearing and heading at each time: the error e (T, 3) of an estimate x (T, 3)
    (metrics.errors) and its covariance P (T, 3, 3), mapped to the relative polar coordinates by
    their Jacobian at x (relloc.filter.polar).

    A range-only posterior is curved along the range circle; a Gaussian in Cartesian coordinates
    is over-confident across that curve where the bearing is uncertain, one in range and bearing
    is not. This says whether the size of P is right where its Cartesian shape cannot be."""
    J = polar.jacobian(x)
    return nees(polar.error(x, e), J @ np.asarray(P) @ J.transpose(0, 2, 1))


def chi2_quantile(p: float, dof: float) -> float:
    """Chi-square quantile by the Wilson-Hilferty approximation (well under 1 % off for dof >= 10)."""
    z = _normal_quantile(p)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3


def _normal_quantile(p: float) -> float:
    """Inverse standard normal CDF by bisection on math.erf (exact to 1e-12)."""
    lo, hi = -12.0, 12.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 0.5 * (1.0 + math.erf(mid / math.sqrt(2.0))) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def nees_band(runs: int, dim: int = 3, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the NEES averaged over `runs` independent runs of a `dim`-state filter."""
    tail = 0.5 * (1.0 - confidence)
    dof = runs * dim
    return chi2_quantile(tail, dof) / runs, chi2_quantile(1.0 - tail, dof) / runs


def share_interval(share: float, runs: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a share measured over `runs` independent runs: where the true rate
    lies at that confidence, so a documented share outside it means the estimator has changed."""
    z = _normal_quantile(0.5 + 0.5 * confidence)
    centre = (share + z * z / (2 * runs)) / (1 + z * z / runs)
    half = z / (1 + z * z / runs) * math.sqrt(share * (1 - share) / runs + z * z / (4 * runs * runs))
    return centre - half, centre + half


@dataclass(frozen=True)
class Accuracy:
    """An estimate scored against the truth, where the truth covers it (a motion-capture record
    may end early). The position RMSE is also split into the estimates within BLIND_S of a range
    (before or after: one partition of the log's time for every estimate) and the blind ones,
    with their share; None where a part is empty, or where no covariance or range times were given."""

    position_rmse: float  # [m]
    heading_rmse: float  # [rad]
    final_position_error: float  # [m]
    median_position_error: float  # [m]
    position_rmse_seen: float | None
    position_rmse_blind: float | None
    blind_share: float | None
    mean_nees: float | None  # over time, in x, y and heading
    mean_polar_nees: float | None  # the same in range, bearing and heading

    def to_json(self) -> dict:
        return asdict(self)


def score(t, x, P, truth: Truth, range_times=None) -> Accuracy:
    """An estimate (t, x, P; P may be None) against the truth: see Accuracy."""
    inside = truth.check_covers(t).covers(t)  # the commands check it before the work
    t, x = np.asarray(t)[inside], np.asarray(x)[inside]
    e = errors(t, x, truth)
    pos, hdg = rmse(e)
    distance = np.hypot(e[:, 0], e[:, 1])
    seen = blind = share = None
    if range_times is not None:
        far = blind_at(range_times, t)
        seen, blind = (rmse(e[rows])[0] if rows.any() else None for rows in (~far, far))
        share = float(np.mean(far))
    consistency = (None, None)
    if P is not None:
        P = np.asarray(P)[inside]
        consistency = float(np.mean(nees(e, P))), float(np.mean(polar_nees(x, e, P)))
    return Accuracy(pos, hdg, float(distance[-1]), float(np.median(distance)), seen, blind, share, *consistency)


@dataclass(frozen=True)
class RuleSummary:
    """One selection rule's answer of a bank run (what relloc filter prints), scored with truth."""

    rule: str
    hypothesis: int
    chi_acceptance: float  # the winner's share of ranges with a small residual
    final: np.ndarray  # [px, py, dpsi] at the end
    accuracy: Accuracy | None = None


def rule_summaries(bank, truth: Truth | None = None) -> list[RuleSummary]:
    """Each selection rule's winner of a bank run (relloc.filter.bank.BankResult), with its errors
    where there is a truth."""
    out = []
    for rule in RULES:
        k = bank.winner(rule)
        accuracy = None
        if truth is not None:
            t, x, _ = bank.estimate(rule)
            accuracy = score(t, x, None, truth)
        out.append(RuleSummary(rule, k, float(bank.chi[-1, k] / max(bank.n_ranges[-1], 1)), bank.x[-1, k], accuracy))
    return out
