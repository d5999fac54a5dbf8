"""Monte Carlo checks of the paper's claims, shared by the tests and the docs' tables.

`python -m relloc.studies.validation --markdown docs/validation.md docs/estimator.md` measures
every figure of those pages' tables, prints the tables and writes them into the pages.
"""

from __future__ import annotations

import argparse
import functools
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from relloc.evaluation.basin import BASIN_M, ends_in_basin, same_basin
from relloc.evaluation.metrics import errors, nees, nees_band, polar_nees, position_error, score
from relloc.filter.mhekf import run_mhekf
from relloc.io.log import log_settings
from relloc.sim import dropouts
from relloc.sim.scenario import load_scenario
from relloc.sim.simulator import simulate
from relloc.smoother.covariance import covariances
from relloc.smoother.noise import estimate_noise
from relloc.smoother.solve import choose, solve
from relloc.studies.experiment import evaluate
from relloc.studies.figures import run_case
from relloc.studies.tables import machine, names_on, write_tables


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
    ok = ends_in_basin(err)
    return BasinShare(len(err), float(ok[:, 0].mean()), float(ok[:, 1].mean()), err)


def single_divergence_rate(seeds=range(100), workers=2, **changes) -> float:
    """Share of single-EKF runs (the paper's large P0) ending more than BASIN_M from the truth."""
    err = np.array(_map(_single_run, list(seeds), changes, workers))
    return float(np.mean(~ends_in_basin(err)))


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
           "filter_online_position_rmse": score(*bank.online("chi"), None, sim.truth).position_rmse,
           "smoother_polar_nees": score(best.t, best.x, best.P, sim.truth).mean_polar_nees,
           "smoother_linear_nees": score(best.t, best.x, covariances(ev.problem, best.values, best.x)[0],
                                         sim.truth).mean_nees}
    log = dropouts.PAPER_DROPOUTS.apply(sim.log, seed)
    bank_d = run_mhekf(log, s)
    best_d = choose(log, bank_d, s).best
    row["dropout_smoother_position_rmse"] = score(best_d.t, best_d.x, None, sim.truth).position_rmse
    row["dropout_filter_position_rmse"] = score(*bank_d.estimate("chi")[:2], None, sim.truth).position_rmse
    row["dropout_filter_online_position_rmse"] = score(*bank_d.online("chi"), None, sim.truth).position_rmse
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


def _no_settings_run(args):
    """One paper-case seed without heading rows, processed with the scenario's settings and with
    none, as `relloc process LOG` does (the log's, settings.for_log, sigma_rho estimated from it,
    then the calibration): each one's right basin and position RMSE over the bound."""
    seed, _ = args
    scenario = load_scenario("paper-mhekf")
    sim = simulate(replace(scenario.sim, headings=False), seed)
    row = {}
    own = estimate_noise(sim.log, log_settings(sim.log)).settings
    for name, settings in (("scenario", scenario.settings), ("log", own)):
        m = evaluate(sim, sim.log, settings, calibrate=name == "log").metrics
        row[f"{name}_right_basin"] = m["smoother_right_basin"]
        row[f"{name}_over_bound"] = m["smoother_position_rmse"] / m["bound_position_rms"]
    return row


def no_settings_study(seeds=range(50), workers=2) -> SmootherStudy:
    """The paper case without heading rows, with its scenario's settings and with none, per seed."""
    return SmootherStudy(_map(_no_settings_run, list(seeds), {}, workers))


POLAR_HELD = {"coordinates": "polar", "input_noise": "held"}  # relloc's default filter
FILTERS = {  # the paper case's scenario file names the paper's EKF: {} is it
    "paper": {}, "second order": {"second_order": True}, "polar held": POLAR_HELD,
    "polar held alpha 0": {**POLAR_HELD, "alpha": 0.0}, "cartesian held": {"input_noise": "held"},
    "polar rate": {"coordinates": "polar"},
}


def _pct(share: float) -> str:
    return f"{100 * share:.0f} %"


