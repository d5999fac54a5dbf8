"""Monte Carlo checks of the paper's claims, shared by the tests and the README's numbers.

`python -m relloc.validation` prints every figure the README quotes.
"""

from __future__ import annotations

import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from relloc.evaluation.basin import BASIN_M, same_basin
from relloc.evaluation.metrics import errors, nees, nees_band, polar_nees, position_error, score
from relloc.filter.mhekf import run_mhekf
from relloc.sim import dropouts
from relloc.sim.scenario import load_scenario
from relloc.sim.simulator import simulate
from relloc.smoother.solve import choose, solve
from relloc.studies.experiment import evaluate
from relloc.studies.figures import run_case


def _mhekf_run(args):
    seed, changes = args
    scenario = load_scenario("paper-mhekf").with_settings(**changes)
    sim, result = run_case(scenario, seed)
    return [float(position_error(result.t[-1:], result.estimate(rule)[1][-1:], sim.truth)[0])
            for rule in ("chi", "likelihood")]


def _single_run(args):
    seed, changes = args
    scenario = load_scenario("paper-single").with_settings(**changes)
    sim, result = run_case(scenario, seed)
    return float(position_error(result.t[-1:], result.x[-1:, 0], sim.truth)[0])


def _nees_run(args):
    """One EKF started at the truth plus a draw from the MHEKF case's P0: NEES over time, in
    Cartesian and in polar coordinates (2, T)."""
    seed, changes = args
    scenario = load_scenario("paper-mhekf").with_settings(n_eta=1, **changes)
    sim, result = run_case(scenario, seed)
    x, P = result.x[:, 0], result.covariance(0)
    e = errors(result.t, x, sim.truth)
    return np.stack([nees(e, P), polar_nees(x, e, P)])


def _map(fn, seeds, changes, workers):
    jobs = [(s, changes) for s in seeds]
    if workers == 1:
        return list(map(fn, jobs))
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(fn, jobs, chunksize=4))


@dataclass(frozen=True)
class BasinShare:
    runs: int
    chi: float  # share of runs whose chi-count choice ends within BASIN_M
    likelihood: float  # the same for the likelihood rule
    final_errors: np.ndarray  # (runs, 2)


def mhekf_basin_share(seeds=range(100), workers=2, **changes) -> BasinShare:
    err = np.array(_map(_mhekf_run, list(seeds), changes, workers))
    ok = err <= BASIN_M
    return BasinShare(len(err), float(ok[:, 0].mean()), float(ok[:, 1].mean()), err)


def single_divergence_rate(seeds=range(100), workers=2, **changes) -> float:
    """Share of single-EKF runs (the paper's large P0) ending more than BASIN_M from the truth."""
    err = np.array(_map(_single_run, list(seeds), changes, workers))
    return float(np.mean(err > BASIN_M))


@dataclass(frozen=True)
class NeesResult:
    runs: int
    mean_nees: np.ndarray  # (T,) NEES averaged over runs at each time
    run_nees: np.ndarray  # (runs,) each run's NEES averaged over time
    band: tuple[float, float]
    polar: "NeesResult | None" = None  # the same in range, bearing and heading (metrics.polar_nees)

    @property
    def overall(self) -> float:
        return float(self.mean_nees.mean())

    @property
    def share_in_band(self) -> float:
        lo, hi = self.band
        return float(np.mean((self.mean_nees >= lo) & (self.mean_nees <= hi)))


def nees_monte_carlo(runs=50, workers=2, **changes) -> NeesResult:
    per_run = np.array(_map(_nees_run, list(range(runs)), changes, workers))  # (runs, 2, T)
    cartesian, polar = (NeesResult(runs, v.mean(axis=0), v.mean(axis=1), nees_band(runs))
                        for v in (per_run[:, 0], per_run[:, 1]))
    return replace(cartesian, polar=polar)


