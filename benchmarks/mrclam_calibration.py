"""What calibrating the odometry and the ranges could gain on MR.CLAM: all 10 pairs of Dataset 6
re-solved with calibrations measured against Vicon, the table in docs/real-data.md.

    python benchmarks/mrclam_calibration.py [--data DIR] [--workers 2]

Each pair is processed as shipped (scenarios/mrclam.toml: the fleet's mean odometry scales), then
its smoother's graph is rebuilt with, in turn, each robot's own distance and turn scales, the
pair's median range error as a range bias, and the robots' mean lead of their commands over their
Vicon motion as the odometry's time offset (relloc.io.mrclam.odometry_scales, odometry_lead), and
solved again from the shipped optimum (Levenberg-Marquardt; without the restarts across range gaps,
which would triple the time). The parameters are the truth's, not estimates: the gains are what an
estimator of these parameters could reach, near the shipped optimum.
"""

from __future__ import annotations

import argparse
import itertools
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from mrclam_table import add_data_options

from relloc.evaluation.metrics import score
from relloc.io.log import RANGE
from relloc.io.mrclam import ROBOTS, odometry_lead, odometry_scales, range_errors, read_mrclam
from relloc.pipeline import process
from relloc.sim.scenario import load_scenario
from relloc.smoother.covariance import with_covariance
from relloc.smoother.graph import Problem, nominal
from relloc.smoother.solve import SmoothResult, optimise
from relloc.studies.tables import machine, write_tables

ROOT = Path(__file__).resolve().parent.parent
PAIRS = list(itertools.combinations(ROBOTS, 2))
STEPS = ("per-robot scales", "+ range bias", "+ time offset")


def calibrations(folder, pair, settings, log, truth) -> list[np.ndarray]:
    """The three calibrations (graph.nominal's layout: vehicle 2, the frame, first), each adding to the last."""
    theta = nominal(2)
    for j, robot in enumerate((pair[1], pair[0])):  # vehicle 2 is the pair's second robot
        distance, turn = odometry_scales(folder, robot)
        theta[3 * j], theta[3 * j + 1] = distance / settings.speed_scale, turn / settings.turn_scale
    out = [theta.copy()]
    theta[-2] = float(np.median(range_errors(log, truth)))
    out.append(theta.copy())
    theta[-1] = float(np.mean([odometry_lead(folder, robot) for robot in pair]))
    out.append(theta.copy())
    return out


def measure(job) -> dict:
    folder, pair = job
    settings = load_scenario("mrclam").settings
    log, truth = read_mrclam(folder, pair)
    ranges = log.t[log.kind == RANGE]
    shipped = process(log, settings, truth).choice.best
    row = {"pair": f"{pair[0]},{pair[1]}", "shipped": score(shipped.t, shipped.x, shipped.P, truth, ranges).position_rmse}
    for name, theta in zip(STEPS, calibrations(folder, pair, settings, log, truth)):
        problem = Problem(log, settings, calibration=theta)
        values, iterations = optimise(problem, shipped.values)
        result = SmoothResult(problem.grid[problem.out_index], problem.estimate(values), None, shipped.hypothesis,
                              float(problem.graph.error(values)), float(problem.graph.error(shipped.values)),
                              iterations, {"build": 0.0, "optimise": 0.0, "marginals": 0.0}, False, values)
        result = with_covariance(problem, result)
        row[name] = score(result.t, result.x, result.P, truth, ranges).position_rmse
        row[f"{name} parameters"] = theta.tolist()
    return row


def table(rows: list[dict]) -> str:
    out = ["| pair | as shipped (fleet's mean scales) | " + " | ".join(STEPS) + " | range bias | time offset |",
           "|---|---|" + "---|" * len(STEPS) + "---|---|"]
    for r in rows:
        theta = r[f"{STEPS[-1]} parameters"]
        out.append(f"| {r['pair']} | {r['shipped']:.2f} m | " + " | ".join(f"{r[s]:.2f} m" for s in STEPS)
                   + f" | {theta[-2]:+.3f} m | {theta[-1]:+.2f} s |")
    out.append("| median | " + " | ".join(f"{np.median([r[k] for r in rows]):.2f} m" for k in ("shipped",) + STEPS)
               + " | | |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_data_options(ap)
    args = ap.parse_args()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = []
        for row in pool.map(measure, [(args.data, pair) for pair in PAIRS]):
            rows.append(row)
            print(f"pair {row['pair']}: " + ", ".join(f"{k} {row[k]:.2f} m" for k in ("shipped",) + STEPS), flush=True)
    print(table(rows))
    out = ROOT / "benchmarks" / "results" / "mrclam-calibration.json"
    out.write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    write_tables(ROOT / "docs" / "real-data.md", {"mrclam-calibration": table(rows)})


if __name__ == "__main__":
    main()
