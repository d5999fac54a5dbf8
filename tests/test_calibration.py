"""Calibration from the log (--calibrate): odometry scales, turn biases, a range bias and a time
offset estimated with the trajectories; recovered where the log was miscalibrated, kept nowhere
else but at the test's level."""

import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

from relloc import Settings
from relloc.cli import main
from relloc.evaluation.metrics import score
from relloc.filter.mhekf import run_mhekf
from relloc.fleet_pipeline import process_fleet
from relloc.io.log import ODOM, RANGE, write_log
from relloc.sim.fleet import FleetConfig, simulate_fleet
from relloc.sim.simulator import SimConfig, simulate
from relloc.smoother import calibration
from relloc.smoother.calibration import (
    _projected_columns,
    calibrate_thinned,
    chance_fall,
    estimate_calibration,
    kinds,
    residuals,
)
from relloc.smoother.graph import ESTIMATE_STEP, Problem, nominal
from relloc.smoother.solve import choose, optimise

# robots a few metres apart, ranges to 10 cm, for 200 s: where a few per cent of odometry scale matter
ROBOTS = SimConfig(duration=200.0, rate=10.0, separation=5.0, speed=0.3, speed_variation=0.1, turn_rate=0.1,
                   turn_rate_relative=0.1, sigma_v=0.02, sigma_omega=0.02, sigma_rho=0.1, headings=False)
SETTINGS = Settings(sigma_rho=0.1, sigma_v=0.02, sigma_omega=0.02, p0_sigma_xy=0.5, range_kernel="huber")
SPEED_1, TURN_BIAS_2 = 1.08, 0.004  # vehicle 1's odometry overstates its speed; vehicle 2's turn rate reads high
# the calibration that undoes them, in nominal(2)'s layout (vehicle 2 first)
UNDO = {3: 1 / SPEED_1, 2: -TURN_BIAS_2}


def miscalibrated(log):
    """The log with vehicle 1's speeds SPEED_1 times and vehicle 2's turn rates TURN_BIAS_2 more."""
    v, w = log.v.copy(), log.omega.copy()
    v[(log.kind == ODOM) & (log.vehicle == 1)] *= SPEED_1
    w[(log.kind == ODOM) & (log.vehicle == 2)] += TURN_BIAS_2
    return replace(log, v=v, omega=w)


def _calibrated_run(args) -> dict:
    """One seed: the smoother's choice at nominal, then calibrated; both scored against the truth."""
    seed, wrong = args
    sim = simulate(ROBOTS, seed)
    log = miscalibrated(sim.log) if wrong else sim.log
    problem = Problem(log, SETTINGS)
    best = choose(log, run_mhekf(log, SETTINGS), SETTINGS, problem).best
    estimate, chain, values = estimate_calibration(lambda th: Problem(log, SETTINGS, calibration=th), problem,
                                                   best.values)
    after = score(chain.grid[chain.out_index], chain.estimate(values), None, sim.truth).position_rmse
    return {"before": score(best.t, best.x, None, sim.truth).position_rmse, "after": after, "kept": estimate.kept,
            "theta": estimate.theta, "sigma": estimate.sigma, "on": estimate.on, "fall": estimate.fall}


def _runs(seeds, wrong: bool) -> list[dict]:
    with ProcessPoolExecutor(2) as pool:
        return list(pool.map(_calibrated_run, [(s, wrong) for s in seeds]))


def test_chance_fall_is_half_the_chi_square_quantile():
    for p, quantile in ((1, 6.635), (3, 11.345), (8, 20.090), (17, 33.409)):  # chi-square's 0.99 quantiles
        assert 2 * chance_fall(p) == pytest.approx(quantile, rel=0.01)


def test_residuals_give_the_graph_cost():
    sim = simulate(replace(ROBOTS, duration=60.0), 0)
    settings = SETTINGS.replace(range_kernel="none")
    problem = Problem(sim.log, settings)
    best = choose(sim.log, run_mhekf(sim.log, settings), settings, problem).best
    r, roots = residuals(problem, best.values)
    assert np.all(roots == 1.0) and 0.5 * r @ r == pytest.approx(problem.graph.error(best.values), rel=1e-9)


