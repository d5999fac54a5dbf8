"""Benchmark: `relloc process` (MHEKF + smoother over the top hypotheses) against real time.

What is timed: the library call relloc.pipeline.process on simulated logs, each in a fresh
process so its peak memory (ru_maxrss) is its own: the paper case (100 s at 10 Hz), and
unequal circles 100 m apart (bounded geometry for long logs) of growing length at 10 Hz, and
at 50 Hz. Reported per case: wall time, the split (filter, smoother optimisation, marginals),
real-time factor (log seconds per wall second; goal for the paper case >= 100), peak memory,
and the growth exponent of wall time with log length (1 = linear). Beside the wall time, the
process's CPU seconds and the share of the machine's time its host stole meanwhile (/proc/stat),
since on a shared virtual machine the second moves the first by up to a factor of two. The paper case is timed as
the first call in its process (numba's compiled filter loaded from its cache included) and
again as a second call in the same process (each run of a sweep or a script after the first).

With --hour, one hour at 10 Hz and at 50 Hz too (goal at 50 Hz: under 2 minutes and 2 GB).

Run:  python benchmarks/bench_process.py [--quick | --hour]
"""

from __future__ import annotations

import argparse
import resource
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from machine import Stolen, share_text, write_results


def one_case(case):
    from relloc import Settings, SimConfig, simulate
    from relloc.pipeline import process

    name, duration, rate = case
    if name == "paper":
        cfg = SimConfig()
    else:
        cfg = SimConfig(kind="circles", duration=duration, rate=rate, separation=100.0, radius1=60.0,
                        radius2=40.0, speed=5.0, fine_rate=max(200.0, 4 * rate))
    sim = simulate(cfg, seed=1)
    start = time.perf_counter()
    with Stolen() as stolen:
        result = process(sim.log, Settings(n_eta=36), sim.truth)
    wall = time.perf_counter() - start
    sec = result.summary.seconds
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    row = {"case": name, "log_seconds": cfg.duration, "rate_hz": cfg.rate, "rows": len(sim.log),
           "wall_s": wall, "filter_s": sec["filter"], "optimise_s": sec["smoother_optimise"],
           "marginals_s": sec["smoother_marginals"], "realtime_factor": cfg.duration / wall,
           "peak_mb": peak_mb, "cpu_s": stolen.cpu_s, "steal_share": stolen.share,
           "position_rmse_m": result.summary.smoother.accuracy.position_rmse}
    if name == "paper":  # once more in the same process: what each run of a sweep or a script costs
        start = time.perf_counter()
        process(sim.log, Settings(n_eta=36), sim.truth)
        row["wall_again_s"] = time.perf_counter() - start
        row["realtime_factor_again"] = cfg.duration / row["wall_again_s"]
    return row


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="paper case and two short logs only")
    p.add_argument("--hour", action="store_true", help="also one hour at 10 Hz and at 50 Hz")
    args = p.parse_args()
    cases = [("paper", 100.0, 10.0), ("circles", 200.0, 10.0), ("circles", 400.0, 10.0)]
    if not args.quick:
        cases += [("circles", 800.0, 10.0), ("circles", 200.0, 50.0), ("circles", 400.0, 50.0)]
    if args.hour:
        cases += [("circles", 3600.0, 10.0), ("circles", 3600.0, 50.0)]
    rows = []
    for case in cases:  # one fresh process per case, one at a time
        with ProcessPoolExecutor(1) as pool:
            rows.append(pool.submit(one_case, case).result())
        r = rows[-1]
        print(f"{r['case']:>8} {r['log_seconds']:>6.0f} s {r['rate_hz']:>4.0f} Hz | wall {r['wall_s']:7.2f} s "
              f"(filter {r['filter_s']:.2f}, optimise {r['optimise_s']:.2f}, marginals {r['marginals_s']:.2f}) | "
              f"x{r['realtime_factor']:6.1f} real time | peak {r['peak_mb']:6.0f} MiB | CPU {r['cpu_s']:.2f} s, "
              f"host steal {share_text(r['steal_share'])} | RMSE {r['position_rmse_m']:.2f} m",
              flush=True)
    growth = {}
    for rate in (10.0, 50.0):
        pts = [(r["log_seconds"], r["wall_s"]) for r in rows if r["case"] == "circles" and r["rate_hz"] == rate]
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            growth[f"{rate:g} Hz"] = float(np.polyfit(x, y, 1)[0])
    for k, v in growth.items():
        print(f"growth exponent of wall time with log length at {k}: {v:.2f}")
    paper, again = rows[0]["realtime_factor"], rows[0]["realtime_factor_again"]
    print(f"paper case: x{paper:.1f} real time as a process's first call, x{again:.1f} as its second: "
          f"goal >= 100x {'met' if min(paper, again) >= 100 else 'NOT met'}")
    for r in rows:
        if r["log_seconds"] >= 3600 and r["rate_hz"] == 50:
            gb = r["peak_mb"] * 2**20 / 1e9
            met = r["wall_s"] < 120 and gb < 2.0
            print(f"one hour at 50 Hz: {r['wall_s']:.0f} s, {gb:.2f} GB: goal < 120 s and < 2 GB "
                  f"{'met' if met else 'NOT met'}")
    write_results("process", args.quick, {"rows": rows, "growth_exponent": growth})


if __name__ == "__main__":
    main()
