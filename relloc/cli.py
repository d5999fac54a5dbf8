"""The relloc command line: thin wrappers over the library."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import statistics
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

from relloc.evaluation.metrics import BLIND_S, rule_summaries, score
from relloc.geometry import wrap
from relloc.interrupts import held, received, stopped
from relloc.io.fleet import (
    FleetLog,
    check_fleet,
    pair_truth,
    read_any_truth,
    read_fleet_log,
    write_fleet_log,
    write_world_truth,
)
from relloc.io.gross import explained, without_gross
from relloc.io.log import (
    ANY_PROCESS_OUTPUT,
    HEADING,
    LIMITS,
    NONPOSITIVE_SHARE,
    ODOM,
    RANGE,
    LogError,
    Truth,
    check_file_out,
    check_out,
    columns,
    first_range,
    into_log,
    log_settings,
    odometry_scatter,
    read_log,
    record_times,
    staged_folder,
    write_log,
    write_truth,
)
from relloc.io.mrclam import read_mrclam, read_mrclam_fleet
from relloc.settings import CHOICES, MAX_N_ETA, MAX_N_PSI, P0_SHARE, RULE_ALIASES, RULES, Settings
from relloc.sim import dropouts
from relloc.sim import fleet as fleet_sim
from relloc.sim.scenario import ScenarioError, load_scenario
from relloc.sim.simulator import simulate


def _given(args):
    """--settings' scenario, whose estimator settings are used (None without them): read before the
    log, so that a misspelt name is an error before any work; a --truth that is not there is one
    too, named as the option."""
    for option, value in (("--truth", args.truth), ("--settings", args.settings)):
        if value is not None and not value.strip():  # a review's find: '' was taken for none given
            raise ValueError(f"{option} is empty: give the file (or leave {option} out)")
    if args.truth and not Path(args.truth).exists():
        raise LogError(f"--truth {args.truth}: no such file")
    if args.truth and Path(args.truth).is_dir():
        raise LogError(f"--truth {args.truth}: a folder, not a truth file")
    if not args.settings:
        return None
    given = load_scenario(args.settings)
    if not given.estimator_keys:  # a review's find: a file of [simulation] alone gave relloc's defaults silently
        raise ScenarioError(f"--settings {args.settings}: sets no key of an [estimator] table, so nothing the "
                            "estimator uses; give a file that does, or leave --settings out for the log's own")
    return given


def _settings(args, log, given) -> Settings:
    """`given`'s settings (_given's scenario), or without them the log's (io.log.log_settings: scaled
    to its first range, of those motion explains at the paper's sigma_rho that it keeps (io.gross),
    odometry sigmas no tighter than its scatter), with the options' changes."""
    settings = given.settings if given is not None else log_settings(explained(log, Settings().sigma_rho))
    if args.n_eta is not None:
        settings = settings.replace(n_eta=args.n_eta)
    if args.n_psi is not None:
        settings = settings.replace(n_psi=args.n_psi)
    if getattr(args, "kernel", None):
        settings = settings.replace(range_kernel=args.kernel)
    return settings


def _table(bank, rules, start: float = 0.0) -> str:
    """The filter's answer by each selection rule (RuleSummary), with its errors where known; times
    as into_log has them, from `start` (the log's first)."""
    lines = [f"hypotheses {bank.n}, ranges {int(bank.n_ranges[-1])}, diverged {int(bank.diverged.sum())}, "
             f"first range {bank.rho0:.2f} m at {into_log(bank.t0, start)}"]
    head = f"{'rule':<11}{'hyp':>5}{'chi %':>8}{'px':>10}{'py':>10}{'dpsi deg':>10}"
    has_truth = rules[0].accuracy is not None
    if has_truth:
        head += f"{'final err m':>13}{'pos RMSE m':>12}{'hdg RMSE deg':>14}"
    lines.append(head)
    for r in rules:
        px, py, dpsi = r.final
        line = (f"{r.rule:<11}{r.hypothesis:>5}{100 * r.chi_acceptance:>8.1f}{px:>10.2f}{py:>10.2f}"
                f"{math.degrees(float(wrap(dpsi))):>10.2f}")  # wrapped, as in filter.csv
        if has_truth:
            a = r.accuracy
            line += f"{a.final_position_error:>13.2f}{a.position_rmse:>12.2f}{math.degrees(a.heading_rmse):>14.2f}"
        lines.append(line)
    return "\n".join(lines)


def _online_line(bank, rule: str, online, start: float = 0.0) -> str:
    """When `rule`'s winner took the lead (filter.csv shows it throughout, a running MHEKF only from
    then) and, with `online` (the Accuracy of each time's leader, BankResult.online), how it scores;
    times from `start` (the log's first)."""
    lead = bank.leads_from(rule)
    line = (f"online: hypothesis {bank.winner(rule)} leads from {into_log(lead, start)}"
            + (" (from the first estimate)" if lead == bank.t[0] else ", others before (filter.csv shows it throughout)"))
    if online is not None:
        line += f"; each time's leader: position RMSE {online.position_rmse:.2f} m"
    return line + _elsewhere(bank, rule)


def _elsewhere(bank, rule: str) -> str:
    """The filter's AMBIGUOUS note, where hypotheses at least as likely as its answer lie outside
    its region (BankResult.elsewhere), or nothing."""
    from relloc.filter.bank import LIKELIHOOD_TIE  # deferred: numba loads slowly (the bank has loaded it by now)

    others = bank.elsewhere(rule)
    if not len(others):
        return ""
    w = bank.winner(rule)
    far = max(math.hypot(*(bank.x[-1, i, :2] - bank.x[-1, w, :2])) for i in others)
    above = max(float(bank.loglik[-1, i] - bank.loglik[-1, w]) for i in others)
    return (f"\nfilter: AMBIGUOUS: {len(others)} other hypothes{'i' if len(others) == 1 else 'e'}s at least as "
            f"likely end outside its 99 % region, up to {far:.3g} m from it"
            + (f", the likeliest {above:.3g} nats above it" if above > LIKELIHOOD_TIE else "")
            + ": the ranges do not prefer it to them")