def _against_the_resolved_cost(settings, which, steps):
    """The miscalibrated 120 s log's optimum under `settings`: its residuals, the projected columns
    of the parameters `which`, its cost, and the cost re-solved to convergence with each parameter
    moved by + and - its step."""
    sim = simulate(replace(ROBOTS, duration=120.0), 1)
    log = miscalibrated(sim.log)
    problem = Problem(log, settings)
    values = choose(log, run_mhekf(log, settings), settings, problem).best.values
    values, _ = optimise(problem, values, 1e-12)
    theta = nominal(2)
    build = lambda th: Problem(log, settings, calibration=th)  # noqa: E731
    r0, columns = _projected_columns(build, problem, values, theta, np.array(which))
    moved_costs = []
    for i, h in zip(which, steps):
        costs = []
        for sign in (1, -1):
            moved = theta.copy()
            moved[i] += sign * h
            chain = build(moved)
            costs.append(chain.graph.error(optimise(chain, values, 1e-12)[0]))
        moved_costs.append(costs)
    return r0, columns, problem.graph.error(values), moved_costs


def test_projected_columns_are_the_optimum_costs_derivatives():
    """Each parameter's column of the projected Jacobian against finite differences of the graph's
    cost minimised over the trajectories (re-solved to convergence on either side)."""
    which = [0, 2, 3, 6, 7]  # speed scale and turn bias of vehicle 2, speed scale of 1, range bias, time offset
    steps = (1e-3, 1e-4, 1e-3, 1e-3, 1e-3)
    r0, columns, base, moved = _against_the_resolved_cost(SETTINGS.replace(range_kernel="none"), which, steps)
    for col, (i, h, costs) in enumerate(zip(which, steps, moved)):
        t = columns[:, col]
        if i == 7:  # the time offset's cost has a kink at 0, where the messages fall on the grid's
            # times (a shift either way brings in the message before or the one after): the column
            # is the secant of a step forward, so against the cost's forward difference (its
            # gradient and half the step's curvature)
            predicted, numeric = t @ r0 + 0.5 * h * t @ t, (costs[0] - base) / h
        else:
            predicted, numeric = t @ r0, (costs[0] - costs[1]) / (2 * h)
        assert predicted == pytest.approx(numeric, rel=0.02, abs=0.02), (i, predicted, numeric)


def test_projected_columns_give_the_optimum_costs_curvature_under_the_huber_kernel():
    """The normal matrix's diagonal (Gauss-Newton's curvature) against the second difference of the
    graph's cost minimised over the trajectories, with the range kernel relloc uses without settings.
    Each column was once taken from a Gauss-Newton step of the graph rebuilt with the parameter,
    which under this kernel put the range bias's curvature at 2176 where the cost's is 45: a range
    bias the log leaves loose looked determined to 2 cm (measured now: 41 against 45)."""
    which, steps = [3, 6], (5e-3, 2e-2)  # vehicle 1's speed scale, the range bias
    _, columns, base, moved = _against_the_resolved_cost(SETTINGS, which, steps)
    for col, (i, h, costs) in enumerate(zip(which, steps, moved)):
        curvature = (costs[0] + costs[1] - 2 * base) / h ** 2
        assert columns[:, col] @ columns[:, col] == pytest.approx(curvature, rel=0.15), (i, curvature)


@pytest.mark.slow
def test_a_miscalibrated_log_is_calibrated():
    """Vehicle 1's speed 8 % high and vehicle 2's turn rate 0.004 rad/s high, six seeds: each
    recovered within its standard deviations (median over the seeds under 2), kept on every seed, the
    smoother's RMSE lower on five or more and its median ratio under 0.6 (measured: 0.37)."""
    runs = _runs(range(6), True)
    assert all(r["kept"] for r in runs)
    for i, value in UNDO.items():
        z = [abs(r["theta"][i] - value) / r["sigma"][i] for r in runs]
        assert np.median(z) < 2.0, (i, z)  # measured 0.93 and 0.81
    ratio = np.array([r["after"] / r["before"] for r in runs])
    assert np.sum(ratio < 1) >= 5 and np.median(ratio) < 0.6, ratio


@pytest.mark.slow
def test_a_calibrated_log_keeps_nominal():
    """Nothing to calibrate, ten seeds: kept on at most one (the test's level is 1 %), the cost's fall
    as fitting noise makes it (its mean within three standard errors of half a chi-square's, p / 2;
    measured: kept on one, the mean fall 5.3 against 3.8)."""
    runs = _runs(range(10), False)
    assert sum(r["kept"] for r in runs) <= 1
    p = np.array([r["on"].sum() for r in runs])
    falls = np.array([r["fall"] for r in runs])
    assert abs(falls.mean() - p.mean() / 2) < 3 * np.sqrt(2 * p.mean()) / 2 / np.sqrt(len(runs)), (falls, p)
    for r in runs:
        if not r["kept"]:
            assert r["after"] == r["before"]


