"""The paper's figures regenerated from scenarios/ (relloc figures), and the demo's figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relloc.evaluation import plots
from relloc.filter.bank import BankResult, run_bank
from relloc.filter.mhekf import run_mhekf
from relloc.pipeline import process
from relloc.sim import dropouts
from relloc.sim.scenario import Scenario, load_scenario
from relloc.sim.simulator import Simulation, simulate


def run_case(scenario: Scenario, seed: int) -> tuple[Simulation, BankResult]:
    """Simulate a scenario and run its estimator: the MHEKF, or one EKF when n_eta is 1.

    The single filter starts from the truth plus a draw from its own P0, as in the paper's fig. 5.
    """
    sim = simulate(scenario.sim, seed)
    settings = scenario.settings
    if settings.n_eta == 1:
        s = settings
        p0 = np.diag([s.p0_sigma_xy**2, s.p0_sigma_xy**2, s.p0_sigma_dpsi**2])
        x0 = sim.truth.x[0] + np.random.default_rng([seed, 1]).multivariate_normal(np.zeros(3), p0)
        return sim, run_bank(sim.log, x0, p0, settings)
    return sim, run_mhekf(sim.log, settings)


def mhekf_figures(sim: Simulation, result: BankResult, out: Path, prefix: str, numbers) -> list[Path]:
    """Figures of one MHEKF run: guesses, trajectories, all hypotheses, chi-count, the winner."""
    out.mkdir(parents=True, exist_ok=True)
    k = result.winner("chi")
    t, x, P = result.estimate("chi")
    g, tr, al, ch, ev, er = (out / f"{prefix}fig{n:02d}.png" for n in numbers)
    plots.guesses(result, sim.truth.x[0], g)
    plots.trajectories(sim.world, tr)
    plots.all_hypotheses_errors(result, sim.truth, al, winner=k)
    plots.chi_counts(result, ch, winner=k)
    plots.estimate_vs_truth(t, x, sim.truth, ev, f"Chosen hypothesis {k} (chi-count) vs truth")
    plots.errors_with_bounds(t, x, P, sim.truth, er, f"Chosen hypothesis {k}: errors with 3-sigma bounds")
    return [g, tr, al, ch, ev, er]


def paper_figures(out="graphs", seed: int = 1) -> list[Path]:
    """Regenerate the paper's figures 2-10 and 12-14 from the three paper scenarios."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    sim, res = run_case(load_scenario("paper-mhekf"), seed)
    written += mhekf_figures(sim, res, out, "", (2, 4, 7, 8, 9, 10))
    fig3 = out / "fig03.png"
    plots.guesses(res, sim.truth.x[0], fig3, zoom=True)
    written.append(fig3)
    sim1, single = run_case(load_scenario("paper-single"), seed)
    t, x, P = single.estimate("chi")
    plots.estimate_vs_truth(t, x, sim1.truth, out / "fig05.png", "Single EKF, large initial uncertainty: truth vs estimate")
    plots.errors_with_bounds(t, x, P, sim1.truth, out / "fig06.png", "Single EKF, large initial uncertainty: errors, 3-sigma")
    written += [out / "fig05.png", out / "fig06.png"]
    simh, hard = run_case(load_scenario("paper-hardware"), seed)
    k = hard.winner("chi")
    t, x, P = hard.estimate("chi")
    plots.trajectories(simh.world, out / "fig12.png", "Hardware case: true trajectories")
    plots.estimate_vs_truth(t, x, simh.truth, out / "fig13.png", f"Hardware case: hypothesis {k} vs truth")
    plots.errors_with_bounds(t, x, P, simh.truth, out / "fig14.png", f"Hardware case: errors of hypothesis {k}, 3-sigma")
    written += [out / "fig12.png", out / "fig13.png", out / "fig14.png"]
    written.append(dropout_figure(out / "dropout-errors.png", seed))
    return sorted(written)


def dropout_figure(path, seed: int = 1) -> Path:
    """The paper case with half the ranges lost and three 10 s bursts of lost ranges and
    vehicle-1 odometry: filter and smoother errors against the truth, the bursts shaded."""
    scenario = load_scenario("paper-mhekf")
    sim = simulate(scenario.sim, seed)
    result = process(dropouts.PAPER_DROPOUTS.apply(sim.log, seed), scenario.settings, sim.truth)
    best = result.choice.best
    plots.filter_vs_smoother(result.bank.estimate("chi"), (best.t, best.x, best.P), sim.truth, path, result.spans,
                             "50 % of ranges lost, three 10 s bursts of no ranges and no vehicle-1 odometry")
    return Path(path)