def _versus(demo) -> str:
    """The demo's table: filter against smoother on the same run, and what its columns mean."""
    from relloc.evaluation.basin import BASIN_M  # deferred: loaded with the demo already, gtsam with it
    s = demo.result.summary
    rows = [("filter", s.filter.hypothesis, s.filter.accuracy, demo.filter_in_basin),
            ("smoother", s.smoother.hypothesis, s.smoother.accuracy, demo.smoother_in_basin)]
    lines = [f"{'':<10}{'hypothesis':>11}{'pos RMSE m':>12}{'hdg RMSE deg':>14}{'NEES':>8}{'right basin':>13}"]
    for name, k, a, basin in rows:
        lines.append(f"{name:<10}{k:>11}{a.position_rmse:>12.2f}{math.degrees(a.heading_rmse):>14.2f}"
                     f"{a.mean_nees:>8.2f}{'yes' if basin else 'no':>13}")
    lines.append(f"right basin: the filter's final position within {BASIN_M:g} m of the truth; the smoother at the "
                 "optimum its graph reaches from the truth")
    lines.append("NEES: the mean over time in x, y and heading, 3 where the covariance is honest")
    if s.filter_vs_smoother is not None:  # what a log without truth shows of the filter's NEES
        lines.append(f"without the truth, the filter's NEES with the smoother for it: "
                     f"{s.filter_vs_smoother.filter_nees:.2f} (relloc process prints it for any log)")
    return "\n".join(lines)


def _simulated_dropouts(args, fleet: bool) -> dropouts.Dropouts:
    """simulate's dropouts; an option that would change nothing (a burst length without bursts, a
    delay without late messages) or a pair's in a fleet is an error, as in a sweep file."""
    given = [f"--{name.replace('_', '-')}" for name in ("odom1_loss", "bursts", "burst_length", "burst_target")
             if getattr(args, name)]
    if fleet and given:
        raise ValueError(f"{' and '.join(given)}: a pair's dropout{'s' * (len(given) > 1)}; a fleet's links come "
                         "and go by its [fleet] windows (seen_mean, unseen_mean) and loss")
    for name, value in (("--burst-length", args.burst_length), ("--burst-target", args.burst_target)):
        if value is not None and not args.bursts:
            raise ValueError(f"{name} without --bursts: no burst is lost, so it changes nothing")
    if args.late_delay is not None and not args.late:
        raise ValueError("--late-delay without --late: no message is late, so it changes nothing")
    if args.late and args.late_delay == 0:
        raise ValueError("--late with --late-delay 0: no message is late")
    return dropouts.Dropouts(range_loss=args.range_loss, odom1_loss=args.odom1_loss, burst_count=args.bursts,
                             burst_length=dropouts.BURST_LENGTH if args.burst_length is None else args.burst_length,
                             burst_target=args.burst_target or "both", late_share=args.late,
                             late_delay=dropouts.LATE_DELAY if args.late_delay is None else args.late_delay)


def cmd_simulate(args) -> int:
    check_out(args.out, ("log.csv", "truth.csv"))  # before the work
    scenario = load_scenario(args.scenario)
    if scenario.sim is None:
        raise ScenarioError(f"{scenario.path}: no [simulation] table: these are settings for real logs")
    cfg = scenario.sim if args.outliers is None else replace(scenario.sim, outlier_share=args.outliers)
    drops = _simulated_dropouts(args, scenario.fleet is not None)
    out = Path(args.out)
    if scenario.fleet is not None:  # a fleet log and its world truth; the dropouts per link
        with _named(scenario.path):
            fleet = fleet_sim.simulate_fleet(replace(scenario.fleet, motion=cfg), args.seed)
        log = fleet_sim.apply_dropouts(drops, fleet.log, args.seed)
        with staged_folder(out, ("log.csv", "truth.csv")) as stage:  # both or neither
            write_fleet_log(log, stage / "log.csv", f"{scenario.path}: the simulated log")  # not the staged file
            write_world_truth(fleet.truth, stage / "truth.csv")
        print(f"wrote {out / 'log.csv'} ({len(log.t)} rows, {len(log.vehicles)} vehicles, "
              f"{len(log.ranged_pairs())} pair{'s' * (len(log.ranged_pairs()) != 1)} ranged) and {out / 'truth.csv'} "
              "(world poses)")
        return 0
    with _named(scenario.path):
        sim = simulate(cfg, args.seed)
    log = drops.apply(sim.log, args.seed)
    with staged_folder(out, ("log.csv", "truth.csv")) as stage:  # both or neither
        write_log(log, stage / "log.csv", f"{scenario.path}: the simulated log")
        write_truth(sim.truth, stage / "truth.csv")
    print(f"wrote {out / 'log.csv'} ({len(log)} rows) and {out / 'truth.csv'}")
    return 0


@contextlib.contextmanager
def _named(path):
    """A ValueError of the work on a scenario (too large to simulate) named by its file."""
    try:
        yield
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def cmd_filter(args) -> int:
    check_out(args.out, ("filter.csv",), _reads(args))  # before the work
    given = _given(args)
    if "peer" in columns(args.log):
        raise LogError(f"{args.log}: a fleet log (a peer column): relloc filter reads pair logs; relloc process "
                       "reads fleet logs (its filter.csv holds each pairwise MHEKF to the frame vehicle)")
    log = read_log(args.log, args.lenient)
    _one_sided_headings(log, args.log)
    truth = _pair_truth(args.truth, log) if args.truth else None
    with held():  # Ctrl-C waits for the import's end (relloc.interrupts)
        from relloc.filter.mhekf import run_mhekf  # deferred: numba loads slowly; a bad log needs none

    settings = _settings(args, log, given)
    print(_defaults_line(args, settings, False, log, given))
    _compiled()
    log, _ = without_gross(log, settings.sigma_rho, args.log)
    start = time.perf_counter()
    result = run_mhekf(log, settings, None if args.progress else False)
    elapsed = time.perf_counter() - start
    out = Path(args.out)
    result.checked(args.rule)
    result.write_filter_csv(out / "filter.csv", args.rule)
    print(_table(result, rule_summaries(result, truth), log.t[0]))
    print(_online_line(result, args.rule, score(*result.online(args.rule), None, truth) if truth is not None else None,
                       log.t[0]))
    print(f"filtered in {elapsed:.2f} s; wrote {out / 'filter.csv'} (rule: {args.rule})")
    return 0


def _reads(args) -> dict:
    """The files relloc filter and process read, by what they are (check_out's `reads`)."""
    return {what: path for what, path in (("the log", args.log), ("the truth", args.truth),
                                          ("the settings", args.settings)) if path}


def cmd_process(args) -> int:
    with _warnings_last():
        return _process(args)


