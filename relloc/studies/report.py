"""relloc report: a result store as runs.csv, a summary table per axis, and plots along each axis.

runs.csv holds only what a run's inputs determine (its wall time is in the store and the
summary), so the same sweep gives the same file byte for byte however it was run.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from relloc.evaluation import plots
from relloc.io.log import _fmt, atomic_write
from relloc.studies.experiment import METRICS
from relloc.studies.store import Run, Store
from relloc.studies.sweep import PARAM_NAMES

AXIS_LABELS = {"range_loss": "share of ranges lost at random", "odom1_loss": "share of vehicle 1's odometry lost",
               "burst_count": "bursts of lost messages", "burst_length": "length of each burst [s]",
               "outlier_share": "share of non-line-of-sight ranges", "n_eta": "bearing hypotheses N_eta"}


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
    return (run.scenario, run.scenario_hash, _sortable(run.params[n] for n in PARAM_NAMES), run.seed)


def write_runs_csv(runs: list[Run], path) -> None:
    with atomic_write(path) as handle:
        w = csv.writer(handle, lineterminator="\n")
        w.writerow(["scenario", "scenario_hash", *PARAM_NAMES, "seed", "status", *METRICS, "error"])
        for r in sorted(runs, key=_order):
            w.writerow([r.scenario, r.scenario_hash, *(_cell(r.params[n]) for n in PARAM_NAMES), r.seed, r.status,
                        *(_cell(r.metrics[m]) for m in METRICS), r.error])


def axes_of(runs: list[Run]) -> list[str]:
    """The parameters that vary among these runs."""
    return [n for n in PARAM_NAMES if len({r.params[n] for r in runs}) > 1]


def stats(runs: list[Run]) -> dict:
    """Medians and 90th percentiles over the runs that completed; success over all runs (a failed
    run is not a success)."""
    ok = [r for r in runs if r.status == "ok"]

    def col(name):
        return np.array([r.metrics[name] for r in ok], dtype=float)

    out = {"runs": len(runs), "failed": len(runs) - len(ok)}
    for name in ("filter_position_rmse", "smoother_position_rmse", "bound_position_rms"):
        c = col(name)
        out[f"{name}_median"] = float(np.median(c)) if len(c) else math.nan
        out[f"{name}_p90"] = float(np.percentile(c, 90)) if len(c) else math.nan
    for name in ("filter_right_basin", "smoother_right_basin", "ambiguous"):
        out[name] = float(np.sum(col(name)) / len(runs))
    return out


def _groups(runs: list[Run], keys: list[str]) -> dict[tuple, list[Run]]:
    groups = defaultdict(list)
    for r in runs:
        groups[tuple(r.params[k] for k in keys)].append(r)
    return dict(sorted(groups.items(), key=lambda kv: _sortable(kv[0])))


COLUMNS = (("runs", "runs", "{:d}"), ("filter_position_rmse_median", "filter RMSE median [m]", "{:.2f}"),
           ("filter_position_rmse_p90", "filter RMSE p90 [m]", "{:.2f}"),
           ("smoother_position_rmse_median", "smoother RMSE median [m]", "{:.2f}"),
           ("smoother_position_rmse_p90", "smoother RMSE p90 [m]", "{:.2f}"),
           ("bound_position_rms_median", "bound median [m]", "{:.2f}"),
           ("filter_right_basin", "filter success", "{:.0%}"), ("smoother_right_basin", "smoother success", "{:.0%}"),
           ("ambiguous", "ambiguous", "{:.0%}"), ("failed", "failed", "{:d}"))


def _table(runs: list[Run], keys: list[str]) -> list[str]:
    lines = ["| " + " | ".join([*keys, *(c[1] for c in COLUMNS)]) + " |",
             "|" + "---|" * (len(keys) + len(COLUMNS))]
    for values, group in _groups(runs, keys).items():
        s = stats(group)
        cells = [_cell(v) for v in values] + [fmt.format(s[k]) if not (isinstance(s[k], float) and math.isnan(s[k]))
                                              else "-" for k, _, fmt in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _plot(runs: list[Run], axis: str, others: list[str], title: str, path: Path) -> Path:
    """Median (and 90th percentile) RMSE and success along `axis`, one series per value of the others."""
    series = {}
    for values, group in _groups(runs, others).items():
        label = ", ".join(f"{k} {_cell(v)}" for k, v in zip(others, values))
        by_x = _groups(group, [axis])
        series[label] = ([x for (x,) in by_x], [stats(g) for g in by_x.values()])
    plots.sweep_axis(series, AXIS_LABELS[axis], title, path)
    return path


def report(store: Store, out) -> list[Path]:
    """runs.csv, summary.md and one plot per numeric axis of each scenario in the store."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = store.runs()
    if not runs:
        raise ValueError(f"{store.path}: the result store holds no runs yet")
    definitions = store.definitions()
    write_runs_csv(runs, out / "runs.csv")
    written = [out / "runs.csv"]
    by_key = defaultdict(list)
    for r in runs:
        by_key[(r.scenario, r.scenario_hash)].append(r)
    names = [name for name, _ in by_key]
    lines = ["# Sweep results", "",
             f"From `{store.path.name}`: {len(runs)} runs. RMSE medians and 90th percentiles are over the runs that "
             "completed; success is the share of all runs whose answer is in the right basin (the filter: final "
             "position error within 5 m; the smoother: the optimum its graph reaches from the truth). "
             "The bound is the Cramer-Rao bound's position RMS of each run's log. Wall times are in the store, "
             "not in runs.csv, so that runs.csv depends only on the runs' inputs.", ""]
    for (name, key), group in sorted(by_key.items()):
        label = name if names.count(name) == 1 else f"{name}-{key[:6]}"
        d = definitions.get(key, {})
        seconds = np.median([r.seconds for r in group])
        lines += [f"## {label}", "", d.get("description", ""), "",
                  f"{len(group)} runs, {sum(r.status != 'ok' for r in group)} failed; median wall time per run "
                  f"{seconds:.2f} s. Scenario hash `{key}`.", ""]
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
        failures = [r for r in group if r.status != "ok"]
        if failures:
            lines += ["Failed runs (first five):", ""] + [f"- seed {r.seed}, {r.params}: {r.error}" for r in failures[:5]] + [""]
    with atomic_write(out / "summary.md") as handle:
        handle.write("\n".join(lines))
    written.insert(1, out / "summary.md")
    return written

