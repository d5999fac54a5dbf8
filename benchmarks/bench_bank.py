"""Benchmark: relloc's vectorised EKF bank against N separate filterpy EKFs doing the same steps.

Why: the MHEKF runs one EKF per hypothesis, and relloc does all N at once on (N, 3) and
(N, 3, 3) arrays (relloc.filter.ekf). The goal is that this is at least 30x faster than the obvious
alternative, N filterpy ``ExtendedKalmanFilter`` objects stepped one by one, at N = 36.

What is timed, for N = 36, 360 and 3600: K range periods of the paper case (simulate(seed=0),
10 Hz), each 0.1 s of propagation in 10 Euler sub-steps with the input u = [v1, v2, omega1,
omega2] held from the previous odometry rows, then one range update (sigma_rho = 1, alpha = 0.7),
starting from relloc.filter.mhekf.initial_guesses. The reported time is per range period
(10 sub-steps + 1 update) for the whole bank.

- Bank: relloc.filter.ekf.propagate and relloc.filter.ekf.range_update, called directly.
- Baseline: N ``ExtendedKalmanFilter(dim_x=3, dim_z=1)`` objects. Each sub-step is filterpy's
  own ``predict``, P = F P F^T + Q, with F = I + h A and Q = h B Qu B^T set from relloc.filter.model at
  the filter's state and ``predict_x`` overridden to the Euler step x += h f(x, u): the same
  sub-step relloc's bank takes, one filter at a time. The update is filterpy's
  own ``update(z, HJacobian, Hx, R=sigma_rho**2)`` (Joseph form). filterpy has no partial heading
  update, so it is applied afterwards: x3 = alpha x3- + (1 - alpha) x3+, P33 = alpha^2 P33- +
  (1 - alpha^2) P33+, the rest of P as filterpy left it; with the optimal gain this is exactly the
  Joseph form with gain diag(1, 1, 1 - alpha) K that relloc uses (the agreement check below
  confirms it). The heading is then wrapped with relloc.geometry.wrap, as relloc does.

The same for relloc's default filter (state [range, bearing, dpsi], relloc.filter.polar), at N = 36: the
bank with polar=True against filterpy EKFs on the polar state whose F and Q are the Cartesian
sub-step's carried through the change of coordinates (polar.jacobian at both ends, numpy) and
whose update has H = [1, 0, 0]; the bearing is wrapped with the heading.

Both sides must end at the same x and P (max error relative to each array's largest entry
<= 1e-9) at every N, else the benchmark fails. The bank is timed over several repetitions; the
baseline over fewer at large N (1 at N = 3600), as each repetition there takes seconds.

Run:  cd /work/main && python benchmarks/bench_bank.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numba
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from machine import machine

from relloc.filter import ekf, model
from relloc.filter import polar as polar_coordinates
from relloc.filter.mhekf import initial_guesses
from relloc.geometry import wrap
from relloc.io.log import ODOM, RANGE
from relloc.settings import Settings
from relloc.sim.simulator import SimConfig, simulate

DT, STEPS = 0.1, 10
# (N, K range periods, bank repetitions, baseline repetitions)
# (N_eta, N_psi, K range periods, bank repetitions, baseline repetitions); 36 x 36 samples both
# the bearing and the heading, the case of logs with no heading rows
# the last field: the polar state (relloc's default filter) instead of the paper's Cartesian one
FULL = [(36, 1, 50, 7, 3, False), (360, 1, 15, 7, 3, False), (3600, 1, 4, 5, 1, False), (36, 36, 6, 5, 1, False),
        (36, 1, 50, 7, 3, True)]
QUICK = [(36, 1, 10, 3, 1, False), (36, 1, 10, 3, 1, True)]
TOL = 1e-9
RESULTS = Path(__file__).resolve().parent / "results"


def paper_case(k: int):
    """Inputs u (k, 4) held over each period and the range z (k,) that ends it, from the paper log."""
    log = simulate(SimConfig(), seed=0).log
    times = np.unique(log.t[log.kind == RANGE])[: k + 1]
    us = np.empty((k, 4))
    for j, t in enumerate(times[:-1]):
        for vehicle in (1, 2):
            row = np.flatnonzero((log.kind == ODOM) & (log.vehicle == vehicle) & (log.t == t))[-1]
            us[j, vehicle - 1], us[j, vehicle + 1] = log.v[row], log.omega[row]
    zs = np.array([log.range[(log.kind == RANGE) & (log.t == t)][0] for t in times[1:]])
    return log, us, zs


def run_bank(x, P, us, zs, s: Settings, qu, polar=False):
    for u, z in zip(us, zs):
        x, P = ekf.propagate(x, P, u, DT, qu, STEPS, polar)
        x, P, _, _ = ekf.range_update(x, P, z, s.sigma_rho, s.alpha, polar=polar)
    return x, P


class RelativeEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the relative motion model's Euler step as its state prediction."""

    h = DT / STEPS

    def predict_x(self, u=0):
        self.x = self.x + self.h * model.f(self.x[:, 0], u)[:, None]