@contextlib.contextmanager
def _warnings_last():
    """The warnings raised inside shown as it ends, after the lines on the work they are about (the
    smoother's fit warning had come before the auto-noise line, of the stage before it); also where
    it ends in an error."""
    shown = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            warnings.simplefilter("ignore", ResourceWarning)  # as main's
            try:
                yield
            finally:
                shown = list(caught)
    finally:
        for w in shown:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def _process(args) -> int:
    check_out(args.out, ANY_PROCESS_OUTPUT, _reads(args))  # before the work
    given = _given(args)
    if "peer" in columns(args.log):  # a fleet log (docs/formats.md, "Fleets")
        return _process_fleet(args, given)
    if args.frame not in (None, "2"):
        raise LogError(f"--frame {args.frame}: a pair log's frame is vehicle 2 (a fleet log, with a peer column, "
                       "may name any)")
    log = read_log(args.log, args.lenient)
    _one_sided_headings(log, args.log)
    truth = _pair_truth(args.truth, log) if args.truth else None
    with held():  # Ctrl-C waits for the import's end (relloc.interrupts)
        from relloc.pipeline import process, write_outputs  # deferred: gtsam, numba load slowly; a bad log needs none
        from relloc.smoother.noise import unestimable

    settings = _settings(args, log, given)
    used = explained(log, settings.sigma_rho)  # as process will use it: less its gross ranges
    why_not = unestimable(used.t[used.kind == RANGE])
    if args.auto_noise and why_not:  # asked for: before anything is printed or run
        raise ValueError(f"--auto-noise: {why_not}")
    auto_noise = _auto_noise(args, why_not is None)
    print(_defaults_line(args, settings, auto_noise, log, given, why_not))
    _compiled()
    result = process(log, settings, truth, auto_noise=auto_noise, progress=None if args.progress else False,
                     calibrate=_calibrate(args), source=args.log, rule=args.rule)
    result = replace(result, summary=replace(result.summary, settings_source=args.settings or "log"))
    written = write_outputs(result, args.out, truth)
    s = result.summary
    if s.auto_noise is not None:  # first, as it ran: the filter and the smoother below are at its noise
        print(_noise_line(s.auto_noise.to_json(), s.seconds["auto_noise"]))
    print(_table(result.bank, rule_summaries(result.bank, truth), log.t[0]))
    print(_online_line(result.bank, args.rule, s.filter.online_accuracy, log.t[0]))
    sm = s.smoother
    line = (f"smoother: hypothesis {sm.hypothesis} chosen of {len(sm.candidates)} candidates smoothed"
            + (" (the MHEKF's on the log in time order: messages arrived late)" if log.has_late else "")
            + f", cost {sm.cost:.1f}")
    if sm.accuracy is not None:
        a = sm.accuracy
        line += f", position RMSE {a.position_rmse:.2f} m, heading RMSE {math.degrees(a.heading_rmse):.2f} deg"
        if a.blind_share > 0:
            seen = "none" if a.position_rmse_seen is None else f"{a.position_rmse_seen:.2f} m"
            share = 100 * a.blind_share
            line += (f" ({seen} within {BLIND_S:g} s of a range, {a.position_rmse_blind:.2f} m over the "
                     f"{share:.{0 if share >= 1 else 1}f} % of the estimates the truth covers further from one)")
    print(line + (f" (AMBIGUOUS: {_why_ambiguous(sm.regularised, sm.heading_undetermined)})" if sm.ambiguous else ""))
    if s.filter_vs_smoother is not None:
        print(_agreement(s.filter_vs_smoother.to_json()))
    if s.calibration is not None:
        print(s.calibration.line((s.settings.speed_scale, s.settings.turn_scale)))
    if s.nonpositive_ranges:  # most of them no noise (read_rows warns): not called so (a review's find)
        many = s.nonpositive_ranges > NONPOSITIVE_SHARE * s.filter.ranges
        print(f"{s.nonpositive_ranges} range{'s' * (s.nonpositive_ranges > 1)} at or below zero "
              f"({'over half of them: see the warning' if many else 'noise on close passes'}) used as measured")
    print(f"{_noise_seconds(s.seconds)}filter {s.seconds['filter']:.2f} s, smoother {s.seconds['smoother']:.2f} s; "
          f"wrote {', '.join(p.name for p in written)} to {Path(args.out).resolve()}/")
    return 0


def _agreement(a: dict, short: bool = False) -> str:
    """The filter against the smoother (summary.json's filter_vs_smoother) in a line (short: a part
    of a fleet vehicle's): without truth, the smoother's answer is the yardstick of the filter's covariance."""
    if short:
        return (f"filter {a['position_rms_apart']:.2f} m RMS from the smoother, NEES {a['filter_nees']:.2f} "
                "against it")
    return (f"filter against smoother: {a['position_rms_apart']:.2f} m and {math.degrees(a['heading_rms_apart']):.2f} "
            f"deg RMS apart ({a['final_position_apart']:.2f} m at the end); the filter's NEES with the smoother for "
            f"the truth {a['filter_nees']:.2f} (3 where its covariance holds its errors), the smoother outside its "
            f"99 % region at {100 * a['outside_share']:.0f} % of its times")


def _one_sided_headings(log, path) -> None:
    """A warning where only one vehicle has heading rows: the relative heading needs both (a review's
    find: they were left unused without a word)."""
    rows = log.kind == HEADING
    if rows.any() and not log.has_headings:
        warnings.warn(f"{path}: heading rows of vehicle {int(log.vehicle[rows][0])} only: the relative heading "
                      "needs both vehicles', so they are not used (the filter samples the heading)", UserWarning,
                      stacklevel=2)


def _compiled() -> None:
    """The filter compiled before the work is timed, and said so where that took a while (an
    install's first run): it was charged to the first timed step, auto-noise's 12.5 s against 1.4 s."""
    from relloc.filter.mhekf import compile_filter  # deferred: numba loads slowly

    spent = compile_filter()
    if spent > 3.0:  # compiling takes about 10 s; loading the cache well under 1 s, on a busy machine 1-2 s
        print(f"compiled the filter in {spent:.1f} s (an install's first run: numba keeps it)")


def _auto_noise(args, enough: bool) -> bool:
    """Whether to estimate the noise from the log: as --auto-noise or --no-auto-noise say, else
    where no --settings are given and the log has `enough` ranges to leave out."""
    return args.auto_noise if args.auto_noise is not None else (not args.settings and enough)


def _calibrate(args) -> bool:
    """Whether to calibrate: as --calibrate or --no-calibrate say, else where no --settings are given."""
    return args.calibrate if args.calibrate is not None else not args.settings


LOG_SCALED = {"p0_sigma_xy": "m", "range_kernel": "", "sigma_v": "m/s", "sigma_omega": "rad/s"}  # settings.for_log's


