"""The fleet's Cramer-Rao bound (relloc.evaluation.bound.fleet_cramer_rao) and fleet sweeps
(relloc.studies: a sweep file with a [fleet] table, its runs, store and report)."""

from dataclasses import replace

import numpy as np

from relloc.evaluation.bound import cramer_rao, fleet_cramer_rao
from relloc.evaluation.metrics import rms_sigmas
from relloc.fleet_pipeline import process_fleet
from relloc.sim.fleet import simulate_fleet
from relloc.sim.scenario import load_scenario
from relloc.smoother.fleet import FleetProblem
from relloc.smoother.graph import Problem


def test_a_two_vehicle_fleets_bound_is_the_pairs():
    scenario = load_scenario("fleet-4")
    cfg = replace(scenario.fleet, n_vehicles=2, motion=replace(scenario.fleet.motion, duration=40.0))
    sim = simulate_fleet(cfg, 3)
    fleet = FleetProblem(sim.log, scenario.settings)
    assert fleet.names == ("2", "1")
    mine = fleet_cramer_rao(fleet, sim.truth)
    world = np.stack([sim.truth[v][:, 1:] for v in ("1", "2")], axis=1)
    pair = cramer_rao(Problem(sim.log.pair("1", "2"), scenario.settings), sim.truth["1"][:, 0], world)
    assert mine.shape == (1, *pair.shape) and np.all(np.isfinite(pair))
    # the same graph at the same truth through the same code: measured equal to the last bit
    np.testing.assert_allclose(mine[0], pair, rtol=1e-9, atol=1e-9 * np.abs(pair).max())


def test_the_fleet_bound_is_finite_and_the_smoothers_errors_are_of_its_size():
    """fleet-4 (vehicle 4 never ranged to the frame), 8 seeds: the bound is positive definite; the
    smoother's mean squared position error over the runs and vehicles against the bound's mean
    trace. A run's errors are dominated by a few slow modes (each vehicle's placement), so its RMSE
    is about |z| sigma: the mean of per-run ratios would sit near E|z| = 0.8 even for an efficient
    estimator; the ratio of the mean squares is 1 for one."""
    scenario = load_scenario("fleet-4")
    squares, bounds = [], []
    for seed in range(8):
        sim = simulate_fleet(scenario.fleet, seed)
        got = process_fleet(sim.log, scenario.settings, truth=sim.truth, workers=1)
        crb = fleet_cramer_rao(got.problem, sim.truth)
        assert crb.shape == got.result.P.shape and np.all(np.linalg.eigvalsh(crb) > 0)
        for j, name in enumerate(got.result.vehicles[1:]):
            squares.append(got.summary["vehicles"][name]["smoother_accuracy"]["position_rmse"] ** 2)
            bounds.append(rms_sigmas(crb[j])[0] ** 2)
    ratio = np.sqrt(np.mean(squares) / np.mean(bounds))
    assert 0.8 <= ratio <= 1.25, ratio  # measured 0.98
