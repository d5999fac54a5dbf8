"""A bank of EKFs run over a log in one compiled event loop, and its record (BankResult)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from relloc import odometry
from relloc.filter import ekf
from relloc.filter import polar as polar_coordinates
from relloc.filter.arrival import as_received
from relloc.geometry import wrap
from relloc.io.log import RANGE, Log, check_log, record_times, write_estimates
from relloc.progress import bar as progress_bar
from relloc.settings import Settings, check_choice, rule_name
from relloc.workers import free_memory

# [nats] final log-likelihoods this close to the best's are not told apart by the filter (a ratio of
# e): with many ranges only neighbours of the best are (the paper case, seeds 0-4: none apart); with
# few, starts in other basins are (BankResult.unresolved)
LIKELIHOOD_TIE = 1.0
UNRESOLVED = 3  # more candidates at most from those (the smoother's choose)
ELSEWHERE = 11.345  # chi-square(3)'s 99 % quantile (exact; the filter does not import evaluation's): BankResult.elsewhere


@dataclass(frozen=True)
class BankResult:
    """Every hypothesis's trajectory, covariance and scores at the record times (io.log.record_times:
    vehicle-2 odom, and the last range's where it comes after them);
    the covariances of all of them, or of those in `kept` (see with_covariances)."""

    t: np.ndarray  # (T,)
    x: np.ndarray  # (T, N, 3)
    P_entries: np.ndarray  # (T, N or len(kept), 6): each covariance's distinct entries (ekf.ENTRIES)
    chi: np.ndarray  # (T, N) cumulative chi-count (int32)
    loglik: np.ndarray  # (T, N) cumulative range log-likelihood
    n_ranges: np.ndarray  # (T,) ranges used so far
    diverged: np.ndarray  # (N,) bool: marked diverged, never chosen
    diverged_at: np.ndarray  # (N,) time it was marked, NaN if never
    frozen: np.ndarray  # (N,) bool: numerically lost, held at its last finite values
    x0: np.ndarray  # (N, 3)
    P0: np.ndarray  # (N, 3, 3)
    t0: float
    rho0: float
    kept: np.ndarray | None = None  # the hypotheses whose covariances P_entries holds, in order; None: all

    @property
    def P(self) -> np.ndarray:
        """(T, N, 3, 3) every covariance, expanded on each call (see covariance for one hypothesis)."""
        if self.kept is not None:
            raise ValueError(f"only the covariances of hypotheses {self.kept.tolist()} were recorded")
        return ekf.expand(self.P_entries)

    def covariance(self, k: int, rows=slice(None)) -> np.ndarray:
        """(T, 3, 3) hypothesis k's covariances, or those at `rows` of the record times (an index: one)."""
        if self.kept is None:
            return ekf.expand(self.P_entries[rows, k])
        where = np.flatnonzero(self.kept == k)
        if where.size == 0:
            raise ValueError(f"hypothesis {k}'s covariances were not recorded (only {self.kept.tolist()}'s)")
        return ekf.expand(self.P_entries[rows, where[0]])

    def with_covariances(self, log: Log, settings: Settings, hypotheses) -> "BankResult":
        """This bank holding the covariances of `hypotheses` only, got by running them again (a
        hypothesis's run does not depend on its bank): a long log's record of every covariance is
        the largest thing a run holds (an hour at 50 Hz, 36 hypotheses: 0.31 GB)."""
        kept = np.array(sorted(set(int(k) for k in hypotheses)), dtype=np.int64)
        again = run_bank(log, self.x0[kept], self.P0[kept], settings)
        if not np.array_equal(again.x, self.x[:, kept]):
            raise RuntimeError("a hypothesis run again took another course: the bank is not deterministic")
        return replace(self, P_entries=again.P_entries, kept=kept)

    @property
    def n(self) -> int:
        return self.x0.shape[0]

    def ranking(self, rule: str = "chi") -> list[int]:
        """Hypotheses best first, diverged ones left out (unless all diverged): by chi-count
        (ties: likelihood), or by likelihood."""
        rule = rule_name(rule)
        alive = _or_all(~self.diverged)
        chi, ll = self.chi[-1], self.loglik[-1]
        if rule == "chi":
            order = np.lexsort((-ll, -chi))  # primary: chi descending, then loglik descending
        else:
            order = np.argsort(-ll, kind="stable")
        return [int(i) for i in order if alive[i]]

    def candidates(self, k: int, rule: str = "chi", apart: float = 0.0, tied: bool = False) -> list[int]:
        """The smoother's k starts: the best k - 1 by `rule`, and the best one whose start lies more
        than `apart` sigmas (Mahalanobis under P0) from all of theirs. Neighbouring guesses overlap
        by design and often lead to one optimum; the last candidate searches somewhere else. With
        `tied`, then those the scores cannot tell from them elsewhere (unresolved)."""
        ranking = self.ranking(rule)
        taken = ranking[: max(k - 1, 1)]
        for i in ranking[len(taken):]:
            if len(taken) == k:
                break
            if np.all(self._apart2(taken, [i]) > apart**2):
                taken.append(i)
        taken += [i for i in ranking if i not in taken][: k - len(taken)]  # none apart: the next
        return taken + self.unresolved(taken, apart) if tied else taken

    def unresolved(self, taken: list[int], apart: float, more: int = UNRESOLVED) -> list[int]:
        """Up to `more` hypotheses the scores cannot tell from the best (a final log-likelihood within
        LIKELIHOOD_TIE of the best one's not diverged) whose starts lie more than `apart` sigmas from
        every one of `taken` and those chosen before them, each the farthest. Where ranges are few the
        scores do not separate the basins: a review's log (16 ranges, a minute apart) had 22
        hypotheses within a nat of the best, the three candidates all in a basin costing 3.29 against
        the right one's 0.05, and the smoother gave it as sure (11.2 m, NEES 51)."""
        ll = np.where(np.isfinite(self.loglik[-1]), self.loglik[-1], -np.inf)
        alive = _or_all(~self.diverged)
        best = ll[alive].max()
        tied = np.array([i for i in np.flatnonzero(alive & (ll >= best - LIKELIHOOD_TIE)) if i not in taken], int)
        if not taken or not len(tied) or not np.isfinite(best):
            return []
        nearest = self._apart2(taken, tied).min(axis=1)  # each tied start's to the nearest chosen
        added = []
        while len(added) < more:
            far = int(np.argmax(nearest))
            if not nearest[far] > apart**2:
                break
            added.append(int(tied[far]))
            nearest = np.minimum(nearest, self._apart2([tied[far]], tied)[:, 0])
        return added

    def elsewhere(self, rule: str = "chi") -> np.ndarray:
        """The hypotheses at least as likely as `rule`'s winner at the end (a final log-likelihood
        finite and at most LIKELIHOOD_TIE below its, or above: under the chi-count rule a likelier
        one too), not diverged (but where all are), whose final estimate lies outside the 99 % region
        of a difference from the winner's (squared Mahalanobis distance under twice its covariance
        above ELSEWHERE; every one where that covariance is not positive definite): the ranges do not
        prefer the winner to them, and its covariance does not hold them (two vehicles standing
        still, the winner the truth's mirror image: 20 m off, NEES 45,334, nothing said)."""
        w = self.winner(rule)
        ll = self.loglik[-1]
        finite = np.isfinite(ll)
        floor = ll[w] - LIKELIHOOD_TIE if finite[w] else -np.inf
        tied = np.flatnonzero(_or_all(~self.diverged) & finite & (np.where(finite, ll, -np.inf) >= floor))
        tied = tied[tied != w]
        try:
            inverse = np.linalg.inv(np.linalg.cholesky(2.0 * self.covariance(w, -1)))  # the last alone
        except np.linalg.LinAlgError:  # not positive definite, or not finite: no region holds them
            return tied
        return tied[_mahalanobis2(self.x[-1, tied] - self.x[-1, w], inverse) > ELSEWHERE]

    def _apart2(self, to, of) -> np.ndarray:
        """(len(of), len(to)): the squared Mahalanobis distance under P0[i] of each start `to` from
        each start i of `of`, the heading's difference wrapped."""
        to, of = np.asarray(to, int), np.asarray(of, int)
        d = self.x0[to][None, :, :] - self.x0[of][:, None, :]
        d[..., 2] = wrap(d[..., 2])
        return np.einsum("oti,oij,otj->ot", d, np.linalg.pinv(self.P0[of]), d)

    def leaders(self, rule: str = "chi") -> np.ndarray:
        """(T,) the hypothesis `rule` ranks first at each record time, of those not marked diverged by
        then (all where none is left), ties as in ranking: what a running MHEKF shows at that time.
        filter.csv shows the winner at the end throughout; this is the online answer. The last row
        is the winner: a hypothesis marked after the last record time is out of the ranking too."""
        rule = rule_name(rule)
        alive = ~(self.diverged & (self.diverged_at <= self.t[:, None]))
        alive[-1] = ~self.diverged
        alive = _or_all(alive)
        ll = np.where(alive, self.loglik, -np.inf)
        if rule == "chi":
            chi = np.where(alive, self.chi, -1)  # a count is never negative
            ll = np.where(chi == chi.max(axis=1, keepdims=True), ll, -np.inf)
        return np.argmax(ll, axis=1)

    def leads_from(self, rule: str = "chi") -> float:
        """The record time from which `rule`'s winner at the end leads at every time (leaders)."""
        behind = np.flatnonzero(self.leaders(rule) != self.winner(rule))
        return float(self.t[behind[-1] + 1]) if len(behind) else float(self.t[0])

    def online(self, rule: str = "chi") -> tuple[np.ndarray, np.ndarray]:
        """(t, x (T,3)) the leading hypothesis's estimate at each time (leaders)."""
        return self.t, self.x[np.arange(len(self.t)), self.leaders(rule)]

    def winner(self, rule: str = "chi") -> int:
        """Index of the best hypothesis at the end by `rule` (see ranking)."""
        return self.ranking(rule)[0]

    def estimate(self, rule: str = "chi"):
        """(t, x (T,3), P (T,3,3)) of the winning hypothesis."""
        k = self.winner(rule)
        return self.t, self.x[:, k], self.covariance(k)

    def checked(self, rule: str = "chi"):
        """estimate(rule), an error where it is not finite (`relloc filter` wrote blank covariance
        cells for ranges of 1e-300 m), and a warning where every hypothesis diverged: the chosen
        one is then the least bad of them, no estimate."""
        answer = self.estimate(rule)
        check_finite("the filter", *answer)
        if self.n and self.diverged.all():
            warnings.warn(f"every one of the {self.n} hypotheses diverged (a recent mean NIS over diverge_nis): "
                          "filter.csv holds the least bad of them, no estimate; ranges or odometry in other units, "
                          "a sigma far too small, or messages out of time would do it", stacklevel=2)
        return answer

    def write_filter_csv(self, path, rule: str = "chi") -> None:
        t, x, P = self.estimate(rule)
        write_estimates(t, x, P, path)


