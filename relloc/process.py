"""relloc process: the MHEKF, then the smoother over its best hypotheses; files, summary, figures."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import dropouts, plots
from .log import ODOM, RANGE, Log, Truth, atomic_write, write_tum
from .metrics import errors, nees, polar_nees, rmse, seconds_from
from .mhekf import RULES, BankResult, run_mhekf
from .settings import Settings
from .smoother import Choice, Problem, choose


@dataclass(frozen=True)
class Processed:
    bank: BankResult  # the MHEKF: every hypothesis's trajectory and scores, the winners' covariances
    choice: Choice
    summary: dict
    spans: np.ndarray  # (n, 2) dropouts found in the log: gaps in the ranges or in vehicle 1's odometry
    problem: Problem  # the smoother's graph, with the settings used (as estimated, with auto_noise)


def dropout_spans(log: Log, min_seconds: float = 1.0) -> np.ndarray:
    """Where the ranges or vehicle 1's odometry stop for more than three of their periods and a second."""
    found = [dropouts.gaps(log.t[log.kind == RANGE], min_seconds=min_seconds),
             dropouts.gaps(log.t[(log.kind == ODOM) & (log.vehicle == 1)], min_seconds=min_seconds)]
    return np.concatenate(found) if len(found[0]) + len(found[1]) else np.empty((0, 2))


BLIND_S = 10.0  # an estimate further than this from the nearest range is "blind": odometry alone holds it


def _accuracy(t, x, P, truth: Truth, range_times) -> dict:
    """Errors where the truth covers the estimate (a motion-capture record may end early); the
    position RMSE also split into the estimates within BLIND_S of a range (before or after: one
    partition of the log's time for the filter and the smoother) and the blind ones, with
    their share (None where a part is empty)."""
    inside = truth.covers(t)
    t, x, P = t[inside], x[inside], P[inside]
    e = errors(t, x, truth)
    pos, hdg = rmse(e)
    blind = seconds_from(range_times, t) > BLIND_S
    split = {name: (rmse(e[rows])[0] if rows.any() else None) for name, rows in (("seen", ~blind), ("blind", blind))}
    return {"position_rmse": pos, "heading_rmse": hdg, "final_position_error": float(np.hypot(*e[-1, :2])),
            "median_position_error": float(np.median(np.hypot(e[:, 0], e[:, 1]))),
            "position_rmse_seen": split["seen"], "position_rmse_blind": split["blind"],
            "blind_share": float(np.mean(blind)),
            "mean_nees": float(np.mean(nees(e, P))), "mean_polar_nees": float(np.mean(polar_nees(x, e, P)))}


def process(log: Log, settings: Settings = Settings(), truth: Truth | None = None, auto_noise: bool = False,
            progress: bool | None = False) -> Processed:
    """The MHEKF and the smoother; with auto_noise, first the noise levels estimated from the log.
    progress: bars on stderr for the filter and the smoother (None: only on a terminal)."""
    noise, noise_seconds = None, 0.0
    if auto_noise:
        from .noise import estimate_noise

        begin = time.perf_counter()
        noise = estimate_noise(log, settings, progress=progress)
        settings = noise.settings
        noise_seconds = time.perf_counter() - begin
    start = time.perf_counter()
    bank = run_mhekf(log, settings, progress, covariances=False)
    bank = bank.with_covariances(log, settings, [bank.winner(rule) for rule in RULES])  # all one reports
    filtered = time.perf_counter()
    problem = Problem(log, settings)
    choice = choose(log, bank, settings, problem, progress=progress)
    smoothed = time.perf_counter()
    k = bank.winner("chi")
    summary = {
        "hypotheses": bank.n,
        "filter": {"hypothesis": k, "hypothesis_nis": bank.winner("nis"),
                   "chi_count": int(bank.chi[-1, k]), "ranges": int(bank.n_ranges[-1]),
                   "diverged": int(bank.diverged.sum())},
        "smoother": {"hypothesis": choice.best.hypothesis, "cost": choice.best.cost,
                     "iterations": choice.best.iterations, "ambiguous": choice.ambiguous,
                     "regularised": choice.best.regularised, "failed": list(choice.failed),
                     "restarts": list(choice.best.restarts),
                     "candidates": [{"hypothesis": c.hypothesis, "cost": c.cost, "chi_count": int(bank.chi[-1, c.hypothesis]),
                                     "final": c.x[-1].tolist()} for c in choice.candidates]},
        "seconds": {"filter": filtered - start, "smoother": smoothed - filtered, **{
            f"smoother_{name}": sum(c.seconds[name] for c in choice.candidates) for name in ("optimise", "marginals")}},
        "settings": settings.__dict__,
    }
    if noise is not None:
        summary["auto_noise"] = noise.report()
        summary["seconds"]["auto_noise"] = noise_seconds
    spans = dropout_spans(log)
    summary["dropouts"] = {"spans": len(spans), "seconds": float(np.sum(spans[:, 1] - spans[:, 0]))}
    if truth is not None:
        ranges = log.t[log.kind == RANGE]
        summary["filter"]["accuracy"] = _accuracy(*bank.estimate("chi"), truth, ranges)
        summary["smoother"]["accuracy"] = _accuracy(choice.best.t, choice.best.x, choice.best.P, truth, ranges)
    return Processed(bank, choice, summary, spans, problem)


def write_outputs(result: Processed, out, truth: Truth | None = None) -> list[Path]:
    """filter.csv, smoother.csv, their TUM trajectories (and the truth's), summary.json and two figures."""
    out = Path(out)
    result.bank.write_filter_csv(out / "filter.csv")
    result.choice.best.write_csv(out / "smoother.csv")
    filt = result.bank.estimate("chi")
    best = result.choice.best
    tum = [("filter.tum", filt[0], filt[1]), ("smoother.tum", best.t, best.x)]
    if truth is not None:
        tum.append(("truth.tum", truth.t, truth.x))
    for name, t, x in tum:
        write_tum(t, x, out / name)
    with atomic_write(out / "summary.json") as handle:
        json.dump(result.summary, handle, indent=2)
    smooth = (best.t, best.x, best.P)
    plots.filter_vs_smoother(filt, smooth, truth, out / "errors.png", result.spans)
    plots.relative_paths(filt, smooth, truth, out / "paths.png")
    return [out / n for n in ("filter.csv", "smoother.csv", *(name for name, _, _ in tum), "summary.json", "errors.png",
                              "paths.png")]
