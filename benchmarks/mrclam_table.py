"""The MR.CLAM tables of docs/real-data.md: all 10 robot pairs of Dataset 6 against Vicon.

    python benchmarks/mrclam_table.py [--data DIR] [--workers 2] [--configs NAME ...]

Runs `relloc process` (scenarios/mrclam.toml) on every pair: as is, with --auto-noise, with
emulated magnetometer heading rows (--heading-sigma 0.05), with each of the other three filters
seeding the smoother, and with no settings as `relloc process LOG` runs (the log's settings,
relloc.settings.for_log, and sigma_rho from the log), also with --no-auto-noise; measures the
data's range error and each robot's odometry scale first. Writes benchmarks/results/mrclam.json and
the tables of docs/real-data.md (configurations not run this time are taken from the JSON).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from machine import MRCLAM

from relloc.io.log import log_settings
from relloc.io.mrclam import ROBOTS, odometry_scales, range_errors, read_mrclam
from relloc.sim.scenario import load_scenario
from relloc.studies.real_data import evaluate_pair
from relloc.studies.tables import machine, write_tables

ROOT = Path(__file__).resolve().parent.parent
PAIRS = list(itertools.combinations(ROBOTS, 2))
CONFIGS = {"ranges only": {}, "auto-noise": {"auto_noise": True}, "heading-sigma 0.05": {"heading_sigma": 0.05},
           # what `relloc process LOG` does: the log's settings (relloc.settings.for_log), sigma_rho and the
           # calibration from the log
           "no settings": {"log_defaults": True, "auto_noise": True, "calibrate": True},
           "no settings, --no-calibrate": {"log_defaults": True, "auto_noise": True},
           "no settings, --no-auto-noise --no-calibrate": {"log_defaults": True},
           "calibrated": {"calibrate": True},  # --calibrate
           # the filter that seeds the smoother (scenarios/mrclam.toml: Cartesian, held noise)
           "paper EKF": {"filter": {"input_noise": "rate"}}, "polar, held": {"filter": {"coordinates": "polar"}},
           "polar, rate": {"filter": {"coordinates": "polar", "input_noise": "rate"}}}
FILTER_ROWS = (("ranges only", "Cartesian, held noise (`scenarios/mrclam.toml`)"),
               ("paper EKF", "Cartesian, rate noise (the paper's EKF)"),
               ("polar, held", "polar, held noise (relloc's default)"), ("polar, rate", "polar, rate noise"))
PAGE = ROOT / "docs" / "real-data.md"
TABLES = {"mrclam-pairs": "ranges only", "mrclam-auto-noise": "auto-noise", "mrclam-heading": "heading-sigma 0.05",
          "mrclam-no-settings": "no settings", "mrclam-no-settings-uncalibrated": "no settings, --no-calibrate",
          "mrclam-no-settings-paper-noise": "no settings, --no-auto-noise --no-calibrate", "mrclam-calibrated": "calibrated"}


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
    options = dict(CONFIGS[config])
    if options.pop("log_defaults", False):
        settings = log_settings(read_mrclam(folder, pair)[0])
    else:
        settings = load_scenario("mrclam").settings.replace(**options.pop("filter", {}))
    return config, evaluate_pair(folder, pair, settings, **options)


def _metres(value) -> str:
    return "-" if value is None else f"{value:.2f} m"


def table(rows: list[dict]) -> str:
    """One configuration's runs as a Markdown table."""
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
    noise = [r["auto_noise"] for r in rows if "auto_noise" in r]
    if noise:
        sigma = [n["sigma_rho"] for n in noise]
        each = [round_["seconds"] for n in noise for round_ in n["rounds"]]
        whole = [sum(round_["seconds"] for round_ in n["rounds"]) for n in noise]
        out.append(f"\nnoise from the log: sigma_rho {min(sigma):.2f}-{max(sigma):.2f} m (median {np.median(sigma):.2f} m) in "
                   f"{min(len(n['rounds']) for n in noise)}-{max(len(n['rounds']) for n in noise)} rounds; a round "
                   f"{min(each):.0f}-{max(each):.0f} s, a pair's rounds {min(whole):.0f}-{max(whole):.0f} s in all")
    calibration = [(r["pair"].replace(",", "-"), r["calibration"]) for r in rows if "calibration" in r]
    if calibration:
        kept = [p for p, c in calibration if c["kept"]]
        flat = [p for p, c in calibration if not c["converged"]]
        chance = [p for p, c in calibration if c["converged"] and not c["kept"]]
        whole = [sum(c["seconds"]) for _, c in calibration]
        why = [f"{what} on {', '.join(pairs)}" for what, pairs in (("not converged", flat), ("a fall under chance's",
                                                                                           chance)) if pairs]
        out.append(f"\ncalibration kept on {len(kept)} of {len(calibration)} pairs ({', '.join(kept) or 'none'}); "
                   + "".join(f"{w}; " for w in why) + f"a pair's rounds {min(whole):.0f}-{max(whole):.0f} s in all")
    return "\n".join(out)


