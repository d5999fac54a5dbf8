"""Benchmark: sweep throughput with 2 worker processes against 1, side by side.

What is timed: the command a user runs, `relloc sweep dropout-rate --seeds 0:S --workers W`
(the shipped sweep: ten range-loss rates of the paper's 100 s case), each time in a new process
and into a fresh result store, with W = 1 (every run in the command's own process: the
baseline) and W = 2 (a process pool), alternating, R repetitions. The wall time is what the user
waits for: both commands start Python and import relloc, the pool's workers start theirs too.
Reported: runs per second of each, the ratio (goal: at least 1.7 with 2 workers on 2 cores), and
the share of the machine's CPU time its host took meanwhile (steal). The two stores' runs.csv
must be byte-identical, else the benchmark fails.

The machine's own ceiling, measured in the same repetition: the same runs done by two warm
processes, each given half of them as one task with no store and no scheduling (perfect
splitting), against one process doing them all. The sweep's ratio over the ceiling's is what
the sweep machinery loses; the ceiling below 2 is what the machine does (shared vCPUs).

Run:  python benchmarks/bench_sweep.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import Stolen, machine, share_text

from relloc.studies.report import write_runs_csv
from relloc.studies.store import Store
from relloc.studies.sweep import load_sweep

RELLOC = Path(sys.executable).with_name("relloc")  # the console command of this environment

RESULTS = Path(__file__).resolve().parent / "results"


def timed_sweep(sweep, workers: int, folder: Path) -> tuple[float, float | None, bytes]:
    """Wall time of the `relloc sweep` command, the host's steal share meanwhile, its runs.csv."""
    path = folder / f"w{workers}-{time.monotonic_ns()}.sqlite"
    seeds = f"{sweep.seeds.start}:{sweep.seeds.stop}"
    command = [str(RELLOC), "sweep", sweep.scenario.name, "--seeds", seeds, "--out", str(path),
               "--workers", str(workers), "--no-progress"]
    with Stolen() as stolen:
        start = time.perf_counter()
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - start
    with Store(path, create=False) as store:
        runs = store.runs()
        assert len(runs) == len(sweep.runs()) and all(r.status == "ok" for r in runs), path
        write_runs_csv(runs, folder / "runs.csv")
    return wall, stolen.share, (folder / "runs.csv").read_bytes()


def _chunk(jobs):
    from relloc.studies.experiment import run

    for job in jobs:
        run(*job)
    return len(jobs)


def ceiling(sweep) -> tuple[float, float]:
    """Wall time of all runs in this process, and split in two halves over two warm processes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    jobs = [(sweep.scenario.sim, sweep.scenario.settings, p, seed) for p, seed in sweep.runs()]
    start = time.perf_counter()
    _chunk(jobs)
    one = time.perf_counter() - start
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(_chunk, [[], []]))  # start and import first
        start = time.perf_counter()
        assert sum(pool.map(_chunk, [jobs[0::2], jobs[1::2]])) == len(jobs)
        two = time.perf_counter() - start
    return one, two


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="two seeds, one repetition")
    p.add_argument("--seeds", type=int, default=4, help="seeds per loss rate (ten rates)")
    p.add_argument("--repetitions", type=int, default=5)
    args = p.parse_args()
    seeds, reps = (2, 1) if args.quick else (args.seeds, args.repetitions)
    sweep = load_sweep("dropout-rate", seeds=f"0:{seeds}")
    runs = len(sweep.runs())
    info = machine()
    print("machine:", ", ".join(f"{k}={v}" for k, v in info.items() if k != "openblas_configuration"))
    print(f"dropout-rate sweep, {runs} runs of {sweep.scenario.sim.duration:g} s each, {reps} repetitions")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            one, steal1, csv1 = timed_sweep(sweep, 1, Path(tmp))
            two, steal2, csv2 = timed_sweep(sweep, 2, Path(tmp))
            if csv1 != csv2:
                raise SystemExit("FAILED: 1 and 2 workers gave different runs.csv")
            c1, c2 = ceiling(sweep)
            rows.append({"repetition": rep, "wall_1_s": one, "wall_2_s": two, "runs_per_s_1": runs / one,
                         "runs_per_s_2": runs / two, "speedup": one / two, "ceiling_1_s": c1, "ceiling_2_s": c2,
                         "ceiling": c1 / c2, "steal_share_1": steal1, "steal_share_2": steal2})
            print(f"repetition {rep}: 1 worker {one:.1f} s ({runs / one:.2f} runs/s, host steal {share_text(steal1)}), "
                  f"2 workers {two:.1f} s ({runs / two:.2f} runs/s, steal {share_text(steal2)}): x{one / two:.2f}; "
                  f"machine ceiling x{c1 / c2:.2f} ({c1:.1f} s / {c2:.1f} s)", flush=True)
    speedups, ceilings = [r["speedup"] for r in rows], [r["ceiling"] for r in rows]
    median = statistics.median(speedups)
    print(f"2 workers against 1: median x{median:.2f} (range {min(speedups):.2f}..{max(speedups):.2f}); "
          f"goal >= 1.7: {'met' if median >= 1.7 else 'NOT met'}; the machine's ceiling: median "
          f"x{statistics.median(ceilings):.2f} (range {min(ceilings):.2f}..{max(ceilings):.2f})")
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / ("sweep-quick.json" if args.quick else "sweep.json")
    out.write_text(json.dumps({"machine": info, "runs": runs, "duration_s": sweep.scenario.sim.duration, "rows": rows,
                               "median_speedup": median,
                               "median_ceiling": statistics.median(ceilings)}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
