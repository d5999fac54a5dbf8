"""Monte Carlo checks of the paper's claims, shared by the tests and the README's numbers.

`python -m relloc.validation` prints every figure the README quotes.
"""

from __future__ import annotations

import math
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from .figures import run_case
from .metrics import errors, nees, nees_band, position_error
from .scenario import load_scenario

BASIN_M = 5.0  # a run "ends in the right basin" when its final position error is within this


def _mhekf_run(args):
    seed, changes = args
    scenario = load_scenario("paper-mhekf").with_settings(**changes)
    sim, result = run_case(scenario, seed)
    return [float(position_error(result.t[-1:], result.estimate(rule)[1][-1:], sim.truth)[0])
            for rule in ("chi", "nis")]


def _single_run(args):
    seed, changes = args
    scenario = load_scenario("paper-single").with_settings(**changes)
    sim, result = run_case(scenario, seed)
    return float(position_error(result.t[-1:], result.x[-1:, 0], sim.truth)[0])


def _nees_run(args):
    """One EKF started at the truth plus a draw from the MHEKF case's P0: NEES over time."""
    seed, changes = args
    scenario = load_scenario("paper-mhekf").with_settings(n_eta=1, **changes)
    sim, result = run_case(scenario, seed)
    e = errors(result.t, result.x[:, 0], sim.truth)
    return nees(e, result.P[:, 0])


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
    nis: float  # the same for the likelihood rule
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

    @property
    def overall(self) -> float:
        return float(self.mean_nees.mean())

    @property
    def share_in_band(self) -> float:
        lo, hi = self.band
        return float(np.mean((self.mean_nees >= lo) & (self.mean_nees <= hi)))


def nees_monte_carlo(runs=50, workers=2, **changes) -> NeesResult:
    per_run = np.array(_map(_nees_run, list(range(runs)), changes, workers))
    return NeesResult(runs, per_run.mean(axis=0), per_run.mean(axis=1), nees_band(runs))


def main() -> int:
    workers = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    for label, changes in (("paper EKF", {}), ("with second-order range terms", {"second_order": True})):
        share = mhekf_basin_share(workers=workers, **changes)
        single = single_divergence_rate(workers=workers, **changes)
        n = nees_monte_carlo(workers=workers, **changes)
        n3 = nees_monte_carlo(workers=workers, p0_sigma_xy=3.0, **changes)
        print(f"{label}: MHEKF right basin (final error <= {BASIN_M:g} m) over {share.runs} seeds: "
              f"chi-count {share.chi:.0%}, likelihood {share.nis:.0%}; median final error "
              f"{np.median(share.final_errors[:, 0]):.2f} m (chi)")
        print(f"{label}: single EKF, P0 100 m: {single:.0%} of 100 runs end more than {BASIN_M:g} m off")
        print(f"{label}: NEES over {n.runs} runs: mean {n.overall:.2f}, band {n.band[0]:.2f}..{n.band[1]:.2f}, "
              f"share of times inside {n.share_in_band:.0%}; median run {np.median(n.run_nees):.2f}, "
              f"runs above 10: {np.sum(n.run_nees > 10)}; with P0 3 m: mean {n3.overall:.2f}, "
              f"share of times inside {n3.share_in_band:.0%}, below {np.mean(n3.mean_nees < n3.band[0]):.0%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())


def _smoother_run(args):
    """Final position errors of the filter (chi), the smoother from the chi winner, and the graph's choice;
    the smoother's NEES and position / heading RMSE; whether the choice was flagged ambiguous."""
    from .smoother import Problem, choose

    seed, changes = args
    scenario = load_scenario("paper-mhekf").with_settings(**changes)
    sim, bank = run_case(scenario, seed)
    s = scenario.settings
    choice = choose(sim.log, bank, s)
    k = bank.winner("chi")
    from_chi = next((c for c in choice.candidates if c.hypothesis == k), None)
    if from_chi is None:
        from_chi = Problem(sim.log, s).solve(bank.t, bank.x[:, k], k)
    best = choice.best
    e = errors(best.t, best.x, sim.truth)
    pos_rmse = float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)))
    return (float(position_error(bank.t[-1:], bank.x[-1:, k], sim.truth)[0]),
            float(position_error(from_chi.t[-1:], from_chi.x[-1:], sim.truth)[0]),
            float(position_error(best.t[-1:], best.x[-1:], sim.truth)[0]),
            float(np.mean(nees(e, best.P))), pos_rmse, float(np.sqrt(np.mean(e[:, 2] ** 2))),
            float(choice.ambiguous))


@dataclass(frozen=True)
class SmootherShare:
    runs: int
    filter_chi: float  # share within BASIN_M: the filter's chi-count choice
    smoother_chi: float  # the smoother seeded by the chi-count choice
    smoother_graph: float  # the smoother's own choice among the top hypotheses
    per_run: np.ndarray  # (runs, 7): the _smoother_run tuple

    @property
    def mean_nees(self) -> float:
        return float(self.per_run[:, 3].mean())


def smoother_basin_share(seeds=range(100), workers=2, **changes) -> SmootherShare:
    per = np.array(_map(_smoother_run, list(seeds), changes, workers))
    ok = per[:, :3] <= BASIN_M
    return SmootherShare(len(per), *(float(v) for v in ok.mean(axis=0)), per)
