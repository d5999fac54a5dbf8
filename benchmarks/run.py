"""Run every benchmark, one after another in fresh processes, print their headline figures and write
the tables of benchmarks/README.md from their JSON.

Each benchmark prints its own table and writes its own JSON in benchmarks/results/; this collects
the headline figures into benchmarks/results/all.json and renders each table of the README (between
its `<!-- table:NAME begin ... -->` and `<!-- table:NAME end -->` markers) from its benchmark's JSON,
with the machine that JSON records. Needs the bench extra (filterpy).

Run:  python benchmarks/run.py [--quick | --tables-only]

--quick runs each benchmark's short mode and leaves the README alone (its cases are smaller);
--tables-only runs nothing and writes the README's tables from the JSON already in benchmarks/results/.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
from pathlib import Path

from relloc.studies.tables import write_tables

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
README = HERE / "README.md"
# (script, its arguments, its arguments in --quick mode (None: not run then), its JSON, its JSON in --quick mode,
# headline figures: label -> path into the JSON)
BENCHMARKS = [
    ("bench_bank.py", [], ["--quick"], "bank.json", "bank-quick.json",
     {"bank vs filterpy, N = 36": ("rows", 0, "speedup")}),
    ("bench_process.py", ["--hour"], ["--quick"], "process.json", "process-quick.json",
     {"paper case, x real time": ("rows", 0, "realtime_factor")}),
    ("bench_marginals.py", [], ["--quick"], "marginals.json", "marginals-quick.json",
     {"covariances, chain vs Bayes tree per row": ("rows", -1, "speedup_vs_bayes_tree")}),
    ("bench_incremental.py", [], ["--quick"], "incremental-3600s-lag-2.json", "incremental-60s-lag-2.json",
     {"ISAM2, 2 s lag, p99 latency, ms": ("all", "p99_ms")}),
    ("bench_incremental.py", ["--seconds", "60", "--lag", "5"], None, "incremental-60s-lag-5.json", None, {}),
    ("bench_incremental.py", ["--seconds", "60", "--lag", "10"], None, "incremental-60s-lag-10.json", None, {}),
    ("bench_incremental.py", ["--seconds", "60", "--lag", "inf"], None, "incremental-60s-lag-all.json", None, {}),
    ("bench_blind.py", ["--hour"], ["--quick"], "blind.json", "blind-quick.json",
     {"mostly blind log, whole-graph LM vs relloc's, 600 s": ("rows", 0, "speedup_vs_whole")}),
    ("bench_fleet.py", [], ["--quick"], "fleet.json", "fleet-quick.json",
     {"fleet over its pairwise runs, time": ("rows", 0, "fleet_over_pairwise_s")}),
    ("bench_fleet.py", ["--hour"], None, "fleet-hour.json", None,
     {"ten vehicles for an hour, fleet s": ("rows", 0, "fleet_s")}),
    ("bench_sweep.py", [], ["--quick"], "sweep.json", "sweep-quick.json",
     {"sweep, 2 workers vs 1": ("median_speedup",), "machine ceiling, 2 vs 1": ("median_ceiling",)}),
]


def _get(data, path):
    for key in path:
        data = data[key]
    return data


# --- the README's tables, each from its benchmark's JSON ---------------------------------------------------------

def _sig(x: float, max_decimals: int, sig: int = 3) -> str:
    """x to `sig` significant digits but at most `max_decimals` decimals (whole digits never rounded off),
    thousands separated: 0.0929 -> 0.093 (3 decimals), 52.447 -> 52.4, 1806.4 -> 1,806."""
    if x == 0 or not math.isfinite(x):
        return f"{x:,.{max_decimals}f}"
    magnitude = math.floor(math.log10(abs(float(f"{x:.{sig}g}"))))
    return f"{x:,.{min(max(0, sig - 1 - magnitude), max_decimals)}f}"


def _markdown(head, rows) -> str:
    line = lambda cells: ("| " + " | ".join(str(v) for v in cells) + " |").replace("|  |", "| |")  # noqa: E731
    return "\n".join([line(head), "|" + "---|" * len(head)] + [line(row) for row in rows])


def _steal(shares, each: str = "") -> str:
    """The host's steal shares (machine.Stolen.share) for a table's heading: "host steal 0 %" where
    they all round to 0 %, else the largest; `each` names what each share was measured over."""
    known = [s for s in shares if s is not None]
    if not known:
        return "host steal unknown"
    where = "" if len(known) == len(shares) else " where measured"
    if round(100 * max(known)) == 0:
        return f"host steal 0 %{f' in every {each}' if each else ''}{where}"
    return f"host steal up to {100 * max(known):.0f} %{f' in a {each}' if each else ''}{where}"


def bank_table(data) -> str:
    goals = {(36, False): 30, (3600, False): 300}  # bench_bank.py's goals, as the page has shown them

    def timing(t):
        median = _sig(t["median_ms"], 3)
        return f"{median} (one repetition)" if t["reps"] == 1 else \
            f"{median} [{_sig(t['min_ms'], 3)}-{_sig(t['max_ms'], 3)}]"

    rows = []
    for r in data["rows"]:
        sampled = r["label"].removesuffix(" polar")
        label = (f"{sampled.replace('x', ' x ')} (bearing and heading sampled)" if "x" in sampled else f"{r['N']:,}")
        if r["polar"]:
            label += ", relloc's polar filter (against filterpy on the polar state)"
        goal = goals.get((r["N"], r["polar"]))
        rows.append([label, timing(r["bank"]), timing(r["filterpy"]),
                     f"{r['speedup']:.0f}x" + (f" (goal {goal}x)" if goal else "")])
    numba = f"numba {data['numba']}; " if "numba" in data else ""
    return (f"{numba}ms per range period, median [min-max]:\n\n"
            + _markdown(["N", "bank", "N filterpy EKFs", "speed-up"], rows))


def process_table(data) -> str:
    rows = []
    for r in sorted(data["rows"], key=lambda r: (r["rate_hz"], r["log_seconds"], r["case"] != "paper")):
        paper, hour = r["case"] == "paper", r["log_seconds"] >= 3600 and r["rate_hz"] == 50
        label = ("paper case" if paper else r["case"]) + f", {r['log_seconds']:,.0f} s at {r['rate_hz']:.0f} Hz"
        wall = f"{_sig(r['wall_s'], 2)} s"
        factor = f"{r['realtime_factor']:.0f}x"
        memory = f"{r['peak_mb']:,.0f} MiB"
        if "wall_again_s" in r:
            wall += f" (second call {_sig(r['wall_again_s'], 2)} s)"
            factor += f", second call {r['realtime_factor_again']:.0f}x"
        if paper:
            factor += " (goal 100x)"
        if hour:
            wall = f"**{wall}** (goal 120 s)"
            memory = f"**{memory} = {r['peak_mb'] * 2**20 / 1e9:.2f} GB** (goal 2 GB)"
        split = " / ".join(_sig(r[k], 2) for k in ("filter_s", "optimise_s", "marginals_s")) + " s"
        rows.append([label, wall, split, factor, memory])
    cpu = [r["cpu_s"] / r["wall_s"] for r in data["rows"] if r.get("cpu_s") is not None]
    cpu_text = f" (CPU seconds {min(cpu):.2f}-{max(cpu):.2f} times the wall seconds)" if cpu else ""
    return (f"relloc's default filter (polar, held noise; `Settings(n_eta=36)`), "
            f"{_steal([r.get('steal_share') for r in data['rows']])}{cpu_text}:\n\n"
            + _markdown(["log", "wall", "filter / optimise / marginals", "real-time factor", "peak memory"], rows))


def marginals_table(data) -> str:
    rows = []
    for r in data["rows"]:  # bench_marginals.py runs every case at 50 Hz
        gtsam = (f"{_sig(r['gtsam_marginals_per_row_s'], 2)} s" if "gtsam_marginals_per_row_s" in r
                 else "not run (grows with the graph)")
        rows.append([f"{r['log_seconds']:,.0f} s at 50 Hz ({r['rows']:,})", f"{_sig(r['chain_s'], 2)} s",
                     f"{_sig(r['bayes_tree_per_row_s'], 2)} s ({r['speedup_vs_bayes_tree']:.1f}x)", gtsam,
                     f"{_sig(r['optimise_s'], 2)} s"])
    return _markdown(["log (rows)", "chain", "Bayes tree (METIS) per row", "gtsam.Marginals per row", "one LM solve"],
                     rows)


def _lag(lag_s) -> str:
    return "no lag (the whole history)" if math.isinf(lag_s) else f"{lag_s:g} s lag"


def incremental_table(data) -> str:
    span = "the hour" if data["log_seconds"] == 3600 else "the log"
    log = "one hour" if data["log_seconds"] == 3600 else f"{data['log_seconds']:,g} s"
    a, accuracy = data["all"], data["position_rmse_m"]
    total = f"{_sig(data['total_s'], 2)} s for {data['log_seconds']:,.0f} s of log"
    if "peak_mb" in data:
        total += f"; peak memory {data['peak_mb'] * 2**20 / 1e9:.1f} GB (the whole run, with the MHEKF)"
    rows = [["per update: median / 99th percentile / maximum",
             f"{_sig(a['median_ms'], 2)} ms / **{_sig(a['p99_ms'], 2)} ms** (goal 20 ms) / {_sig(a['max_ms'], 2)} ms"]]
    if "p99_ms_by_tenth" in data:
        rows.append([f"99th percentile in each tenth of {span}",
                     " ".join(f"{v:.1f}" for v in data["p99_ms_by_tenth"]) + " ms"])
    rows += [["all updates", total],
             ["baseline: one batch solve of the whole graph",
              f"{_sig(data['batch_solve_s'], 2)} s ({1e3 * data['batch_solve_s'] / a['median_ms']:,.0f} times the "
              "median update)"],
             ["position RMSE against the truth: causal / fixed-lag / batch / filter",
              " / ".join(f"{accuracy[k]:.2f}" for k in ("causal", "fixed_lag", "batch", "filter")) + " m"]]
    return _markdown([f"{log} at {data['rate_hz']:g} Hz ({data['updates']:,} updates), {_lag(data['lag_s'])}", ""],
                     rows)


def incremental_lags_table(*datas) -> str:
    rows = []
    for d in sorted(datas, key=lambda d: d["lag_s"]):
        whole = math.isinf(d["lag_s"])
        rmse = f"{_sig(d['position_rmse_m']['causal'], 2)} m"
        if whole:
            rmse += f" (within {1e3 * d['final_vs_batch_m']:.0f} mm of the batch at the end)"
        rows.append(["whole history (no lag)" if whole else f"{d['lag_s']:g} s", f"{_sig(d['all']['p99_ms'], 0)} ms",
                     rmse])
    return _markdown(["lag", "99th percentile per update", "causal position RMSE"], rows)


def sweep_table(data) -> str:
    rows = data["rows"]
    steal = _steal([r.get(k) for r in rows for k in ("steal_share_1", "steal_share_2")], "command")
    speedups, ceilings = [r["speedup"] for r in rows], [r["ceiling"] for r in rows]
    walls = [r["wall_1_s"] for r in rows]
    median = data["median_speedup"]
    return _markdown(
        [f"{data['runs']} runs of {data['duration_s']:g} s, {len(rows)} repetitions, {steal}", "median", "range"],
        [["sweep, 2 workers against 1", f"**{median:.2f}x** (goal 1.7x: {'met' if median >= 1.7 else 'NOT met'})",
          f"{min(speedups):.2f}-{max(speedups):.2f}x"],
         ["the machine's ceiling, 2 processes against 1", f"{data['median_ceiling']:.2f}x",
          f"{min(ceilings):.2f}-{max(ceilings):.2f}x"],
         [f"one worker: seconds for the {data['runs']} runs", f"{_sig(statistics.median(walls), 2)} s",
          f"{_sig(min(walls), 2)}-{_sig(max(walls), 2)} s"]])


def blind_table(data) -> str:
    rows = []
    for r in data["rows"]:
        rows.append([f"{r['log_seconds']:,.0f} s at 50 Hz, seed {r['seed']}",
                     f"{_sig(r['blind_solve_s'], 2)} s (cost {r['blind_cost']:.3f})",
                     f"{_sig(r['blind_whole_s'], 2)} s (cost {r['blind_whole_cost']:.3f}, "
                     f"{r['blind_whole_iterations']} iterations)",
                     f"{r['speedup_vs_whole']:.1f}x", f"{_sig(r['ranged_solve_s'], 2)} s",
                     f"{r['blind_vs_ranged']:.2f}"])
    return _markdown(["log (ranged 5 s)", "relloc (LM to the last range)", "LM over the whole graph", "speed-up",
                      "the log fully ranged", "blind / ranged"], rows)


def fleet_table(*datas) -> str:
    rows = []
    for r in [r for data in datas for r in data["rows"]]:
        rows.append([r["case"], f"{r['vehicles']} / {r['pairs']}", f"{r['log_seconds']:,.0f} s",
                     f"{_sig(r['fleet_s'], 1)} s, {r['fleet_peak_mb']:,.0f} MiB",
                     f"{_sig(r['pairwise_s'], 1)} s, {r['pairwise_peak_mb']:,.0f} MiB", f"{r['fleet_over_pairwise_s']:.2f}",
                     f"{r['fleet_median_rmse']:.2f} m", f"{r['pairwise_median_rmse']:.2f} m"])
    return _markdown(["case", "vehicles / pairs ranged", "log", "fleet: wall, peak memory",
                      "pairwise runs: wall in all, peak memory", "fleet / pairwise time",
                      "fleet: median RMSE of the pairs", "pairwise: median RMSE"], rows)


# table name on the page -> (its renderer, the JSON files it is rendered from)
TABLES = {
    "bench-bank": (bank_table, ["bank.json"]),
    "bench-process": (process_table, ["process.json"]),
    "bench-marginals": (marginals_table, ["marginals.json"]),
    "bench-incremental": (incremental_table, ["incremental-3600s-lag-2.json"]),
    "bench-incremental-lags": (incremental_lags_table,
                               ["incremental-60s-lag-5.json", "incremental-60s-lag-10.json",
                                "incremental-60s-lag-all.json"]),
    "bench-sweep": (sweep_table, ["sweep.json"]),
    "bench-blind": (blind_table, ["blind.json"]),
    "bench-fleet": (fleet_table, ["fleet.json", "fleet-hour.json"]),
}
MACHINE_KEYS = ("cpu_count", "processor", "python", "numpy", "numpy_blas")  # what tables.machine_line names


def machine_info(datas) -> dict:
    """The machine the JSON files record, in the keys machine_line reads; "unknown" where a file does not say
    (older files have platform.processor(), often empty), and values that differ between files joined by "or"."""
    info = {}
    for key in MACHINE_KEYS:
        values = []
        for data in datas:
            m = data.get("machine", {})
            value = m.get(key, m.get("cpus") if key == "cpu_count" else None)
            value = "unknown" if value in (None, "") else str(value)
            if value not in values:
                values.append(value)
        info[key] = " or ".join(values)
    return info


def render_tables(results: Path = RESULTS) -> dict[str, tuple[str, dict]]:
    """Every table of the README from the JSON in `results`, with its machine: name -> (markdown, info)."""
    missing = sorted({f for _, files in TABLES.values() for f in files if not (results / f).exists()})
    if missing:
        raise SystemExit(f"no {', '.join(missing)} in {results}: run the benchmarks first (python benchmarks/run.py)")
    out = {}
    for name, (render, files) in TABLES.items():
        datas = [json.loads((results / f).read_text()) for f in files]
        out[name] = (render(*datas), machine_info(datas))
    return out


def write_readme(page: Path = README, results: Path = RESULTS) -> None:
    tables = render_tables(results)  # all rendered before the page is touched
    for name, (markdown, info) in tables.items():
        write_tables(page, {name: markdown}, info=info)
    print(f"wrote {len(tables)} tables into {page}: {', '.join(tables)}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="each benchmark's quick mode (the README is not written)")
    mode.add_argument("--tables-only", action="store_true",
                      help="run no benchmark: write the README's tables from the JSON in benchmarks/results/")
    args = p.parse_args()
    if args.tables_only:
        write_readme()
        return
    headline = {}
    for script, arguments, quick_arguments, full, quick, figures in BENCHMARKS:
        if args.quick and quick_arguments is None:
            continue
        arguments = quick_arguments if args.quick else arguments
        print(f"== {' '.join([script, *arguments])}", flush=True)
        subprocess.run([sys.executable, str(HERE / script), *arguments], check=True, cwd=HERE)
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
    if not args.quick:
        write_readme()


if __name__ == "__main__":
    main()
