"""Benchmark: the smoother on a mostly blind log (ranges only in its first 5 s), against LM over the
whole graph (relloc's previous way), with the same log fully ranged beside them.

What is timed, on the paper's MHEKF case at 50 Hz, for the chosen hypothesis's start: `solve`
(LM up to the last range, then dead reckoning after it: Problem.core) and, in the same run, LM over
the whole graph from the same start (GTSAM's defaults, relloc's time ordering). Both costs are
given: the first reaches the optimum at least as low. The fully ranged log's `solve` is the
reference the blind one should not exceed.

Run:  python benchmarks/bench_blind.py [--quick | --hour]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import gtsam
from machine import write_results

from relloc import Settings, run_mhekf, simulate
from relloc.io.log import RANGE
from relloc.sim.scenario import load_scenario
from relloc.smoother.graph import Problem
from relloc.smoother.solve import solve


def whole_graph_lm(problem, t, x) -> tuple[float, float, int]:
    params = gtsam.LevenbergMarquardtParams()
    params.setOrdering(problem.ordering)
    params.setLinearSolverType("SEQUENTIAL_CHOLESKY")
    start = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(problem.graph, problem.initial(t, x), params)
    values = optimizer.optimize()
    return time.perf_counter() - start, float(problem.graph.error(values)), int(optimizer.iterations())


def one_case(seconds: float, seed: int) -> dict:
    cfg = replace(load_scenario("paper-mhekf").sim, duration=seconds, rate=50.0)
    sim = simulate(cfg, seed)
    ranges = sim.log.t[sim.log.kind == RANGE]
    blind = sim.log.select((sim.log.kind != RANGE) | (sim.log.t <= ranges[0] + 5.0))
    settings = Settings(n_eta=36)
    row = {"log_seconds": seconds, "seed": seed}
    for name, log in (("ranged", sim.log), ("blind", blind)):
        bank = run_mhekf(log, settings)
        k = bank.winner("chi")
        problem = Problem(log, settings)
        start = time.perf_counter()
        result = solve(problem, bank.t, bank.x[:, k], k, covariance=False)
        row[f"{name}_solve_s"], row[f"{name}_cost"] = time.perf_counter() - start, result.cost
        row[f"{name}_iterations"] = result.iterations
        if name == "blind":
            row["blind_whole_s"], row["blind_whole_cost"], row["blind_whole_iterations"] = whole_graph_lm(
                problem, bank.t, bank.x[:, k])
    row["speedup_vs_whole"] = row["blind_whole_s"] / row["blind_solve_s"]
    row["blind_vs_ranged"] = row["blind_solve_s"] / row["ranged_solve_s"]
    return row


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="120 s only")
    p.add_argument("--hour", action="store_true", help="add an hour, one seed")
    args = p.parse_args()
    cases = [120.0] if args.quick else [600.0] + ([3600.0] if args.hour else [])
    rows = []
    for seconds in cases:
        for seed in (0, 1, 2) if seconds < 3600 else (0,):
            r = one_case(seconds, seed)
            rows.append(r)
            print(f"{seconds:>6.0f} s at 50 Hz, seed {seed} | blind: solve {r['blind_solve_s']:.2f} s "
                  f"(cost {r['blind_cost']:.4f}), whole-graph LM {r['blind_whole_s']:.2f} s (cost "
                  f"{r['blind_whole_cost']:.4f}, {r['blind_whole_iterations']} iterations): {r['speedup_vs_whole']:.1f}x "
                  f"| ranged: solve {r['ranged_solve_s']:.2f} s | blind / ranged {r['blind_vs_ranged']:.2f}", flush=True)
    write_results("blind", args.quick, {"rows": rows})


if __name__ == "__main__":
    main()