def _defaults_line(args, settings: Settings, auto_noise: bool, log, given=None, why_not: str | None = None) -> str:
    """Where the estimator's settings came from, in a line; of a settings file (`given`, its
    scenario), the fields it leaves at relloc's defaults where the log's differ, and what it turns
    off (a review's find: a file of sigma_rho alone took the rest from the paper's 100 m case,
    without a word); `why_not`: why the noise could not be estimated from the log (noise.unestimable)."""
    smoother = hasattr(args, "calibrate")  # relloc process; relloc filter has no kernel and no calibration
    if given is not None:
        line = f"settings: {args.settings}" + (", sigma_rho from the log" if auto_noise else "")
        own = log_settings(explained(log, Settings().sigma_rho))
        chosen = set(given.estimator_keys) | ({"range_kernel"} if getattr(args, "kernel", None) or not smoother
                                              else set())
        left = [f"{name} {_shown(getattr(settings, name), unit)} (the log's {_shown(getattr(own, name), unit)})"
                for name, unit in LOG_SCALED.items()
                if name not in chosen and _differs(getattr(own, name), getattr(settings, name))]
        if left:
            line += "; where it leaves relloc's defaults (the paper's case), the log's differ: " + ", ".join(left)
        off = []
        if smoother and not auto_noise:
            if not why_not:
                off.append("auto-noise (--auto-noise to turn on)")
            elif args.auto_noise is None:
                off.append(f"auto-noise ({why_not})")
        if smoother and not _calibrate(args):
            off.append("calibrate (--calibrate to turn on)")
        return line + ("; off: " + ", ".join(off) if off else "")
    rho = "sigma_rho from the log (--no-auto-noise for the paper's)" if auto_noise else "the paper's sigma_rho"
    if not auto_noise and getattr(args, "auto_noise", False) is None:  # relloc filter has no such option
        rho += f" ({why_not})" if why_not else ""
    kernel = f"a {settings.range_kernel} kernel on the ranges, " if smoother else ""
    basis = "the first range" if first_range(log) > 0 else "1 m: the first range is not above zero"
    paper, (speed, turn) = Settings(), odometry_scatter(log)  # a review's: the scatter was not shown
    return (f"settings: none given, the log's: each guess's position sigma {settings.p0_sigma_xy:.3g} m ({P0_SHARE:g} "
            f"of {basis}), {kernel}{rho}, odometry sigma_v "
            f"{settings.sigma_v:.3g} m/s and sigma_omega {settings.sigma_omega:.3g} rad/s (each the larger of the "
            f"paper's, {paper.sigma_v:g} and {paper.sigma_omega:g}, and the log's scatter, {speed:.2g} m/s and "
            f"{turn:.2g} rad/s)")


def _differs(a, b) -> bool:
    """Another kernel, or a sigma over 1.5 times the other (the paper's 10 m against a log's 10.1 m is not)."""
    return a != b if isinstance(a, str) else max(a, b) > 1.5 * min(a, b)


def _shown(value, unit: str) -> str:
    return f"{value:.3g} {unit}" if unit else str(value)


def _why_ambiguous(regularised: bool, heading: bool, other: str = "answer") -> str:
    """Why an answer is flagged ambiguous, in the words of the AMBIGUOUS note."""
    if regularised:
        return "the ranges leave the pose undetermined"
    if heading:
        return "the data leave the heading undetermined, its sigma above a uniform angle's"
    return f"another {other} fits about as well"


def _noise_seconds(seconds: dict) -> str:
    """The last line's first words where the noise was estimated: its time, before the filter's."""
    return f"auto-noise {seconds['auto_noise']:.2f} s, " if "auto_noise" in seconds else ""


def _noise_line(noise: dict, seconds: float) -> str:
    """What --auto-noise found (summary.json's auto_noise) in `seconds` (the filter and smoother
    run first at the given noise, and the rounds), in a line."""
    return (f"auto-noise: sigma_rho {noise['sigma_rho']:.4g} m after {len(noise['rounds'])} rounds"
            + ("" if noise["converged"] else " (NOT settled: the last round's)") + " "
            f"({seconds:.1f} s: the filter and smoother at the given sigma_rho, then the rounds' "
            f"{sum(r['seconds'] for r in noise['rounds']):.1f} s), from "
            f"{noise['held_out']} ranges left out (the odometry's kept: sigma_v {noise['sigma_v']:.4g} m/s, "
            f"sigma_omega {noise['sigma_omega']:.4g} rad/s)")


def _pair_truth(path, log):
    """A pair log's truth, in the pair's form or the world form (vehicles 1 and 2), checked to cover
    the filter's times (the smoother's hold them)."""
    truth = read_any_truth(path)
    if isinstance(truth, dict):
        records = truth
        truth = pair_truth(records, "1", "2", path)  # without 1 or 2 an error, and no warning before it
        _unused_truth(path, records, ("1", "2"), "a pair's: 1, 2")  # as a fleet's (a fuzz's find: they went unsaid)
    times = record_times(log)
    truth.check_covers(times, path)
    part = truth.partly(times)
    if part:
        warnings.warn(f"{path}: the truth {part}: {Truth.PARTLY}", UserWarning, stacklevel=2)
    return truth


def _unused_truth(path, records: dict, vehicles, whose: str) -> None:
    """A warning naming a world truth's vehicles the log has not (`whose`: the log's), which go
    unused (a misspelt id showed only as its vehicle's "not scored")."""
    strangers = sorted(set(records) - set(vehicles))
    if strangers:
        warnings.warn(f"{path}: truth rows of vehicle{'s' * (len(strangers) > 1)} {', '.join(strangers)}, not in the "
                      f"log ({whose}): not used", UserWarning, stacklevel=3)


