"""Benchmark: relloc process of a fleet log against the pairwise runs on the same pairs, time and peak
memory, each run a `relloc process` of its own (as a user runs it), side by side in one run.

Cases: MR.CLAM Dataset 6's five robots (RELLOC_MRCLAM, else ../shared/data/mrclam6; `--settings
mrclam`, and the fleet alone with `--auto-noise` too); simulated fleets (`fleet-4`'s motion and
noise, every link in radio range, seen in windows) growing in N at 300 s, and four vehicles growing
in length. `--hour` runs ten vehicles for an hour at 10 Hz alone (the issue's case, about 65 minutes
with its 45 pairwise runs), into a JSON of its own (results/fleet-hour.json), whose row
benchmarks/run.py adds to the same table. With MR.CLAM it writes the fleet table of
docs/real-data.md. Pairwise: every ranged pair's log (`FleetLog.pair`) processed alone, the frame
vehicle as vehicle 2 where it is in the pair. Reported: wall seconds and peak resident memory of
each, the fleet's over the pairwise runs' sum, and with truth the median over the pairs of the
position RMSE.

Run: python benchmarks/bench_fleet.py [--quick | --hour]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from machine import MRCLAM, write_results

from relloc.io.fleet import pair_truth, write_fleet_log, write_world_truth
from relloc.io.log import write_log, write_truth
from relloc.io.mrclam import read_mrclam_fleet
from relloc.sim.fleet import simulate_fleet
from relloc.sim.scenario import load_scenario
from relloc.studies.tables import machine, write_tables

REAL_DATA = Path(__file__).resolve().parent.parent / "docs" / "real-data.md"


def timed_process(log: Path, truth: Path, settings: str, out: Path, *options: str) -> dict:
    """`relloc process` in a process of its own: wall seconds, peak resident memory (MiB), summary."""
    start = time.perf_counter()
    child = subprocess.Popen([sys.executable, "-m", "relloc", "process", str(log), "--truth", str(truth),
                              "--settings", settings, "--out", str(out), "--no-progress", *options],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - start
    if status != 0:
        raise RuntimeError(f"relloc process {log} failed: {child.stderr.read().decode()}")
    return {"seconds": seconds, "peak_mb": usage.ru_maxrss / 1024.0,
            "summary": json.loads((out / "summary.json").read_text())}


def one_case(name: str, fleet, truth: dict, settings: str, folder: Path) -> dict:
    """The fleet's run and its pairs' runs, side by side."""
    write_fleet_log(fleet, folder / "fleet.csv")
    write_world_truth(truth, folder / "truth.csv")
    got = timed_process(folder / "fleet.csv", folder / "truth.csv", settings, folder / "fleet")
    frame = got["summary"]["frame"]
    fleet_rmse, pair_rmse, pair_s, pair_mb, pair_rows = [], [], 0.0, 0.0, []
    for pair in got["summary"]["pairs"]:
        one, two = pair["one"], pair["two"]
        write_log(fleet.pair(one, two), folder / f"pair-{one}-{two}.csv")
        write_truth(pair_truth(truth, one, two), folder / f"truth-{one}-{two}.csv")
        alone = timed_process(folder / f"pair-{one}-{two}.csv", folder / f"truth-{one}-{two}.csv", settings,
                              folder / f"pair-{one}-{two}")
        pair_s, pair_mb = pair_s + alone["seconds"], max(pair_mb, alone["peak_mb"])
        pair_rmse.append(alone["summary"]["smoother"]["accuracy"]["position_rmse"])
        fleet_rmse.append(pair["smoother_accuracy"]["position_rmse"])
        pair_rows.append({"one": one, "two": two, "ranges": pair["ranges"],
                          "fleet": [fleet_rmse[-1], math.degrees(pair["smoother_accuracy"]["heading_rmse"])],
                          "pairwise": [pair_rmse[-1],
                                       math.degrees(alone["summary"]["smoother"]["accuracy"]["heading_rmse"])]})
    row = {"case": name, "vehicles": len(fleet.vehicles), "log_seconds": float(fleet.t[-1] - fleet.t[0]),
           "pairs": len(pair_rmse), "frame": frame, "fleet_s": got["seconds"], "fleet_peak_mb": got["peak_mb"],
           "fleet_seconds": got["summary"]["seconds"], "pairwise_s": pair_s, "pairwise_peak_mb": pair_mb,
           "fleet_over_pairwise_s": got["seconds"] / pair_s, "fleet_median_rmse": float(np.median(fleet_rmse)),
           "pairwise_median_rmse": float(np.median(pair_rmse)),
           "fleet_rmse": fleet_rmse, "pairwise_rmse": pair_rmse, "pair_rows": pair_rows}
    print(f"{name}: {row['vehicles']} vehicles, {row['log_seconds']:.0f} s, {row['pairs']} pairs | fleet "
          f"{row['fleet_s']:.1f} s, {row['fleet_peak_mb']:.0f} MiB, median RMSE {row['fleet_median_rmse']:.2f} m | "
          f"pairwise {pair_s:.1f} s in all, {pair_mb:.0f} MiB, median RMSE {row['pairwise_median_rmse']:.2f} m | "
          f"fleet / pairwise time {row['fleet_over_pairwise_s']:.2f}", flush=True)
    return row


def right_basin(run: Path, fleet, truth: dict) -> bool:
    """The fleet run's smoothed poses (its smoother.csv) within one position sigma, everywhere, of the
    optimum the same graph (at the run's settings, from its summary.json) reaches from the truth
    (evaluation.basin)."""
    from relloc.evaluation.basin import fleet_truth_optimum
    from relloc.settings import Settings
    from relloc.smoother.fleet import FleetProblem

    settings = Settings(**json.loads((run / "summary.json").read_text())["settings"])
    problem = FleetProblem(fleet, settings)
    optimum = fleet_truth_optimum(problem, truth)
    rows = np.genfromtxt(run / "smoother.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    for j, name in enumerate(optimum.vehicles[1:]):
        mine = rows[rows["vehicle"].astype(str) == name]
        sigma = np.sqrt(optimum.P[j, :, 0, 0] + optimum.P[j, :, 1, 1])
        if not np.all(np.hypot(mine["px"] - optimum.x[j, :, 0], mine["py"] - optimum.x[j, :, 1]) < sigma):
            return False
    return True


def real_data_table(row: dict) -> str:
    """docs/real-data.md's fleet table: each pair from the fleet's run beside its pairwise run."""
    lines = ["| pair | ranges | fleet pos / hdg RMSE | pairwise pos / hdg RMSE |", "|---|---|---|---|"]
    for p in row["pair_rows"]:
        lines.append(f"| {p['one']},{p['two']} | {p['ranges']} | {p['fleet'][0]:.2f} m / {p['fleet'][1]:.0f} deg | "
                     f"{p['pairwise'][0]:.2f} m / {p['pairwise'][1]:.0f} deg |")
    lines.append("")
    lines.append(f"median position RMSE over the {row['pairs']} pairs: fleet {row['fleet_median_rmse']:.2f} m (goal "
                 f"0.55 m), pairwise {row['pairwise_median_rmse']:.2f} m; the fleet in the right basin (the optimum "
                 f"reached from the Vicon start): {'yes' if row['right_basin'] else 'no'}; fleet "
                 f"{row['fleet_s']:.0f} s and {row['fleet_peak_mb']:,.0f} MiB peak (goal 120 s, 2 GB), the pairwise "
                 f"runs {row['pairwise_s']:.0f} s in all, one at a time")
    if "auto_noise" in row:
        a = row["auto_noise"]
        lines.append("")
        lines.append(f"the fleet with `--auto-noise` too: sigma_rho {a['sigma_rho']:.3f} m estimated; median position "
                     f"RMSE {a['median_rmse']:.2f} m (pairs {min(a['rmse']):.2f}-{max(a['rmse']):.2f} m); right basin: "
                     f"{'yes' if a['right_basin'] else 'no'}; {a['seconds']:.0f} s ({a['estimate_s']:.0f} s of it the "
                     f"estimate) and {a['peak_mb']:,.0f} MiB peak")
    return "\n".join(lines)


def simulated(n: int, seconds: float, seed: int = 0, rate: float = 10.0):
    """fleet-4's motion and noise for n vehicles over `seconds`, every link within radio range."""
    scenario = load_scenario("fleet-4")
    cfg = scenario.fleet
    cfg = replace(cfg, n_vehicles=n, radius=float("inf"), columns=None,
                  motion=replace(cfg.motion, duration=seconds, rate=rate))
    return simulate_fleet(cfg, seed)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="three vehicles for 100 s only")
    mode.add_argument("--hour", action="store_true", help="ten vehicles for an hour at 10 Hz only (results/fleet-hour.json)")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="relloc-bench-fleet-") as tmp:
        # untimed: a new install's first run compiles the MHEKF into numba's cache (about 9 s)
        subprocess.run([sys.executable, "-m", "relloc", "demo", "--out", str(Path(tmp) / "warm-up"), "--no-progress"],
                       check=True, stdout=subprocess.DEVNULL)

        def case(name, fleet, truth, settings):
            folder = Path(tmp) / name
            folder.mkdir()
            rows.append(one_case(name, fleet, truth, settings, folder))

        if args.quick:
            sim = simulated(3, 100.0)
            case("sim-3x100", sim.log, sim.truth, "fleet-4")
        elif args.hour:
            sim = simulated(10, 3600.0)
            case("sim-10x3600", sim.log, sim.truth, "fleet-4")
        else:
            data = MRCLAM
            if data.is_dir():
                log, truth = read_mrclam_fleet(data, (1, 2, 3, 4, 5))
                case("mrclam6-5", log, truth, "mrclam")
                folder = Path(tmp) / "mrclam6-5"
                rows[-1]["right_basin"] = right_basin(folder / "fleet", log, truth)
                auto = timed_process(folder / "fleet.csv", folder / "truth.csv", "mrclam", folder / "auto",
                                     "--auto-noise")
                rmse = [p["smoother_accuracy"]["position_rmse"] for p in auto["summary"]["pairs"]]
                rows[-1]["auto_noise"] = {
                    "seconds": auto["seconds"], "peak_mb": auto["peak_mb"], "rmse": rmse,
                    "median_rmse": float(np.median(rmse)), "sigma_rho": auto["summary"]["auto_noise"]["sigma_rho"],
                    "estimate_s": auto["summary"]["seconds"]["auto_noise"],
                    "right_basin": right_basin(folder / "auto", log, truth)}
                print(f"mrclam6-5 --auto-noise: {auto['seconds']:.0f} s, median RMSE {np.median(rmse):.2f} m, "
                      f"right basin {rows[-1]['auto_noise']['right_basin']}", flush=True)
                write_tables(REAL_DATA, {"mrclam-fleet": real_data_table(rows[-1])}, machine())
            for n in (3, 4, 6, 8):
                sim = simulated(n, 300.0)
                case(f"sim-{n}x300", sim.log, sim.truth, "fleet-4")
            for seconds in (100.0, 900.0):
                sim = simulated(4, seconds)
                case(f"sim-4x{seconds:.0f}", sim.log, sim.truth, "fleet-4")
    write_results("fleet-hour" if args.hour else "fleet", args.quick, {"rows": rows})


if __name__ == "__main__":
    main()
