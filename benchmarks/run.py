"""Run every benchmark, one after another in fresh processes, and print their headline figures.

Each benchmark prints its own table and writes its own JSON in benchmarks/results/; this collects
the headline figures into benchmarks/results/all.json. Needs the bench extra (filterpy).

Run:  python benchmarks/run.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
# (script, its JSON, its JSON in --quick mode, headline figures: label -> path into the JSON)
BENCHMARKS = [
    ("bench_bank.py", "bank.json", "bank-quick.json", {"bank vs filterpy, N = 36": ("rows", 0, "speedup")}),
    ("bench_process.py", "process.json", "process-quick.json",
     {"paper case, x real time": ("rows", 0, "realtime_factor")}),
    ("bench_marginals.py", "marginals.json", "marginals-quick.json",
     {"covariances, chain vs Bayes tree per row": ("rows", -1, "speedup_vs_bayes_tree")}),
    ("bench_incremental.py", "incremental-3600s-lag-2.json", "incremental-60s-lag-2.json",
     {"ISAM2, 2 s lag, p99 latency, ms": ("all", "p99_ms")}),
    ("bench_sweep.py", "sweep.json", "sweep-quick.json",
     {"sweep, 2 workers vs 1": ("median_speedup",), "machine ceiling, 2 vs 1": ("median_ceiling",)}),
]


def _get(data, path):
    for key in path:
        data = data[key]
    return data


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="each benchmark's quick mode")
    args = p.parse_args()
    headline = {}
    for script, full, quick, figures in BENCHMARKS:
        print(f"== {script}", flush=True)
        subprocess.run([sys.executable, str(HERE / script), *(["--quick"] if args.quick else [])], check=True, cwd=HERE)
        data = json.loads((RESULTS / (quick if args.quick else full)).read_text())
        for label, path in figures.items():
            try:
                headline[label] = _get(data, path)
            except (KeyError, IndexError, TypeError):
                headline[label] = None
    print("\n== headline figures")
    for label, value in headline.items():
        print(f"{label:<34} {value:.2f}" if isinstance(value, (int, float)) else f"{label:<34} {value}")
    (RESULTS / ("all-quick.json" if args.quick else "all.json")).write_text(json.dumps(headline, indent=2))


if __name__ == "__main__":
    main()