def _process_fleet(args, given) -> int:
    """relloc process of a fleet log: every vehicle in the frame vehicle's body frame."""
    fleet = read_fleet_log(args.log, args.lenient)
    check_fleet(fleet, args.log)
    frame = fleet.frame(args.frame)
    truth = read_any_truth(args.truth) if args.truth else None
    if truth is not None and not isinstance(truth, dict):
        raise LogError(f"{args.truth}: a fleet's truth is in the world form (t,vehicle,x,y,psi)")
    # every relative truth the scores use, before the work, over the times scored: the frame's odometry
    # (the smoother's) and, of a vehicle ranging to the frame, its filter's
    frame_t = fleet.t[(fleet.kind == ODOM) & (fleet.vehicle == fleet.vehicles.index(frame))]
    ranged = {n for a, b, _ in fleet.ranged_pairs() for n in (a, b) if frame in (a, b)} - {frame}
    if truth is not None:
        _unused_truth(args.truth, truth, fleet.vehicles, f"its: {', '.join(fleet.vehicles)}")
        if frame not in truth:
            raise LogError(f"{args.truth}: no truth rows of the frame vehicle {frame!r} (every score is in its frame)")
        unscored = [name for name in fleet.vehicles if name not in truth]
        if unscored:  # a recording's truth may miss a vehicle (import bag writes those with a truth topic)
            warnings.warn(f"{args.truth}: no truth rows of vehicle{'s' * (len(unscored) > 1)} {', '.join(unscored)}: "
                          "not scored", UserWarning, stacklevel=1)
    partly = {}  # each way of covering the log, and the vehicles so covered (MR.CLAM's four: one clause)
    for name in fleet.vehicles if truth is not None else ():
        if name in truth:
            rel = pair_truth(truth, name, frame, args.truth).check_covers(frame_t, args.truth)
            if name in ranged:
                rel.check_covers(record_times(fleet.pair(name, frame)), args.truth)
            part = rel.partly(frame_t) if name != frame else None
            if part:
                partly.setdefault(part, []).append(name)
    if partly:
        said = "; ".join(f"of vehicle{'s' * (len(names) > 1)} {', '.join(names)} {part}" for part, names in partly.items())
        warnings.warn(f"{args.truth}: the truth {said}: {Truth.PARTLY}", UserWarning, stacklevel=1)
    for a, b, _ in fleet.ranged_pairs() if truth is not None else ():
        if a in truth and b in truth:
            pair_truth(truth, a, b, args.truth).check_covers(frame_t, args.truth)
    with held():  # Ctrl-C waits for the import's end (relloc.interrupts)
        from relloc.fleet_pipeline import process_fleet, write_fleet_outputs  # deferred: gtsam, numba
        from relloc.smoother.noise import unestimable

    print(f"fleet of {len(fleet.vehicles)} vehicles ({', '.join(fleet.vehicles)}), frame: vehicle {frame}; "
          + (f"{n} pairs range" if (n := len(fleet.ranged_pairs())) != 1 else "1 pair ranges"))
    settings = _settings(args, fleet, given)
    used = explained(fleet, settings.sigma_rho)  # as process_fleet will use it: less its gross ranges
    why_not = unestimable(used.t[used.kind == RANGE])
    if args.auto_noise and why_not:  # asked for: before anything is printed or run
        raise ValueError(f"--auto-noise: {why_not}")
    auto_noise = _auto_noise(args, why_not is None)
    print(_defaults_line(args, settings, auto_noise, fleet, given, why_not))
    _compiled()
    result = process_fleet(fleet, settings, frame=frame, truth=truth, progress=None if args.progress else False,
                           auto_noise=auto_noise, calibrate=_calibrate(args), source=args.log, rule=args.rule)
    result.summary["settings_source"] = args.settings or "log"
    written = write_fleet_outputs(result, args.out, truth)
    s = result.summary
    if "auto_noise" in s:
        print(_noise_line(s["auto_noise"], s["seconds"]["auto_noise"]))
    if result.calibration is not None:
        print(result.calibration.line((settings.speed_scale, settings.turn_scale)))

    def placed(p) -> str:
        return ("the search grew from it" if p["anchor"] is None else
                f"placed against {p['anchor']} by hypothesis {p['hypothesis']} ({p['tried']} tried)")

    # the frame's own placement too: the others' estimates in its frame rest on it
    for p in (p for p in s["smoother"]["placements"] if p["vehicle"] == frame):
        print(f"vehicle {frame} (the frame): {placed(p)}")
    for name, v in s["vehicles"].items():
        line = f"vehicle {name}: {placed(v['placement'])}, final sigma {_sigma_said(v['final_sigma'])}"
        for who in ("filter", "smoother"):
            if f"{who}_accuracy" in v:
                a = v[f"{who}_accuracy"]
                line += (f"; {who} position RMSE {a['position_rmse']:.2f} m, heading "
                         f"{math.degrees(a['heading_rmse']):.2f} deg, NEES {a['mean_nees']:.2f}")
        if "filter_vs_smoother" in v:
            line += "; " + _agreement(v["filter_vs_smoother"], short=True)
        if v.get("filter_as_likely_elsewhere"):
            line += f"; filter AMBIGUOUS ({v['filter_as_likely_elsewhere']} at least as likely outside its region)"
        print(line + ("" if v["ranged_to_frame"] else " (never ranged to the frame: through the others)")
              + (f" (AMBIGUOUS: {_why_ambiguous(v['regularised'], v['heading_undetermined'], 'placement')})"
                 if v["ambiguous"] else ""))
    _searches_line(s["smoother"])
    scored = [pair for pair in s["pairs"] if "smoother_accuracy" in pair]  # with truth of both ends
    for pair in scored:
        a = pair["smoother_accuracy"]
        print(f"pair {pair['one']}-{pair['two']} ({pair['ranges']} ranges): smoother position RMSE "
              f"{a['position_rmse']:.2f} m, heading {math.degrees(a['heading_rmse']):.2f} deg")
    if len(scored) > 1:
        rmse = statistics.median(p["smoother_accuracy"]["position_rmse"] for p in scored)
        print(f"pairs: median smoother position RMSE {rmse:.2f} m over the {len(scored)} pairs")
    without = f", without each vehicle {s['seconds']['without_each']:.2f} s" if "without_each" in s["seconds"] else ""
    print(f"{_noise_seconds(s['seconds'])}filters {s['seconds']['filter']:.2f} s, smoother "
          f"{s['seconds']['smoother']:.2f} s{without}; "
          f"wrote {', '.join(p.name for p in written)} to {Path(args.out).resolve()}/")
    return 0


def _sigma_said(sigma) -> str:
    """A position sigma [m] as printed: beyond any log's ranges, undetermined (a review's find:
    "40950941839973.71 m" where nothing held the vehicle; null in summary.json where not finite)."""
    if sigma is not None and sigma <= LIMITS["range"]:
        return f"{sigma:.2f} m"
    return f"over {LIMITS['range']:g} m (undetermined)"


def _searches_line(smoother: dict) -> None:
    """The fleet's searches, where the first one's optimum cost more than the noise model allows."""
    fit, searches = smoother["fit"], smoother["searches"]

    def ended(x: dict) -> str:
        return f"failed ({x['failed']})" if x["cost"] is None else f"{x['cost']:.1f}" + (" (kept)" if x["kept"] else "")

    if len(searches) > 1:
        print(f"searched again: the optimum grown from pair {'-'.join(searches[0]['pair'])} cost "
              f"{searches[0]['cost']:.1f}, above the {fit['limit']:.1f} the noise model allows; "
              + "; ".join(f"from pair {'-'.join(x['pair'])} {ended(x)}" for x in searches[1:]))


def _pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two robot numbers like 1,2, got {text!r}") from None
    return a, b


