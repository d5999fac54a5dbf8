"""relloc report: a result store as runs.csv, a summary table per axis, and plots along each axis.

A fleet sweep's runs (their params name n_vehicles) have their own metrics, table and plot: the fleet
against the pairwise smoother on the directly ranged pairs, with the fleet graph's bound.

runs.csv holds only what a run's inputs determine (its wall time is in the store and the
summary), so the same sweep gives the same file byte for byte however it was run.
"""

from __future__ import annotations

import csv
import math
import re
import warnings
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

from relloc.evaluation import plots
from relloc.evaluation.metrics import pooled_over_bound
from relloc.io.log import _fmt, atomic_write
from relloc.studies.experiment import FLEET_METRICS, METRICS, Params
from relloc.studies.store import Run, Store, StoreError
from relloc.studies.sweep import (
    KEY_DEFAULTS,
    PAIR_PARAMS,
    PARAM_NAMES,
    axis_cases,
    keyed,
    late_messages,
    params_key,
    run_params,
    stored_key,
)
from relloc.studies.tables import names_on, write_tables

AXIS_LABELS = {"range_loss": "share of ranges lost at random", "odom1_loss": "share of vehicle 1's odometry lost",
               "burst_count": "bursts of lost messages", "burst_length": "length of each burst [s]",
               "outlier_share": "share of non-line-of-sight ranges", "n_eta": "bearing hypotheses N_eta",
               "n_vehicles": "vehicles in the fleet", "late_share": "share of messages that arrive late",
               "late_delay": "late messages' mean delay [s]"}
FLEET_AXIS_LABELS = {"range_loss": "share of each link's ranges lost at random"}


def stored_runs(store: Store) -> list[Run]:
    """The store's runs, each with every parameter (run_params: those its key leaves out put back)."""
    return [replace(r, params=run_params(r.params)) for r in store.runs()]


def is_fleet(run: Run) -> bool:
    return run.params.get("n_vehicles") is not None


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return _fmt(value)
    return str(value)


def _sortable(values) -> tuple:
    """Parameter values as a sort key: None (the base case's setting) first."""
    return tuple((v is not None, v) for v in values)


def _order(run: Run):
    return (run.scenario, run.scenario_hash, _sortable(run.params.get(n) for n in PARAM_NAMES), run.seed)


def columns(runs: list[Run]) -> tuple[list[str], list[str]]:
    """runs.csv's parameter and metric columns: a pair's, and a fleet's where the store holds fleet runs
    (a store of pair runs gives the file it gave before fleets)."""
    fleet, pair = any(is_fleet(r) for r in runs), not all(is_fleet(r) for r in runs)
    # a parameter added since stores were first written is a column where a run sets it (a fleet's n_vehicles)
    params = [n for n in PARAM_NAMES
              if n not in KEY_DEFAULTS or any(r.params.get(n, KEY_DEFAULTS[n]) != KEY_DEFAULTS[n] for r in runs)]
    if not pair:  # a store of fleet runs: no column of a pair's dropouts (burst_target "both" read as bursts)
        params = [n for n in params if n not in PAIR_PARAMS]
    metrics = list(METRICS if pair else ()) + [m for m in (FLEET_METRICS if fleet else ()) if not pair or m not in METRICS]
    return params, metrics


def write_runs_csv(runs: list[Run], path) -> None:
    params, metrics = columns(runs)
    with atomic_write(path) as handle:
        w = csv.writer(handle, lineterminator="\n")
        w.writerow(["scenario", "scenario_hash", *params, "seed", "status", *metrics, "error"])
        for r in sorted(runs, key=_order):
            w.writerow([r.scenario, r.scenario_hash, *(_cell(r.params.get(n)) for n in params), r.seed, r.status,
                        *(_cell(r.metrics.get(m)) for m in metrics), r.error])


def axes_of(runs: list[Run]) -> list[str]:
    """The parameters that vary among these runs (late_delay and late among those with late messages:
    a run without them has neither, sweep.keyed)."""
    def varies(n):
        among = [r for r in runs if n not in ("late_delay", "late") or late_messages(r.params)]
        return len({r.params.get(n) for r in among}) > 1
    return [n for n in PARAM_NAMES if varies(n)]