def check_finite(who: str, t, x, P) -> None:
    """A numerical failure is an error, never an output holding NaN or inf."""
    bad = ~(np.isfinite(x).all(axis=1) & np.isfinite(P).all(axis=(1, 2)))
    if bad.any():
        raise ValueError(f"{who}'s estimate or covariance is not finite from t = {t[np.argmax(bad)]:g} s on "
                         f"({int(bad.sum())} of {len(t)} rows): a numerical failure")


def _mahalanobis2(d: np.ndarray, inverse: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of differences `d` (n, 3) in [px, py, dpsi], the heading's wrapped,
    under L L^T, `inverse` = L^-1 (its Cholesky factor's inverse; NaN differences: never inside)."""
    d = d.copy()
    d[:, 2] = wrap(d[:, 2])
    m2 = np.sum((d @ inverse.T) ** 2, axis=1)
    return np.where(np.isnan(m2), np.inf, m2)


def _or_all(alive: np.ndarray) -> np.ndarray:
    """The hypotheses a ranking may choose from, by the last axis: those alive, or all where none is."""
    return alive | ~alive.any(axis=-1, keepdims=True)


MAX_SUBSTEPS = 100_000  # per event: a longer gap is crossed in longer Euler steps (a row's clock off
# by days, t = 1e6 s in a log of seconds, would otherwise step the whole gap at the range rate, for an hour)


def _substep(log: Log, nn: int) -> float:
    """Euler step length Ts / NN, Ts the median interval between ranges."""
    tr = log.t[log.kind == RANGE]
    gaps = np.diff(tr)
    gaps = gaps[gaps > 0]
    ts = float(np.median(gaps)) if gaps.size else 0.1
    return ts / nn


def run_bank(log: Log, x0, P0, settings: Settings = Settings(), progress: bool | None = False,
             covariances: bool = True, label: str = "filter") -> BankResult:
    """Run a bank of EKFs over a log from its first range on, in time order, events at their own times.

    progress: a bar of the log's seconds done on stderr (None: only on a terminal), named label.
    covariances: record every hypothesis's covariances, or none (BankResult.with_covariances adds some).

    Late messages (Log.arrival) are met in order of arrival, taken or dropped by settings.late.
    A hypothesis is marked diverged (and never chosen) once its recent mean NIS exceeds
    settings.diverge_nis, i.e. it can no longer explain the ranges; it goes on being propagated.
    One whose state or covariance stops being finite, positive definite or within reason is
    also frozen: held at its last finite values and no longer propagated or scored.
    """
    check_log(log)
    log = odometry.calibrated(log, settings)
    if log.has_late:
        log = as_received(log, settings.late)
    polar = check_choice(settings, "coordinates") == "polar"
    x = np.array(x0, dtype=float, ndmin=2)
    p = np.array(P0, dtype=float, ndmin=3)
    if polar:
        J = polar_coordinates.jacobian(x)
        x, p = polar_coordinates.coordinates(x), J @ p @ J.transpose(0, 2, 1)
    p = ekf.entries(p)
    n = len(x)
    first = int(np.argmax(log.kind == RANGE))
    t0, rho0 = float(log.t[first]), float(log.range[first])
    idx = np.flatnonzero(log.t >= t0)
    times, group = np.unique(log.t[idx], return_inverse=True)  # the events, grouped by time
    rec_times = record_times(log)
    inputs = _inputs(log, times, t0, settings)
    ranges = idx[log.kind[idx] == RANGE]
    range_start = np.searchsorted(group[log.kind[idx] == RANGE], np.arange(len(times) + 1))
    slots = np.full(len(times), -1, np.int64)
    slots[np.searchsorted(times, rec_times)] = np.arange(len(rec_times))
    T = len(rec_times)
    kept = np.arange(n if covariances else 0)
    check_memory(T, n, len(kept))
    xs, ps = np.empty((T, n, 3)), np.empty((T, len(kept), len(ekf.ENTRIES)))
    chis, lls, nr = np.empty((T, n), np.int32), np.empty((T, n)), np.empty(T, dtype=np.int64)
    chi, ll = np.zeros(n, np.int32), np.zeros(n)
    recent_nis = np.ones(n)  # exponentially weighted mean NIS over about diverge_window ranges
    diverged, frozen = np.zeros(n, bool), np.zeros(n, bool)
    diverged_at = np.full(n, np.nan)
    s = settings
    constants = (float(s.sigma_rho), float(s.alpha), bool(s.second_order), polar, float(s.c),
                 float(s.diverge_window), float(s.diverge_nis), 1e3 * max(rho0, 1.0))
    # the event loop's arguments, packed: the bank's state (changed in place), the events, the record
    state = (x, p, frozen, diverged, diverged_at, chi, ll, recent_nis)
    events = (times, *inputs, log.range[ranges], range_start, slots)
    record = (xs, ps, kept, chis, lls, nr)
    bar = progress_bar(round(float(times[-1]) - t0, 1), "s", label, progress)
    chunk = max(1, len(times) // 200)  # the bar moves in steps of half a percent
    used = 0
    for g in range(0, len(times), chunk):
        used = _run_groups(g, min(g + chunk, len(times)), used, state, events, record, constants)
        bar.update(round(float(times[min(g + chunk, len(times)) - 1]) - t0, 1) - bar.n)
    bar.close()
    if polar:
        xs, ps = _cartesian(xs, ps, kept)
    return BankResult(rec_times, xs, ps, chis, lls, nr, diverged, diverged_at, frozen,
                      np.array(x0, dtype=float, ndmin=2), np.array(P0, dtype=float, ndmin=3), t0, rho0,
                      None if covariances else kept)


def check_memory(records: int, n: int, kept: int) -> None:
    """Refuse a bank whose guesses and record would not fit in the machine's free memory (a
    ValueError naming what to change), rather than let the machine swap or the process be killed."""
    need = n * (3 + 9) * 8 + records * (n * (3 * 8 + 4 + 8) + kept * len(ekf.ENTRIES) * 8)
    free = free_memory()
    if free is not None and need > free:
        raise ValueError(f"the bank's record of {n} hypotheses over {records} times needs {need / 2**30:.1f} GiB, "
                         f"more than the {free / 2**30:.1f} GiB free: use fewer hypotheses (n_eta, n_psi)")


def _cartesian(xs, ps, kept):
    """A polar bank's records (T, N, 3), (T, len(kept), 6) in [px, py, dpsi]: each covariance the
    Cartesian second moment of the filter's Gaussian in range, bearing and heading (polar.moments),
    one hypothesis at a time to hold no more than one trajectory's matrices at once."""
    out = polar_coordinates.cartesian(xs)
    for j, k in enumerate(kept):
        ps[:, j] = ekf.entries(polar_coordinates.moments(out[:, k], ekf.expand(ps[:, j])))
    return out, ps


def _inputs(log: Log, times, t0: float, settings: Settings):
    """For the propagation to each event time: its length, Euler sub-steps, the inputs in force
    (v1, v2, omega1, omega2: each vehicle's last message before that time, 0 before its first) and
    their noise diag(Qu), each vehicle's sigmas grown with the age of its message in force. With
    settings.input_noise "held" each message's error is one draw held for the vehicle's period, so
    its noise rate is Qu times that period (the paper's "rate" takes Qu as the rate itself)."""
    per_message = check_choice(settings, "input_noise") == "held"
    dt = np.diff(times, prepend=t0)
    steps = np.clip(np.ceil(dt / _substep(log, settings.nn) - 1e-9), 1, MAX_SUBSTEPS).astype(np.int64)
    t_prev = np.concatenate([[t0], times[:-1]])
    u, q = np.zeros((len(times), 4)), np.zeros((len(times), 4))
    for vehicle in (1, 2):
        tm, vm, wm, period = odometry.messages(log, vehicle)
        j = np.searchsorted(tm, times, side="left") - 1  # the message in force: the last one earlier
        held = j >= 0
        jj = np.maximum(j, 0)
        u[:, vehicle - 1], u[:, vehicle + 1] = np.where(held, vm[jj], 0.0), np.where(held, wm[jj], 0.0)
        sv, sw = odometry.stale_sigmas(np.where(held, times - tm[jj], tm[0] - t_prev), period, settings)
        rate = period if per_message and math.isfinite(period) else 1.0
        q[:, vehicle - 1], q[:, vehicle + 1] = sv * sv * rate, sw * sw * rate
    return dt, steps, u, q


@njit(**ekf.JIT)
def _sound(x, p, limit):
    """Whether a hypothesis holds a finite state within `limit` of the origin and a finite positive
    definite P (its Cholesky pivots all positive: a review's find, the determinant expanded came out
    at or below zero by rounding for a P of condition 1e10 that Cholesky factors) with position
    variances under limit^2. Every comparison with a NaN is False, and an infinite entry other than
    P[2, 2] fails one of them."""
    a, b, c, d, e, f = p[0], p[1], p[2], p[3], p[4], p[5]  # [[a, b, c], [b, d, e], [c, e, f]]
    limit2 = limit * limit
    if not (abs(x[0]) <= limit and abs(x[1]) <= limit and math.isfinite(x[2]) and a > 0 and a <= limit2
            and d <= limit2 and f < math.inf):
        return False
    d2 = d - b * b / a
    if not d2 > 0:
        return False
    e2 = e - b * c / a
    return f - c * c / a - e2 * e2 / d2 > 0


@njit(**ekf.JIT)
def _run_groups(g_from, g_to, used, state, events, record, constants):
    """The bank over the event groups [g_from, g_to), in place; returns the ranges used so far.
    Each group: propagate to its time, take its ranges, record the bank at a record slot (the
    covariances of the hypotheses `kept`). A
    hypothesis whose step leaves it unsound (_sound, or a variance that is not positive) is frozen
    at its last values: no longer propagated or scored. The arguments are packed as run_bank packs them."""
    x, p, frozen, diverged, diverged_at, chi, ll, recent_nis = state
    times, dts, steps, us, qs, ranges, range_start, slots = events
    xs, ps, kept, chis, lls, nr = record
    sigma_rho, alpha, second_order, polar, c, window, diverge_nis, pos_limit = constants
    n = x.shape[0]
    xt, pt = np.empty(3), np.empty(6)
    for g in range(g_from, g_to):
        t = times[g]
        if dts[g] > 0:
            for i in range(n):
                if not frozen[i]:
                    ekf.propagate_step(x[i], p[i], us[g], qs[g], dts[g], steps[g], polar, xt, pt)
                    if _sound(xt, pt, pos_limit):
                        x[i], p[i] = xt, pt
                    else:
                        _freeze(i, t, frozen, diverged, diverged_at)
        for r in range(range_start[g], range_start[g + 1]):
            for i in range(n):
                if frozen[i]:
                    continue
                nu, s = ekf.range_update1(x[i], p[i], ranges[r], sigma_rho, alpha, second_order, polar, xt, pt)
                if not (s > 0 and _sound(xt, pt, pos_limit)):
                    _freeze(i, t, frozen, diverged, diverged_at)
                    continue
                x[i], p[i] = xt, pt
                nis = nu * nu / s
                if abs(nu) <= c * sigma_rho:
                    chi[i] += 1
                ll[i] -= 0.5 * (nis + math.log(2.0 * math.pi * s))
                recent_nis[i] += (nis - recent_nis[i]) / window
            used += 1
            if used >= window:
                for i in range(n):
                    if not frozen[i] and not diverged[i] and recent_nis[i] > diverge_nis:
                        diverged[i] = True
                        diverged_at[i] = t
        k = slots[g]
        if k >= 0:
            xs[k], chis[k], lls[k], nr[k] = x, chi, ll, used
            for j in range(kept.shape[0]):
                ps[k, j] = p[kept[j]]
    return used


@njit(**ekf.JIT)
def _freeze(i, t, frozen, diverged, diverged_at):
    if not diverged[i]:
        diverged_at[i] = t
    frozen[i] = diverged[i] = True


# the event loop calls ekf's compiled steps: its cache goes where ekf.py changed (numba sees only bank.py)
ekf.drop_stale_cache((_sound, _run_groups, _freeze), (ekf.__file__,), "bank-ekf-sources.sha256")