def _robots(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected robot numbers like 1,2,3, got {text!r}") from None


def _import_counts(log) -> str:
    """What an import printed: ranges (a fleet's by pair), odom rows per vehicle, headings."""
    fleet = isinstance(log, FleetLog)
    names = log.vehicles if fleet else ("1", "2")
    codes = range(len(names)) if fleet else (1, 2)
    ranges = f"ranges {int((log.kind == RANGE).sum())}"
    if fleet:
        ranges += f" ({', '.join(f'{a}-{b} {n}' for a, b, n in log.ranged_pairs())})"
    odom = [f"odom {name} {int(((log.kind == ODOM) & (log.vehicle == c)).sum())}" for name, c in zip(names, codes)]
    return ", ".join([ranges, *odom, f"headings {int((log.kind == HEADING).sum())}"])


def _read_by_import(args) -> set[Path]:
    """The files an import reads: the dataset's (.dat) or the bag's (a folder's metadata and
    storage files, or the file), and the topics file."""
    path = Path(args.path)
    if path.is_dir():
        suffixes = (".dat",) if args.source == "mrclam" else (".db3", ".mcap", ".yaml", ".zstd")  # .db3.zstd too
        files = {p.resolve() for p in path.iterdir() if p.suffix in suffixes}
    else:
        files = {path.resolve()}
    if args.source == "bag":
        files.add(Path(args.topics).resolve())
    return files


def cmd_import(args) -> int:
    if getattr(args, "seed", None) is not None and args.heading_sigma is None:  # as simulate's no-op options
        raise ValueError("--seed without --heading-sigma: no heading noise is drawn, so it changes nothing")
    check_file_out(args.out)  # before the work
    if args.truth:
        check_file_out(args.truth, "--truth")
    if args.truth and Path(args.truth).resolve() == Path(args.out).resolve():
        raise ValueError(f"--truth {args.truth}: the same file as --out")
    inputs = _read_by_import(args)
    for option, out in (("--out", args.out), ("--truth", args.truth)):
        if out and Path(out).resolve() in inputs:
            raise ValueError(f"{option} {out}: a file this import reads; write to another file")
    if args.source == "mrclam" and args.robots:
        log, truth = read_mrclam_fleet(args.path, args.robots, args.heading_sigma, args.seed or 0, args.odom_rate)
        what = f"robots {', '.join(map(str, args.robots))}"
    elif args.source == "mrclam":
        log, truth = read_mrclam(args.path, args.pair, args.heading_sigma, args.seed or 0, args.odom_rate)
        what = f"robots {args.pair[0]} (vehicle 1) and {args.pair[1]} (vehicle 2)"
    else:
        with held():  # Ctrl-C waits for the import's end (relloc.interrupts)
            from relloc.io.bag import FleetTopics, load_topics, read_bag, read_fleet_bag  # deferred: rosbags

        topics = load_topics(args.topics)
        fleet = isinstance(topics, FleetTopics)
        log, truth = (read_fleet_bag if fleet else read_bag)(args.path, topics)
        what = f"vehicles {', '.join(log.vehicles)} of {args.path}" if fleet else args.path
        if args.truth and truth is None:
            raise LogError(f"{args.topics}: --truth needs a truth topic for "
                           + ("a vehicle at least" if fleet else "both vehicles"))
    fleet = isinstance(log, FleetLog)
    # a log no file may hold is its data's fault, not --out's (a fuzz's find)
    (write_fleet_log if fleet else write_log)(log, args.out, f"{args.path}: the imported log")
    if args.truth:
        (write_world_truth if fleet else write_truth)(truth, args.truth)
    print(f"imported {what}: {_import_counts(log)}, {log.t[-1] - log.t[0]:.1f} s; wrote {args.out}"
          + (f" and {args.truth}" if args.truth else ""))
    return 0


def cmd_demo(args) -> int:
    check_out(args.out)  # before the work
    with held():  # Ctrl-C waits for the import's end (relloc.interrupts)
        from relloc.studies.demo import run_demo  # deferred: gtsam, numba and matplotlib take seconds to load

    _compiled()
    with staged_folder(args.out) as stage:  # every output moved in at the end, or none
        demo = run_demo(stage, args.seed, None if args.progress else False)
    print(f"relloc demo: {demo.scenario.description}, seed {args.seed}")
    print(_table(demo.result.bank, rule_summaries(demo.result.bank, demo.sim.truth)))
    print(_online_line(demo.result.bank, "chi", demo.result.summary.filter.online_accuracy))
    print()
    print(_versus(demo))
    sm = demo.result.summary.smoother
    print(f"smoother: {len(sm.candidates)} candidates smoothed, the least graph cost kept (hypothesis "
          f"{sm.hypothesis}, cost {sm.cost:.1f})" + (f"; AMBIGUOUS: {_why_ambiguous(sm.regularised, sm.heading_undetermined)}" if sm.ambiguous else ""))
    print(f"simulated, filtered and smoothed in {demo.seconds:.2f} s")
    print(f"wrote {', '.join(p.name for p in demo.written)} to {Path(args.out).resolve()}/")
    return 0


def cmd_figures(args) -> int:
    check_out(args.out)  # before the work
    with held():  # Ctrl-C waits for the import's end (relloc.interrupts)
        from relloc.studies.figures import paper_figures  # deferred: gtsam, numba and matplotlib load slowly

    with staged_folder(args.out) as stage:
        written = paper_figures(stage, args.seed)
    print(f"wrote {len(written)} figures to {Path(args.out).resolve()}/")
    return 0


def cmd_sweep(args) -> int:
    with held():  # Ctrl-C waits for the import's end (relloc.interrupts)
        from relloc.studies.store import Store  # deferred: a sweep's runs load gtsam and numba
        from relloc.studies.sweep import load_sweep, run_sweep

    sweep = load_sweep(args.scenario, args.seeds)  # a bad file stops here, before the store is touched
    check_file_out(args.out, in_place=True)
    total = len(sweep.runs())
    axes = ", ".join(f"{k}: {len(v)} value{'s' * (len(v) != 1)}" for k, v in sweep.axes.items()) or "no axes"
    print(f"{sweep.scenario.name}: {total} run{'s' * (total != 1)} ({axes}; seeds {sweep.seeds.start}:"
          f"{sweep.seeds.stop}), store {args.out}")
    try:
        with Store(args.out) as store:
            others = [k[:6] for k, d in store.definitions().items() if d.get("name") == sweep.scenario.name
                      and k != sweep.key and store.done(k)]
            if others:
                print(f"the store also holds {sweep.scenario.name} with another base case ({', '.join(others)}): "
                      "this one's runs are kept apart, and relloc report says how the cases differ")
            outcome = run_sweep(sweep, store, args.workers, args.scheduler, progress=None if args.progress else False,
                                retry_failed=args.retry_failed)
    except BaseException:
        if received() and Path(args.out).exists():  # Ctrl-C: what is kept, and how to go on
            with contextlib.suppress(Exception), Store(args.out, create=False) as store:  # never hides the interrupt
                kept = total - len(sweep.missing(store.done(sweep.key)))
                print(f"relloc: {kept} of {total} runs are in {args.out}; the same command goes on from there",
                      file=sys.stderr)
        raise
    print(f"{outcome.done} run{'s' * (outcome.done != 1)} done in {outcome.seconds:.1f} s ({outcome.failed} failed), "
          f"{outcome.skipped} already in the store; next: relloc report {args.out} --out DIR")
    if outcome.failed:
        print(f"relloc: warning: {outcome.failed} run{'s' * (outcome.failed != 1)} failed; the first: "
              f"{outcome.first_error}", file=sys.stderr)
    return 0


def cmd_report(args) -> int:
    check_out(args.out)  # before the work
    with held():  # Ctrl-C waits for the import's end (relloc.interrupts)
        from relloc.studies.report import earlier_plots, report, write_markdown  # deferred: matplotlib loads slowly
        from relloc.studies.store import Store

    with Store(args.results, create=False) as store, staged_folder(args.out, leftovers=earlier_plots(args.out)) as stage:
        written = report(store, stage)
        for page in args.markdown:
            names = write_markdown(store, page)
            print(f"wrote table(s) {', '.join(names)} into {page}")
    print(f"wrote {', '.join(p.name for p in written)} to {Path(args.out).resolve()}/")
    return 0


class _Parser(argparse.ArgumentParser):
    """A bad option ends with one line naming it (argparse's own way prints the usage first)."""

    def error(self, message):
        """One line; a missing command names the commands there are (a review's find: it did not)."""
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction) and message.endswith(f"required: {action.dest}"):
                message += f" (one of {', '.join(action.choices)}; {self.prog} --help says what each does)"
        self.exit(2, f"{self.prog}: error: {message}\n")