def stats(runs: list[Run]) -> dict:
    """Medians and 90th percentiles over the runs that completed; success over all runs (a failed
    run is not a success)."""
    ok = [r for r in runs if r.status == "ok"]

    def col(name):  # a store written before a metric was added has none of it
        return np.array([r.metrics.get(name, math.nan) for r in ok], dtype=float)

    out = {"runs": len(runs), "failed": len(runs) - len(ok)}
    for name in ("filter_position_rmse", "filter_online_position_rmse", "smoother_position_rmse", "bound_position_rms"):
        c = col(name)
        out[f"{name}_median"] = float(np.median(c)) if len(c) else math.nan
        out[f"{name}_p90"] = float(np.percentile(c, 90)) if len(c) else math.nan
    for name in ("filter_right_basin", "smoother_right_basin", "ambiguous", "smoother_misfit"):
        out[name] = float(np.sum(col(name)) / len(runs))
    flagged, right = col("filter_ambiguous"), col("filter_right_basin")
    out["filter_flagged"] = "-" if np.isnan(flagged).all() else " / ".join(  # false alarms, then hits
        f"{np.mean(flagged[inside]):.0%}" if inside.any() else "-" for inside in (right == 1, right == 0))
    return out


def fleet_stats(runs: list[Run]) -> dict:
    """A fleet sweep's: medians and 90th percentiles over the runs that completed (the error of the
    vehicles never ranged to the frame over the runs that have some); over the runs in the right
    basin, where a Gaussian's consistency applies, RMSE over the bound pooled over every vehicle (the
    root of the ratio of mean squares: 1 for an efficient estimator) and the mean NEES (one run in
    another basin, thousands, would hide the rest); the right basin's share over all runs."""
    ok = [r for r in runs if r.status == "ok"]

    def col(name):  # a store written before a metric was added has none of it
        c = np.array([r.metrics.get(name, math.nan) for r in ok], dtype=float)
        return c[np.isfinite(c)]

    out = {"runs": len(runs), "failed": len(runs) - len(ok)}
    for name in ("fleet_pair_rmse", "pairwise_pair_rmse", "bound_pair_rms", "pairwise_bound_pair_rms",
                 "fleet_position_rmse", "bound_position_rms", "unranged_position_rmse", "fleet_over_pairwise"):
        c = col(name)
        out[f"{name}_median"] = float(np.median(c)) if len(c) else math.nan
        out[f"{name}_p90"] = float(np.percentile(c, 90)) if len(c) else math.nan
    right = [r for r in ok if r.metrics["fleet_right_basin"] == 1]
    out["fleet_nees_mean"] = float(np.mean([r.metrics["fleet_nees"] for r in right])) if right else math.nan
    out["fleet_over_bound"] = pooled_over_bound([x for r in right for x in r.metrics["vehicle_position_rmse"]],
                                                [x for r in right for x in r.metrics["vehicle_bound_rms"]])
    out["fleet_right_basin"] = float(np.sum(col("fleet_right_basin")) / len(runs))
    searches = col("fleet_searches")
    out["searched_again"] = float(np.mean(searches > 1)) if len(searches) else math.nan
    return out


def _groups(runs: list[Run], keys: list[str]) -> dict[tuple, list[Run]]:
    groups = defaultdict(list)
    for r in runs:
        groups[tuple(r.params[k] for k in keys)].append(r)
    return dict(sorted(groups.items(), key=lambda kv: _sortable(kv[0])))


