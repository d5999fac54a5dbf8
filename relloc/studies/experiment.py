"""One simulated experiment: simulate, drop messages, filter, smooth, and score both against the truth.

The unit of work of a sweep (relloc.studies.sweep) and of the smoother study (relloc.studies.validation). A run
depends only on its inputs and seed, so it gives the same numbers in any process and any order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace

import numpy as np

from relloc.evaluation.basin import ends_in_basin, same_basin, truth_optimum
from relloc.evaluation.bound import cramer_rao
from relloc.evaluation.metrics import rms_sigmas, score
from relloc.filter.bank import BankResult
from relloc.filter.mhekf import run_mhekf
from relloc.io.log import RANGE, Log
from relloc.settings import Settings, rule_name
from relloc.sim import dropouts
from relloc.sim.simulator import SimConfig, Simulation, simulate
from relloc.smoother.graph import Problem
from relloc.smoother.solve import Choice, SmoothResult, choose

METRICS = ("ranges", "hypotheses",
           "filter_hypothesis", "filter_position_rmse", "filter_heading_rmse", "filter_final_error", "filter_nees",
           "filter_right_basin",
           "smoother_hypothesis", "smoother_position_rmse", "smoother_heading_rmse", "smoother_final_error",
           "smoother_nees", "smoother_right_basin", "ambiguous",
           "bound_position_rms", "bound_heading_rms")


@dataclass(frozen=True)
class Evaluation:
    metrics: dict  # METRICS
    bank: BankResult
    choice: Choice
    problem: Problem
    truth_seeded: SmoothResult  # the smoother started from the truth: the right basin's optimum


def evaluate(sim: Simulation, log: Log, settings: Settings, rule: str = "chi") -> Evaluation:
    """Filter and smoother on `log` (sim's log, perhaps with dropouts), scored against sim's truth.

    Right basin: the filter's final position error is within BASIN_M; the smoother's answer is the
    optimum its graph reaches when started from the truth (basin.same_basin). The bound is the
    Cramer-Rao bound of the log as given (so it counts the dropped messages)."""
    bank = run_mhekf(log, settings)
    problem = Problem(log, settings)
    choice = choose(log, bank, settings, problem, rule)
    best = choice.best
    truth_seeded = truth_optimum(problem, sim.truth)
    row = {"ranges": int(np.count_nonzero(log.kind == RANGE)), "hypotheses": bank.n,
           "filter_hypothesis": bank.winner(rule), "smoother_hypothesis": best.hypothesis}
    scores = {"filter": score(*bank.estimate(rule), sim.truth), "smoother": score(best.t, best.x, best.P, sim.truth)}
    for name, a in scores.items():
        row[f"{name}_position_rmse"], row[f"{name}_heading_rmse"] = a.position_rmse, a.heading_rmse
        row[f"{name}_final_error"], row[f"{name}_nees"] = a.final_position_error, a.mean_nees
    row["filter_right_basin"] = int(ends_in_basin(scores["filter"].final_position_error))
    row["smoother_right_basin"] = int(same_basin(best, truth_seeded))
    row["ambiguous"] = int(choice.ambiguous)
    crb = cramer_rao(problem, sim.t, sim.world)
    row["bound_position_rms"], row["bound_heading_rms"] = rms_sigmas(crb)
    return Evaluation(row, bank, choice, problem, truth_seeded)


@dataclass(frozen=True)
class Params:
    """What a sweep varies between runs (besides the seed); defaults are the base case's. The
    first five are the run's dropouts (sim.dropouts.Dropouts, which says what each means); the
    fields are flat because a sweep file names them as its axes and the store keys its runs by them."""

    range_loss: float = 0.0
    odom1_loss: float = 0.0
    burst_count: int = 0
    burst_length: float = 0.0
    burst_target: str = "both"
    outlier_share: float | None = None  # share of non-line-of-sight ranges (None: the base's)
    n_eta: int | None = None  # bearing hypotheses (None: the base's)
    rule: str = "chi"  # selection rule of the filter's answer and the smoother's candidates

    @property
    def dropouts(self) -> dropouts.Dropouts:
        return dropouts.Dropouts(**{f.name: getattr(self, f.name) for f in fields(dropouts.Dropouts) if hasattr(self, f.name)})

    def __post_init__(self):  # 0 and 0.0 are one parameter value (and one store key); so are a rule and its alias
        for name in ("range_loss", "odom1_loss", "burst_length", "outlier_share"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "rule", rule_name(self.rule))


def run(sim_config: SimConfig, settings: Settings, p: Params, seed: int) -> dict:
    """One run: {"status": "ok" or "failed", "error", "metrics" (METRICS), "seconds"}.

    A run that raises is recorded as failed with its error, so that one bad seed does not stop a
    sweep of thousands; its metrics are NaN."""
    start = time.perf_counter()
    try:
        if p.outlier_share is not None:
            sim_config = replace(sim_config, outlier_share=p.outlier_share)
        if p.n_eta is not None:
            settings = settings.replace(n_eta=p.n_eta)
        sim = simulate(sim_config, seed)
        metrics = evaluate(sim, p.dropouts.apply(sim.log, seed), settings, p.rule).metrics
        status, error = "ok", ""
    except Exception as err:  # noqa: BLE001 - recorded, counted and shown by the sweep
        text = " ".join(str(err).split())  # GTSAM's messages run over many lines
        metrics, status, error = {k: float("nan") for k in METRICS}, "failed", f"{type(err).__name__}: {text}"[:300]
    return {"status": status, "error": error, "metrics": metrics, "seconds": time.perf_counter() - start}

