"""Benchmark: a covariance on every output row, against one joint-marginal query per row.

What is timed, on the smoother's graph of unequal circles 100 m apart at 50 Hz, at the optimum of
the MHEKF's chosen hypothesis: relloc's ChainMarginals (one square-root pass over the graph's
chain, all rows at once), against the two ways of asking GTSAM row by row, in the same run: the
Bayes tree of a METIS elimination queried per row (relloc's previous code) and gtsam.Marginals
(its default ordering) queried per row, the latter on the shorter logs only (its queries grow
with the graph). The answers are compared (largest difference relative to each row's largest
entry), and the optimisation of the same graph is timed beside them: what the covariances cost
against it.

Run:  python benchmarks/bench_marginals.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Y
from machine import write_results

from relloc import Settings, SimConfig, run_mhekf, simulate
from relloc.smoother.graph import Problem
from relloc.smoother.marginals import ChainMarginals
from relloc.smoother.solve import solve


def per_row_bayes_tree(problem, values):
    linear = problem.graph.linearize(values)
    tree = linear.eliminateMultifrontal(gtsam.Ordering.MetisGaussianFactorGraph(linear))
    out = []
    for k in problem.out_index:
        keys = (X(int(k)), Y(int(k)))
        factors = tree.joint(*keys)
        a, _ = factors.jacobian()
        order = list(factors.keys())
        cov = np.linalg.inv(a.T @ a)
        index = np.concatenate([np.arange(3) + 3 * order.index(key) for key in keys])
        out.append(cov[np.ix_(index, index)])
    return np.array(out)


def per_row_gtsam(problem, values):
    marginals = gtsam.Marginals(problem.graph, values)
    return np.array([marginals.jointMarginalCovariance(gtsam.KeyVector([X(int(k)), Y(int(k))])).fullMatrix()
                     for k in problem.out_index])


def gap(a, b) -> float:
    return float(np.max(np.abs(a - b).max(axis=(1, 2)) / np.abs(b).max(axis=(1, 2))))


def one_case(seconds: float, with_gtsam: bool) -> dict:
    sim = simulate(SimConfig(kind="circles", duration=seconds, rate=50.0, separation=100.0, radius1=60.0,
                             radius2=40.0, speed=5.0, fine_rate=200.0), seed=1)
    settings = Settings(n_eta=36)
    bank = run_mhekf(sim.log, settings)
    problem = Problem(sim.log, settings)
    k = bank.winner("chi")
    start = time.perf_counter()
    values = solve(problem, bank.t, bank.x[:, k], k, covariance=False).values
    row = {"log_seconds": seconds, "rows": len(problem.out_index), "optimise_s": time.perf_counter() - start}
    start = time.perf_counter()
    chain = ChainMarginals(problem.graph, values, len(problem.grid)).blocks[problem.out_index]
    row["chain_s"] = time.perf_counter() - start
    start = time.perf_counter()
    tree = per_row_bayes_tree(problem, values)
    row["bayes_tree_per_row_s"] = time.perf_counter() - start
    row["bayes_tree_vs_chain"] = gap(tree, chain)
    if with_gtsam:
        start = time.perf_counter()
        theirs = per_row_gtsam(problem, values)
        row["gtsam_marginals_per_row_s"] = time.perf_counter() - start
        row["gtsam_vs_chain"] = gap(theirs, chain)
    row["speedup_vs_bayes_tree"] = row["bayes_tree_per_row_s"] / row["chain_s"]
    return row


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="100 s only")
    args = p.parse_args()
    cases = [(100.0, True)] if args.quick else [(100.0, True), (200.0, True), (600.0, False)]
    rows = []
    for seconds, with_gtsam in cases:
        r = one_case(seconds, with_gtsam)
        rows.append(r)
        extra = (f" | gtsam.Marginals per row {r['gtsam_marginals_per_row_s']:.2f} s (differs {r['gtsam_vs_chain']:.1e})"
                 if with_gtsam else "")
        print(f"{seconds:>6.0f} s at 50 Hz, {r['rows']} rows | chain {r['chain_s']:.2f} s | Bayes tree per row "
              f"{r['bayes_tree_per_row_s']:.2f} s ({r['speedup_vs_bayes_tree']:.1f}x, differs {r['bayes_tree_vs_chain']:.1e})"
              f"{extra} | one optimisation {r['optimise_s']:.2f} s", flush=True)
    write_results("marginals", args.quick, {"rows": rows})


if __name__ == "__main__":
    main()
