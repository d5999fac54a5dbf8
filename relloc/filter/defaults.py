"""Settings for a log given none: the MHEKF's guesses scaled to the log's first range and the
range noise measured from its ranges, so that `relloc process LOG` suits robots 2 m apart as well
as vehicles 100 m apart (the library's Settings() are the paper's 100 m-scale values)."""

from __future__ import annotations

import numpy as np

from relloc.io.log import RANGE, Log
from relloc.settings import SIGMA_FLOOR, Settings

P0_SHARE = 0.1  # each guess's position sigma, as a share of the first range (the paper: 10 m at 100 m)
MIN_TRIPLES = 10  # fewer ranges close in time than this: the range noise is not measured


def range_noise(log: Log) -> float | None:
    """The ranges' noise sigma, robustly: the second differences of consecutive ranges close in time
    (within three median spacings; the motion's own curvature over them is far below any range
    noise), each scaled to the noise's sigma, their median absolute value / 0.6745. None where
    fewer than MIN_TRIPLES such triples exist."""
    t, r = log.t[log.kind == RANGE], log.range[log.kind == RANGE]
    if len(t) < MIN_TRIPLES + 2:
        return None
    h1, h2 = np.diff(t)[:-1], np.diff(t)[1:]
    spacing = np.median(np.diff(t)[np.diff(t) > 0]) if np.any(np.diff(t) > 0) else 0.0
    close = (h1 > 0) & (h2 > 0) & (h1 <= 3 * spacing) & (h2 <= 3 * spacing)
    if np.count_nonzero(close) < MIN_TRIPLES:
        return None
    ratio = h2[close] / h1[close]  # r[i+1] - r[i] - ratio (r[i] - r[i-1]): zero for a linear trend
    d = r[2:][close] - r[1:-1][close] - ratio * (r[1:-1][close] - r[:-2][close])
    scaled = d / np.sqrt(1.0 + (1.0 + ratio) ** 2 + ratio**2)
    return float(np.median(np.abs(scaled)) / 0.6745)


def for_log(log: Log, base: Settings = Settings()) -> tuple[Settings, dict]:
    """`base` with each guess's P0 a tenth of the first range (N_eta follows by the overlap rule: 36
    guesses at any range, as the paper's at 100 m) and sigma_rho the ranges' measured noise; and
    what was chosen, with why, for the summary."""
    rho0 = float(log.range[np.argmax(log.kind == RANGE)])
    chosen = {}
    if rho0 > 0:
        chosen["p0_sigma_xy"] = max(P0_SHARE * rho0, SIGMA_FLOOR)
    noise = range_noise(log)
    if noise is not None:
        chosen["sigma_rho"] = max(noise, SIGMA_FLOOR)
    why = {"p0_sigma_xy": f"{P0_SHARE:g} of the first range ({rho0:.4g} m)",
           "sigma_rho": "the ranges' spread (second differences of ranges close in time)"}
    return base.replace(**chosen), {name: {"value": value, "from": why[name]} for name, value in chosen.items()}
