"""Figures: the paper's plots (figs. 2-14) from a simulation and a bank result."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from relloc.evaluation.metrics import BLIND_S, errors  # noqa: E402
from relloc.io.log import EPOCH_CLOCK, atomic_write  # noqa: E402

STATE_LABELS = ("px [m]", "py [m]", "dpsi [deg]")
BLIND_LABEL = f"over {BLIND_S:g} s from any range"  # the hatching of blind stretches (metrics.blind_stretches)


def _scale(k):
    return np.degrees if k == 2 else (lambda a: a)


def _save(fig, path, rect=None):
    """Write the figure atomically (a failed run leaves no half-written image); `rect`: the part of
    the figure the axes may take (tight_layout's; the rest is left to a figure legend)."""
    fig.tight_layout(rect=rect)
    with atomic_write(path, binary=True) as handle:
        fig.savefig(handle, format=Path(path).suffix.lstrip(".") or "png", dpi=110)
    plt.close(fig)


def _ellipse(mean, cov, n_sigma, n=60):
    vals, vecs = np.linalg.eigh(cov)
    a = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)])
    return mean[:, None] + vecs @ (n_sigma * np.sqrt(np.maximum(vals, 0))[:, None] * circle)


def guesses(result, truth_x0, path, zoom=False, n_sigma=2.0):
    """Initial guesses with their n-sigma ellipses, the true relative position and vehicle 2 (figs. 2, 3)."""
    fig, ax = plt.subplots(figsize=(6, 6))
    for i, (x0, p0) in enumerate(zip(result.x0, result.P0)):
        e = _ellipse(x0[:2], p0[:2, :2], n_sigma)
        ax.plot(e[0], e[1], color="tab:green", lw=0.7, label=f"initial {n_sigma:g}-sigma bound" if i == 0 else None)
    ax.plot(result.x0[:, 0], result.x0[:, 1], "b.", label="initial guesses")
    ax.plot(truth_x0[0], truth_x0[1], "r*", ms=12, label="true relative position")
    ax.plot(0, 0, "ks", label="vehicle 2")
    if zoom:
        r = 3.5 * np.sqrt(result.P0[0, 0, 0]) + 0.2 * result.rho0
        ax.set_xlim(truth_x0[0] - r, truth_x0[0] + r)
        ax.set_ylim(truth_x0[1] - r, truth_x0[1] + r)
    ax.set_aspect("equal")
    ax.set_xlabel("px [m]")
    ax.set_ylabel("py [m]")
    ax.set_title("MHEKF initial guesses" + (" (zoomed)" if zoom else ""))
    ax.legend(loc="upper right", fontsize=8)
    _save(fig, path)


def trajectories(world, path, title="True trajectories"):
    """Both vehicles' true paths, east right and north up (figs. 4, 12)."""
    fig, ax = plt.subplots(figsize=(6, 6))
    for i, color in ((0, "tab:blue"), (1, "tab:red")):
        ax.plot(world[:, i, 1], world[:, i, 0], color=color, label=f"vehicle {i + 1}")
        ax.plot(world[0, i, 1], world[0, i, 0], "o", color=color)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("E [m]")
    ax.set_ylabel("N [m]")
    ax.set_title(title + " (dots: start)")
    ax.legend()
    _save(fig, path)


