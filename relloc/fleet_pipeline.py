"""relloc process of a fleet log: the pairwise MHEKFs, the fleet smoother seeded by them, files,
summary and figures (docs/formats.md, "Fleets")."""

from __future__ import annotations

import time
from concurrent.futures import as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from relloc.evaluation import plots
from relloc.evaluation.agreement import agreement
from relloc.evaluation.metrics import blind_stretches, score
from relloc.filter.arrival import on_time
from relloc.filter.mhekf import run_mhekf
from relloc.geometry import relative_pose
from relloc.io.fleet import FleetLog, frame_truth, pair_truth, write_fleet_estimates
from relloc.io.gross import without_gross
from relloc.io.log import RANGE, Log, check_values, earlier_outputs, staged_folder, write_tum
from relloc.pipeline import blind_share, dropout_spans, odometry_gaps, write_summary
from relloc.progress import bar as progress_bar
from relloc.settings import Settings
from relloc.smoother.calibration import CalibrationEstimate, calibrate_thinned
from relloc.smoother.fleet import (
    Candidate,
    FleetProblem,
    FleetResult,
    smooth_fleet,
    with_fleet_covariance,
    without_each,
)
from relloc.smoother.fleet import ambiguous as fleet_ambiguous
from relloc.smoother.graph import ESTIMATE_STEP
from relloc.smoother.noise import held_out_folds, validated
from relloc.smoother.solve import above_limit, final_sigma, fit, heading_undetermined
from relloc.workers import default_workers
from relloc.workers import pool as workers_pool

POOL_ROWS = 20_000  # a smaller log's pairwise MHEKFs take less than a worker's start (about 2 s): run here


@dataclass(frozen=True)
class FleetProcessed:
    fleet: FleetLog
    problem: FleetProblem
    banks: dict  # (one, two) -> BankResult of the pair log (one vehicle 1, two vehicle 2)
    starts: dict  # the same, whose candidates started the search: banks, or of the log in time order (filter.arrival)
    result: FleetResult
    filters: dict  # name -> (t, x, P): the pairwise filter of each vehicle ranged directly to the frame
    summary: dict  # summary.json
    calibration: CalibrationEstimate | None = None  # with calibrate


def pairwise_banks(fleet: FleetLog, settings: Settings, frame: str, progress: bool | None = False,
                   workers: int | None = None) -> dict:
    """The MHEKF of every pair that has ranges, the frame (where in the pair) as vehicle 2; the pairs
    are independent, so run `workers` at a time in spawned processes (default: a worker per core
    from POOL_ROWS rows, none below)."""
    jobs = {}
    for a, b, _ in fleet.ranged_pairs():
        one, two = (b, a) if a == frame else (a, b)
        jobs[one, two] = fleet.pair(one, two)
    bar = progress_bar(len(jobs), "pair", "pairwise MHEKFs", progress)
    workers = min(workers or (default_workers() if len(fleet.t) >= POOL_ROWS else 1), len(jobs))
    banks = {}
    if workers <= 1:
        for key, log in jobs.items():
            banks[key] = run_mhekf(log, settings, False, covariances=False)
            bar.update()
    else:
        with workers_pool(workers) as executor:
            futures = {executor.submit(run_mhekf, log, settings, False, covariances=False): key
                       for key, log in jobs.items()}
            for future in as_completed(futures):
                try:
                    banks[futures[future]] = future.result()
                except BrokenProcessPool:
                    one, two = futures[future]
                    raise ValueError(f"the worker process of the pairwise MHEKF {one}-{two} died (a crash, or the "
                                     "kernel's out-of-memory killer)") from None
                bar.update()
    bar.close()
    return {key: banks[key] for key in jobs}  # in the pairs' order, whichever finished first