COLUMNS = (("runs", "runs", "{:d}"), ("filter_position_rmse_median", "filter RMSE median [m]", "{:.2f}"),
           ("filter_position_rmse_p90", "filter RMSE p90 [m]", "{:.2f}"),
           ("filter_online_position_rmse_median", "online filter RMSE median [m]", "{:.2f}"),
           ("smoother_position_rmse_median", "smoother RMSE median [m]", "{:.2f}"),
           ("smoother_position_rmse_p90", "smoother RMSE p90 [m]", "{:.2f}"),
           ("bound_position_rms_median", "bound median [m]", "{:.2f}"),
           ("filter_right_basin", "filter success", "{:.0%}"),
           ("filter_flagged", "filter flagged AMBIGUOUS: in the basin / outside", "{}"),
           ("smoother_right_basin", "smoother success", "{:.0%}"),
           ("ambiguous", "ambiguous", "{:.0%}"), ("smoother_misfit", "above the cost limit (fit)", "{:.0%}"),
           ("failed", "failed", "{:d}"))


FLEET_COLUMNS = (("runs", "runs", "{:d}"),
                 ("fleet_pair_rmse_median", "fleet: ranged pairs' RMSE median [m]", "{:.2f}"),
                 ("fleet_pair_rmse_p90", "fleet p90 [m]", "{:.2f}"),
                 ("pairwise_pair_rmse_median", "pairwise: median [m]", "{:.2f}"),
                 ("pairwise_pair_rmse_p90", "pairwise p90 [m]", "{:.2f}"),
                 ("fleet_over_pairwise_median", "fleet / pairwise, median", "{:.2f}"),
                 ("bound_pair_rms_median", "pairs' bound median [m]", "{:.2f}"),
                 ("pairwise_bound_pair_rms_median", "pairs' bound alone: median [m]", "{:.2f}"),
                 ("fleet_position_rmse_median", "vehicles in the frame: RMSE median [m]", "{:.2f}"),
                 ("fleet_over_bound", "RMSE / bound, pooled (right basin)", "{:.2f}"),
                 ("unranged_position_rmse_median", "never ranged to the frame: RMSE median [m]", "{:.2f}"),
                 ("fleet_nees_mean", "NEES mean (right basin)", "{:.2f}"),
                 ("fleet_right_basin", "right basin", "{:.0%}"),
                 ("searched_again", "searched again (fit)", "{:.0%}"), ("failed", "failed", "{:d}"))


def _table(runs: list[Run], keys: list[str]) -> list[str]:
    fleet = any(is_fleet(r) for r in runs)
    table, summarise = (FLEET_COLUMNS, fleet_stats) if fleet else (COLUMNS, stats)
    lines = ["| " + " | ".join([*keys, *(c[1] for c in table)]) + " |",
             "|" + "---|" * (len(keys) + len(table))]
    for values, group in _groups(runs, keys).items():
        s = summarise(group)
        cells = [_cell(v) for v in values] + [fmt.format(s[k]) if not (isinstance(s[k], float) and math.isnan(s[k]))
                                              else "-" for k, _, fmt in table]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _plot(runs: list[Run], axis: str, others: list[str], title: str, path: Path) -> Path:
    """Median (and 90th percentile) RMSE and success along `axis`, one series per value of the others."""
    fleet = any(is_fleet(r) for r in runs)
    series = {}
    groups = _groups(runs, others)
    if "late" in others:  # a run without late messages has no policy: it is each policy's point (late_share 0)
        at = others.index("late")
        policies = {values: group for values, group in groups.items() if values[at] is not None}
        if policies and len(policies) < len(groups):
            groups = {values: group + [r for r in runs if not late_messages(r.params) and all(
                r.params[k] == v for i, (k, v) in enumerate(zip(others, values)) if i != at)]
                for values, group in policies.items()}
    for values, group in groups.items():
        label = ", ".join(f"{k} {_cell(v)}" for k, v in zip(others, values))
        by_x = _groups(group, [axis])
        series[label] = ([x for (x,) in by_x], [(fleet_stats if fleet else stats)(g) for g in by_x.values()])
    if fleet:
        plots.fleet_sweep_axis(series, FLEET_AXIS_LABELS.get(axis, AXIS_LABELS[axis]), title, path)
    else:
        plots.sweep_axis(series, AXIS_LABELS[axis], title, path)
    return path