class PolarEKF(ExtendedKalmanFilter):
    """filterpy's EKF on [range, bearing, dpsi]: the Cartesian Euler step in other coordinates."""

    h = DT / STEPS

    def predict_x(self, u=0):
        xc = polar_coordinates.cartesian(self.x[:, 0])
        self.x = polar_coordinates.coordinates(xc + self.h * model.f(xc, u))[:, None]


def make_filters(x0, P0, s: Settings, polar=False):
    filters = []
    for x, P in zip(x0, P0):
        kf = (PolarEKF if polar else RelativeEKF)(dim_x=3, dim_z=1)
        kf.x, kf.P = x.reshape(3, 1).copy(), P.copy()
        kf.R = np.array([[s.sigma_rho**2]])
        filters.append(kf)
    return filters


def h_jacobian(x):
    return model.H(x[:, 0])[None, :]


def hx(x):
    return np.array([[model.h(x[:, 0])]])


def polar_h_jacobian(x):
    return np.array([[1.0, 0.0, 0.0]])


def polar_hx(x):
    return np.array([[x[0, 0]]])


def filterpy_period(kf, u, z, s: Settings, qu):
    """One range period of one filterpy EKF: the Euler sub-steps, then the partial update."""
    polar = isinstance(kf, PolarEKF)
    for _ in range(STEPS):
        xv = kf.x[:, 0]
        if polar:
            xc = polar_coordinates.cartesian(xv)
            to_new = polar_coordinates.jacobian((xc + kf.h * model.f(xc, u))[None])[0]
            from_old = np.linalg.inv(polar_coordinates.jacobian(xc[None])[0])
            kf.F = to_new @ (np.eye(3) + kf.h * model.A(xc, u)) @ from_old
            kf.Q = kf.h * to_new @ model.Q(xc, qu) @ to_new.T
        else:
            kf.F = np.eye(3) + kf.h * model.A(xv, u)
            kf.Q = kf.h * model.Q(xv, qu)
        kf.predict(u)
    x3, p33 = kf.x[2, 0], kf.P[2, 2]
    kf.update(z, polar_h_jacobian if polar else h_jacobian, polar_hx if polar else hx, R=s.sigma_rho**2)
    kf.x[2, 0] = wrap(s.alpha * x3 + (1 - s.alpha) * kf.x[2, 0])
    kf.P[2, 2] = s.alpha**2 * p33 + (1 - s.alpha**2) * kf.P[2, 2]
    if polar:
        kf.x[1, 0] = wrap(kf.x[1, 0])


def run_filterpy(filters, us, zs, s: Settings, qu):
    for u, z in zip(us, zs):
        for kf in filters:
            filterpy_period(kf, u, z, s, qu)
    return np.array([kf.x[:, 0] for kf in filters]), np.array([kf.P for kf in filters])


