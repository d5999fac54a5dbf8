"""One MR.CLAM robot pair evaluated against Vicon: the rows of the real-data tables (docs/real-data.md)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from relloc.evaluation.basin import same_basin, truth_optimum
from relloc.evaluation.bound import cramer_rao
from relloc.evaluation.metrics import rms_sigmas
from relloc.io.log import RANGE, world_records
from relloc.io.mrclam import read_mrclam, vicon
from relloc.pipeline import process


def evaluate_pair(folder, pair, settings, heading_sigma=None, auto_noise=False, calibrate=False) -> dict:
    """Import one pair, run relloc process on it, and measure filter and smoother against Vicon,
    with the Cramer-Rao bound of its graph at the Vicon trajectories (what no estimator beats
    on average if the noise settings are right)."""
    start = time.perf_counter()
    log, truth = read_mrclam(folder, pair, heading_sigma)
    result = process(log, settings, truth, auto_noise=auto_noise, calibrate=calibrate)
    seconds = time.perf_counter() - start
    row = {"pair": f"{pair[0]},{pair[1]}", "ranges": int(np.sum(log.kind == RANGE)), "seconds": seconds,
           "split": dict(result.summary.seconds),
           "duration": float(log.t[-1] - log.t[0]), "ambiguous": result.choice.ambiguous}
    for name, part in (("filter", result.summary.filter), ("smoother", result.summary.smoother)):
        row.update({f"{name}_{key}": value for key, value in part.accuracy.to_json().items()})
    # the right basin, as for the simulations: the optimum the smoother reaches started from the truth
    row["right_basin"] = same_basin(result.choice.best, truth_optimum(result.problem, truth))
    crb = cramer_rao(result.problem, *world_records(*vicon(Path(folder), pair), folder))
    row["bound_position_rms"], row["bound_heading_rms"] = rms_sigmas(crb[truth.covers(result.choice.best.t)])
    if auto_noise:
        row["auto_noise"] = result.summary.auto_noise.to_json()
    if calibrate:
        row["calibration"] = result.summary.calibration.to_json()
    return row
