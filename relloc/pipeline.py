"""relloc process: the MHEKF, then the smoother over its best hypotheses; files, summary, figures."""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from relloc.evaluation import plots
from relloc.evaluation.agreement import Agreement, agreement
from relloc.evaluation.metrics import BLIND_S, Accuracy, blind_at, blind_stretches, score
from relloc.filter.bank import BankResult, check_finite
from relloc.filter.mhekf import offline_bank, run_mhekf
from relloc.io.fleet import FleetLog
from relloc.io.gross import without_gross
from relloc.io.log import (
    ODOM,
    PROCESS_OUTPUTS,
    RANGE,
    Log,
    Truth,
    atomic_write,
    check_log,
    earlier_outputs,
    staged_folder,
    write_tum,
)
from relloc.settings import RULES, Settings
from relloc.sim import dropouts
from relloc.smoother.calibration import CalibrationEstimate, calibrate_thinned
from relloc.smoother.covariance import with_covariance
from relloc.smoother.graph import Problem
from relloc.smoother.noise import NoiseEstimate, estimate_noise
from relloc.smoother.solve import Choice, choose, fit, heading_undetermined


def _as_json(obj, **after) -> dict:
    """A summary part's fields in order, each of `after`'s keys followed by its dict, the accuracies
    last (docs/formats.md's order)."""
    out = {}
    for k, v in asdict(obj).items():
        if not k.endswith("accuracy"):
            out[k] = v
        out.update(after.get(k, {}))
    return {**out, **{k: v.to_json() for k, v in vars(obj).items() if isinstance(v, Accuracy)}}


@dataclass(frozen=True)
class FilterSummary:
    """The MHEKF's answer: the chi-count winner, the likelihood rule's, and the scores of the
    one `rule` picked (filter.csv's)."""

    hypothesis: int  # filter.csv's: the winner by `rule` (the chi-count's by default)
    hypothesis_nis: int  # the likelihood rule's winner (the key keeps the rule's old name)
    chi_count: int  # of the rule's winner
    ranges: int
    diverged: int
    accuracy: Accuracy | None = None  # with truth: the rule's winner, filter.csv
    leads_from: float | None = None  # the time from which the rule's winner leads (BankResult.leads_from)
    as_likely_elsewhere: int = 0  # hypotheses at least as likely as the winner outside its region (BankResult.elsewhere)
    online_accuracy: Accuracy | None = None  # with truth: each time's leader by the rule against it (BankResult.online)
    rule: str = "chi"  # the selection rule of filter.csv and of the smoother's candidates

    @property
    def ambiguous(self) -> bool:
        return self.as_likely_elsewhere > 0

    def to_json(self) -> dict:
        return _as_json(self, as_likely_elsewhere={"ambiguous": self.ambiguous})


@dataclass(frozen=True)
class CandidateSummary:
    hypothesis: int
    cost: float
    chi_count: int
    final: list  # [px, py, dpsi] at the end


@dataclass(frozen=True)
class SmootherSummary:
    """The smoother's choice among its candidates, how it was reached, and its scores."""

    hypothesis: int
    cost: float
    iterations: int
    ambiguous: bool
    regularised: bool
    failed: list
    restarts: list
    candidates: list  # CandidateSummary
    accuracy: Accuracy | None = None  # with truth
    fit: dict | None = None  # the cost against what the noise model allows (smoother.solve.fit)
    heading_undetermined: bool = False  # its sigma somewhere above a uniform angle's (solve.heading_undetermined)


@dataclass(frozen=True)
class Summary:
    """What relloc process found (summary.json is its to_json())."""

    hypotheses: int
    filter: FilterSummary
    smoother: SmootherSummary
    seconds: dict  # filter, smoother, smoother_optimise, smoother_marginals (and auto_noise)
    settings: Settings  # as used (as estimated, with auto_noise)
    dropouts: dict  # spans, seconds: gaps in the ranges or in either vehicle's odometry
    auto_noise: NoiseEstimate | None = None  # with auto_noise
    nonpositive_ranges: int = 0  # ranges at or below zero (noise on close passes), used as measured
    blind_share: float = 0.0  # share of the estimates further than BLIND_S from any range: dead reckoning
    settings_source: str = "given"  # where the settings came from: "log" (settings.for_log) or --settings' file
    calibration: CalibrationEstimate | None = None  # with calibrate
    gross_ranges: int = 0  # ranges no motion explains, left out before the work (io.gross)
    filter_vs_smoother: Agreement | None = None  # the filter against the smoother, without truth

    def to_json(self) -> dict:
        out = {"hypotheses": self.hypotheses, "filter": self.filter.to_json(), "smoother": _as_json(self.smoother)}
        if self.filter_vs_smoother is not None:
            out["filter_vs_smoother"] = self.filter_vs_smoother.to_json()
        out.update({"seconds": dict(self.seconds), "settings": dict(self.settings.__dict__)})
        if self.auto_noise is not None:
            out["auto_noise"] = self.auto_noise.to_json()
        out["dropouts"] = dict(self.dropouts)
        out["nonpositive_ranges"] = self.nonpositive_ranges
        out["blind_share"] = self.blind_share
        out["settings_source"] = self.settings_source
        if self.calibration is not None:
            out["calibration"] = self.calibration.to_json()
        out["gross_ranges"] = self.gross_ranges
        return out