def main() -> int:
    workers = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    for label, changes in (("paper EKF", {}), ("with second-order range terms", {"second_order": True}),
                           ("polar, held noise", {"coordinates": "polar", "input_noise": "held"}),
                           ("polar, held noise, alpha 0", {"coordinates": "polar", "input_noise": "held", "alpha": 0.0})):
        share = mhekf_basin_share(workers=workers, **changes)
        single = single_divergence_rate(workers=workers, **changes)
        n = nees_monte_carlo(workers=workers, **changes)
        n3 = nees_monte_carlo(workers=workers, p0_sigma_xy=3.0, **changes)
        print(f"{label}: MHEKF right basin (final error <= {BASIN_M:g} m) over {share.runs} seeds: "
              f"chi-count {share.chi:.0%}, likelihood {share.likelihood:.0%}; median final error "
              f"{np.median(share.final_errors[:, 0]):.2f} m (chi)")
        print(f"{label}: single EKF, P0 100 m: {single:.0%} of 100 runs end more than {BASIN_M:g} m off")
        print(f"{label}: NEES over {n.runs} runs: mean {n.overall:.2f}, band {n.band[0]:.2f}..{n.band[1]:.2f}, "
              f"share of times inside {n.share_in_band:.0%}; median run {np.median(n.run_nees):.2f}, "
              f"runs above 10: {np.sum(n.run_nees > 10)}; with P0 3 m: mean {n3.overall:.2f}, "
              f"share of times inside {n3.share_in_band:.0%}, below {np.mean(n3.mean_nees < n3.band[0]):.0%}")
        print(f"{label}: the same in range, bearing and heading: mean {n.polar.overall:.2f}, median run "
              f"{np.median(n.polar.run_nees):.2f}, runs above 10: {np.sum(n.polar.run_nees > 10)}")
    study = smoother_study(workers=workers)
    c = study.column
    print(f"smoother: right basin {study.share('right_basin_graph'):.0%} (graph's choice), "
          f"{study.share('right_basin_chi'):.0%} (chi-count seeded); RMSE / bound median "
          f"{np.median(c('smoother_position_rmse') / c('bound_position_rms')):.2f} position, "
          f"{np.median(c('smoother_heading_rmse') / c('bound_heading_rms')):.2f} heading; position RMSE median "
          f"{np.median(c('smoother_position_rmse')):.2f} m (filter {np.median(c('filter_position_rmse')):.2f} m); "
          f"NEES median {np.median(c('smoother_nees')):.2f}, mean {c('smoother_nees').mean():.2f} "
          f"(runs above 9: {np.sum(c('smoother_nees') > 9)}); in range, bearing and heading median "
          f"{np.median(c('smoother_polar_nees')):.2f}, mean {c('smoother_polar_nees').mean():.2f}")
    print(f"with dropouts: smoother RMSE median {np.median(c('dropout_smoother_position_rmse')):.2f} m "
          f"({np.median(c('dropout_smoother_position_rmse') / c('smoother_position_rmse')):.2f} x its own), "
          f"filter {np.median(c('dropout_filter_position_rmse')):.2f} m "
          f"({np.median(c('dropout_filter_position_rmse') / c('filter_position_rmse')):.2f} x)")
    return 0


def _smoother_run(args):
    """One paper-case seed through filter and smoother, with and without dropouts (half the ranges
    lost plus three 10 s bursts of lost ranges and vehicle-1 odometry). The right basin is the optimum
    that the smoother reaches when it is started from the truth."""
    seed, changes = args
    scenario = load_scenario("paper-mhekf").with_settings(**changes)
    s = scenario.settings
    sim = simulate(scenario.sim, seed)
    ev = evaluate(sim, sim.log, s)
    bank = ev.bank
    k = bank.winner("chi")
    from_chi = next((c for c in ev.choice.candidates if c.hypothesis == k), None) or solve(ev.problem, bank.t, bank.x[:, k], k)
    best = ev.choice.best
    row = {**ev.metrics, "right_basin_chi": same_basin(from_chi, ev.truth_seeded),
           "right_basin_graph": bool(ev.metrics["smoother_right_basin"]),
           "smoother_polar_nees": score(best.t, best.x, best.P, sim.truth).mean_polar_nees}
    log = dropouts.PAPER_DROPOUTS.apply(sim.log, seed)
    bank_d = run_mhekf(log, s)
    best_d = choose(log, bank_d, s).best
    row["dropout_smoother_position_rmse"] = score(best_d.t, best_d.x, None, sim.truth).position_rmse
    row["dropout_filter_position_rmse"] = score(*bank_d.estimate("chi")[:2], None, sim.truth).position_rmse
    return row


@dataclass(frozen=True)
class SmootherStudy:
    rows: list  # one dict per seed (_smoother_run)

    def column(self, name) -> np.ndarray:
        return np.array([r[name] for r in self.rows], dtype=float)

    def share(self, name) -> float:
        return float(self.column(name).mean())


def smoother_study(seeds=range(100), workers=2, **changes) -> SmootherStudy:
    return SmootherStudy(_map(_smoother_run, list(seeds), changes, workers))


if __name__ == "__main__":
    sys.exit(main())
