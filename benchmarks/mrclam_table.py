"""The README's MR.CLAM table: all 10 robot pairs of Dataset 6, ranges only, against Vicon.

    python benchmarks/mrclam_table.py [--data ../shared/data/mrclam6] [--workers 2]

Runs `relloc process` (scenarios/mrclam.toml) on every pair three ways: as is, with --auto-noise,
and with emulated magnetometer heading rows (--heading-sigma 0.05); measures the data's range
error and each robot's odometry scale first. Writes benchmarks/results/mrclam.json and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from relloc.io.mrclam import ROBOTS, odometry_scales, range_errors, read_mrclam
from relloc.sim.scenario import load_scenario
from relloc.studies.real_data import evaluate_pair

ROOT = Path(__file__).resolve().parent.parent
PAIRS = list(itertools.combinations(ROBOTS, 2))
CONFIGS = {"ranges only": {}, "auto-noise": {"auto_noise": True}, "heading-sigma 0.05": {"heading_sigma": 0.05}}


def measure(folder) -> list[dict]:
    rows = []
    for pair in PAIRS:
        e = range_errors(*read_mrclam(folder, pair))
        rows.append({"pair": f"{pair[0]},{pair[1]}", "ranges": len(e), "median": float(np.median(e)),
                     "robust_sd": float(1.4826 * np.median(np.abs(e - np.median(e)))), "sd": float(np.std(e)),
                     "p95_abs": float(np.percentile(np.abs(e), 95))})
    return rows


def _run(job):
    folder, pair, config = job
    return config, evaluate_pair(folder, pair, load_scenario("mrclam").settings, **CONFIGS[config])


def _metres(value) -> str:
    return "-" if value is None else f"{value:.2f} m"


def table(rows: list[dict]) -> str:
    """One configuration's runs as the README's Markdown table."""
    out = ["| pair | ranges | filter pos / hdg RMSE | smoother pos / hdg RMSE | bound pos / hdg | smoother median error | smoother RMSE seen / blind (blind share) | right basin | time (filter + smoother) |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['pair']} | {r['ranges']} | {r['filter_position_rmse']:.2f} m / "
                   f"{math.degrees(r['filter_heading_rmse']):.0f} deg | {r['smoother_position_rmse']:.2f} m / "
                   f"{math.degrees(r['smoother_heading_rmse']):.0f} deg | {r['bound_position_rms']:.2f} m / "
                   f"{math.degrees(r['bound_heading_rms']):.0f} deg | {r['smoother_median_position_error']:.2f} m | "
                   f"{_metres(r['smoother_position_rmse_seen'])} / {_metres(r['smoother_position_rmse_blind'])} ({100 * r['smoother_blind_share']:.0f} %) | "
                   f"{'yes' if r['right_basin'] else 'no'}{' (ambiguous)' if r['ambiguous'] else ''} | {r['seconds']:.0f} s ({r['split']['filter']:.0f} + {r['split']['smoother']:.0f}) |")
    med = np.median([r["smoother_position_rmse"] for r in rows])
    seen, blind = (np.median([r[key] for r in rows if r[key] is not None] or [math.nan])
                   for key in ("smoother_position_rmse_seen", "smoother_position_rmse_blind"))
    bound = np.median([r["bound_position_rms"] for r in rows])
    out.append(f"\nmedian smoother position RMSE {med:.2f} m (goal 0.5 m; {seen:.2f} m within 10 s of a range, {blind:.2f} m blind); "
               f"median bound {bound:.2f} m, {sum(r['bound_position_rms'] > 0.5 for r in rows)} of {len(rows)} pairs' bounds above 0.5 m; right basin "
               f"{sum(r['right_basin'] for r in rows)} of {len(rows)}; median filter position RMSE "
               f"{np.median([r['filter_position_rmse'] for r in rows]):.2f} m")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "mrclam6"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    args = ap.parse_args()
    measured = measure(args.data)
    print("| pair | ranges | median error | robust sd | sd | 95 % of abs error |\n|---|---|---|---|---|---|")
    for m in measured:
        print(f"| {m['pair']} | {m['ranges']} | {m['median']:+.3f} m | {m['robust_sd']:.3f} m | {m['sd']:.3f} m | "
              f"{m['p95_abs']:.3f} m |")
    scales = {robot: odometry_scales(args.data, robot) for robot in ROBOTS}
    print("\n| robot | distance scale | turn scale |\n|---|---|---|")
    for robot, (sd, st) in scales.items():
        print(f"| {robot} | {sd:.3f} | {st:.3f} |")
    print(f"| all (mean) | {np.mean([s[0] for s in scales.values()]):.3f} | {np.mean([s[1] for s in scales.values()]):.3f} |")
    jobs = [(args.data, pair, config) for config in args.configs for pair in PAIRS]
    results = {config: [] for config in args.configs}
    with ProcessPoolExecutor(args.workers) as pool:
        for config, row in pool.map(_run, jobs):
            results[config].append(row)
            print(f"{config}: pair {row['pair']} smoother {row['smoother_position_rmse']:.2f} m "
                  f"in {row['seconds']:.0f} s", flush=True)
    for config, rows in results.items():
        print(f"\n### {config}\n\n{table(rows)}")
    out = ROOT / "benchmarks" / "results" / "mrclam.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    earlier = json.loads(out.read_text())["runs"] if out.exists() else {}  # configurations not run this time
    out.write_text(json.dumps({"machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
                               "range_error": measured, "odometry_scales": scales, "runs": {**earlier, **results}}, indent=2))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