@dataclass(frozen=True)
class Processed:
    bank: BankResult  # the MHEKF: every hypothesis's trajectory and scores, the winners' covariances
    choice: Choice
    summary: Summary
    spans: np.ndarray  # (n, 2) dropouts found in the log: gaps in the ranges or in either vehicle's odometry
    problem: Problem  # the smoother's graph, with the settings used (as estimated, with auto_noise) and the calibration


def blind_share(range_times, t, vehicle: str | None = None) -> float:
    """The share of the estimates at `t` further than BLIND_S from every range, with a warning where
    it is over half: a pair's, or a fleet `vehicle`'s by its own ranges."""
    share = float(np.mean(blind_at(range_times, t)))
    if share > 0.5:
        who, whose, ranges = (f"vehicle {vehicle}: ", "its", "range of its") if vehicle else ("", "the", "range")
        warnings.warn(f"{who}{100 * share:.1f} % of {whose} estimates are more than {BLIND_S:g} s from any {ranges}: "
                      "there the answer is odometry alone, its uncertainty growing", stacklevel=3)
    return share


ODOMETRY_GAP_S = 10.0  # a vehicle's odometry silent longer than this is warned of (odometry_gaps)


def _span(log) -> tuple[float, float]:
    """The first and last time of the log's odometry and ranges: heading rows before them (a
    review's: rows at t = 0 before odometry from 20 s) are no stretch of the estimates'."""
    times = log.t[(log.kind == ODOM) | (log.kind == RANGE)]
    return float(times.min()), float(times.max())


def odometry_gaps(log, vehicles: dict, frame, source: str) -> list[tuple]:
    """(name, start, end) of each stretch of the log's span over ODOMETRY_GAP_S long without a
    message of a vehicle's odometry, before its first or after its last, or between two of the
    `frame` vehicle's own (the others' are the link's dropouts, counted as such), `vehicles`
    {code: name}, each warned of: there the estimator takes the vehicle to stand still (before its
    first message) or holds its last message, its noise growing, so the ranges alone place it; and
    the estimates, at the frame vehicle's odometry times, have none there (a review's find: with
    vehicle 2's odometry stopping at 50 s of 100, smoother.csv ended at 50 s, without a word)."""
    found = []
    first, last = _span(log)
    for code, name in vehicles.items():
        times = np.unique(log.t[(log.kind == ODOM) & (log.vehicle == code)])
        if not len(times):
            continue
        edges = np.concatenate([[first], times, [last]])
        long = np.diff(edges) > ODOMETRY_GAP_S
        if code != frame:
            long[1:-1] = False
        for i in np.flatnonzero(long):
            start, end = float(edges[i]), float(edges[i + 1])
            found.append((name, start, end))
            how = ("the vehicle is taken to stand still until its first message" if i == 0 else
                   "its last message is held across it")
            rows = "; the estimates, at its odometry's times, have none there" if code == frame else ""
            to_end = ", to the log's end" if i == len(edges) - 2 else ""
            warnings.warn(f"{source}: vehicle {name}'s odometry has no message from t = {start:.10g} to {end:.10g} s "
                          f"({end - start:.1f} s{to_end}): {how}, its uncertainty growing, so the ranges alone place "
                          f"it there{rows}", stacklevel=3)
    return found


def dropout_spans(log: Log, min_seconds: float = 1.0) -> np.ndarray:
    """Where the ranges or either vehicle's odometry stop for more than three of their periods and a
    second, between two messages, from the last one to the log's end, or (the odometry) from the
    log's start to its first message; overlapping ones merged."""
    found = []
    first, last = _span(log)
    streams = [(log.t[log.kind == RANGE], False)] + [
        (log.t[(log.kind == ODOM) & (log.vehicle == code)], True) for code in (1, 2)]
    for times, leading in streams:
        if not len(times):
            continue
        found.append(dropouts.gaps(times, min_seconds=min_seconds))
        period = np.median(np.diff(np.unique(times))) if len(np.unique(times)) > 1 else 0.0
        if last - times[-1] > max(3.0 * period, min_seconds):
            found.append(np.array([[times[-1], last]]))
        if leading and times[0] - first > max(3.0 * period, min_seconds):
            found.append(np.array([[first, times[0]]]))
    spans = np.concatenate(found) if sum(map(len, found)) else np.empty((0, 2))
    merged = []  # a gap in the ranges and one in the odometry may overlap: their union
    for start, end in spans[np.argsort(spans[:, 0], kind="stable")]:
        if merged and start <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append([start, end])
    return np.array(merged).reshape(-1, 2)


