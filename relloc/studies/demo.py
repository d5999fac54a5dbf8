"""relloc demo: the paper's MHEKF case simulated, filtered and smoothed, filter against smoother."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

from relloc.evaluation.basin import ends_in_basin, same_basin, truth_optimum
from relloc.io.log import write_log, write_truth
from relloc.pipeline import Processed, process, write_outputs
from relloc.sim.scenario import Scenario, load_scenario
from relloc.sim.simulator import Simulation, simulate
from relloc.studies.figures import mhekf_figures

DEMO_SCENARIO = "paper-mhekf"
FIGURES = (2, 4, 7, 8, 9, 10)  # the paper's figures of one MHEKF run


@dataclass(frozen=True)
class Demo:
    scenario: Scenario
    sim: Simulation
    result: Processed
    filter_in_basin: bool  # the filter's final position within BASIN_M of the truth
    smoother_in_basin: bool  # the smoother at the optimum its graph reaches from the truth
    seconds: float  # simulation, filter and smoother
    written: list  # paths


def run_demo(out, seed: int = 1, progress: bool | None = False) -> Demo:
    """Simulate the paper's case, run relloc process on it with the truth, write every output."""
    out = Path(out)
    scenario = load_scenario(DEMO_SCENARIO)
    start = time.perf_counter()
    sim = simulate(scenario.sim, seed)
    result = process(sim.log, scenario.settings, sim.truth, progress=progress)
    result = replace(result, summary=replace(result.summary, settings_source=scenario.name))
    seconds = time.perf_counter() - start
    in_basin = same_basin(result.choice.best, truth_optimum(result.problem, sim.truth))
    written = write_outputs(result, out, sim.truth)
    write_log(sim.log, out / "log.csv")
    write_truth(sim.truth, out / "truth.csv")
    written += [out / "log.csv", out / "truth.csv"]
    written += mhekf_figures(sim, result.bank, out, "", FIGURES)
    return Demo(scenario, sim, result, bool(ends_in_basin(result.summary.filter.accuracy.final_position_error)), in_basin, seconds, written)