def basin_table(shares: dict, singles: dict) -> str:
    """The MHEKF's right-basin shares (docs/validation.md, mhekf-basin)."""
    def pair(name):
        return f"{_pct(shares[name].chi)} / {_pct(shares[name].likelihood)}"

    paper, polar = shares["paper"], shares["polar held"]
    within10 = [np.mean(paper.final_errors[:, r] <= 2 * BASIN_M) for r in (0, 1)]
    rows = [
        (f"MHEKF, paper case, {paper.runs} seeds: chosen hypothesis ends within 5 m of the truth, chi-count rule",
         _pct(paper.chi)),
        ("the same, likelihood rule", _pct(paper.likelihood)),
        ("the same, within 10 m, chi-count / likelihood rule", f"{_pct(within10[0])} / {_pct(within10[1])}"),
        ("median final position error, chi-count / likelihood rule",
         f"{np.median(paper.final_errors[:, 0]):.2f} m / {np.median(paper.final_errors[:, 1]):.2f} m"),
        ("single EKF with the paper's P0 (100 m): runs ending more than 5 m off", _pct(singles["paper"])),
        ("with `second_order = true`: MHEKF within 5 m, chi-count / likelihood", pair("second order")),
        ("relloc's default filter (polar, held noise): MHEKF within 5 m, chi-count / likelihood",
         f"{pair('polar held')} (within 10 m: {_pct(np.mean(polar.final_errors[:, 0] <= 2 * BASIN_M))})"),
        ("the same with alpha = 0 (the full heading update)", pair("polar held alpha 0")),
        ("the paper's Cartesian state with held noise / the polar state with the paper's rate noise",
         f"{pair('cartesian held')}; {pair('polar rate')}"),
        ("single EKF with the paper's P0 (100 m), runs ending more than 5 m off: polar with held noise / "
         "Cartesian with held noise", f"{_pct(singles['polar held'])} / {_pct(singles['cartesian held'])}"),
    ]
    return _table(("figure", "value"), rows)


def consistency_table(results: dict) -> str:
    """A single EKF's NEES over 50 runs, per filter (docs/estimator.md, filter-consistency)."""
    labels = {"paper": "the paper's EKF (`cartesian`, `rate`)", "cartesian held": "Cartesian, held noise",
              "polar rate": "polar, rate noise", "polar held": "**polar, held noise (relloc's default)**",
              "polar held alpha 0": "the same with alpha = 0 (full heading update)"}
    rows = []
    for name, label in labels.items():
        n = results[name]
        lo, hi = n.band
        where = "inside the band" if lo <= n.overall <= hi else ("above the band" if n.overall > hi else
                                                                "below the band: conservative")
        mean = f"{n.overall:.2f} ({where})"
        if name == "polar held":
            mean = f"**{mean}**; {_pct(n.share_in_band)} of the times inside"
        above = n.run_nees[n.run_nees > 10]
        count = f"{len(above)}" + (f" ({', '.join(f'{v:.1f}' for v in sorted(above))})" if 0 < len(above) <= 2 else "")
        rows.append((label, mean, f"{np.median(n.run_nees):.2f}", count))
    lo, hi = results["paper"].band
    return (_table(("filter", "NEES mean over runs", "median run", "runs above 10"), rows)
            + f"\n\n{results['paper'].runs} runs; the two-sided 95 % band of the run-averaged NEES is {lo:.2f} to {hi:.2f}.")


def accuracy_table(studies: dict) -> str:
    """The chosen hypothesis's position RMSE per filter, and each time's leader's (what a running
    MHEKF shows: BankResult.online) (docs/estimator.md, filter-accuracy)."""
    labels = {"polar held": "polar, held noise (relloc's default)", "paper": "the paper's EKF (`cartesian`, `rate`)",
              "cartesian held": "Cartesian, held noise"}

    def median(k, column):
        return f"{np.median(studies[k].column(column)):.2f} m"

    rows = [(label, median(k, "filter_position_rmse"), median(k, "filter_online_position_rmse"),
             median(k, "dropout_filter_position_rmse"), median(k, "dropout_filter_online_position_rmse"))
            for k, label in labels.items()]
    return _table(("filter", "position RMSE, median (the hypothesis chosen at the end)", "each time's leader",
                   "with the smoother study's dropouts", "each time's leader, with them"), rows)


