"""One simulated experiment: simulate, drop messages, filter, smooth, and score both against the truth.

The unit of work of a sweep (relloc.studies.sweep) and of the smoother study (relloc.studies.validation). A run
depends only on its inputs and seed, so it gives the same numbers in any process and any order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace

import numpy as np

from relloc.evaluation.agreement import agreement
from relloc.evaluation.basin import ends_in_basin, fleet_truth_optimum, same_basin, same_fleet_basin, truth_optimum
from relloc.evaluation.bound import chain_bound, cramer_rao, fleet_cramer_rao
from relloc.evaluation.metrics import pooled_over_bound, rms_sigmas, score
from relloc.filter.bank import BankResult
from relloc.filter.mhekf import offline_bank, run_mhekf
from relloc.fleet_pipeline import FleetProcessed, process_fleet
from relloc.io.fleet import FleetLog, pair_truth
from relloc.io.gross import without_gross
from relloc.io.log import RANGE, Log
from relloc.pipeline import calibrated
from relloc.settings import Settings, rule_name
from relloc.sim import dropouts
from relloc.sim.fleet import FleetConfig, FleetSimulation, apply_dropouts, simulate_fleet
from relloc.sim.simulator import SimConfig, Simulation, simulate
from relloc.smoother.fleet import FleetResult
from relloc.smoother.graph import Problem
from relloc.smoother.solve import Choice, SmoothResult, above_limit, choose

METRICS = ("ranges", "hypotheses",
           "filter_hypothesis", "filter_position_rmse", "filter_heading_rmse", "filter_final_error", "filter_nees",
           "filter_right_basin", "filter_ambiguous", "filter_nees_vs_smoother", "filter_online_position_rmse",
           "filter_online_heading_rmse",
           "smoother_hypothesis", "smoother_position_rmse", "smoother_heading_rmse", "smoother_final_error",
           "smoother_nees", "smoother_right_basin", "ambiguous", "smoother_misfit",
           "bound_position_rms", "bound_heading_rms")
# a fleet run's (evaluate_fleet): medians over the directly ranged pairs ("pair") or over the vehicles
# but the frame, each in the frame's frame ("position", "bound", "nees")
FLEET_METRICS = ("ranges", "ranged_pairs", "unranged_vehicles",
                 "fleet_pair_rmse", "pairwise_pair_rmse", "fleet_over_pairwise", "bound_pair_rms",
                 "pairwise_bound_pair_rms", "fleet_position_rmse", "fleet_heading_rmse", "fleet_right_basin",
                 "fleet_nees", "fleet_nees_max", "bound_position_rms", "fleet_over_bound", "unranged_position_rmse",
                 "fleet_searches")


@dataclass(frozen=True)
class Evaluation:
    metrics: dict  # METRICS
    bank: BankResult
    choice: Choice
    problem: Problem
    truth_seeded: SmoothResult  # the smoother started from the truth: the right basin's optimum


def evaluate(sim: Simulation, log: Log, settings: Settings, rule: str = "chi", calibrate: bool = False) -> Evaluation:
    """Filter and smoother on `log` (sim's log, perhaps with dropouts), scored against sim's truth;
    with calibrate, the smoother's answer calibrated as relloc process does (pipeline.calibrated).

    The filter's metrics are the hypothesis chosen at the end's over the whole run (filter.csv's);
    filter_online_* are each record time's leader's (BankResult.online). Right basin: the filter's
    final position error is within BASIN_M; the smoother's answer is the
    optimum its graph reaches when started from the truth (basin.same_basin). The bound is the
    Cramer-Rao bound of the log as given (so it counts the dropped messages)."""
    log, _ = without_gross(log, settings.sigma_rho, "the simulated log")  # as relloc process does
    bank = run_mhekf(log, settings)
    problem = Problem(log, settings)
    choice = choose(log, offline_bank(log, bank, settings), settings, problem, rule)  # as relloc process does
    if calibrate:
        choice, problem, _ = calibrated(log, settings, choice, problem, False)
    best = choice.best
    truth_seeded = truth_optimum(problem, sim.truth)
    row = {"ranges": int(np.count_nonzero(log.kind == RANGE)), "hypotheses": bank.n,
           "filter_hypothesis": bank.winner(rule), "smoother_hypothesis": best.hypothesis}
    filtered = bank.estimate(rule)
    scores = {"filter": score(*filtered, sim.truth), "smoother": score(best.t, best.x, best.P, sim.truth)}
    for name, a in scores.items():
        row[f"{name}_position_rmse"], row[f"{name}_heading_rmse"] = a.position_rmse, a.heading_rmse
        row[f"{name}_final_error"], row[f"{name}_nees"] = a.final_position_error, a.mean_nees
    row["filter_right_basin"] = int(ends_in_basin(scores["filter"].final_position_error))
    row["filter_ambiguous"] = int(len(bank.elsewhere(rule)) > 0)  # others at least as likely elsewhere
    row["filter_nees_vs_smoother"] = agreement(filtered, (best.t, best.x)).filter_nees  # as without truth
    online = score(*bank.online(rule), None, sim.truth)  # each time's leader: what a running MHEKF showed
    row["filter_online_position_rmse"], row["filter_online_heading_rmse"] = online.position_rmse, online.heading_rmse
    row["smoother_right_basin"] = int(same_basin(best, truth_seeded))
    row["ambiguous"] = int(choice.ambiguous)
    row["smoother_misfit"] = int(above_limit(best.cost, problem.dof))  # another basin's, or the sigmas too small
    crb = cramer_rao(problem, sim.t, sim.world)
    row["bound_position_rms"], row["bound_heading_rms"] = rms_sigmas(crb)
    return Evaluation(row, bank, choice, problem, truth_seeded)


@dataclass(frozen=True)
class FleetEvaluation:
    metrics: dict  # FLEET_METRICS, and per vehicle (lists in the order of processed.result.vehicles[1:]):
    # vehicle_position_rmse, vehicle_nees, vehicle_bound_rms
    processed: FleetProcessed
    pairwise: dict  # (one, two) -> Choice: the pair smoother on that pair's log alone
    truth_seeded: FleetResult  # the fleet's graph started from the truth: the right basin's optimum


def evaluate_fleet(sim: FleetSimulation, log: FleetLog, settings: Settings, rule: str = "chi") -> FleetEvaluation:
    """The fleet estimator (fleet_pipeline.process_fleet) and, on every directly ranged pair of the
    same log, the pair smoother alone (seeded by the same pairwise MHEKF), scored against sim's
    truth; `rule` picks both's candidates.

    Right basin: the fleet's answer is the optimum its graph reaches from the truth
    (basin.same_fleet_basin). The bound is the fleet graph's Cramer-Rao bound (of the log as given),
    of each vehicle in the frame and of each ranged pair. fleet_over_bound pools a run's vehicles
    (evaluation.metrics.pooled_over_bound)."""
    got = process_fleet(log, settings, truth=sim.truth, workers=1, rule=rule,
                        suspects=False)  # a sweep's worker spawns no pool of its own, nor solves without each vehicle
    log, result, summary = got.fleet, got.result, got.summary  # the log as processed: less its gross ranges
    names = result.vehicles[1:]
    pairs = list(got.banks)
    pairwise, fleet_rmse, pair_rmse, alone_bound = {}, [], [], []
    entries = {(e["one"], e["two"]): e for e in summary["pairs"]}
    for (one, two), bank in got.banks.items():
        entry = entries[one, two]
        pair_log = log.pair(one, two)
        alone = Problem(pair_log, settings)
        pairwise[one, two] = choice = choose(pair_log, got.starts[one, two], settings, alone, rule)
        # the pair's graph alone at the truth: what its own ranges and odometry allow
        alone_bound.append(rms_sigmas(chain_bound(alone, {"1": sim.truth[one], "2": sim.truth[two]})[0])[0])
        times = pair_log.t[pair_log.kind == RANGE]
        pair_rmse.append(score(choice.best.t, choice.best.x, None, pair_truth(sim.truth, one, two), times).position_rmse)
        fleet_rmse.append(entry["smoother_accuracy"]["position_rmse"])
    accuracy = [summary["vehicles"][n]["smoother_accuracy"] for n in names]
    rmse = np.array([a["position_rmse"] for a in accuracy])
    nees = np.array([a["mean_nees"] for a in accuracy])
    crb = fleet_cramer_rao(got.problem, sim.truth)
    bound = np.array([rms_sigmas(b)[0] for b in crb])
    pair_bound = [rms_sigmas(b)[0] for b in fleet_cramer_rao(got.problem, sim.truth, pairs)]
    unranged = [i for i, n in enumerate(names) if not summary["vehicles"][n]["ranged_to_frame"]]
    truth_seeded = fleet_truth_optimum(got.problem, sim.truth)
    row = {"ranges": int(np.count_nonzero(log.kind == RANGE)), "ranged_pairs": len(pairs),
           "unranged_vehicles": len(unranged),
           "fleet_pair_rmse": float(np.median(fleet_rmse)), "pairwise_pair_rmse": float(np.median(pair_rmse)),
           "bound_pair_rms": float(np.median(pair_bound)), "pairwise_bound_pair_rms": float(np.median(alone_bound)),
           "fleet_position_rmse": float(np.median(rmse)),
           "fleet_heading_rmse": float(np.median([a["heading_rmse"] for a in accuracy])),
           "fleet_right_basin": int(same_fleet_basin(result, truth_seeded)),
           "fleet_nees": float(np.mean(nees)), "fleet_nees_max": float(np.max(nees)),
           "bound_position_rms": float(np.median(bound)),
           "fleet_over_bound": pooled_over_bound(rmse, bound),
           "unranged_position_rmse": float(np.median(rmse[unranged])) if unranged else float("nan"),
           "fleet_searches": len(result.searches)}
    row["fleet_over_pairwise"] = row["fleet_pair_rmse"] / row["pairwise_pair_rmse"]
    row["vehicle_position_rmse"], row["vehicle_nees"], row["vehicle_bound_rms"] = rmse.tolist(), nees.tolist(), \
        bound.tolist()
    return FleetEvaluation(row, got, pairwise, truth_seeded)


def metric_names(case) -> tuple:
    """The metrics of a run of `case`: a pair's (a SimConfig) or a fleet's (a FleetConfig)."""
    return FLEET_METRICS if isinstance(case, FleetConfig) else METRICS


@dataclass(frozen=True)
class Params:
    """What a sweep varies between runs (besides the seed); defaults are the base case's. The
    first five and late_share, late_delay are the run's dropouts (sim.dropouts.Dropouts, which says
    what each means); the fields are flat because a sweep file names them as its axes and the store
    keys its runs by them."""

    range_loss: float = 0.0
    odom1_loss: float = 0.0
    burst_count: int = 0
    burst_length: float = 0.0
    burst_target: str = "both"
    outlier_share: float | None = None  # share of non-line-of-sight ranges (None: the base's)
    n_eta: int | None = None  # bearing hypotheses (None: the base's)
    rule: str = "chi"  # selection rule of the filter's answer and the smoother's candidates
    n_vehicles: int | None = None  # a fleet's size (None: a pair's run); range_loss is then each link's
    late_share: float = 0.0  # share of the messages that arrive late (a pair's), by late_delay on average [s]
    late_delay: float = 0.0
    late: str | None = None  # what the filter does with a late message (settings.late; None: the base's)

    @property
    def dropouts(self) -> dropouts.Dropouts:
        return dropouts.Dropouts(**{f.name: getattr(self, f.name) for f in fields(dropouts.Dropouts) if hasattr(self, f.name)})

    def __post_init__(self):  # 0 and 0.0 are one parameter value (and one store key); so are a rule and its alias
        for name in ("range_loss", "odom1_loss", "burst_length", "outlier_share", "late_share", "late_delay"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "rule", rule_name(self.rule))


def run(sim_config: SimConfig | FleetConfig, settings: Settings, p: Params, seed: int) -> dict:
    """One run: {"status": "ok" or "failed", "error", "metrics" (METRICS; a fleet's, FLEET_METRICS),
    "seconds"}; a FleetConfig is a fleet's run (evaluate_fleet), its dropouts per link.

    A run that raises is recorded as failed with its error, so that one bad seed does not stop a
    sweep of thousands; its metrics are NaN."""
    start = time.perf_counter()
    try:
        if p.n_eta is not None:
            settings = settings.replace(n_eta=p.n_eta)
        if p.late is not None:
            settings = settings.replace(late=p.late)
        if isinstance(sim_config, FleetConfig):
            cfg = sim_config if p.n_vehicles is None else replace(sim_config, n_vehicles=p.n_vehicles)
            if p.outlier_share is not None:
                cfg = replace(cfg, motion=replace(cfg.motion, outlier_share=p.outlier_share))
            sim = simulate_fleet(cfg, seed)
            metrics = evaluate_fleet(sim, apply_dropouts(p.dropouts, sim.log, seed), settings, p.rule).metrics
        else:
            if p.outlier_share is not None:
                sim_config = replace(sim_config, outlier_share=p.outlier_share)
            sim = simulate(sim_config, seed)
            metrics = evaluate(sim, p.dropouts.apply(sim.log, seed), settings, p.rule).metrics
        status, error = "ok", ""
    except Exception as err:  # noqa: BLE001 - recorded, counted and shown by the sweep
        text = " ".join(str(err).split())  # GTSAM's messages run over many lines
        metrics = {k: float("nan") for k in metric_names(sim_config)}
        status, error = "failed", f"{type(err).__name__}: {text}"[:300]
    return {"status": status, "error": error, "metrics": metrics, "seconds": time.perf_counter() - start}