def _info(recorded: dict) -> dict:
    """A configuration's recorded machine in the keys machine_line reads ("unknown" where not recorded)."""
    return {key: recorded.get(key) or recorded.get(alias, "unknown") for key, alias in
            (("cpu_count", "cpus"), ("processor", "processor"), ("python", "python"), ("numpy", "numpy"),
             ("numpy_blas", "numpy_blas"))}


def noise_table(measured: list[dict]) -> str:
    out = ["| pair | ranges against Vicon | median error | robust sd | sd | 95 % of abs error |", "|---|---|---|---|---|---|"]
    for m in measured:
        out.append(f"| {m['pair']} | {m['ranges']} | {m['median']:+.3f} m | {m['robust_sd']:.3f} m | {m['sd']:.3f} m | "
                   f"{m['p95_abs']:.3f} m |")
    return "\n".join(out)


def filters_table(runs: dict) -> str:
    """The four filters seeding the smoother, ranges only."""
    out = ["| filter | smoother median RMSE | pairs in the right basin | filter median RMSE |", "|---|---|---|---|"]
    for config, label in FILTER_ROWS:
        rows = runs[config]
        out_pairs = [r["pair"].replace(",", "-") for r in rows if not r["right_basin"]]
        basin = f"{len(rows) - len(out_pairs)}" + (f" ({', '.join(out_pairs)} out)" if out_pairs else "")
        out.append(f"| {label} | {np.median([r['smoother_position_rmse'] for r in rows]):.2f} m | {basin} | "
                   f"{np.median([r['filter_position_rmse'] for r in rows]):.2f} m |")
    return "\n".join(out)


def add_data_options(ap: argparse.ArgumentParser) -> None:
    """--data (the MR.CLAM folder) and --workers, as every MR.CLAM benchmark takes them."""
    ap.add_argument("--data", default=str(MRCLAM),
                    help="the MR.CLAM Dataset 6 folder (default: $RELLOC_MRCLAM, else ../shared/data/mrclam6 "
                         "beside the checkout)")
    ap.add_argument("--workers", type=int, default=2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_data_options(ap)
    ap.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    args = ap.parse_args()
    measured = measure(args.data)
    print(noise_table(measured))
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
    earlier = json.loads(out.read_text()) if out.exists() else {"runs": {}}  # configurations not run this time
    info = machine()
    machines = {config: earlier.get("machines", {}).get(config, earlier.get("machine", {})) for config in earlier["runs"]}
    machines.update({config: info for config in results})
    runs = {config: rows for config, rows in {**earlier["runs"], **results}.items() if config in CONFIGS}
    out.write_text(json.dumps({"machines": machines, "range_error": measured, "odometry_scales": scales, "runs": runs},
                              indent=2))
    write_tables(PAGE, {"mrclam-noise": noise_table(measured)}, info)
    for name, config in TABLES.items():
        if config in runs:
            write_tables(PAGE, {name: table(runs[config])}, _info(machines[config]))
    if all(config in runs for config, _ in FILTER_ROWS):
        ran = {str(_info(machines[config])) for config, _ in FILTER_ROWS}
        write_tables(PAGE, {"mrclam-filters": filters_table(runs)},
                     _info(machines["ranges only"]) if len(ran) == 1 else {**info, "processor": "several machines"})
    print(f"wrote {PAGE}")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
