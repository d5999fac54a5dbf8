"""Ranges no motion explains: a range, or a run of up to RUN in a row, that jumps from both its
neighbours on its link by more than the two vehicles could have moved, where those two neighbours
agree with each other.

One such reading in a log (a radio's 90 km, a corrupt row) drove every MHEKF hypothesis to diverge
(the filter's error 433 m against 4.7 m without it) and the noise estimate to 53 m; a Huber kernel
bounds its pull on the graph, not on the filter that seeds it. They are left out before the work,
counted (summary.json `gross_ranges`) and warned of. What this leaves in is the kernel's and the
noise model's: a jump within the motion, or a run of more than RUN bad readings, kept without a
word. (Runs are left out since two corrupt readings in a row, 90 km each, were kept and diverged
every hypothesis: the filter 11.4 m against 2.4 m.)
"""

from __future__ import annotations

import warnings

import numpy as np

from relloc.io.log import ODOM, RANGE

SPEED_MARGIN = 2.0  # the odometry's largest speeds, doubled (scale errors, messages held over gaps)
MARGIN_SIGMAS = 20.0  # and a jump beyond that motion by more than this many sigma_rho
RUN = 3  # the most readings in a row left out together
RULE = 2  # the rule's version, in a sweep's store key where its runs have outliers: bump when it leaves out others


def gross(t: np.ndarray, r: np.ndarray, ends: np.ndarray, speeds: np.ndarray, sigma_rho: float,
          erratic: list | None = None) -> np.ndarray:
    """Which ranges (times `t`, values `r`, each between the vehicles `ends` (n, 2) whose largest
    speeds are `speeds` by vehicle index) no motion explains: apart from both neighbours on the
    link (the first and last: from the next two on their side), which are not apart from each other;
    and runs of up to RUN in a row within the link, each apart from both neighbours of the run (at
    the first and last only a single one: the next readings could be a longer bad run). Apart: by
    more than SPEED_MARGIN times the two vehicles' speeds over the time between, plus MARGIN_SIGMAS
    sigma_rho.
    Only isolated ones: single ones so found next to another (readings jumping back and forth, or a
    good one between two bad) are not, nor runs among them, and their link's ends and count are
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
        left, right = np.where(k == 0, 1, k - 1), np.where(k == n - 1, n - 2, k + 1)
        inner = (k > 0) & (k < n - 1)
        flagged = inner & apart(k, left) & apart(k, right) & ~apart(left, right)
        runs = _runs(n, apart)
        bad = flagged | runs
        # the first and last against the next two on their side, where those two are not bad themselves
        # and the third agrees with them (G B B G on a short link: no telling which pair is the bad)
        for e, p, q, beyond in ((0, 1, 2, 3), (n - 1, n - 2, n - 3, n - 4)):
            flagged[e] = (not (bad[p] or bad[q]) and apart(e, p) and apart(e, q) and not apart(p, q)
                          and (n < 4 or not apart(q, beyond)))
        isolated = flagged & ~flagged[left] & ~flagged[right]  # next to another: no telling which are the bad
        if np.any(flagged & ~isolated):
            erratic.append((int(a), int(b), int(np.count_nonzero(flagged & ~isolated))))
        out[rows] = isolated | (runs & ~_spread(flagged & ~isolated))
    return out


def _runs(n: int, apart) -> np.ndarray:
    """Which of a link's n readings are in a run of 2 to RUN within it, each apart from both readings
    beside the run, those two not apart, and each of them agreeing with the reading beyond it where
    there is one (at least one there is): two bad readings that agree (a sentinel every third
    reading) would otherwise make the good ones between them a run."""
    out = np.zeros(n, bool)
    for length in range(2, min(RUN, n - 2) + 1):
        k = np.arange(1, n - length)  # each run's first
        p, q = k - 1, k + length
        outer_p, outer_q = np.maximum(p - 1, 0), np.minimum(q + 1, n - 1)
        hit = (~apart(p, q) & ((p == 0) | ~apart(outer_p, p)) & ((q == n - 1) | ~apart(q, outer_q))
               & ((p > 0) | (q < n - 1)))
        for j in range(length):
            hit &= apart(k + j, p) & apart(k + j, q)
        for j in range(length):
            out[k[hit] + j] = True
    return out


def _spread(mask: np.ndarray) -> np.ndarray:
    """The readings within RUN of one in `mask`: beside readings jumping back and forth, no run is told apart."""
    out = mask.copy()
    for j in range(1, RUN + 1):
        out[j:] |= mask[:-j]
        out[:-j] |= mask[j:]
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


def without_gross(log, sigma_rho: float, source: str = "log", after: float | None = None):
    """The log less its gross_rows, and how many; a warning names the first three, another the
    links whose jumps next to each other were kept. `after`: the sigma_rho of a pass before this one
    on the same log (less what that pass left out), whose erratic links are not named again; the
    warnings say the sigma_rho of this one, the estimated (--auto-noise)."""
    erratic, before = [], []
    bad = gross_rows(log, sigma_rho, erratic)
    if after is not None:
        gross_rows(log, after, before)
        erratic = [e for e in erratic if e[:2] not in {b[:2] for b in before}]
        source = f"{source} (at the sigma_rho estimated, {sigma_rho:.4g} m)"
    if erratic:
        names = log.vehicles if hasattr(log, "peer") else ("", "1", "2")
        links = ", ".join(f"{names[a]}-{names[b]} ({n})" for a, b, n in erratic)
        warnings.warn(f"{source}: ranges that no motion explains next to each other, kept as they are (no telling "
                      f"which are the bad; the range kernel's to weigh), on link(s) {links}", stacklevel=2)
    if not len(bad):
        return log, 0
    shown = ", ".join(f"t = {log.t[i]:.13g} s: {log.range[i]:.6g} m" for i in bad[:3])  # an epoch's milliseconds
    warnings.warn(f"{source}: {len(bad)} range(s) no motion explains left out (each, alone or in a run of up to "
                  f"{RUN}, jumps from the readings beside it on its link by more than the vehicles could move): {shown}"
                  + (", ..." if len(bad) > 3 else ""), stacklevel=2)
    return explained(log, sigma_rho, bad), len(bad)
