"""Ranges no motion explains: a range that jumps from both its neighbours on its link by more than
the two vehicles could have moved, where those two neighbours agree with each other.

One such reading in a log (a radio's 90 km, a corrupt row) drove every MHEKF hypothesis to diverge
(the filter's error 433 m against 4.7 m without it) and the noise estimate to 53 m; a Huber kernel
bounds its pull on the graph, not on the filter that seeds it. They are left out before the work,
counted (summary.json `gross_ranges`) and warned of. What this leaves in is the kernel's and the
noise model's: a jump within the motion, or a run of bad readings that agree with each other.
"""

from __future__ import annotations

import warnings

import numpy as np

from relloc.io.log import ODOM, RANGE

SPEED_MARGIN = 2.0  # the odometry's largest speeds, doubled (scale errors, messages held over gaps)
MARGIN_SIGMAS = 20.0  # and a jump beyond that motion by more than this many sigma_rho


def gross(t: np.ndarray, r: np.ndarray, ends: np.ndarray, speeds: np.ndarray, sigma_rho: float,
          erratic: list | None = None) -> np.ndarray:
    """Which ranges (times `t`, values `r`, each between the vehicles `ends` (n, 2) whose largest
    speeds are `speeds` by vehicle index) no motion explains: apart from both neighbours on the
    link (the first and last: from the next two on their side), which are not apart from each other.
    Apart: by more than SPEED_MARGIN times the two vehicles' speeds over the time between, plus
    MARGIN_SIGMAS sigma_rho. Only isolated ones: those so found next to another (readings jumping
    back and forth, or a good one between two bad) are not, and their link's ends and count are
    appended to `erratic`."""
    out = np.zeros(len(t), bool)
    erratic = [] if erratic is None else erratic
    links, link = np.unique(np.sort(ends, axis=1), axis=0, return_inverse=True)
    for i, (a, b) in enumerate(links):
        rows = np.flatnonzero(link.ravel() == i)
        rows = rows[np.argsort(t[rows], kind="stable")]
        n = len(rows)
        if n < 3:
            continue
        tt, rr, speed = t[rows], r[rows], SPEED_MARGIN * (speeds[a] + speeds[b])

        def apart(p, q):
            return np.abs(rr[p] - rr[q]) > speed * np.abs(tt[p] - tt[q]) + MARGIN_SIGMAS * sigma_rho

        k = np.arange(n)
        before = np.where(k == 0, 1, np.where(k == n - 1, n - 2, k - 1))
        after = np.where(k == 0, 2, np.where(k == n - 1, n - 3, k + 1))
        flagged = apart(k, before) & apart(k, after) & ~apart(before, after)
        isolated = flagged & ~flagged[before] & ~flagged[after]  # next to another: no telling which are the bad
        if np.any(flagged & ~isolated):
            erratic.append((int(a), int(b), int(np.count_nonzero(flagged & ~isolated))))
        out[rows] = isolated
    return out


def gross_rows(log, sigma_rho: float, erratic: list | None = None) -> np.ndarray:
    """The rows of the log (a pair's Log or a FleetLog, which names each range's `peer`) that are
    ranges no motion explains (gross; `erratic`: as gross's)."""
    ranges = np.flatnonzero(log.kind == RANGE)
    if hasattr(log, "peer"):
        ends = np.stack([log.vehicle[ranges], log.peer[ranges]], axis=1)
        n_vehicles = len(log.vehicles)
    else:  # a pair log's ranges are between vehicles 1 and 2
        ends = np.tile([1, 2], (len(ranges), 1))
        n_vehicles = 3
    speeds = np.zeros(n_vehicles)
    odom = log.kind == ODOM
    for j in range(n_vehicles):
        v = np.abs(log.v[odom & (log.vehicle == j)])
        speeds[j] = v.max() if v.size else 0.0
    return ranges[gross(log.t[ranges], log.range[ranges], ends, speeds, sigma_rho, erratic)]


def explained(log, sigma_rho: float, bad: np.ndarray | None = None):
    """The log less its gross_rows (or the rows `bad`), without a word."""
    keep = np.ones(len(log.t), bool)
    keep[gross_rows(log, sigma_rho) if bad is None else bad] = False
    return log.select(keep)


def without_gross(log, sigma_rho: float, source: str = "log"):
    """The log less its gross_rows, and how many; a warning names the first three, another the
    links whose jumps next to each other were kept."""
    erratic = []
    bad = gross_rows(log, sigma_rho, erratic)
    if erratic:
        names = log.vehicles if hasattr(log, "peer") else ("", "1", "2")
        links = ", ".join(f"{names[a]}-{names[b]} ({n})" for a, b, n in erratic)
        warnings.warn(f"{source}: ranges that no motion explains next to each other, kept as they are (no telling "
                      f"which are the bad; the range kernel's to weigh), on link(s) {links}", stacklevel=2)
    if not len(bad):
        return log, 0
    shown = ", ".join(f"t = {log.t[i]:.10g} s: {log.range[i]:.6g} m" for i in bad[:3])
    warnings.warn(f"{source}: {len(bad)} range(s) no motion explains left out (each jumps from both its "
                  f"neighbours on its link by more than the vehicles could move): {shown}"
                  + (", ..." if len(bad) > 3 else ""), stacklevel=2)
    return explained(log, sigma_rho, bad), len(bad)