def strict_json(value, where: str = "", nulls: dict | None = None):
    """`value` with every float that is not finite replaced by None, its place and reason noted in
    `nulls`: summary.json is strict JSON, which has no NaN or inf."""
    if isinstance(value, dict):
        return {k: strict_json(v, f"{where}.{k}" if where else str(k), nulls) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v, f"{where}[{i}]", nulls) for i, v in enumerate(value)]
    if isinstance(value, float) and not np.isfinite(value):
        if nulls is not None:
            nulls[where] = f"not a finite number ({value})"
        return None
    return value


def write_summary(summary: dict, stage: Path) -> None:
    """summary.json written strictly (strict_json's nulls said under `null_because`), last of a run's
    outputs: its `outputs` names every file in `stage`, itself too (what a later run may remove)."""
    nulls = {}
    summary = strict_json(summary, nulls=nulls)
    if nulls:
        summary["null_because"] = nulls
    summary["outputs"] = sorted({p.name for p in stage.iterdir()} | {"summary.json"})
    with atomic_write(stage / "summary.json") as handle:
        json.dump(summary, handle, indent=2, allow_nan=False)


def process(log: Log, settings: Settings = Settings(), truth: Truth | None = None, auto_noise: bool = False,
            progress: bool | None = False, calibrate: bool = False, source: str = "the log",
            rule: str = "chi") -> Processed:
    """The MHEKF and the smoother, on the log less the ranges no motion explains (io.gross, warned
    of as `source`'s); with auto_noise, first the noise levels estimated from the log (and the
    ranges no motion explains at that noise left out too); with
    calibrate, the smoother's answer then calibrated (smoother.calibration); `rule` (settings.RULES)
    picks filter.csv's hypothesis and the smoother's candidates.
    progress: bars on stderr for the filter and the smoother (None: only on a terminal)."""
    _check_arguments(log, settings, truth)
    check_log(log, source)  # a Log built in Python: what read_log checks of a file's values
    log, gross_ranges = without_gross(log, settings.sigma_rho, source)
    noise, noise_seconds = None, 0.0
    if auto_noise:
        begin = time.perf_counter()
        given, noise = settings.sigma_rho, estimate_noise(log, settings, progress=progress, rule=rule)
        settings = noise.settings
        noise_seconds = time.perf_counter() - begin
        # and again at the noise the log shows: at the given sigma_rho (without settings the paper's 1 m)
        # a jump of 20 m passed on ranges of 0.1 m noise
        log, more = without_gross(log, settings.sigma_rho, source, after=given)
        gross_ranges += more
    start = time.perf_counter()
    bank = run_mhekf(log, settings, progress, covariances=False)
    bank = bank.with_covariances(log, settings, [bank.winner(r) for r in RULES])  # all one reports
    starts = offline_bank(log, bank, settings, progress)
    filtered = time.perf_counter()
    problem = Problem(log, settings)
    choice = choose(log, starts, settings, problem, rule, progress=progress)
    calibration = None
    if calibrate:
        choice, problem, calibration = calibrated(log, settings, choice, problem, progress)
    smoothed = time.perf_counter()
    best, k, answer = choice.best, bank.winner(rule), bank.checked(rule)
    check_finite("the smoother", best.t, best.x, best.P)
    accuracy, online = (None, None), None
    if truth is not None:
        ranges = log.t[log.kind == RANGE]
        accuracy = score(*answer, truth, ranges), score(best.t, best.x, best.P, truth, ranges)
        online = score(*bank.online(rule), None, truth, ranges)
    seconds = {"filter": filtered - start, "smoother": smoothed - filtered, **{
        f"smoother_{name}": sum(c.seconds[name] for c in choice.candidates) for name in ("optimise", "marginals")}}
    if noise is not None:
        seconds["auto_noise"] = noise_seconds
    if calibration is not None:
        seconds["calibration"] = sum(calibration.seconds)
    spans = dropout_spans(log)
    odometry_gaps(log, {1: "1", 2: "2"}, 2, source)
    blind = blind_share(log.t[log.kind == RANGE], best.t)
    summary = Summary(
        bank.n,
        FilterSummary(k, bank.winner("likelihood"), int(bank.chi[-1, k]), int(bank.n_ranges[-1]),
                      int(bank.diverged.sum()), accuracy[0], bank.leads_from(rule), len(bank.elsewhere(rule)), online,
                      rule),
        SmootherSummary(best.hypothesis, best.cost, best.iterations, choice.ambiguous, best.regularised,
                        list(choice.failed), list(best.restarts),
                        [CandidateSummary(c.hypothesis, c.cost, int(starts.chi[-1, c.hypothesis]), c.x[-1].tolist())
                         for c in choice.candidates], accuracy[1], fit(best.cost, problem.dof, "the smoother's optimum"),
                        heading_undetermined(best.P)),
        seconds, settings, {"spans": len(spans), "seconds": float(np.sum(spans[:, 1] - spans[:, 0]))},
        noise, int(np.count_nonzero((log.kind == RANGE) & (log.range <= 0))), blind, calibration=calibration,
        gross_ranges=gross_ranges, filter_vs_smoother=agreement(answer, (best.t, best.x)))
    return Processed(bank, choice, summary, spans, problem)


