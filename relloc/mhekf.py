"""The multi-hypothesis EKF: a bank of filters around the first range circle, scored over time."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import ekf, model, odometry
from .log import HEADING, ODOM, RANGE, Log, check_log, write_estimates
from .progress import bar as progress_bar
from .settings import Settings

RULES = ("chi", "nis")


def n_eta_for(rho0: float, sigma_xy: float, coverage: int = 3) -> int:
    """Bearing hypotheses needed so that every point of the range circle lies inside the
    3-sigma ellipse of at least `coverage` neighbouring guesses."""
    if not (rho0 > 0 and sigma_xy > 0 and math.isfinite(rho0) and math.isfinite(sigma_xy)):
        raise ValueError(f"cannot size the hypotheses from rho0 = {rho0} and sigma = {sigma_xy}")
    half_angle = 2.0 * math.asin(min(1.0, 3.0 * sigma_xy / (2.0 * rho0)))
    return max(1, math.ceil(coverage * math.pi / half_angle - 1e-9))


def sampled_psi_sigma(n_psi: int, coverage: int = 3) -> float:
    """Heading sigma at which N_psi evenly spaced headings give the same coverage."""
    return coverage * (2.0 * math.pi / n_psi) / 6.0


@dataclass(frozen=True)
class BankResult:
    """Every hypothesis's trajectory, covariance and scores at the record times (vehicle-2 odom)."""

    t: np.ndarray  # (T,)
    x: np.ndarray  # (T, N, 3)
    P_entries: np.ndarray  # (T, N, 6): each covariance's distinct entries (ekf.ENTRIES), 2/3 of the full memory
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

    @property
    def P(self) -> np.ndarray:
        """(T, N, 3, 3) every covariance, expanded on each call (see covariance for one hypothesis)."""
        return ekf.expand(self.P_entries)

    def covariance(self, k: int) -> np.ndarray:
        """(T, 3, 3) hypothesis k's covariances."""
        return ekf.expand(self.P_entries[:, k])

    @property
    def n(self) -> int:
        return self.x0.shape[0]

    def ranking(self, rule: str = "chi") -> list[int]:
        """Hypotheses best first, diverged ones left out (unless all diverged): by chi-count
        (ties: likelihood), or by likelihood."""
        if rule not in RULES:
            raise ValueError(f"unknown selection rule {rule!r} (one of {', '.join(RULES)})")
        alive = ~self.diverged if np.any(~self.diverged) else np.ones(self.n, bool)
        chi, ll = self.chi[-1], self.loglik[-1]
        if rule == "chi":
            order = np.lexsort((-ll, -chi))  # primary: chi descending, then loglik descending
        else:
            order = np.argsort(-ll, kind="stable")
        return [int(i) for i in order if alive[i]]

    def winner(self, rule: str = "chi") -> int:
        """Index of the best hypothesis at the end by `rule` (see ranking)."""
        return self.ranking(rule)[0]

    def estimate(self, rule: str = "chi"):
        """(t, x (T,3), P (T,3,3)) of the winning hypothesis."""
        k = self.winner(rule)
        return self.t, self.x[:, k], self.covariance(k)

    def write_filter_csv(self, path, rule: str = "chi") -> None:
        t, x, P = self.estimate(rule)
        write_estimates(t, x, P, path)


def _sound(x, P, limit: float) -> np.ndarray:
    """Which hypotheses hold a finite state within `limit` of the origin and a finite positive
    definite P (Sylvester's criterion on its upper triangle) with position variances under
    limit^2. Every comparison with a NaN is False, and an infinite entry other than P[2, 2] fails
    one of them."""
    a, b, c, d, e, f = (P[:, i, j] for i, j in ekf.ENTRIES)
    m2 = a * d - b * b
    det = m2 * f - a * e * e - d * c * c + 2.0 * b * c * e  # of [[a, b, c], [b, d, e], [c, e, f]]
    limit2 = limit * limit
    return ((np.abs(x[:, 0]) <= limit) & (np.abs(x[:, 1]) <= limit) & np.isfinite(x[:, 2])
            & (a > 0) & (a <= limit2) & (d <= limit2) & (m2 > 0) & (det > 0) & (f < np.inf))


def _substep(log: Log, nn: int) -> float:
    """Euler step length Ts / NN, Ts the median interval between ranges."""
    tr = log.t[log.kind == RANGE]
    gaps = np.diff(tr)
    gaps = gaps[gaps > 0]
    ts = float(np.median(gaps)) if gaps.size else 0.1
    return ts / nn