def test_a_log_of_one_range_determines_nothing():
    """One range leaves even the relative pose undetermined (its covariances regularised): on the
    thinned graph every parameter but two once read as determined (speed scales to 5e-5), and on
    the full graph the calibration failed (GTSAM's IndeterminantLinearSystem)."""
    from relloc.io.log import log_settings
    from relloc.pipeline import process
    from relloc.sim.scenario import load_scenario

    sim = simulate(load_scenario("paper-mhekf").sim, 1)
    first = np.flatnonzero(sim.log.kind == RANGE)[0]
    log = sim.log.select((sim.log.kind != RANGE) | (np.arange(len(sim.log.t)) == first))
    settings = log_settings(log)
    got = process(log, settings, calibrate=True)
    assert got.problem.dof < 1 and got.summary.smoother.regularised
    assert not got.summary.calibration.on.any() and not got.summary.calibration.kept
    problem = Problem(log, settings)
    best = choose(log, run_mhekf(log, settings), settings, problem).best
    estimate, chain, values = estimate_calibration(lambda th: Problem(log, settings, calibration=th), problem,
                                                   best.values)
    assert not estimate.on.any() and chain is problem and values is best.values
    assert estimate.line() == "calibration: nothing determined by the log (left nominal)"


def test_a_parameter_the_log_stops_determining_returns_to_nominal(monkeypatch):
    """A parameter determined in the first round whose column vanishes in a later one (the log no
    longer determines it at the new optimum) goes back to nominal and off, the graph re-solved
    without it; the rest go on and are kept. Where none is left, all are nominal and none kept."""
    sim = simulate(replace(ROBOTS, duration=120.0), 2)
    log = miscalibrated(sim.log)
    problem = Problem(log, SETTINGS)
    best = choose(log, run_mhekf(log, SETTINGS), SETTINGS, problem).best
    offset = kinds(2).index("time_offset")
    real, calls = calibration._projected_columns, []

    def vanishing(build, chain, values, theta, free):
        r0, columns = real(build, chain, values, theta, free)
        calls.append(list(free))
        if len(calls) > 1 and offset in free:
            columns[:, list(free).index(offset)] = 0.0
        return r0, columns

    monkeypatch.setattr(calibration, "_projected_columns", vanishing)
    estimate, chain, values = estimate_calibration(lambda th: Problem(log, SETTINGS, calibration=th), problem,
                                                   best.values)
    assert offset in calls[0] and offset in calls[1] and all(offset not in free for free in calls[2:])
    assert not estimate.on[offset] and estimate.theta[offset] == 0.0 and chain.calibration[offset] == 0.0
    assert estimate.sigma[offset] == pytest.approx(calibration.PRIOR["time_offset"])  # the prior alone
    assert estimate.kept and estimate.on[3] and abs(estimate.theta[3] - UNDO[3]) < 3 * estimate.sigma[3]
    assert len(estimate.costs) == len(estimate.seconds) + 1
    assert chain.graph.error(values) == pytest.approx(estimate.costs[-1])

    def all_vanishing(build, chain, values, theta, free):  # from the second round none determined
        r0, columns = real(build, chain, values, theta, free)
        calls.append(list(free))
        return r0, columns * (len(calls) == 1)

    calls.clear()
    monkeypatch.setattr(calibration, "_projected_columns", all_vanishing)
    estimate, chain, _ = estimate_calibration(lambda th: Problem(log, SETTINGS, calibration=th), problem,
                                              best.values)
    assert len(calls) == 2 and not estimate.kept and not estimate.on.any() and chain is problem
    assert np.array_equal(estimate.theta, nominal(2))