def estimate_vs_truth(t, x, truth, path, title):
    """True against estimated px, py, dpsi (figs. 5, 9, 13)."""
    tx = truth.at(t)
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for k, ax in enumerate(axes):
        s = _scale(k)
        ax.plot(t, s(tx[:, k]), "k--", label="true")
        ax.plot(t, s(x[:, k]), "tab:blue", label="estimate")
        ax.set_ylabel(STATE_LABELS[k])
    axes[0].legend(fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    _save(fig, path)


def errors_with_bounds(t, x, P, truth, path, title):
    """Estimate errors with their +-3 sigma bounds (figs. 6, 10, 14)."""
    e = errors(t, x, truth)
    sig = np.sqrt(np.diagonal(P, axis1=1, axis2=2))
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for k, ax in enumerate(axes):
        s = _scale(k)
        ax.plot(t, s(e[:, k]), "tab:red", label="error")
        ax.plot(t, s(3 * sig[:, k]), "b:", label="+-3 sigma")
        ax.plot(t, s(-3 * sig[:, k]), "b:")
        ax.set_ylabel(STATE_LABELS[k].replace(" [", " error ["))
        lim = np.percentile(np.abs(s(e[:, k])), 99) * 3 + 1e-9
        ax.set_ylim(-max(lim, s(3 * sig[:, k]).max() * 1.1), max(lim, s(3 * sig[:, k]).max() * 1.1))
    axes[0].legend(fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    _save(fig, path)


def all_hypotheses_errors(result, truth, path, winner=None):
    """Errors of every hypothesis over time (fig. 7)."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for i in range(result.n):
        e = errors(result.t, result.x[:, i], truth)
        for k, ax in enumerate(axes):
            ax.plot(result.t, _scale(k)(e[:, k]), lw=1.6 if i == winner else 0.5,
                    color="k" if i == winner else None, zorder=3 if i == winner else 1)
    for k, ax in enumerate(axes):
        ax.set_ylabel(STATE_LABELS[k].replace(" [", " error ["))
    axes[0].set_title(f"Errors of all {result.n} hypotheses" + (" (black: chosen)" if winner is not None else ""))
    axes[-1].set_xlabel("t [s]")
    _save(fig, path)


def chi_counts(result, path, winner=None):
    """Cumulative chi-count of every hypothesis (fig. 8)."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i in range(result.n):  # the chosen on top, and named (a review's: it lay under the ranges' line)
        ax.plot(result.t, result.chi[:, i], lw=1.6 if i == winner else 0.6, color="k" if i == winner else None,
                zorder=3 if i == winner else 2, label=f"chosen: hypothesis {i}" if i == winner else None)
    ax.plot(result.t, result.n_ranges, ":", color="0.5", lw=1.2, zorder=1, label="ranges so far")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("cumulative chi-count")
    ax.set_title("Cumulative chi-count per hypothesis" + (" (black: chosen)" if winner is not None else ""))
    ax.legend()
    _save(fig, path)


def filter_vs_smoother(filt, smooth, truth, path, spans=(), title=None, note=None, span_label="dropout"):
    """Filter and smoother against the truth: errors with their 3-sigma bands (or the estimates
    with their bands when there is no truth), `spans` (start, end: dropouts, or what `span_label`
    names) hatched grey.
    `filt` and `smooth` are (t, x, P) triples; `note`: a second title line (the AMBIGUOUS flags,
    where a band does not hold the other answers)."""
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    _error_panels(axes, filt, smooth, truth, spans, span_label)
    title = title or ("Filter and smoother" + (" errors" if truth is not None else "") + ", shaded: 3 sigma")
    axes[0].set_title(title + (f"\n{note}" if note else ""))
    _save(fig, path)


def fleet_errors(vehicles: dict, path, frame: str):
    """A column of filter and smoother panels (filter_vs_smoother's) per vehicle: `vehicles` maps
    a name to (filt or None, smooth, truth or None, spans: where it is blind, fleet_pipeline.blind_spans)."""
    fig, axes = plt.subplots(3, len(vehicles), figsize=(4.5 * len(vehicles), 7.5), sharex=True, squeeze=False)
    for column, (name, (filt, smooth, truth, spans)) in zip(axes.T, vehicles.items()):
        _error_panels(column, filt, smooth, truth, spans, BLIND_LABEL, legend=False)
        column[0].set_title(f"vehicle {name} in {frame}'s frame" + ("" if filt is not None else " (smoother only)"),
                            fontsize=9)
    shown = {}  # one legend above the columns (in each column it hid the errors), each entry once
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            shown.setdefault(label, handle)
    fig.legend(list(shown.values()), list(shown), loc="upper center", ncol=len(shown), fontsize=8)
    _save(fig, path, rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))


def _error_panels(axes, filt, smooth, truth, spans, span_label="dropout", legend=True):
    """Three panels (px, py, dpsi) of filter (may be None) and smoother errors with 3-sigma bands,
    `spans` hatched (labelled `span_label`)."""
    t0 = float(smooth[0][0]) if abs(smooth[0][0]) > EPOCH_CLOCK else 0.0  # a real log's epoch clock: time since its start
    for ax in axes:
        for i, (start, end) in enumerate(spans):
            # hatched grey behind the rest: apart from the filter's orange band and the smoother's blue one
            ax.axvspan(start - t0, end - t0, facecolor="none", hatch="///", edgecolor="0.8", lw=0, zorder=0,
                       label=span_label if i == 0 else None)

    def error_or_estimate(t, x):
        """Errors, left blank where the truth does not reach; the estimate itself without truth."""
        if truth is None:
            return x
        e = errors(t, x, truth)
        e[~truth.covers(t)] = np.nan
        return e

    drawn = {}  # each estimate's errors (or values), as drawn
    for estimate, name, color in ((filt, "filter", "tab:orange"), (smooth, "smoother", "tab:blue")):
        if estimate is None:
            continue
        t, x, P = estimate
        y = drawn[name] = error_or_estimate(t, x)
        sig = 3 * np.sqrt(np.diagonal(P, axis1=1, axis2=2))
        for k, ax in enumerate(axes):
            s = _scale(k)
            centre = np.zeros_like(y[:, k]) if truth is not None else y[:, k]
            low, high = s(centre - sig[:, k]), s(centre + sig[:, k])
            ax.fill_between(t - t0, low, high, color=color, alpha=0.18, lw=0, label=f"{name} 3-sigma")
            for edge in (low, high):  # the band's edges in its colour: where the two bands overlap, their tints mix
                ax.plot(t - t0, edge, color=color, lw=0.6, alpha=0.7)
            ax.plot(t - t0, s(y[:, k]), color=color, lw=1.0, label=f"{name}" + (" error" if truth is not None else ""))
    for k, ax in enumerate(axes):
        label = STATE_LABELS[k]
        ax.set_ylabel(label.replace(" [", " error [") if truth is not None else label)
        if truth is not None:
            e = drawn["smoother"][:, k]
            lim = 4 * max(np.nanpercentile(np.abs(_scale(k)(e)), 99), 3 * _scale(k)(np.sqrt(np.median(smooth[2][:, k, k]))))
            if k == 2:  # a wrapped heading's error is within 180 degrees (the axis ran to 500)
                lim = min(lim, 180.0)
            ax.set_ylim(-lim, lim)
            if filt is not None:  # the axis is the smoother's: say where the filter runs off it
                _off_the_axis(ax, _scale(k)(drawn["filter"][:, k]), lim, "deg" if k == 2 else "m")
    if legend:
        axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel(f"time into the log [s] (t - {t0:.3f})" if t0 else "t [s]")


def _off_the_axis(ax, error, lim: float, unit: str) -> None:
    """A note in the panel's corner, in the filter's colour, where its `error` leaves the axis (+-lim)."""
    finite = error[np.isfinite(error)]
    off = np.abs(finite) > lim
    if off.any():
        share = 100 * off.mean()
        said = f"{share:.{0 if share >= 1 else 1}f}" if share >= 0.05 else "<0.1"
        ax.text(0.01, 0.04, f"filter off the axis {said} % of the time, "
                f"up to {np.abs(finite).max():.3g} {unit}", transform=ax.transAxes, color="tab:orange", fontsize=7,
                bbox={"facecolor": "white", "alpha": 0.8, "lw": 0, "pad": 1})


def fleet_map(paths: dict, truths: dict, path, frame: str):
    """Every vehicle's smoothed path and (dashed) its truth in the frame vehicle's initial frame
    (x, its forward, drawn up): `paths` and `truths` map a name to (K, 3) poses."""
    fig, ax = plt.subplots(figsize=(7, 7))
    for i, (name, x) in enumerate(paths.items()):
        color = f"C{i % 10}"
        ax.plot(x[:, 1], x[:, 0], color=color, lw=1.0, label=f"{name}" + (" (frame)" if name == frame else ""))
        ax.plot(x[0, 1], x[0, 0], "o", color=color, ms=5, mec="k", mew=0.6, zorder=5)  # above every path
        if name in truths:
            ax.plot(truths[name][:, 1], truths[name][:, 0], "--", color=color, lw=0.8, alpha=0.7)
    ax.set_xlabel(f"y in {frame}'s initial frame [m] (right in NED frames, left in ROS ones)")
    ax.set_ylabel(f"x (forward) in {frame}'s initial frame [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, title="smoothed" + (", dashed: truth" if truths else ""), title_fontsize=8)
    ax.set_title(f"The fleet's smoothed paths in {frame}'s initial frame, dots: starts\n"
                 "ranges fix the vehicles' places from each other, not the whole fleet's drift (odometry alone)",
                 fontsize=8)
    _save(fig, path)


def relative_paths(filt, smooth, truth, path):
    """Vehicle 1's path in vehicle 2's frame: filter, smoother and (if given) truth."""
    fig, ax = plt.subplots(figsize=(6, 6))
    if truth is not None:
        ax.plot(truth.x[:, 1], truth.x[:, 0], "k--", lw=1, label="truth")
    ax.plot(filt[1][:, 1], filt[1][:, 0], color="tab:orange", lw=1, label="filter")
    ax.plot(smooth[1][:, 1], smooth[1][:, 0], color="tab:blue", lw=1, label="smoother")
    ax.plot(0, 0, "ks", label="vehicle 2")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("py [m] (right in NED frames, left in ROS ones)")
    ax.set_ylabel("px (forward) [m]")
    ax.set_title("Vehicle 1 in vehicle 2's frame")
    ax.legend(fontsize=8)
    _save(fig, path)


def sweep_axis(series: dict, axis: str, title: str, path):
    """A sweep along one axis: median position RMSE of filter and smoother, of the filter's online
    answer (each time's leader) and the bound (90th percentiles dashed), and each estimator's success
    rate; one colour per series (the first series' smoother blue and filter orange, as in errors.png)."""
    _axis_plot(series, axis, title, path, (("smoother", "smoother", "s-"), ("filter", "filter (chosen at the end)", "o-"),
                                           ("filter_online", "filter online (each time's leader)", "^-")),
               "{}_position_rmse", "{}_right_basin", "bound_position_rms_median", "Cramer-Rao bound",
               ("success [%]", "success: the smoother's answer in the right basin, the filter's final error within 5 m"))


def fleet_sweep_axis(series: dict, axis: str, title: str, path):
    """A fleet sweep along one axis: on the directly ranged pairs, the median position RMSE of the
    fleet and of the pairwise smoother and the fleet graph's bound there (90th percentiles dashed),
    and the fleet's runs in the right basin; one colour per series."""
    _axis_plot(series, axis, title, path, (("fleet", "fleet", "s-"), ("pairwise", "pairwise smoother", "o-")),
               "{}_pair_rmse", "{}_right_basin", "bound_pair_rms_median", "fleet's Cramer-Rao bound",
               ("runs in the right basin [%]", None))


def _axis_plot(series, axis, title, path, estimators, rmse, basin, bound, bound_label, success):
    """sweep_axis's figure: `estimators` (name, label, style), `rmse` and `basin` the stats' keys of
    each (formats of its name), `bound` the bound's; an estimator without a basin key has no success line;
    `success`: the success panel's label and what success is (None: the label says)."""
    many = len(series) > 1
    rows = len(estimators) + 1  # with several series, one legend under both panels (inside, it hid the lines)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2 + (0.2 * rows if many else 0)))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, (xs, st)) in enumerate(series.items()):
        tag = f" ({label})" if many and label else ""
        for j, (name, shown, style) in enumerate(estimators):
            c = colours[(len(estimators) * i + j) % len(colours)]
            key = rmse.format(name)
            medians = [s[f"{key}_median"] for s in st]
            if np.all(np.isnan(medians)):  # a store older than the metric
                continue
            ax.plot(xs, medians, style, color=c, label=f"{shown}, median{tag}")
            ax.plot(xs, [s[f"{key}_p90"] for s in st], "--", color=c, lw=0.8)
            if basin.format(name) in st[0]:
                bx.plot(xs, [100 * s[basin.format(name)] for s in st], style, color=c, label=f"{shown}{tag}")
        ax.plot(xs, [s[bound] for s in st], "k:", label=f"{bound_label}{tag}" if i == 0 or many else None)
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    low, high = ax.get_ylim()
    ticks = (0.5, 1, 2, 5, 10, 20, 50, 100, 200) if high / low > 10 else (  # within a decade, finer
        0.2, 0.3, 0.5, 0.7, 1, 1.5, 2, 3, 5, 7, 10, 15, 20, 30, 50, 70, 100, 150, 200)
    ticks = [t for t in ticks if low <= t <= high]
    if len(ticks) >= 2:  # else matplotlib's own, labelled (a span between two of these had none)
        ax.set_yticks(ticks)
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    else:
        ax.yaxis.set_minor_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_xlabel(axis)
    ax.set_ylabel("position RMSE [m] (dashed: 90th percentile)")
    if all(isinstance(x, (int, float)) and float(x).is_integer() for xs, _ in series.values() for x in xs):  # counts
        for panel in (ax, bx):
            panel.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    if many:  # a column for each series; the success panel's lines are the RMSE panel's colours and markers
        fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=len(series), fontsize=7)
    else:
        ax.legend(fontsize=7, framealpha=0.85)
    ax.grid(True, which="both", alpha=0.3)
    bx.set_xlabel(axis)
    bx.set_ylabel(success[0])
    if success[1]:
        bx.set_title(success[1], fontsize=8)
    bx.set_ylim(-3, 103)
    if not many:
        bx.legend(fontsize=7)
    bx.grid(True, alpha=0.3)
    fig.suptitle(title)
    _save(fig, path, rect=(0, 0.2 * rows / fig.get_figheight() + 0.02, 1, 1) if many else None)