def process_fleet(fleet: FleetLog, settings: Settings = Settings(), *, frame: str | None = None,
                  truth: dict | None = None, progress: bool | None = False, workers: int | None = None, auto_noise: bool = False,
                  calibrate: bool = False, source: str = "the log", rule: str = "chi",
                  suspects: bool = True) -> FleetProcessed:
    """The pairwise MHEKFs, their top candidates (settings.top_k by `rule`, settings.RULES) the fleet
    smoother's search starts, on the log less the ranges no motion explains (io.gross, warned of as
    `source`'s); `truth`: world records (io.fleet.read_world_truth), for the scores;
    `workers`: processes for the pairwise MHEKFs and a large fleet's search (1: none); with
    auto_noise, first the noise levels estimated from the fleet graph (smoother.noise.validated, as
    for a pair), then all of it with them; with calibrate, the fleet's optimum then calibrated
    (smoother.calibration, as for a pair); with suspects, where the optimum costs more than the
    noise model allows, the graph solved without each vehicle in turn (smoother.fleet.without_each),
    and the fit's warning names those without which the others fit."""
    if not isinstance(fleet, FleetLog) or not isinstance(settings, Settings):
        raise TypeError(f"process_fleet takes a FleetLog (read_fleet_log) and Settings, got {type(fleet).__name__} and "
                        f"{type(settings).__name__}" + (" (a pair's Log goes to process)" if isinstance(fleet, Log) else ""))
    check_values(fleet, source)  # a FleetLog built in Python: what read_fleet_log checks of a file's values
    frame = fleet.frame(frame)
    fleet, gross_ranges = without_gross(fleet, settings.sigma_rho, source)
    noise, noise_seconds = None, 0.0
    if auto_noise:
        begin = time.perf_counter()
        held_out_folds(fleet.t[fleet.kind == RANGE])  # enough ranges, before the work
        banks = pairwise_banks(on_time(fleet), settings, frame, progress, workers)  # offline, as the starts below
        first = smooth_fleet(FleetProblem(fleet, settings, frame, grid_step=ESTIMATE_STEP), _candidates(banks, settings, rule),
                             progress, covariance=False, workers=workers)
        noise = validated(lambda s: FleetProblem(fleet, s, frame, grid_step=ESTIMATE_STEP), first.values, settings,
                          progress)
        given, settings = settings.sigma_rho, noise.settings
        noise_seconds = time.perf_counter() - begin
        fleet, more = without_gross(fleet, settings.sigma_rho, source, after=given)  # at the noise found, as a pair's
        gross_ranges += more
    start = time.perf_counter()
    banks = pairwise_banks(fleet, settings, frame, progress, workers)
    # the search's starts offline: of the log in time order where messages arrived late (filter.mhekf.offline_bank)
    starts = pairwise_banks(on_time(fleet), settings, frame, progress, workers) if fleet.has_late else banks
    filtered = time.perf_counter()
    problem = FleetProblem(fleet, settings, frame)
    result = smooth_fleet(problem, _candidates(starts, settings, rule), progress, covariance=not calibrate, workers=workers)
    calibration = None
    if calibrate:
        calibration, problem, values = calibrate_thinned(
            lambda theta, step: FleetProblem(fleet, settings, frame, theta, step), problem, result.values, progress)
        if calibration.kept:
            result = replace(result, x=problem.estimate(values), cost=float(problem.graph.error(values)), values=values)
        result = with_fleet_covariance(problem, result)
        result = replace(result, ambiguous=fleet_ambiguous(result, settings))
    smoothed = time.perf_counter()
    without = (without_each(problem, result.values, workers, progress)
               if suspects and above_limit(result.cost, problem.dof) else ())
    suspected = time.perf_counter()
    filters = {}
    for (one, two), bank in banks.items():
        if two == frame:
            k = bank.winner(rule)
            bank = bank.with_covariances(fleet.pair(one, two), settings, [k])
            banks[one, two] = bank
            filters[one] = bank.estimate(rule)
    filters = {name: filters[name] for name in result.vehicles if name in filters}  # the fleet's order, as smoother.csv
    for name, (t, x, P) in {**filters, **{n: (result.t, result.x[j], result.P[j])
                                        for j, n in enumerate(result.vehicles[1:])}}.items():
        if not (np.isfinite(x).all() and np.isfinite(P).all()):
            raise ValueError(f"vehicle {name}: an estimate or covariance is not finite: a numerical failure")
    seconds = {"filter": filtered - start, "smoother": smoothed - filtered, **result.seconds}
    if noise is not None:
        seconds["auto_noise"] = noise_seconds
    if calibration is not None:
        seconds["calibration"] = sum(calibration.seconds)
    if without:
        seconds["without_each"] = suspected - smoothed
    summary = _summary(fleet, problem, banks, starts, result, filters, truth, settings, seconds, rule, without)
    odometry_gaps(fleet, dict(enumerate(fleet.vehicles)), fleet.vehicles.index(frame), source)
    for name in result.vehicles[1:]:  # warned of as a pair is, each vehicle by its own ranges
        blind_share(ranges_of(fleet, name), result.t, name)
    if noise is not None:
        summary["auto_noise"] = noise.to_json()
    if calibration is not None:
        summary["calibration"] = calibration.to_json()
    summary["gross_ranges"] = gross_ranges
    return FleetProcessed(fleet, problem, banks, starts, result, filters, summary, calibration)