def initial_guesses(log: Log, settings: Settings):
    """The MHEKF's x0 (N, 3) and P0 (N, 3, 3) from the first range and the heading rows."""
    rho0 = float(log.range[np.argmax(log.kind == RANGE)])
    if log.has_headings:
        heading = {v: log.psi[np.argmax((log.kind == HEADING) & (log.vehicle == v))] for v in (1, 2)}
        dpsi0 = float(model.wrap(heading[1] - heading[2]))
        n_psi = settings.n_psi or 1
    else:
        dpsi0 = 0.0
        n_psi = settings.n_psi or settings.n_psi_auto
    n_eta = settings.n_eta or n_eta_for(rho0, settings.p0_sigma_xy, settings.coverage)
    sigma_psi = settings.p0_sigma_dpsi
    if n_psi > 1:
        sigma_psi = max(sigma_psi, sampled_psi_sigma(n_psi, settings.coverage))
    eta = 2.0 * np.pi * np.arange(n_eta) / n_eta
    psi = dpsi0 + 2.0 * np.pi * np.arange(n_psi) / n_psi
    eta_g, psi_g = np.meshgrid(eta, psi, indexing="ij")
    x0 = np.stack([rho0 * np.cos(eta_g), rho0 * np.sin(eta_g), model.wrap(psi_g)], axis=-1).reshape(-1, 3)
    p0 = np.diag([settings.p0_sigma_xy**2, settings.p0_sigma_xy**2, sigma_psi**2])
    return x0, np.broadcast_to(p0, (len(x0), 3, 3)).copy()