FLEET_NOTE = ("A fleet sweep's runs: the fleet estimator and, on every directly ranged pair of the same run, "
              "the pair smoother alone; the pairs' RMSE is the median over those pairs of one's position in the "
              "other's frame, the pairs' bound the fleet graph's Cramer-Rao bound there (alone: each pair's own "
              "graph's, what its ranges and odometry allow). The vehicles' RMSE and "
              "bound are each vehicle's in the frame vehicle's frame; RMSE / bound is the root of the ratio of "
              "their mean squares over every vehicle of the runs in the right basin (1 for an efficient "
              "estimator); NEES is the mean over those runs of the vehicles' mean NEES (3 when consistent). "
              "Right basin: the fleet's answer is the "
              "optimum its graph reaches from the truth.")


SUMMARY_HEAD = "# Sweep results\n\nFrom `"  # how a report's summary.md begins (earlier_plots)


def report(store: Store, out) -> list[Path]:
    """runs.csv, summary.md and one plot per numeric axis of each scenario in the store."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = stored_runs(store)
    if not runs:
        raise ValueError(f"{store.path}: the result store holds no runs yet")
    definitions = store.definitions()
    write_runs_csv(runs, out / "runs.csv")
    written = [out / "runs.csv"]
    by_key = defaultdict(list)
    for r in runs:
        by_key[(r.scenario, r.scenario_hash)].append(r)
    names = [name for name, _ in by_key]
    lines = [SUMMARY_HEAD + f"{store.path.name}`: {len(runs)} runs. RMSE medians and 90th percentiles are over the runs that "
             "completed; success is the share of all runs whose answer is in the right basin (the filter: final "
             "position error within 5 m; the smoother: the optimum its graph reaches from the truth). "
             "The bound is the Cramer-Rao bound's position RMS of each run's log. Wall times are in the store, "
             "not in runs.csv, so that runs.csv depends only on the runs' inputs.", ""]
    if any(is_fleet(r) for r in runs):
        lines += [FLEET_NOTE, ""]
    for (name, key), group in sorted(by_key.items()):
        label = name if names.count(name) == 1 else f"{name}-{key[:6]}"
        d = definitions.get(key, {})
        lines += [f"## {label}", "", d.get("description", ""), "", f"{_counts(group)}. Scenario hash `{key}`.", ""]
        twins = {f"{n}-{k[:6]}": definitions.get(k, {}) for n, k in by_key if n == name and k != key}
        if twins:
            lines += [f"{differences(d, twins)}.", ""]
        partial = missing(group, d)
        if partial:
            lines += [f"**Not finished**: {partial}.", ""]
            warnings.warn(f"{store.path}: {label} holds {partial}", stacklevel=2)
        axes = axes_of(group)
        if not axes:
            lines += _table(group, []) + [""]
        for axis in axes:
            others = [a for a in axes if a != axis]
            lines += [f"### by {axis}", ""] + _table(group, [axis, *others]) + [""]
            if axis in AXIS_LABELS:
                png = _plot(group, axis, others, f"{label}: along {axis}", out / f"{label}-{axis}.png")
                lines += [f"![{label} along {axis}]({png.name})", ""]
                written.append(png)
        failures = sorted((r for r in group if r.status != "ok"), key=_order)
        if failures:
            lines += ["Failed runs (first five):", ""] + [f"- seed {r.seed}, {dict(sorted(keyed(r.params).items()))}: {r.error}" for r in failures[:5]] + [""]
    with atomic_write(out / "summary.md") as handle:
        handle.write("\n".join(lines))
    written.insert(1, out / "summary.md")
    return written


def earlier_plots(out) -> tuple[str, ...]:
    """The names of the plots an earlier report into `out` listed in its summary.md (a report removes
    those it does not draw again: another store's, or a sweep's since renamed); none where that
    summary.md is not a report's (a review's find: a user's notes of that name had their images removed)."""
    try:
        text = (Path(out) / "summary.md").read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return ()
    if not text.startswith(SUMMARY_HEAD):
        return ()
    return tuple(re.findall(r"!\[[^\]]*\]\(([^)/\\]+\.png)\)", text))