def _hypotheses(bank, settings: Settings, rule: str, pairs: int) -> list[int]:
    """A pair's top candidates (settings.top_k by `rule`); of a fleet of two (one pair), also those
    its scores cannot tell from them (BankResult.unresolved), as the pair's smoother takes them: the
    search of two vehicles is the pair's choice. Among more, the search ranks a newcomer's
    placements by the grown graph, whose other ranges tell basins apart (fleet-4: all of 50 runs in
    the right basin without them; a three-vehicle fleet of 30 s would have had three more a pair)."""
    return bank.candidates(settings.top_k, rule, settings.candidate_spacing, tied=pairs == 1)


def _candidates(banks: dict, settings: Settings, rule: str = "chi") -> list:
    """Every pair's candidates (_hypotheses), where the search starts."""
    return [Candidate(one, two, i, bank.t, bank.x[:, i]) for (one, two), bank in banks.items()
            for i in _hypotheses(bank, settings, rule, len(banks))]


def _pair_estimate(result: FleetResult, one: str, two: str) -> np.ndarray:
    """Vehicle `one`'s smoothed pose in vehicle `two`'s frame (K, 3), from the fleet's estimates."""
    def in_frame(name):
        return np.zeros_like(result.x[0]) if name == result.frame else result.x[result.vehicles.index(name) - 1]
    return relative_pose(np.stack([in_frame(one), in_frame(two)], axis=-2))


def _suspects(without: tuple) -> str:
    """The fit warning's end: the vehicles without which the others fit (smoother.fleet.without_each),
    else the nearest, and those that could not be checked (without them the rest falls apart: in a
    chain of four, the two in the middle)."""
    def named(rows):
        return " or ".join(w["vehicle"] for w in rows)

    def it(rows, one, more):
        return one if len(rows) == 1 else more

    fit = [w for w in without if w["fits"]]
    scored = [w for w in without if w["fits"] is False]
    parts = []
    if fit:
        parts.append(f"without vehicle {named(fit)} the others fit ("
                     + ", ".join(f"{w['cost']:.1f} against {w['limit']:.1f}" for w in fit)
                     + f"): suspect {it(fit, 'its', 'their')} odometry or the ranges to {it(fit, 'it', 'them')}")
    elif scored:
        least = min(scored, key=lambda w: w["cost"] / w["limit"])
        which = "any one vehicle" if len(scored) == len(without) else f"vehicle {named(scored)}"
        nearest = "" if len(scored) == 1 else f"the nearest: without vehicle {least['vehicle']}, "
        parts.append(f"without {which} the others do not fit either ({nearest}{least['cost']:.1f} "
                     f"against {least['limit']:.1f})")
    split = [w for w in without if w["cost"] is None and w["split"]]
    failed = [w for w in without if w["cost"] is None and not w["split"]]
    if split:
        parts.append(f"without vehicle {named(split)} the others are not held together by ranges, so "
                     f"{it(split, 'it is', 'they are')} not checked")
    if failed:
        parts.append(f"without vehicle {named(failed)} the others could not be solved, so "
                     f"{it(failed, 'it is', 'they are')} not checked")
    return "".join(f"; {part}" for part in parts)