def rel_err(a, b) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def timed(fn, reps: int):
    """Seconds of each of `reps` calls of fn() and fn()'s last result."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return times, out


def summary(seconds, k: int) -> dict:
    per = [1e3 * t / k for t in seconds]  # ms per range period
    return {"reps": len(per), "median_ms": statistics.median(per), "min_ms": min(per), "max_ms": max(per)}


def bench(n_eta: int, n_psi: int, k: int, bank_reps: int, base_reps: int, polar: bool) -> dict:
    n = n_eta * n_psi
    s = Settings(n_eta=n_eta, n_psi=n_psi)
    qu = model.Qu(s.sigma_v, s.sigma_v, s.sigma_omega, s.sigma_omega)
    log, us, zs = paper_case(k)
    x0, P0 = initial_guesses(log, s)
    assert len(x0) == n
    if polar:
        J = polar_coordinates.jacobian(x0)
        x0, P0 = polar_coordinates.coordinates(x0), J @ P0 @ J.transpose(0, 2, 1)
    bank_t, (xb, Pb) = timed(lambda: run_bank(x0.copy(), P0.copy(), us, zs, s, qu, polar), bank_reps)
    base_t = []
    for _ in range(base_reps):  # the filters are built outside the timed part
        filters = make_filters(x0, P0, s, polar)
        t, (xf, Pf) = timed(lambda: run_filterpy(filters, us, zs, s, qu), 1)
        base_t += t
    angles = [1, 2] if polar else [2]  # compared wrapped, and left out of the scale
    d, ref = xb - xf, xf.copy()
    d[:, angles], ref[:, angles] = wrap(d[:, angles]), 0.0
    err_x = float(np.max(np.abs(d)) / np.max(np.abs(ref)))
    err_P = rel_err(Pb, Pf)
    assert err_x <= TOL and err_P <= TOL, f"N={n}: bank and filterpy disagree (x {err_x:.1e}, P {err_P:.1e})"
    bank, base = summary(bank_t, k), summary(base_t, k)
    label = (f"{n_eta}x{n_psi}" if n_psi > 1 else str(n)) + (" polar" if polar else "")
    return {"N": n, "label": label, "polar": polar, "K": k, "bank": bank, "filterpy": base,
            "speedup": base["median_ms"] / bank["median_ms"], "rel_err_x": err_x, "rel_err_P": err_P}


def _cell(t: dict, digits: int) -> str:
    return f"{t['median_ms']:.{digits}f} [{t['min_ms']:.{digits}f}-{t['max_ms']:.{digits}f}] x{t['reps']}"


def table(rows) -> str:
    head = (f"{'N':>9} {'K':>3} | {'bank ms/period':<28} | {'filterpy ms/period':<30} | "
            f"{'speed-up':>8} | {'err x':>7} {'err P':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        b, f = r["bank"], r["filterpy"]
        lines.append(
            f"{r['label']:>9} {r['K']:>3} | {_cell(b, 3):<28} | {_cell(f, 1):<30} | "
            f"{r['speedup']:7.1f}x | {r['rel_err_x']:7.1e} {r['rel_err_P']:7.1e}")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 36 only, K = 10 (writes bank-quick.json)")
    args = ap.parse_args(argv)
    rows = [bench(*case) for case in (QUICK if args.quick else FULL)]
    info = machine()
    print("machine:", ", ".join(f"{k}={v}" for k, v in info.items() if k != "openblas_configuration"))
    print("ms per range period (10 Euler sub-steps + 1 range update) for the whole bank: median [min-max] x reps")
    print(table(rows))
    for n, goal, polar in ((36, 30, False), (3600, 300, False), (36, 30, True)):
        row = next((r for r in rows if r["N"] == n and r["polar"] == polar), None)
        if row:
            print(f"goal >= {goal}x at N = {row['label']}: {'met' if row['speedup'] >= goal else 'NOT met'} ({row['speedup']:.1f}x)")
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / ("bank-quick.json" if args.quick else "bank.json")
    out.write_text(json.dumps({"machine": info, "numba": numba.__version__, "dt": DT, "steps": STEPS, "tolerance": TOL,
                               "rows": rows, "table": table(rows).splitlines()}, indent=2) + "\n")
    print("wrote", out)


if __name__ == "__main__":
    main()