def missing(runs: list[Run], definition: dict) -> str | None:
    """What the sweep last run into the store for these runs' base case asks for and the store does
    not hold yet: a sentence, the missing runs counted by their axes' values (None: none missing)."""
    try:
        axes, seeds, fixed = definition["axes"], range(*definition["seeds"]), definition["fixed"]
        wanted = [(combo, params_key(p)) for combo, p in axis_cases(Params(**fixed), axes)]
    except (KeyError, TypeError, ValueError):  # a store written before its definitions said all this
        return None
    have = {(stored_key(r.params), r.seed) for r in runs}
    gaps = [(combo, sum((key, seed) not in have for seed in seeds)) for combo, key in wanted]
    gaps = [(combo, n) for combo, n in gaps if n]
    if not gaps:
        return None
    absent = sum(n for _, n in gaps)
    where = "; ".join(f"{', '.join(f'{a} {v:g}' if isinstance(v, float) else f'{a} {v}' for a, v in zip(axes, combo))}"
                      f"{' has ' if combo else ''}{len(seeds) - n} of {len(seeds)} seeds" for combo, n in gaps[:5])
    total = len(wanted) * len(seeds)
    return (f"{total - absent} of the {total} runs its sweep asks for (seeds {seeds.start}:{seeds.stop}): "
            f"{where}{'; ...' if len(gaps) > 5 else ''}; the same `relloc sweep` command goes on")


def _flat(definition: dict) -> dict:
    """A base case's definition as section.key: value, what its store key hashes (the simulation,
    the estimator, the fleet, the results version (1 where an older relloc did not record it) and,
    where runs have outliers, the gross-range rule's; where they have late messages, the starts')."""
    return {"results version": definition.get("version", 1), "gross-range rule": definition.get("gross_rule"),
            "late messages' smoother starts": definition.get("late_starts"),
            **{f"{section}.{k}": v for section in ("simulation", "estimator", "fleet")
               for k, v in definition.get(section, {}).items()}}


def differences(definition: dict, others: dict[str, dict]) -> str:
    """How a base case differs from the others of its name (label: definition), a sentence."""
    mine = _flat(definition)
    said = []

    def shown(v):
        return "unset" if v is None else _cell(v)

    for label, other in others.items():
        theirs = _flat(other)
        changed = [f"{k} {shown(mine.get(k))} (there {shown(theirs.get(k))})"
                   for k in sorted(set(mine) | set(theirs)) if mine.get(k) != theirs.get(k)]
        said.append(f"from {label} in {', '.join(changed[:6])}{', ...' if len(changed) > 6 else ''}" if changed else
                    f"from {label} in nothing its definition records")
    return f"Differs {'; '.join(said)}"


def _counts(runs: list[Run]) -> str:
    """The runs' count, the failed ones', and the median wall time per run."""
    return (f"{len(runs)} run{'s' * (len(runs) != 1)}, {sum(r.status != 'ok' for r in runs)} failed, median wall "
            "time per run "
            f"{np.median([r.seconds for r in runs]):.1f} s")


def write_markdown(store: Store, page) -> list[str]:
    """Write into a docs page the table of each scenario in the store that the page has markers for
    (table:sweep-NAME, studies.tables): its summary table along its first axis, the runs' count and
    median wall time under it; the names written. A page with markers for none of them is an error."""
    by_name = defaultdict(list)
    for r in stored_runs(store):
        by_name[r.scenario].append(r)
    wanted = {f"sweep-{name}": runs for name, runs in by_name.items()}
    names = sorted(set(wanted) & names_on(page))
    if not names:
        raise StoreError(f"{page}: no table markers for {', '.join(sorted(wanted))} (<!-- table:NAME begin ... -->)")
    tables = {}
    for name in names:
        runs = wanted[name]
        if len({r.scenario_hash for r in runs}) > 1:
            raise StoreError(f"{store.path}: {name[6:]} has runs of more than one base case: report them apart")
        tables[name] = "\n".join(_table(runs, axes_of(runs)) + [
            "", f"{_counts(runs)} (`{store.path.name}`, scenario hash `{runs[0].scenario_hash}`)."])
    write_tables(page, tables)
    return names