def _count(low: int = 1, high: int | None = None):
    """An option's whole number in [low, high]."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"must be a whole number in [{low}, {high}], got {value}" if high is not None
                                             else f"must be a whole number >= {low}, got {value}")
        return value
    return parse


def _number(low: float = 0.0, high: float = math.inf, high_open: bool = False, low_open: bool = False):
    """An option's finite number in [low, high] (or with open ends)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        below = value <= low if low_open else value < low
        above = value >= high if high_open else value > high
        if not math.isfinite(value) or below or above:
            span = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open or high == math.inf else ']'}"
            raise argparse.ArgumentTypeError(f"must be a number in {span}, got {text}")
        return value
    return parse


SHARE, OPEN_SHARE, NONNEGATIVE = _number(0.0, 1.0), _number(0.0, 1.0, high_open=True), _number(0.0)


def _estimator_parser(sub, name: str, help_text: str, log_help: str) -> argparse.ArgumentParser:
    """A command that estimates from a log: the log, the output folder, truth and settings."""
    p = sub.add_parser(name, help=help_text)
    p.add_argument("log", help=log_help)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--truth", help="a truth CSV: errors in the output (a pair's form or the world form"
                   + ("; a fleet's: the world form)" if name == "process" else ")"))
    p.add_argument("--settings", help="a scenario file whose [estimator] settings are used, or the name of one "
                   "shipped with relloc (e.g. mrclam, paper-mhekf; default: settings from the log)")
    p.add_argument("--n-eta", type=_count(1, MAX_N_ETA), help="bearing hypotheses (default: sized from P0 and the first range)")
    p.add_argument("--n-psi", type=_count(1, MAX_N_PSI),
                   help=f"heading hypotheses (default: 1 with heading rows, else {Settings().n_psi_auto})")
    picks = "filter.csv's hypothesis" + (" and the smoother's candidates" if name == "process" else "")
    p.add_argument("--rule", type=lambda r: RULE_ALIASES.get(r, r), choices=RULES, default="chi",
                   help=f"what picks {picks}: chi, the chi-count of small residuals (default), or likelihood, "
                        "the ranges' likelihood (docs/estimator.md)")
    p.add_argument("--lenient", action="store_true", help="a log column the contract does not know is a warning, not an error")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars (shown on a terminal)")
    return p


