"""Benchmark: per-update latency of the ISAM2 (incremental) smoother at 50 Hz.

What is timed: relloc.smoother.incremental on unequal circles 100 m apart (bounded geometry for
long logs) at 50 Hz for D seconds (default 3600), started from the MHEKF's
chosen hypothesis, with a fixed lag of L seconds (default 2; --lag inf keeps the whole history):
the wall time of each grid step's update (new factors and variables in, the current relative
pose out). Reported: median, 99th percentile and maximum latency, overall and over the first
and the last tenth of the log (does it grow?); goal: 99th percentile under 20 ms over one hour.
Baseline, in the same run: one batch Levenberg-Marquardt solve of the whole graph, which an
online smoother without ISAM2 would repeat at every step; and the accuracy given up for the
bounded cost: position RMSE against the truth of the causal estimate, of the fixed-lag
estimate, of the batch and of the filter.

Run:  python benchmarks/bench_incremental.py [--seconds D | --quick] [--lag L]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
from machine import machine

from relloc import Settings, SimConfig, run_mhekf, simulate
from relloc.evaluation.metrics import errors, rmse
from relloc.smoother.graph import Problem
from relloc.smoother.incremental import incremental
from relloc.smoother.solve import solve

RESULTS = Path(__file__).resolve().parent / "results"


def stats(latency: np.ndarray) -> dict:
    ms = 1e3 * latency
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=3600.0)
    p.add_argument("--quick", action="store_true", help="60 s of log")
    p.add_argument("--lag", type=float, default=2.0, help="fixed lag [s]; inf: the whole history")
    args = p.parse_args()
    seconds = 60.0 if args.quick else args.seconds
    cfg = SimConfig(kind="circles", duration=seconds, rate=50.0, separation=100.0, radius1=60.0, radius2=40.0,
                    speed=5.0, fine_rate=200.0)
    sim = simulate(cfg, seed=1)
    settings = Settings(n_eta=36)
    bank = run_mhekf(sim.log, settings)
    k = bank.winner("chi")
    problem = Problem(sim.log, settings, seed=(bank.x0[k], bank.P0[k]))  # one range alone does not fix vehicle 1
    start = time.perf_counter()
    result = incremental(problem, bank.t, bank.x[:, k], lag=args.lag)
    total = time.perf_counter() - start
    start = time.perf_counter()
    batch = solve(problem, bank.t, bank.x[:, k], k, covariance=False)
    batch_s = time.perf_counter() - start
    tenth = max(1, len(result.latency) // 10)
    position_rmse = lambda t, x: float(rmse(errors(t, x, sim.truth))[0])  # noqa: E731
    out = problem.out_index
    accuracy = {"causal": position_rmse(result.t[out], result.x[out]),
                "fixed_lag": position_rmse(result.t[out], result.final[out]),
                "batch": position_rmse(batch.t, batch.x), "filter": position_rmse(bank.t, bank.x[:, k])}
    row = {"log_seconds": seconds, "rate_hz": cfg.rate, "lag_s": args.lag, "updates": len(result.latency),
           "total_s": total, "position_rmse_m": accuracy,
           "all": stats(result.latency), "first_tenth": stats(result.latency[:tenth]),
           "last_tenth": stats(result.latency[-tenth:]),
           "p99_ms_by_tenth": [stats(part)["p99_ms"] for part in np.array_split(result.latency, 10)], "batch_solve_s": batch_s,
           "final_vs_batch_m": float(np.max(np.hypot(*(result.final[:, :2] - batch.x[:, :2]).T))),
           "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}  # the whole run, MHEKF included
    info = machine()
    print("machine:", ", ".join(f"{k}={v}" for k, v in info.items() if k != "openblas_configuration"))
    print(f"ISAM2, {seconds:g} s at {cfg.rate:g} Hz, lag {args.lag:g} s: {row['updates']} updates in {total:.1f} s")
    for part in ("all", "first_tenth", "last_tenth"):
        s = row[part]
        print(f"  {part:<12} median {s['median_ms']:.2f} ms, p99 {s['p99_ms']:.2f} ms, max {s['max_ms']:.1f} ms")
    print("  p99 by tenth " + " ".join(f"{v:.1f}" for v in row["p99_ms_by_tenth"]) + " ms")
    print(f"baseline: one batch solve of the whole graph {batch_s:.2f} s "
          f"({1e3 * batch_s / row['all']['median_ms']:.0f} times the median update); "
          f"ISAM2's final estimate within {row['final_vs_batch_m']:.3f} m of the batch's")
    print("position RMSE against the truth [m]: " + ", ".join(f"{k} {v:.3f}" for k, v in accuracy.items()))
    print(f"goal p99 < 20 ms: {'met' if row['all']['p99_ms'] < 20 else 'NOT met'} over {seconds:g} s "
          f"({'an hour' if seconds >= 3600 else 'not an hour'})")
    RESULTS.mkdir(exist_ok=True)
    lag = "all" if np.isinf(args.lag) else f"{args.lag:g}"
    path = RESULTS / f"incremental-{int(seconds)}s-lag-{lag}.json"
    path.write_text(json.dumps({"machine": info, **row}, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