def hatched_spans(spans: np.ndarray, range_times, t) -> tuple[np.ndarray, str]:
    """What errors.png hatches, and its label: the dropouts, or where they cover over half of the
    estimates' span (ranges that come and go, as MR.CLAM's camera sightings: the whole plot was
    hatched) the stretches further than BLIND_S from any range, as a fleet's plot does."""
    length = float(t[-1] - t[0]) if len(t) else 0.0
    if length > 0 and float(np.sum(spans[:, 1] - spans[:, 0])) > 0.5 * length:
        return blind_stretches(range_times, float(t[0]), float(t[-1])), plots.BLIND_LABEL
    return spans, "dropout"


def _check_arguments(log, settings, truth) -> None:
    """A TypeError naming what was passed where process's arguments are not a Log, Settings and a
    Truth or None (they failed deep inside: "'str' object has no attribute 'kind'")."""
    if isinstance(log, FleetLog):
        raise TypeError("process takes a pair's Log; a FleetLog goes to process_fleet")
    for name, value, kind, made in (("log", log, Log, "read_log"), ("settings", settings, Settings, "Settings()")):
        if not isinstance(value, kind):
            raise TypeError(f"process: {name} must be a {kind.__name__} ({made}), got {type(value).__name__}")
    if truth is not None and not isinstance(truth, Truth):
        raise TypeError(f"process: truth must be a Truth (read_truth) or None, got {type(truth).__name__}")


def calibrated(log: Log, settings: Settings, choice: Choice, problem: Problem, progress) -> tuple:
    """The choice's best answer with the calibration estimated from it (its graph solved again with
    the calibration, the covariances at that optimum): (choice, the calibrated graph, CalibrationEstimate)."""
    best = choice.best
    estimate, problem, values = calibrate_thinned(
        lambda theta, step: Problem(log, settings, calibration=theta, grid_step=step), problem, best.values, progress)
    if estimate.kept:
        best = with_covariance(problem, replace(best, x=problem.estimate(values), P=None,
                                                cost=float(problem.graph.error(values)), values=values))
        choice = replace(choice, best=best, candidates=tuple(
            best if c.hypothesis == best.hypothesis else c for c in choice.candidates))
    return choice, problem, estimate


def write_outputs(result: Processed, out, truth: Truth | None = None) -> list[Path]:
    """filter.csv, smoother.csv, their TUM trajectories (and the truth's), summary.json and two
    figures, staged inside `out` and moved in together at the end (io.log.staged_folder): a failure
    leaves `out` as it was, and a truth.tum of an earlier run with a truth does not stay."""
    rule = result.summary.filter.rule
    filt = result.bank.estimate(rule)
    best = result.choice.best
    with staged_folder(out, PROCESS_OUTPUTS, earlier_outputs(out)) as stage:
        result.bank.write_filter_csv(stage / "filter.csv", rule)
        best.write_csv(stage / "smoother.csv")
        tum = [("filter.tum", filt[0], filt[1]), ("smoother.tum", best.t, best.x)]
        if truth is not None:
            tum.append(("truth.tum", truth.t, truth.x))
        for name, t, x in tum:
            write_tum(t, x, stage / name)
        smooth = (best.t, best.x, best.P)
        s = result.summary
        flags = [f"filter AMBIGUOUS: {s.filter.as_likely_elsewhere} at least as likely elsewhere"] * s.filter.ambiguous \
            + ["smoother AMBIGUOUS"] * s.smoother.ambiguous
        spans, label = hatched_spans(result.spans, result.problem.range_t, best.t)
        plots.filter_vs_smoother(filt, smooth, truth, stage / "errors.png", spans, note="; ".join(flags),
                                 span_label=label)
        plots.relative_paths(filt, smooth, truth, stage / "paths.png")
        write_summary(result.summary.to_json(), stage)
        written = [name for name in PROCESS_OUTPUTS if (stage / name).exists()]
    return [Path(out) / name for name in written]