class _Version(argparse.Action):
    """--version: the installed package's version (its metadata: pyproject.toml's), read only when asked."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from importlib import metadata  # deferred: 50 ms of every command's start, for --version alone

        try:
            version = metadata.version("relloc")
        except metadata.PackageNotFoundError:  # run from a checkout that was never installed
            version = "(not installed)"
        print(f"relloc {version}")
        parser.exit()


def _described(parser) -> None:
    """Each command's --help opens with what it does, its one-line help (a review's find: none did),
    its subcommands' too."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for shown in action._choices_actions:
                command = action.choices[shown.dest]
                if command.description is None:
                    command.description = f"{shown.help[0].upper()}{shown.help[1:]}. docs/commands.md says more."
                _described(command)


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="relloc", description="relloc: where another vehicle is, and which way it points, from ranges and shared odometry.")
    p.add_argument("--version", action=_Version, help="show the installed version and exit")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate a scenario (a pair or a fleet): DIR/log.csv and DIR/truth.csv")
    s.add_argument("scenario", help="a scenario file, or the name of one in scenarios/ (e.g. paper-mhekf, fleet-4)")
    s.add_argument("--seed", type=_count(0), default=0, help="the simulation's and the dropouts' seed (default 0)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--range-loss", type=OPEN_SHARE, default=0.0,
                   help="share of ranges lost at random (a fleet's: of each link's)")
    s.add_argument("--odom1-loss", type=OPEN_SHARE, default=0.0,
                   help="share of vehicle 1's odometry messages lost at random (a pair's only)")
    s.add_argument("--bursts", type=_count(0), default=0, help="bursts of total loss (a pair's only)")
    s.add_argument("--burst-length", type=_number(0.0, low_open=True),
                   help=f"length of each burst [s] (default {dropouts.BURST_LENGTH:g})")
    s.add_argument("--burst-target", choices=dropouts.TARGETS,
                   help="what a burst loses: ranges, vehicle 1's odometry, or both (default)")
    s.add_argument("--outliers", type=SHARE, help="share of ranges with a positive non-line-of-sight bias")
    s.add_argument("--late", type=SHARE, default=0.0, help="share of messages that arrive late (an arrival column)")
    s.add_argument("--late-delay", type=NONNEGATIVE,
                   help=f"mean delay of a late message [s], exponential (default {dropouts.LATE_DELAY:g})")
    s.set_defaults(func=cmd_simulate)

    f = _estimator_parser(sub, "filter", "run the MHEKF on a contract log: DIR/filter.csv",
                          "a pair's log CSV (docs/formats.md)")
    f.set_defaults(func=cmd_filter)

    r = _estimator_parser(sub, "process", "MHEKF and factor-graph smoother: filter.csv, smoother.csv, summary.json, figures",
                          "a log CSV (docs/formats.md): a pair's, or a fleet's (with a peer column)")
    r.add_argument("--kernel", choices=CHOICES["range_kernel"],
                   help="robust kernel on the range factors (default: huber without --settings, else theirs)")
    r.add_argument("--frame", metavar="ID", help="a fleet log's frame vehicle (default: its smallest id; of vehicles 1 and 2 alone, 2)")
    r.add_argument("--auto-noise", action=argparse.BooleanOptionalAction, default=None,
                   help="estimate sigma_rho from the log: how far off the graph predicts ranges left out of it "
                        "(default: on without --settings)")
    r.add_argument("--calibrate", action=argparse.BooleanOptionalAction, default=None,
                   help="estimate each vehicle's odometry scales and turn bias, a range bias and the odometry's "
                        "time offset with the trajectories, each where the log determines it, kept where it fits "
                        "better than chance, applied to smoother.csv (default: on without --settings)")
    r.set_defaults(func=cmd_process)

    imp = sub.add_parser("import", help="a real recording into a contract log: an MR.CLAM dataset or a ROS bag")
    src = imp.add_subparsers(dest="source", required=True)
    m = src.add_parser("mrclam", help="robots of an MR.CLAM dataset (UTIAS): ranges only, commanded odometry")
    m.add_argument("path", metavar="DATASET_DIR", help="a dataset's folder (Robot1_Odometry.dat, ..., Barcodes.dat)")
    which = m.add_mutually_exclusive_group(required=True)
    which.add_argument("--pair", type=_pair, metavar="A,B", help="a pair log: robot A is vehicle 1, robot B vehicle 2")
    which.add_argument("--robots", type=_robots, metavar="A,B,...",
                       help="a fleet log of these robots (two or more), each robot's number its vehicle id")
    m.add_argument("--heading-sigma", type=NONNEGATIVE, metavar="S",
                   help="add each robot's Vicon heading at the first range with this noise [rad] (a magnetometer)")
    m.add_argument("--seed", type=_count(0), help="seed of the heading noise (with --heading-sigma; default 0)")
    m.add_argument("--odom-rate", type=NONNEGATIVE, default=10.0, metavar="HZ",
                   help="odometry thinned to this rate, distance and turn kept (default 10; 0 keeps all ~100 Hz)")
    b = src.add_parser("bag", help="a ROS 1 or ROS 2 bag (sqlite3 or MCAP), topics named in a TOML file")
    b.add_argument("path", metavar="BAG", help="a ROS 2 bag's folder, a .db3 or .mcap file, or a ROS 1 .bag")
    b.add_argument("--topics", required=True, metavar="TOPICS.toml",
                   help="a topics file, of a pair or of a fleet (docs/formats.md; relloc.io.bag)")
    for q in (m, b):
        q.add_argument("--out", required=True, metavar="LOG.csv", help="the contract log (a pair's or a fleet's) to write")
        q.add_argument("--truth", metavar="TRUTH.csv", help="also write the truth: a pair's vehicle 1 in vehicle 2's "
                       "frame, a fleet's world poses")
    imp.set_defaults(func=cmd_import)

    w = sub.add_parser("sweep", help="run a sweep file's experiments into a result store (resumable)")
    w.add_argument("scenario", help="a sweep file, or the name of one in scenarios/ (e.g. dropout-rate)")
    w.add_argument("--out", required=True, metavar="RESULTS.sqlite", help="the result store (created, or resumed)")
    w.add_argument("--seeds", metavar="A:B", help="seeds A to B-1 (default: the file's)")
    w.add_argument("--workers", type=_count(1), help="local worker processes (default: all cores)")
    w.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler (tcp://host:8786) to run on instead")
    w.add_argument("--retry-failed", action="store_true", help="run again the runs stored as failed")
    w.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    w.set_defaults(func=cmd_sweep)

    rp = sub.add_parser("report", help="a result store as DIR/runs.csv, DIR/summary.md and plots")
    rp.add_argument("results", metavar="RESULTS.sqlite", help="a result store relloc sweep wrote")
    rp.add_argument("--out", required=True, help="output folder")
    # one page an option, repeated for more (a review's: "+" took the store's path after it for a page)
    rp.add_argument("--markdown", action="append", default=[], metavar="PAGE",
                    help="a docs page whose sweep tables (markers table:sweep-NAME) to rewrite from the store "
                         "(repeated for more pages)")
    rp.set_defaults(func=cmd_report)

    d = sub.add_parser("demo", help="the paper's MHEKF case simulated, filtered and smoothed: filter against smoother")
    d.add_argument("--out", default="relloc-demo", help="output folder (default: relloc-demo)")
    d.add_argument("--seed", type=_count(0), default=1, help="the simulation's seed (default 1)")
    d.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars (shown on a terminal)")
    d.set_defaults(func=cmd_demo)

    g = sub.add_parser("figures", help="regenerate the paper's figures from scenarios/")
    g.add_argument("--out", default="graphs", help="output folder (default: graphs)")
    g.add_argument("--seed", type=_count(0), default=1, help="the simulations' seed (default 1)")
    g.set_defaults(func=cmd_figures)
    _described(p)
    return p


STDOUT_GONE = 141  # the status of a process a closed pipe's SIGPIPE ends, as a shell reports it


def _stdout_closed() -> bool:
    """Whether stdout is a pipe whose reader has gone (poll's error on its end), not some other
    file's broken pipe (a FIFO given for --out: that error is the command's to report)."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (AttributeError, ValueError, OSError):  # no poll (Windows), a stdout with no descriptor (captured)
        return False


def _stdout_gone() -> int:
    """Where stdout's reader has gone (`relloc process ... | head -1`): the rest of the printing
    goes nowhere, the interpreter's last flush included, and the command ends quietly as a closed
    pipe ends any tool's (the outputs written before are whole: each is staged and moved in)."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return STDOUT_GONE


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        # a file an interrupted import left open (numba's .pyc, Ctrl-C while it compiles): Python's own
        # default ignores these, and a command's one line on Ctrl-C must stay one line
        warnings.simplefilter("ignore", ResourceWarning)
        warnings.formatwarning = lambda message, *a, **k: f"relloc: warning: {message}\n"
        try:
            status = args.func(args)
            sys.stdout.flush()  # here, where a closed pipe is caught, not at the interpreter's exit (status 120)
            return status
        except KeyboardInterrupt:
            return stopped()
        except Exception as err:
            if isinstance(err, BrokenPipeError) and _stdout_closed():  # a review's: `| head` gave "--out DIR:
                return _stdout_gone()  # Broken pipe", status 2
            if received():  # Ctrl-C, which a library turned into an error of its own
                return stopped()
            if isinstance(err, (LogError, ScenarioError, ValueError)):
                print(f"relloc: error: {err}", file=sys.stderr)
                return 2
            if isinstance(err, OSError):  # the disk full, a file that vanished: one line, not a traceback
                where = err.filename or (f"--out {args.out}" if getattr(args, "out", None) else "")
                print(f"relloc: error: {where}{': ' if where else ''}{err.strerror or err}", file=sys.stderr)
                return 2
            raise


if __name__ == "__main__":
    import runpy  # deferred: python -m relloc.cli runs as `python -m relloc` does (relloc/__main__.py)

    runpy.run_module("relloc", run_name="__main__", alter_sys=True)