def smoother_table(study: SmootherStudy) -> str:
    """The smoother against the filter and the bound (docs/validation.md, smoother-study)."""
    c = study.column
    ratio, heading = c("smoother_position_rmse") / c("bound_position_rms"), c("smoother_heading_rmse") / c("bound_heading_rms")
    runs = len(study.rows)
    lo, hi = nees_band(runs)
    nees, linear, polar = c("smoother_nees"), c("smoother_linear_nees"), c("smoother_polar_nees")

    def inside(v):
        return "inside the band" if lo <= v.mean() <= hi else ("above" if v.mean() > hi else "below")

    rows = [
        ("runs in the right basin, graph's choice among its candidates (best two, one spread apart; more where "
         "the scores tie)",
         f"{_pct(study.share('right_basin_graph'))} (>= 99 %)"),
        ("runs in the right basin, smoother seeded by the chi-count choice", _pct(study.share("right_basin_chi"))),
        ("smoother position RMSE / bound RMS, median over runs",
         f"{np.median(ratio):.2f} (<= 1.2); 90th percentile {np.percentile(ratio, 90):.2f}"),
        ("smoother heading RMSE / bound RMS, median", f"{np.median(heading):.2f}; 90th percentile {np.percentile(heading, 90):.2f}"),
        ("position RMSE, median: smoother / filter (chi-count)",
         f"{np.median(c('smoother_position_rmse')):.2f} m / {np.median(c('filter_position_rmse')):.2f} m"),
        ("heading RMSE, median: smoother", f"{np.degrees(np.median(c('smoother_heading_rmse'))):.2f} deg"),
        (f"smoother NEES (mean over time), median run / mean over runs; 95 % band of the mean {lo:.2f}..{hi:.2f}",
         f"{np.median(nees):.2f} / {nees.mean():.2f} ({inside(nees)}; {np.sum(nees > 9)} of {runs} runs above 9)"),
        ("the same with the linear map of the marginals to x, y (before the curved covariance)",
         f"{np.median(linear):.2f} / {linear.mean():.2f} ({inside(linear)}; {np.sum(linear > 9)} runs above 9)"),
        ("the same in range, bearing and heading (`relloc.evaluation.metrics.polar_nees`)",
         f"{np.median(polar):.2f} / {polar.mean():.2f} ({inside(polar)})"),
        ("with 50 % of ranges lost plus three 10 s bursts of lost ranges and vehicle-1 odometry: runs that complete",
         f"{runs} of {runs}"),
        ("... smoother position RMSE, median, and its ratio to the same seed without dropouts",
         f"{np.median(c('dropout_smoother_position_rmse')):.2f} m, "
         f"{np.median(c('dropout_smoother_position_rmse') / c('smoother_position_rmse')):.2f}"),
        ("... filter position RMSE, median, and its ratio to its own no-dropout RMSE",
         f"{np.median(c('dropout_filter_position_rmse')):.2f} m, "
         f"{np.median(c('dropout_filter_position_rmse') / c('filter_position_rmse')):.2f}"),
    ]
    return _table(("figure", "value (goal)"), rows)


def _table(head, rows) -> str:
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                     + ["| " + " | ".join(str(v) for v in row) + " |" for row in rows])


TABLES = ("mhekf-basin", "smoother-study", "filter-consistency", "filter-accuracy")  # the tables main writes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m relloc.studies.validation",
                                 description="The Monte Carlo validation: MHEKF basins, filter consistency, the smoother study.")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--markdown", nargs="*", default=[], metavar="PAGE",
                    help="docs pages whose tables (between table markers) to rewrite, e.g. docs/validation.md docs/estimator.md")
    ap.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES), metavar="TABLE",
                    help=f"only these tables, and only the studies they need ({', '.join(TABLES)}; default all)")
    args = ap.parse_args(argv)
    w = args.workers

    def basins():
        shares = {name: mhekf_basin_share(workers=w, **FILTERS[name])
                  for name in ("paper", "second order", "polar held", "polar held alpha 0", "cartesian held", "polar rate")}
        singles = {name: single_divergence_rate(workers=w, **FILTERS[name])
                   for name in ("paper", "polar held", "cartesian held")}
        return basin_table(shares, singles)

    def consistency():
        return consistency_table({name: nees_monte_carlo(workers=w, **FILTERS[name])
                                  for name in ("paper", "cartesian held", "polar rate", "polar held", "polar held alpha 0")})

    @functools.cache
    def study(name):  # shared by the smoother-study and filter-accuracy tables
        return smoother_study(workers=w, **FILTERS[name])

    build = {"mhekf-basin": basins, "smoother-study": lambda: smoother_table(study("paper")),
             "filter-consistency": consistency,
             "filter-accuracy": lambda: accuracy_table({k: study(k) for k in ("paper", "polar held", "cartesian held")})}
    tables = {name: build[name]() for name in TABLES if name in args.tables}
    for name, table in tables.items():
        print(f"\n{name}\n\n{table}")
    info = machine()
    for page in args.markdown:
        write_tables(page, {name: t for name, t in tables.items() if name in names_on(page)}, info)
        print(f"wrote {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