def run_bank(log: Log, x0, P0, settings: Settings = Settings(), progress: bool | None = False) -> BankResult:
    """Run a bank of EKFs over a log from its first range on, in time order, events at their own times.

    progress: a bar of the log's seconds done on stderr (None: only on a terminal).

    Late messages (Log.arrival) are met in order of arrival, taken or dropped by settings.late.
    A hypothesis is marked diverged (and never chosen) once its recent mean NIS exceeds
    settings.diverge_nis, i.e. it can no longer explain the ranges; it goes on being propagated.
    One whose state or covariance stops being finite, positive definite or within reason is
    also frozen: held at its last finite values and no longer propagated or scored.
    """
    check_log(log)
    log = odometry.calibrated(log, settings)
    if log.has_late:
        from .dropouts import as_received

        log = as_received(log, settings.late)
    x = np.array(x0, dtype=float, ndmin=2)
    P = np.array(P0, dtype=float, ndmin=3)
    n = len(x)
    streams = [odometry.messages(log, vehicle) for vehicle in (1, 2)]
    first = int(np.argmax(log.kind == RANGE))
    t0, rho0 = float(log.t[first]), float(log.range[first])
    pos_limit = 1e3 * max(rho0, 1.0)
    max_step = _substep(log, settings.nn)
    u = np.zeros(4)  # v1, v2, omega1, omega2, held between messages
    last = [math.nan, math.nan]  # time of each vehicle's message in force
    before = (log.kind == ODOM) & (log.t <= t0)
    for vehicle in (1, 2):
        rows = np.nonzero(before & (log.vehicle == vehicle))[0]
        if rows.size:
            u[vehicle - 1], u[vehicle + 1] = log.v[rows[-1]], log.omega[rows[-1]]
            last[vehicle - 1] = log.t[rows[-1]]

    def input_noise(t):
        """Qu at time t: each vehicle's sigmas grown with the age of its message in force."""
        sig = []
        for (tm, _, _, period), t_msg in zip(streams, last):
            age = t - t_msg if t_msg == t_msg else tm[0] - t_prev
            sig.append(odometry.stale_sigmas(age, period, settings))
        return model.Qu(sig[0][0], sig[1][0], sig[0][1], sig[1][1])

    record = (log.kind == ODOM) & (log.vehicle == 2) & (log.t >= t0)
    rec_times = np.unique(log.t[record])
    T = len(rec_times)
    xs, Ps = np.empty((T, n, 3)), np.empty((T, n, len(ekf.ENTRIES)))
    rows, cols = (list(a) for a in zip(*ekf.ENTRIES))
    chis, lls, nr = np.empty((T, n), np.int32), np.empty((T, n)), np.empty(T, dtype=np.int64)
    chi, ll = np.zeros(n, np.int32), np.zeros(n)
    recent_nis = np.ones(n)  # exponentially weighted mean NIS over about diverge_window ranges
    diverged, frozen = np.zeros(n, bool), np.zeros(n, bool)
    diverged_at = np.full(n, np.nan)
    used = 0
    k = 0

    def guard(x_new, P_new, t, bad=None):
        """Freeze hypotheses whose state left all reason; keep their last finite values."""
        ok = _sound(x_new, P_new, pos_limit)
        if bad is not None:
            ok &= ~bad
        if not ok.all():
            bad = ~ok & ~frozen
            frozen[bad] = True
            diverged_at[bad & ~diverged] = t
            diverged[bad] = True
        if frozen.any():
            x_new[frozen], P_new[frozen] = x[frozen], P[frozen]
        return x_new, P_new

    t_prev = t0
    idx = np.nonzero(log.t >= t0)[0]
    times = log.t[idx]
    bounds = np.flatnonzero(np.diff(times)) + 1
    groups = np.split(idx, bounds)
    bar = progress_bar(round(float(times[-1]) - t0, 1), "s", "filter", progress)
    every = max(1, len(groups) // 200)  # the bar moves in steps of half a percent
    for g, group in enumerate(groups):
        t = float(log.t[group[0]])
        if g % every == 0:
            bar.update(round(t - t0, 1) - bar.n)
        dt = t - t_prev
        if dt > 0:
            steps = max(1, math.ceil(dt / max_step - 1e-9))
            x, P = guard(*ekf.propagate(x, P, u, dt, input_noise(t), steps), t)
            t_prev = t
        for i in group:
            kind = log.kind[i]
            if kind == ODOM:
                vehicle = int(log.vehicle[i])
                u[vehicle - 1], u[vehicle + 1] = log.v[i], log.omega[i]
                last[vehicle - 1] = t
            elif kind == RANGE:
                xn, Pn, nu, s = ekf.range_update(x, P, log.range[i], settings.sigma_rho, settings.alpha,
                                                 ~frozen, settings.second_order)
                x, P = guard(xn, Pn, t, ~(s > 0))
                a = ~frozen if frozen.any() else slice(None)  # a slice: no copies while none is frozen
                nis = nu[a] ** 2 / s[a]
                chi[a] += np.abs(nu[a]) <= settings.c * settings.sigma_rho
                ll[a] -= 0.5 * (nis + np.log(2.0 * np.pi * s[a]))
                recent_nis[a] += (nis - recent_nis[a]) / settings.diverge_window
                used += 1
                if used >= settings.diverge_window:
                    lost = ~frozen & ~diverged & (recent_nis > settings.diverge_nis)
                    diverged[lost] = True
                    diverged_at[lost] = t
        if k < T and t == rec_times[k]:
            xs[k], Ps[k], chis[k], lls[k], nr[k] = x, P[:, rows, cols], chi, ll, used
            k += 1
    bar.close()
    return BankResult(rec_times, xs, Ps, chis, lls, nr, diverged, diverged_at, frozen,
                      np.array(x0, dtype=float, ndmin=2), np.array(P0, dtype=float, ndmin=3), t0, rho0)


def run_mhekf(log: Log, settings: Settings = Settings(), progress: bool | None = False) -> BankResult:
    """The MHEKF: guesses around the first range circle, run as one bank (progress: see run_bank)."""
    check_log(log)
    x0, P0 = initial_guesses(log, settings)
    return run_bank(log, x0, P0, settings, progress)


def summary(result: BankResult, truth=None) -> dict:
    """The headline numbers of a bank run, per selection rule; with truth, its errors too."""
    from .metrics import errors, rmse

    out = {"hypotheses": result.n, "t0": result.t0, "rho0": result.rho0,
           "ranges": int(result.n_ranges[-1]), "diverged": int(result.diverged.sum()),
           "frozen": int(result.frozen.sum())}
    for rule in RULES:
        k = result.winner(rule)
        row = {"hypothesis": k, "chi_acceptance": float(result.chi[-1, k] / max(result.n_ranges[-1], 1)),
               "final": result.x[-1, k].tolist()}
        if truth is not None:
            inside = truth.covers(result.t)  # a motion-capture record may end early
            e = errors(result.t[inside], result.x[inside, k], truth)
            row["final_position_error"] = float(np.hypot(*e[-1, :2]))
            row["position_rmse"], row["heading_rmse"] = rmse(e)
        out[rule] = row
    return out