def test_the_calibration_on_the_thinned_grid_is_the_full_grids():
    """A range a second (as MR.CLAM's, sparser than the 10 Hz odometry): the calibration estimated on
    the grid thinned to ESTIMATE_STEP, then the full graph solved with it, gives the full grid's
    estimate (measured: the same parameters on and kept, theta within 0.001 of its sigmas; 2.0 s
    against 4.9 s) and its optimum."""
    sim = simulate(ROBOTS, 0)
    log = miscalibrated(sim.log)
    log = log.select((log.kind != RANGE) | (np.round(log.t * 10).astype(int) % 10 == 0))
    problem = Problem(log, SETTINGS)
    best = choose(log, run_mhekf(log, SETTINGS), SETTINGS, problem).best
    full, full_chain, full_values = estimate_calibration(lambda th: Problem(log, SETTINGS, calibration=th), problem,
                                                         best.values)
    steps = []

    def build(theta, step):
        steps.append(step)
        return Problem(log, SETTINGS, calibration=theta, grid_step=step)

    thin, chain, values = calibrate_thinned(build, problem, best.values)
    assert set(steps) == {ESTIMATE_STEP, 0.0} and steps[-1] == 0.0  # rounds on the thinned grid, then the full
    assert full.kept and thin.kept and np.array_equal(full.on, thin.on)
    assert np.all(np.abs(thin.theta - full.theta) < 0.05 * full.sigma), (thin.theta, full.theta)
    assert np.array_equal(chain.grid, problem.grid) and np.array_equal(chain.calibration, thin.theta)
    assert chain.graph.error(values) == pytest.approx(full_chain.graph.error(full_values), rel=1e-4)


def test_process_calibrates_without_settings_and_says_so(tmp_path, capsys):
    """relloc process: calibration on without --settings, off with them unless --calibrate; its
    estimate in summary.json and a line."""
    sim = simulate(replace(ROBOTS, duration=120.0), 2)
    write_log(miscalibrated(sim.log), tmp_path / "log.csv")
    (tmp_path / "s.toml").write_text("[estimator]\nsigma_rho = 0.1\nsigma_v = 0.02\nsigma_omega = 0.02\n"
                                     "p0_sigma_xy = 0.5\nrange_kernel = \"huber\"\n")
    for options, on in (([], True), (["--settings", str(tmp_path / "s.toml")], False),
                        (["--settings", str(tmp_path / "s.toml"), "--calibrate"], True), (["--no-calibrate"], False)):
        capsys.readouterr()
        assert main(["process", str(tmp_path / "log.csv"), "--out", str(tmp_path / "out"), "--no-progress",
                     *options]) == 0
        s = json.loads((tmp_path / "out" / "summary.json").read_text())
        out = capsys.readouterr().out
        assert ("calibration" in s) == on and ("calibration:" in out) == on, options
        if on:
            c = s["calibration"]
            assert c["kept"] and c["cost_fall"] > c["needed"] > 0 and s["seconds"]["calibration"] > 0
            assert set(c["vehicles"]) == {"1", "2"} and set(c["vehicles"]["1"]) == {"speed_scale", "turn_scale",
                                                                                   "turn_bias"}
            speed = c["vehicles"]["1"]["speed_scale"]
            assert speed["on"] and abs(speed["value"] - 1 / SPEED_1) < 3 * speed["sigma"], speed
            assert {"range_bias", "time_offset"} <= set(c) and "calibration: " in out and "kept" in out


@pytest.mark.slow
def test_a_fleets_miscalibrated_vehicle_is_calibrated():
    """Three robots, vehicle 2's odometry speed 8 % high: the fleet graph's calibration finds its
    scale within three standard deviations, the others' within three of nominal, and every vehicle's
    RMSE falls (measured: 0.35 and 1.26 m to 0.09 and 0.27 m; its scale 0.923 +- 0.005)."""
    sim = simulate_fleet(FleetConfig(motion=ROBOTS, n_vehicles=3, spacing=5.0), 1)
    log = sim.log
    v = log.v.copy()
    v[(log.kind == ODOM) & (log.vehicle == log.vehicles.index("2"))] *= SPEED_1
    log = replace(log, v=v)
    runs = [process_fleet(log, SETTINGS, truth=sim.truth, workers=1, calibrate=c) for c in (False, True)]
    c = runs[1].calibration
    assert c.kept and runs[1].summary["calibration"]["kept"]
    for j, name in enumerate(c.names):
        want = 1 / SPEED_1 if name == "2" else 1.0
        assert abs(c.theta[3 * j] - want) < 3 * c.sigma[3 * j], (name, c.theta[3 * j], c.sigma[3 * j])
    rmse = [[r.summary["vehicles"][n]["smoother_accuracy"]["position_rmse"] for n in r.result.vehicles[1:]]
            for r in runs]
    assert np.all(np.array(rmse[1]) < np.array(rmse[0])), rmse