def _summary(fleet, problem, banks, starts, result, filters, truth, settings, seconds, rule, without) -> dict:
    frame = result.frame
    links = problem.links()
    placements = {p["vehicle"]: p for p in result.placements}
    vehicles = {}
    for j, name in enumerate(result.vehicles[1:], start=1):
        mine = np.any(problem.range_ends == j, axis=1)
        entry = {"ranges": int(mine.sum()), "ranged_to_frame": bool(links[0, j]), "placement": placements.get(name),
                 "ambiguous": bool(result.ambiguous[j - 1]), "regularised": bool(result.regularised[j - 1]),
                 "heading_undetermined": heading_undetermined(result.P[j - 1]), "final": result.x[j - 1, -1].tolist(),
                 "final_sigma": final_sigma(result.P[j - 1])}
        rel = pair_truth(truth, name, frame) if truth is not None and name in truth else None
        if rel is not None:
            entry["smoother_accuracy"] = score(result.t, result.x[j - 1], result.P[j - 1], rel,
                                               problem.range_t[mine]).to_json()
            if name in filters:
                entry["filter_accuracy"] = score(*filters[name], rel, problem.range_t[mine]).to_json()
        if name in filters:
            bank = banks[name, frame]
            entry["filter_hypothesis"] = bank.winner(rule)
            entry["filter_leads_from"] = bank.leads_from(rule)
            entry["filter_as_likely_elsewhere"] = len(bank.elsewhere(rule))
            agreed = agreement(filters[name], (result.t, result.x[j - 1]))
            if agreed is not None:
                entry["filter_vs_smoother"] = agreed.to_json()
            if rel is not None:
                entry["filter_online_accuracy"] = score(*bank.online(rule), None, rel, problem.range_t[mine]).to_json()
        vehicles[name] = entry
    pairs = []
    for (one, two), bank in starts.items():
        entry = {"one": one, "two": two, "ranges": int(bank.n_ranges[-1]), "hypotheses": bank.n,
                 "candidates": [int(i) for i in _hypotheses(bank, settings, rule, len(starts))]}
        if truth is not None and one in truth and two in truth:
            rel = pair_truth(truth, one, two)
            pair_ranges = fleet.pair(one, two)
            accuracy = score(result.t, _pair_estimate(result, one, two), None, rel,
                             pair_ranges.t[pair_ranges.kind == RANGE])
            entry["smoother_accuracy"] = accuracy.to_json()
        pairs.append(entry)
    spans = {name: dropout_spans(fleet.pair(name, frame)) for j, name in enumerate(result.vehicles[1:], start=1)
             if links[0, j]}
    blind = {name: blind_spans(fleet, name) for name in result.vehicles}
    return {"frame": frame, "rule": rule, "vehicles": vehicles, "pairs": pairs,
            "smoother": {"cost": result.cost, "iterations": result.iterations, "placements": list(result.placements),
                         "restarts": list(result.restarts), "softened": list(result.softened),
                         "searches": list(result.searches),
                         "fit": fit(result.cost, problem.dof, "the fleet's optimum", _suspects(without)),
                         "without_each": list(without)},
            "seconds": seconds, "settings": dict(settings.__dict__),
            "dropouts": {name: _spent(s) for name, s in spans.items()},
            "blind": {name: _spent(s) for name, s in blind.items()}}


def _spent(spans: np.ndarray) -> dict:
    return {"spans": len(spans), "seconds": float(np.sum(spans[:, 1] - spans[:, 0]))}


def ranges_of(fleet: FleetLog, name: str) -> np.ndarray:
    """The times of vehicle `name`'s ranges, to any vehicle."""
    i = fleet.vehicles.index(name)
    return fleet.t[(fleet.kind == RANGE) & ((fleet.vehicle == i) | (fleet.peer == i))]


def blind_spans(fleet: FleetLog, name: str) -> np.ndarray:
    """(n, 2) where vehicle `name` is blind: further than BLIND_S from any range of its, to any
    vehicle (the accuracy's seen/blind split); there odometry alone holds its place in the fleet."""
    return blind_stretches(ranges_of(fleet, name), float(fleet.t[0]), float(fleet.t[-1]))


def write_fleet_outputs(processed: FleetProcessed, out, truth: dict | None = None) -> list[Path]:
    """smoother.csv and filter.csv (a leading vehicle column), a TUM file per vehicle (smoother_ID.tum,
    filter_ID.tum, truth_ID.tum), summary.json, errors.png (per vehicle) and map.png, staged inside
    `out` and moved in together (io.log.staged_folder)."""
    result, frame = processed.result, processed.result.frame
    names = result.vehicles[1:]
    rels = {name: pair_truth(truth, name, frame) if truth is not None and name in truth else None for name in names}
    with staged_folder(out, leftovers=earlier_outputs(out)) as stage:
        write_fleet_estimates({n: (result.t, result.x[j], result.P[j]) for j, n in enumerate(names)},
                              stage / "smoother.csv")
        if processed.filters:
            write_fleet_estimates(processed.filters, stage / "filter.csv")
        for j, name in enumerate(names):
            write_tum(result.t, result.x[j], stage / f"smoother_{name}.tum")
            if name in processed.filters:
                t, x, _ = processed.filters[name]
                write_tum(t, x, stage / f"filter_{name}.tum")
            if rels[name] is not None:
                write_tum(rels[name].t, rels[name].x, stage / f"truth_{name}.tum")
        plots.fleet_errors({name: (processed.filters.get(name), (result.t, result.x[j], result.P[j]), rels[name],
                                   blind_spans(processed.fleet, name)) for j, name in enumerate(names)},
                           stage / "errors.png", frame)
        paths = {name: processed.problem.poses(result.values, j) for j, name in enumerate(result.vehicles)}
        truths = frame_truth(truth, frame, float(processed.problem.grid[0])) if truth is not None else {}
        plots.fleet_map(paths, truths, stage / "map.png", frame)
        write_summary(processed.summary, stage)
        written = sorted(p.name for p in stage.iterdir())
    return [Path(out) / name for name in written]

