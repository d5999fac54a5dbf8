"""The fleet smoother (relloc.smoother.fleet) and relloc process of a fleet log: the pair's answer
through the fleet path, the joint marginals, the search's basin and consistency over simulated fleets."""

import itertools
import json
import math
import warnings
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from dense import dense_joint

from relloc.evaluation.agreement import agreement
from relloc.evaluation.basin import fleet_truth_optimum, same_fleet_basin
from relloc.evaluation.metrics import chi2_quantile, nees_band, share_interval
from relloc.fleet_pipeline import process_fleet
from relloc.io.fleet import read_fleet_log, read_world_truth, write_fleet_log, write_world_truth
from relloc.io.log import RANGE, read_estimates, write_log
from relloc.pipeline import process
from relloc.settings import Settings
from relloc.sim.fleet import simulate_fleet
from relloc.sim.scenario import load_scenario
from relloc.sim.simulator import SimConfig, simulate
from relloc.smoother.fleet import FleetProblem
from relloc.smoother.marginals import ChainMarginals
from relloc.smoother.solve import cost_limit, optimise


def test_a_pair_log_through_the_fleet_path_gives_the_pair_answer(tmp_path):
    sim = simulate(seed=1)
    write_log(sim.log, tmp_path / "log.csv")
    fleet = read_fleet_log(tmp_path / "log.csv")
    assert fleet.frame() == "2"  # vehicles 1 and 2 alone: a pair's frame
    pair = process(sim.log, Settings())
    mine = process_fleet(fleet, Settings())
    best = pair.choice.best
    assert mine.result.vehicles == ("2", "1")
    np.testing.assert_array_equal(mine.result.t, best.t)
    # the same optimum, reached by another path of Levenberg-Marquardt steps: equal to its stopping
    # tolerance (a relative decrease of the cost of 1e-5): the cost to 1e-6, every pose within a
    # thousandth of its standard deviation, the covariances within 0.1 %
    assert mine.result.cost == pytest.approx(best.cost, rel=1e-6)
    sigma = np.sqrt(np.diagonal(best.P, axis1=1, axis2=2))
    assert np.all(np.abs(mine.result.x[0] - best.x) <= 1e-3 * sigma)
    np.testing.assert_allclose(mine.result.P[0], best.P, rtol=1e-3, atol=1e-3 * np.abs(best.P).max())
    t, x, P = pair.bank.estimate("chi")
    np.testing.assert_array_equal(mine.filters["1"][1], x)
    np.testing.assert_array_equal(mine.filters["1"][2], P)
    assert mine.result.ambiguous == (pair.choice.ambiguous,) == (False,) and mine.result.regularised == (False,)
    assert mine.summary["vehicles"]["1"]["ambiguous"] is False


def test_auto_noise_recovers_a_fleets_range_sigma(tmp_path, capsys):
    """relloc process --auto-noise of a fleet log: sigma_rho from the fleet graph's residuals, from a
    wrong start, as for a pair (tests/test_noise.py), in summary.json and the printed line; on by
    default without --settings, off by default with them."""
    from relloc.cli import main

    sim = _fleet_case(n=3, duration=40.0, seed=2)
    write_fleet_log(sim.log, tmp_path / "log.csv")
    (tmp_path / "s.toml").write_text("[estimator]\nsigma_rho = 3.0\nsigma_v = 0.1\nsigma_omega = 0.01\n")
    for options in (["--settings", str(tmp_path / "s.toml"), "--auto-noise"], []):
        assert main(["process", str(tmp_path / "log.csv"), *options, "--out", str(tmp_path / "out")]) == 0
        s = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert abs(s["auto_noise"]["sigma_rho"] - 1.0) < 0.1, s["auto_noise"]  # simulated with sigma_rho = 1 m
        assert s["settings"]["sigma_rho"] == s["auto_noise"]["sigma_rho"] and s["seconds"]["auto_noise"] > 0
        out = capsys.readouterr().out
        assert "auto-noise: sigma_rho" in out and ("settings: none given" in out) == (not options)
    assert main(["process", str(tmp_path / "log.csv"), "--settings", str(tmp_path / "s.toml"),
                 "--out", str(tmp_path / "out")]) == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert "auto_noise" not in s and s["settings"]["sigma_rho"] == 3.0


def test_a_vehicle_the_ranges_leave_undetermined_is_regularised_and_flagged_as_the_pair(tmp_path):
    """The pair's equal circles (tests/test_smoother.py) through the fleet path: QR's finite but
    meaningless covariance is not taken; vehicle 1 gets the pair's regularised covariance and flags."""
    cfg = SimConfig(kind="circles", duration=20.0, rate=10.0, separation=10.0, speed=1.0, radius1=5.0,
                    radius2=5.0, sigma_v=0.01, sigma_omega=0.001, sigma_rho=0.05)
    sim = simulate(cfg, seed=0)
    settings = Settings(n_eta=12, p0_sigma_xy=1.0, sigma_rho=0.05, sigma_v=0.01, sigma_omega=0.001)
    write_log(sim.log, tmp_path / "log.csv")
    got = process_fleet(read_fleet_log(tmp_path / "log.csv"), settings).result
    pair = process(sim.log, settings).choice
    assert got.regularised == (True,) and got.ambiguous == (True,) and pair.best.regularised
    sigma = math.sqrt(got.P[0, -1, 0, 0] + got.P[0, -1, 1, 1])
    assert sigma > 5.0 and math.hypot(*(got.x[0, -1, :2] - sim.truth.x[-1, :2])) < 3.0 * sigma
    assert sigma == pytest.approx(math.sqrt(pair.best.P[-1, 0, 0] + pair.best.P[-1, 1, 1]), rel=1e-3)


def test_beside_an_undetermined_vehicle_the_others_keep_their_covariances_and_the_bound_no_nan(tmp_path):
    """The equal circles' vehicles 1 and 2 and a vehicle 3 on a wavy path ranging to 2 (a review's
    case): 1 regularised and flagged, 3 neither, its covariance symmetric positive definite; the
    bound of the singular graph at the truth, which QR still answers, is a covariance or inf at
    every row, never NaN or negative."""
    import csv

    from relloc.evaluation.bound import fleet_cramer_rao

    cfg = SimConfig(kind="circles", duration=20.0, rate=10.0, separation=10.0, speed=1.0, radius1=5.0,
                    radius2=5.0, sigma_v=0.01, sigma_omega=0.001, sigma_rho=0.05)
    sim = simulate(cfg, seed=0)
    write_log(sim.log, tmp_path / "pair.csv")
    rows = list(csv.DictReader(open(tmp_path / "pair.csv")))
    t, w2, rng = sim.t, sim.world[:, 1], np.random.default_rng(5)
    omega = 0.3 * np.sin(0.5 * t)
    psi = np.concatenate([[0.0], np.cumsum(omega[:-1] * np.diff(t))]) + 0.5
    step = np.column_stack([np.cos(psi), np.sin(psi)])[:-1] * np.diff(t)[:, None]
    xy = w2[0, :2] + [8.0, 0.0] + np.concatenate([[[0.0, 0.0]], np.cumsum(step, axis=0)])
    for r in rows:  # the pair's ranges: between 1 and 2
        r["vehicle"], r["peer"] = ("1", "2") if r["type"] == "range" else (r["vehicle"], "")
    for k, tk in enumerate(t):
        rows.append({"t": repr(float(tk)), "type": "odom", "vehicle": "3", "v": "1.0", "omega": repr(float(omega[k]))})
        if k % 2 == 0:
            d = math.hypot(*(xy[k] - w2[k, :2])) + rng.normal(0, 0.05)
            rows.append({"t": repr(float(tk)), "type": "range", "vehicle": "3", "peer": "2", "range": repr(d)})
    rows.sort(key=lambda r: float(r["t"]))
    with open(tmp_path / "fleet.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) + ["peer"] * ("peer" not in rows[0]))
        writer.writeheader()
        writer.writerows({k: r.get(k, "") for k in writer.fieldnames} for r in rows)
    settings = Settings(n_eta=12, p0_sigma_xy=1.0, sigma_rho=0.05, sigma_v=0.01, sigma_omega=0.001)
    got = process_fleet(read_fleet_log(tmp_path / "fleet.csv"), settings, frame="2")
    r = got.result
    assert r.vehicles == ("2", "1", "3") and r.regularised == (True, False) and r.ambiguous == (True, False)
    P3 = r.P[1]
    assert np.abs(P3 - np.swapaxes(P3, -1, -2)).max() < 1e-12 and np.linalg.eigvalsh(P3).min() > 0
    assert math.sqrt(P3[-1, 0, 0] + P3[-1, 1, 1]) < 0.2  # measured 0.064 m
    truth = {"1": np.column_stack([t, sim.world[:, 0]]), "2": np.column_stack([t, w2]),
             "3": np.column_stack([t, xy, psi])}
    crb = fleet_cramer_rao(got.problem, truth)
    assert not np.isnan(crb).any()
    rows_finite = np.isfinite(crb).all(axis=(-2, -1))
    assert np.all(np.linalg.eigvalsh(crb[rows_finite])[:, 0] > 0)


def test_a_vehicle_is_ambiguous_where_its_other_placement_fits_about_as_well():
    """The rule of fleet.ambiguous on placements as the search records them: a runner-up within
    ambiguity_cost that ends over 1 m and 3 sigma away puts in doubt every vehicle whose path to
    the frame in the search's tree runs through that placement."""
    from relloc.smoother.fleet import FleetResult, ambiguous

    def result(vehicles, placements, sigma=0.1):
        k = 4
        return FleetResult(np.arange(k, dtype=float), vehicles, np.zeros((2, k, 3)),
                           np.tile(np.diag([sigma**2, sigma**2, 0.01]), (2, k, 1, 1)), 0.0, 0, {}, tuple(placements))

    def placed(vehicle, anchor, cost=100.0, runner_up=None, distance=None):
        return {"vehicle": vehicle, "anchor": anchor, "hypothesis": 0, "cost": cost, "tried": 3,
                "runner_up_cost": runner_up, "runner_up_distance": distance}

    root = placed("2", None)
    settings = Settings()  # ambiguity_cost 3
    close = [root, placed("1", "2", 100.0, 101.0, 5.0), placed("3", "2", 120.0, 130.0, 5.0)]
    assert ambiguous(result(("2", "1", "3"), close), settings) == (True, False)
    assert ambiguous(result(("2", "1", "3"), close, sigma=3.0), settings) == (False, False)  # within 3 sigma
    same_place = [root, placed("1", "2", 100.0, 100.5, 0.5), placed("3", "1", 120.0, None, None)]
    assert ambiguous(result(("2", "1", "3"), same_place), settings) == (False, False)
    frame_late = [placed("2", None), placed("3", "2", 50.0, 80.0, 9.0), placed("1", "2", 100.0, 101.0, 5.0)]
    assert ambiguous(result(("1", "2", "3"), frame_late), settings) == (True, True)
    # placed through an ambiguous vehicle (a review's cases): a chain 1-2-3 from the frame 1, 2 in
    # doubt: 3 too; grown from 3, 2 in doubt against 3, the frame 1 placed uniquely against 2: 2's
    # pose in the frame is not in doubt, 3's is
    through = [placed("1", None), placed("2", "1", 100.0, 100.5, 50.0), placed("3", "2", 120.0, None, None)]
    assert ambiguous(result(("1", "2", "3"), through), settings) == (True, True)
    from_three = [placed("3", None), placed("2", "3", 100.0, 100.5, 50.0), placed("1", "2", 120.0, None, None)]
    assert ambiguous(result(("1", "2", "3"), from_three), settings) == (False, True)
    # a heading undetermined somewhere (its sigma above a uniform angle's): that vehicle alone
    lost = result(("2", "1", "3"), same_place)
    lost.P[1, 2, 2, 2] = 2.0**2
    assert ambiguous(lost, settings) == (False, True)


def _fleet_case(n=3, duration=30.0, seed=0, spacing=100.0):
    cfg = load_scenario("fleet-4").fleet
    return simulate_fleet(type(cfg)(**{**cfg.__dict__, "n_vehicles": n, "radius": np.inf, "unseen_mean": 0.0,
                                       "spacing": spacing,
                                       "motion": type(cfg.motion)(**{**cfg.motion.__dict__, "duration": duration})}),
                          seed)


def test_a_fleet_by_the_likelihood_rule_offers_the_search_its_candidates():
    """process_fleet(rule=...), as relloc process --rule: the pairs' candidates and the filters'
    hypotheses by that rule (seed 0: pair 2-1's chi-count winner is 11, the likelihood's 8)."""
    from relloc.fleet_pipeline import pairwise_banks

    sim = _fleet_case(n=3, duration=30.0, seed=0)
    settings = load_scenario("fleet-4").settings
    banks = pairwise_banks(sim.log, settings, "1", workers=1)
    assert banks["2", "1"].winner("chi") != banks["2", "1"].winner("likelihood")
    got = process_fleet(sim.log, settings, frame="1", rule="likelihood", workers=1).summary
    assert got["rule"] == "likelihood"
    top = {k: bank.candidates(settings.top_k, "likelihood", settings.candidate_spacing) for k, bank in banks.items()}
    for pair in got["pairs"]:
        assert pair["candidates"] == top[pair["one"], pair["two"]]
    # the search placed each newcomer by its pair's likelihood candidates (a review's: the test above
    # reads the summary's own list); pair 2-1's are 8, 9, 6, the chi-count's 11, 12, 17
    placed = [p for p in got["smoother"]["placements"] if p["anchor"] is not None]
    for p in placed:
        key = (p["vehicle"], p["anchor"]) if (p["vehicle"], p["anchor"]) in top else (p["anchor"], p["vehicle"])
        assert p["hypothesis"] in top[key], p
    assert ("1", "2", 8) in [(p["vehicle"], p["anchor"], p["hypothesis"]) for p in placed]  # by the chi-count: 11
    assert {n: v["filter_hypothesis"] for n, v in got["vehicles"].items()} == {
        n: banks[n, "1"].winner("likelihood") for n in ("2", "3")}


@pytest.mark.parametrize("bad, scale, bias, seed, n, duration", [
    ("3", 1.3, 0.02, 0, 4, 30.0), pytest.param("1", 1.1, 0.01, 1, 5, 60.0, marks=pytest.mark.slow)])
def test_a_fleet_that_does_not_fit_names_the_vehicle_without_which_the_others_fit(bad, scale, bias, seed, n, duration):
    """One vehicle's odometry long and turning off (the second case the frame's): the fleet costs
    more than its noise model allows, and only the graph without that vehicle fits. The cost of
    its own factors would not have named it (the frame's 812.8 against 819.7 on vehicle 5)."""
    from relloc.io.log import ODOM

    sim = _fleet_case(n=n, duration=duration, seed=seed)
    log = sim.log
    mine = (log.kind == ODOM) & (log.vehicle == log.vehicles.index(bad))
    wrong = replace(log, v=np.where(mine, log.v * scale, log.v), omega=np.where(mine, log.omega + bias, log.omega))
    settings = load_scenario("fleet-4").settings
    with pytest.warns(UserWarning, match=rf"without vehicle {bad} the others fit \("):
        got = process_fleet(wrong, settings, frame="1", workers=1)
    smoother = got.summary["smoother"]
    assert smoother["fit"]["fits"] is False
    without = {w["vehicle"]: w for w in smoother["without_each"]}
    assert sorted(without) == sorted(log.vehicles)
    assert [name for name, w in without.items() if w["fits"]] == [bad]
    assert all(w["cost"] > w["limit"] for name, w in without.items() if name != bad)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same fleet as simulated fits: nothing solved again, no warning
        fine = process_fleet(log, settings, frame="1", workers=1).summary["smoother"]
    assert fine["fit"]["fits"] and fine["without_each"] == []


def test_without_a_vehicle_that_holds_the_rest_together_the_rest_is_not_scored(capsys, monkeypatch):
    """A review's find: without vehicle 2, through which alone the frame ranges to 3 and 4, GTSAM's
    damped LM solved the loose rest all the same and its dof counted 3 and 4 as held (53, not 55):
    the rest is split (cost and fits None). Without 3 or 4 it is whole, its dof the graph's own."""
    from types import SimpleNamespace

    import relloc.smoother.fleet as fleet_module
    from relloc.smoother.fleet import WithoutOne, without_each

    sim = _fleet_case(n=4, duration=30.0, seed=0)
    log = sim.log
    codes = [log.vehicles.index(v) for v in ("1", "2", "3", "4")]
    r = log.kind == RANGE
    to_frame = r & ((log.vehicle == codes[0]) | (log.peer == codes[0]))
    others = (log.vehicle == codes[1]) | (log.peer == codes[1])
    star = log.select(~(to_frame & ~others))  # vehicle 1 ranges to 2 alone
    got = process_fleet(star, load_scenario("fleet-4").settings, frame="1", workers=1)
    problem, values = got.problem, got.result.values
    links = problem.links()
    assert links[0, 2] == links[0, 3] == 0 and links[0, 1] > 0
    member = {name: j for j, name in enumerate(problem.names)}
    assert WithoutOne(problem, values).solved(member["2"])[::2] == (None, True)
    for name in ("3", "4"):
        cost, dof, split = WithoutOne(problem, values).solved(member[name])
        assert not split
        kept = [j for j in range(4) if j != member[name]]
        assert cost is not None and dof == problem.dof_of(kept)
        among = np.isin(problem.range_ends, kept).all(axis=1)
        assert dof == int(among.sum()) + (3 - 1) - 3 * 2  # three with heading rows: two differences
    rows = {w["vehicle"]: w for w in without_each(problem, values, workers=1, progress=True)}
    assert rows["2"]["cost"] is None and rows["2"]["fits"] is None and rows["2"]["split"] and rows["3"]["fits"] is True
    err = capsys.readouterr().err
    assert "without each vehicle:   0%" in err and "| 0/4 " in err, err  # the bar, of the four vehicles
    bars = []  # the bar without_each makes, moved on by each vehicle's result (a review's: 0/4 alone could not fail)

    class Bar(SimpleNamespace):
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def update(self, n=1):
            self.n += n

    def made(total, unit, desc, progress, **options):
        bars.append(Bar(total=total, n=0, desc=desc))
        return bars[-1]

    monkeypatch.setattr(fleet_module, "progress_bar", made)
    without_each(problem, values, workers=1)
    assert [(b.desc, b.total, b.n) for b in bars] == [("without each vehicle", 4, 4)]


def test_the_heading_priors_dof_counts_the_vehicles_with_heading_rows():
    """Priors on every two of the h vehicles with heading rows hold h - 1 differences; a vehicle
    without rows adds none, and one alone with rows none at all."""
    from relloc.io.log import HEADING

    sim = _fleet_case(n=4, duration=20.0, seed=0)
    log, settings = sim.log, load_scenario("fleet-4").settings
    ranges = int(np.count_nonzero(log.kind == RANGE))
    for without, headed in (((), 4), (("4",), 3), (("3", "4"), 2), (("2", "3", "4"), 1)):
        codes = [log.vehicles.index(v) for v in without]
        kept = log.select(~((log.kind == HEADING) & np.isin(log.vehicle, codes)))
        problem = FleetProblem(kept, settings, frame="1")
        assert len(problem.headed) == (headed if headed >= 2 else 0)
        priors = sum(isinstance(f, gtsam.BetweenFactorPose2) and f.measured().x() == 0.0 == f.measured().y()
                     for f in problem.steps[int(problem.range_k[0])])
        assert priors == math.comb(headed, 2)
        assert problem.dof == ranges + max(headed - 1, 0) - 3 * 3


def test_without_a_vehicle_the_rests_cost_is_that_of_its_own_fleet_log():
    """Without a vehicle with heading rows, the rest's heading priors hold its own h - 1 vehicles'
    variance (a review's find: they kept the whole fleet's, under-weighted by (h - 1)/h; without
    vehicle 2 of four 77.25 against 77.32); its cost and dof are those of the log without it."""
    from relloc.io.fleet import FleetLog
    from relloc.smoother.fleet import WithoutOne
    from relloc.smoother.solve import levenberg_marquardt

    sim = _fleet_case(n=4, duration=30.0, seed=0)
    log, settings = sim.log, load_scenario("fleet-4").settings
    got = process_fleet(log, settings, frame="1", workers=1)
    problem, values = got.problem, got.result.values
    assert len(problem.headed) == 4 and len(problem.heading_priors) == 6
    member = {name: j for j, name in enumerate(problem.names)}
    for name in ("2", "4"):
        cost, dof, split = WithoutOne(problem, values).solved(member[name])
        code = log.vehicles.index(name)
        r = log.select((log.vehicle != code) & ~((log.kind == RANGE) & (log.peer == code)))
        rest = FleetLog.from_rows([v for v in log.vehicles if v != name], r.t, r.kind,
                                  [log.vehicles[i] for i in r.vehicle], [log.vehicles[i] for i in r.peer],
                                  r.v, r.omega, r.range, r.psi)
        own = FleetProblem(rest, settings, frame="1")
        start = gtsam.Values()
        for j, other in enumerate(own.names):
            for k, t in enumerate(own.grid):
                start.insert(own.key(j, k), values.atPose2(problem.key(member[other], problem.index[t])))
        optimum, _ = levenberg_marquardt(own.graph, start, own.ordering)
        assert not split and dof == own.dof
        assert cost == pytest.approx(own.graph.error(optimum), rel=1e-6)


def test_the_fit_warning_names_what_was_and_was_not_checked():
    """_suspects on rows as without_each gives them (a review's cases): "any one vehicle" only where
    every vehicle was scored; one scored is not called the nearest of one; a vehicle whose rest
    falls apart, or whose solve failed, named as not checked, beside a fit too."""
    from relloc.fleet_pipeline import _suspects

    def row(v, cost=None, limit=None, fits=None, split=False):
        return {"vehicle": v, "cost": cost, "limit": limit, "fits": fits, "split": split}

    bad = [row("1", 300.0, 200.0, False), row("2", 250.0, 200.0, False), row("3", 400.0, 200.0, False)]
    assert _suspects(bad) == ("; without any one vehicle the others do not fit either (the nearest: without "
                              "vehicle 2, 250.0 against 200.0)")
    loose = [row("1", 300.0, 200.0, False), row("2", 90.0, None, None), row("3", split=True)]
    assert _suspects(loose) == ("; without vehicle 1 the others do not fit either (300.0 against 200.0); without "
                                "vehicle 3 the others are not held together by ranges, so it is not checked")
    found = [row("1", 150.0, 200.0, True), row("2", split=True), row("3", split=True), row("4"),
             row("5", 1.0, 2.0, False)]
    assert _suspects(found) == ("; without vehicle 1 the others fit (150.0 against 200.0): suspect its odometry or "
                                "the ranges to it; without vehicle 2 or 3 the others are not held together by ranges, "
                                "so they are not checked; without vehicle 4 the others could not be solved, so it is "
                                "not checked")
    assert _suspects(()) == "" and _suspects([row("1", 90.0, None, None)]) == ""


def test_in_a_chain_the_vehicles_that_hold_it_together_are_named_as_not_checked():
    """A review's find: fleet-4 is a chain (1-2-3-4): without 2 or 3 the rest falls apart, so only
    the ends can be scored, and with vehicle 2's odometry wrong the warning said "without any one
    vehicle the others do not fit either", as if 2 had been cleared. It names 2 and 3 as not checked."""
    from relloc.io.log import ODOM

    cfg = load_scenario("fleet-4").fleet
    sim = simulate_fleet(replace(cfg, motion=replace(cfg.motion, duration=60.0)), 0)
    log = sim.log
    mine = (log.kind == ODOM) & (log.vehicle == log.vehicles.index("2"))
    wrong = replace(log, v=np.where(mine, log.v * 1.3, log.v), omega=np.where(mine, log.omega + 0.02, log.omega))
    with pytest.warns(UserWarning, match=r"without vehicle 1 or 4 the others do not fit either \(the nearest: "
                      r"without vehicle 1, .*\); without vehicle 2 or 3 the others are not held together by "
                      r"ranges, so they are not checked$"):
        got = process_fleet(wrong, load_scenario("fleet-4").settings, frame="1", workers=1)
    rows = {w["vehicle"]: w for w in got.summary["smoother"]["without_each"]}
    assert all(rows[v]["cost"] is None and rows[v]["limit"] is None and rows[v]["fits"] is None for v in "23")
    assert all(rows[v]["fits"] is False and rows[v]["cost"] > rows[v]["limit"] for v in "14")


def test_a_fleets_late_messages_change_its_filters_and_not_its_smoothed_answer():
    """A review's find: an arrival column alone changed the pairwise MHEKFs' candidates and sent a
    vehicle to another basin (163 m off, against 25 m on time). The search starts from the MHEKFs
    on the log in time order (FleetProcessed.starts); filter.csv's filters meet messages as received."""
    sim = _fleet_case(n=3, duration=30.0, seed=0)
    rng = np.random.default_rng(5)
    arrival = sim.log.t + np.where(rng.random(len(sim.log.t)) < 0.3, rng.exponential(2.0, len(sim.log.t)), 0.0)
    arrival[np.argmax(sim.log.kind == RANGE)] = sim.log.t[np.argmax(sim.log.kind == RANGE)]  # the first on time
    late = replace(sim.log, arrival=arrival)
    settings = load_scenario("fleet-4").settings
    a, b = (process_fleet(log, settings, frame="1", workers=1) for log in (late, sim.log))
    assert all(not np.array_equal(a.banks[k].x, a.starts[k].x) for k in a.banks) and b.starts is b.banks
    np.testing.assert_array_equal(a.result.x, b.result.x)
    assert a.summary["pairs"] == b.summary["pairs"]
    assert not np.array_equal(a.filters["2"][1], b.filters["2"][1])

def test_the_search_ranks_placements_on_forked_workers_as_here():
    """A large fleet's search ranks each newcomer's placements and polishes the best two on forked
    workers (FORK_POSES): the same placements, costs and start, pose for pose, as here."""
    from relloc.fleet_pipeline import _candidates, pairwise_banks
    from relloc.smoother.fleet import search

    sim = _fleet_case(n=5, duration=40.0, seed=1)
    settings = load_scenario("fleet-4").settings
    problem = FleetProblem(sim.log, settings, "1")
    candidates = _candidates(pairwise_banks(sim.log, settings, "1", workers=1), settings)
    here, forked = (search(problem, candidates, workers=w) for w in (1, 2))
    assert [p["tried"] for p in here[1]] == [0, 3, 6, 9, 12]
    assert here[1] == forked[1] and here[2] == forked[2]
    assert np.array_equal(gtsam.utilities.extractPose2(here[0]), gtsam.utilities.extractPose2(forked[0]))


def test_a_fleet_forks_workers_from_fork_poses_and_only_where_it_can(monkeypatch):
    """A core each from FORK_POSES poses, one below; as asked where asked; one where processes
    cannot be forked (Windows), asked or not."""
    import relloc.smoother.fleet as fleet

    problem = FleetProblem(_fleet_case(n=3, duration=20.0, seed=0).log, load_scenario("fleet-4").settings, "1")
    poses = problem.layout.m * len(problem.grid)
    monkeypatch.setattr(fleet, "default_workers", lambda: 2)
    monkeypatch.setattr(fleet, "FORK_POSES", poses + 1)
    assert fleet.fleet_workers(problem) == 1 and fleet.fleet_workers(problem, 2) == 2
    monkeypatch.setattr(fleet, "FORK_POSES", poses)
    assert fleet.fleet_workers(problem) == 2 and fleet.fleet_workers(problem, 1) == 1
    monkeypatch.setattr(fleet.multiprocessing, "get_all_start_methods", lambda: ["spawn"])
    assert fleet.fleet_workers(problem) == 1 and fleet.fleet_workers(problem, 2) == 1


def test_a_newcomer_is_placed_through_the_four_vehicles_in_it_ranges_to_most(monkeypatch):
    """From the sixth vehicle on a newcomer's placements are through the ANCHORS (four) vehicles in
    with the most ranges to it, not all (here not the first four in, for some newcomer), and on
    this fleet the search ends where it does through every one; through the next ones where none
    of those placements can be solved; fewer than one is refused."""
    import relloc.smoother.fleet as fleet
    from relloc.fleet_pipeline import _candidates, pairwise_banks

    sim = _fleet_case(n=7, duration=30.0, seed=3)
    settings = load_scenario("fleet-4").settings
    problem = FleetProblem(sim.log, settings, "1")
    candidates = _candidates(pairwise_banks(sim.log, settings, "1", workers=1), settings)
    tried, init = [], fleet.Ranking.__init__

    def recorded(self, problem, values, part, newcomer, inside, jobs):
        tried.append((newcomer, list(inside), {anchor for anchor, _ in jobs}))
        init(self, problem, values, part, newcomer, inside, jobs)

    monkeypatch.setattr(fleet.Ranking, "__init__", recorded)
    capped = fleet.search(problem, candidates, workers=1)
    monkeypatch.undo()
    every = fleet.search(problem, candidates, workers=1, anchors=6)
    assert [p["tried"] for p in capped[1]] == [0, 3, 6, 9, 12, 12, 12]
    assert [p["tried"] for p in every[1]] == [0, 3, 6, 9, 12, 15, 18]
    links, not_first = problem.links(), 0
    for newcomer, inside, anchors in tried:
        most = set(sorted(inside, key=lambda j: -links[newcomer, j])[:fleet.ANCHORS])  # every pair ranges here
        assert anchors == most
        not_first += most != set(inside[:fleet.ANCHORS])
    assert not_first >= 1
    assert [q["vehicle"] for q in capped[1]] == [q["vehicle"] for q in every[1]]
    assert abs(problem.graph.error(capped[0]) - problem.graph.error(every[0])) < 1e-3
    with pytest.raises(ValueError, match="at least one vehicle"):
        fleet.search(problem, candidates, workers=1, anchors=0)
    # where none of the last newcomer's placements through those four can be solved: through the other two
    last, four = tried[-1][0], tried[-1][2]
    ranked = fleet.Ranking.ranked
    monkeypatch.setattr(fleet.Ranking, "ranked",
                        lambda self, i: None if self.newcomer == last and self.jobs[i][0] in four else ranked(self, i))
    fallen = fleet.search(problem, candidates, workers=1)
    assert fallen[1][:-1] == capped[1][:-1]
    assert fallen[1][-1]["tried"] == 18 and problem.names.index(fallen[1][-1]["anchor"]) not in four


def test_a_placements_ranking_cost_is_the_grown_graphs_cost_of_it_solved_alone():
    """Ranking costs a placement by the factors on the newcomer and the rest counted once: the grown
    graph's cost of the placement solved alone (Alone.solve, every pose written), the same
    iterations; grown from a member other than the frame, the frame among the newcomers, and a
    newcomer whose last range to those in comes before theirs (dead-reckoned after it)."""
    from relloc.fleet_pipeline import _candidates, pairwise_banks
    from relloc.smoother.fleet import Alone, Ranking, _relative_start
    from relloc.smoother.graph import Part

    sim = _fleet_case(n=4, duration=30.0, seed=2)
    four = sim.log.vehicles.index("4")
    late = (sim.log.kind == RANGE) & ((sim.log.vehicle == four) | (sim.log.peer == four)) & (sim.log.t > 20.0)
    sim = replace(sim, log=sim.log.select(~late))
    settings = load_scenario("fleet-4").settings
    problem = FleetProblem(sim.log, settings, "1")
    candidates = _candidates(pairwise_banks(sim.log, settings, "1", workers=1), settings)
    member = {name: j for j, name in enumerate(problem.names)}
    inside, values = [1, 2], gtsam.Values()
    for j in inside:
        values = problem.dead_reckoned(j, values, gtsam.Pose2(20.0 * j, -10.0 * j, 0.5 * j))
    compared = 0
    for newcomer in (0, 3):
        part = Part(problem, inside + [newcomer], root=1)
        jobs = []
        for c in candidates:
            ends = {member[c.one], member[c.two]}
            if newcomer in ends and ends - {newcomer} <= set(inside):
                jobs.append(((ends - {newcomer}).pop(), c))
        ranking = Ranking(problem, values, part, newcomer, inside, jobs)
        alone = Alone(problem, values, newcomer, inside)
        assert newcomer != 3 or alone.last < part.k1
        for i, (anchor, c) in enumerate(jobs):
            t_rel, x_rel = _relative_start(c, problem.names[newcomer])
            whole, steps = alone.solve(problem.placed(values, newcomer, anchor, t_rel, x_rel))
            cost, iterations = ranking.ranked(i)
            assert iterations == steps
            assert cost == pytest.approx(part.core[0].error(whole), rel=1e-9)
            compared += 1
    assert compared >= 4 and problem.names[3] == "4"


def test_the_coarse_grid_keeps_every_range_and_carries_values_by_dead_reckoning():
    """settings.search_step: the coarse graph's grid is part of the full one, the frame's odometry
    times a step apart and every range's time on it, and values carried back are each vehicle's
    dead reckoning between the coarse steps (the full graph's dead reckoning from the coarse one's)."""
    sim = _fleet_case(n=3, duration=30.0)
    sim = replace(sim, log=sim.log.select((sim.log.kind != RANGE) | (np.arange(len(sim.log.t)) % 4 == 0)))
    settings = load_scenario("fleet-4").settings
    problem = FleetProblem(sim.log, settings)
    coarse = problem.coarse()
    assert np.all(np.isin(coarse.grid, problem.grid)) and 2 * len(coarse.grid) <= len(problem.grid)
    assert np.all(np.diff(coarse.grid[coarse.out_index]) >= 1.0 - 1e-9)
    np.testing.assert_array_equal(coarse.range_t, problem.range_t)
    np.testing.assert_array_equal(coarse.range_ends, problem.range_ends)
    start = gtsam.Values()
    for j in range(3):
        start = coarse.dead_reckoned(j, start, gtsam.Pose2(10.0 * j, -5.0 * j, 0.3 * j))
    fine = gtsam.Values()
    for j in range(3):
        fine = problem.dead_reckoned(j, fine, gtsam.Pose2(10.0 * j, -5.0 * j, 0.3 * j))
    np.testing.assert_allclose(gtsam.utilities.extractPose2(problem.carried(coarse, start)),
                               gtsam.utilities.extractPose2(fine), atol=1e-9)
    np.testing.assert_allclose(gtsam.utilities.extractPose2(coarse.carried(problem, fine)),
                               gtsam.utilities.extractPose2(start), atol=1e-9)  # and back: its steps picked
    # the same problem: the optima from the truth, converged far below LM's default tolerance (at
    # which the full graph's own optimum moves 0.07 sigma), agree within 0.03 sigma (measured 0.017:
    # the odometry composed between the coarse steps is linearised there)
    full, small = fleet_truth_optimum(problem, sim.truth), fleet_truth_optimum(coarse, sim.truth)
    x_full = problem.estimate(optimise(problem, full.values, 1e-12)[0])
    x_small = coarse.estimate(optimise(coarse, small.values, 1e-12)[0])
    at = np.searchsorted(full.t, small.t)
    sigma = np.sqrt(full.P[:, at, 0, 0] + full.P[:, at, 1, 1])
    assert np.max(np.hypot(*np.moveaxis(x_full[:, at, :2] - x_small[..., :2], -1, 0)) / sigma) < 0.03
    assert FleetProblem(sim.log, settings.replace(search_step=0.0)).coarse() is None
    assert FleetProblem(_fleet_case(n=2, duration=30.0).log, settings).coarse() is None  # a pair: its own grid


def test_a_dense_fleets_search_graph_keeps_one_time_a_step_every_link_in_turn_and_the_same_optimum(monkeypatch):
    """Ranges on most odometry times (every link at 2 Hz at every phase of the 10 Hz odometry):
    every range's time would not halve the grid, so the search's graph keeps, of each second, the
    ranges at one time, the one whose links have waited longest since last kept (searched_ranges),
    where that leaves enough on the median link (SEARCH_RANGES; here lowered to this short log's);
    the smoother's answer from that search is the one searched on the whole graph."""
    from relloc.fleet_pipeline import _candidates, pairwise_banks
    from relloc.smoother import fleet
    from relloc.smoother.fleet import searched_ranges, smooth_fleet

    # the first second: link 0-1 alone at 0.1 (a wait of 0.1), 0-1 and 1-2 at 0.4 (0.4 + 0.4), 2-3
    # at 0.7 (0.7); the next: 0-1 and 1-2 at 1.2 (0.8 + 0.8), 2-3 at 1.7 (1.7); then 2.5 alone
    t = np.array([0.1, 0.4, 0.4, 0.7, 1.2, 1.2, 1.7, 2.5, 2.5])
    ends = np.array([[0, 1], [1, 0], [1, 2], [3, 2], [0, 1], [2, 1], [2, 3], [0, 1], [1, 2]])
    np.testing.assert_array_equal(np.flatnonzero(searched_ranges(t, ends, 0.0, 1.0)), [1, 2, 6, 7, 8])
    sim = _fleet_case(n=4, duration=60.0, seed=3)
    settings = load_scenario("fleet-4").settings
    problem = FleetProblem(sim.log, settings)
    assert problem.coarse() is None  # its median link would keep 10 ranges: too few to search on
    monkeypatch.setattr(fleet, "SEARCH_RANGES", 10)
    coarse = problem.coarse()
    assert not problem.thins(settings.search_step) and coarse is not None
    assert np.all(np.isin(coarse.grid, problem.grid)) and 2 * len(coarse.grid) <= len(problem.grid)
    bins = np.floor((coarse.range_t - problem.grid[0]) / settings.search_step)
    for b in np.unique(bins):  # one time a second, all of its ranges
        at = np.unique(coarse.range_t[bins == b])
        assert len(at) == 1
        np.testing.assert_array_equal(coarse.range_ends[bins == b], problem.range_ends[problem.range_t == at[0]])
    assert len(coarse.range_t) < 0.5 * len(problem.range_t)
    # every link in turn: none waits a quarter of the restarts' gap (measured: 6.6 s at most)
    link = np.unique(np.sort(coarse.range_ends, axis=1), axis=0, return_inverse=True)[1].ravel()
    assert link.max() == 5
    for j in range(6):
        waits = np.diff(np.concatenate([[problem.grid[0]], coarse.range_t[link == j]]))
        assert waits.max() < settings.restart_gap / 4
    candidates = _candidates(pairwise_banks(sim.log, settings, "1", workers=1), settings)
    thinned = smooth_fleet(problem, candidates, workers=1)
    monkeypatch.setattr(FleetProblem, "coarse", lambda self: None)
    whole = smooth_fleet(problem, candidates, workers=1)
    # the same basin (relloc.evaluation.basin: every pose within a sigma) and cost: each answer
    # stopped by LM's relative decrease of 1e-5 from its own start, along a flat direction where
    # LM crawls (measured 1.8e-5 apart in cost, 0.09 sigma at most; solved on to 1e-12, both still
    # moving after 20 iterations, 0.04 sigma apart)
    assert thinned.cost == pytest.approx(whole.cost, rel=1e-4) and same_fleet_basin(thinned, whole)
    # each names the pair it grew from, its graph's best-connected (here the thinned graph's 1-2, the whole's 3-4)
    for result in (thinned, whole):
        assert set(result.searches[0]["pair"]) == {p["vehicle"] for p in result.placements[:2]}
    assert thinned.searches[0]["pair"] != whole.searches[0]["pair"]


def test_the_softened_graph_widens_the_ranges_only_and_its_solve_never_costs_more():
    """Chain.softened: every range factor's error 1 / factor^2 of the graph's (no kernel), every other
    factor the graph's own; the graph itself unchanged and itself at 1. fleet.softened_again keeps
    the solve through the softer cost only where the cost falls, and says so in summary.json."""
    from relloc.smoother.fleet import softened_again, solved

    sim = _fleet_case(n=3, duration=20.0)
    settings = load_scenario("fleet-4").settings
    assert settings.range_kernel == "none"
    problem = FleetProblem(sim.log, settings)
    values = fleet_truth_optimum(problem, sim.truth).values
    before = problem.graph.error(values)
    soft = problem.softened(2.0)
    assert problem.softened(1.0) is problem and soft.settings.sigma_rho == 2.0 * settings.sigma_rho
    ranges = {id(f) for f in problem.range_factors}
    assert soft.graph.size() == problem.graph.size() and len(soft.range_factors) == len(problem.range_factors) > 0
    for mine, theirs in zip(itertools.chain(*soft.steps), itertools.chain(*problem.steps)):
        if id(theirs) in ranges:
            assert mine.error(values) == pytest.approx(theirs.error(values) / 4.0, rel=1e-12)
        else:
            assert mine is theirs
    assert problem.graph.error(values) == before
    # from a solve of a start off the optimum: each factor from it, the least cost kept only where it is less
    start = solved(problem, problem.dead_reckoned(2, problem.dead_reckoned(1, problem.dead_reckoned(0), gtsam.Pose2(
        90.0, 10.0, 0.2)), gtsam.Pose2(0.0, 110.0, -0.1)))
    wide = FleetProblem(sim.log, settings.replace(soften=(2.0, 10.0, 1.0)))
    again = softened_again(wide, start)
    assert [t["factor"] for t in again.softened] == [2.0, 10.0, 1.0]
    costs = [t["cost"] for t in again.softened]
    assert [t["kept"] for t in again.softened] == [c == min(costs) < start.cost for c in costs]
    assert again.cost == min(costs) < start.cost  # factor 2 kept here
    assert again.cost == pytest.approx(wide.graph.error(again.values), rel=1e-12)
    assert np.array_equal(again.x, wide.estimate(again.values))
    assert costs[2] == pytest.approx(solved(wide, start.values).cost, rel=1e-9)  # factor 1: the graph's own solve
    forked = softened_again(wide, start, workers=2)  # side by side on forked workers: the same
    assert forked.softened == again.softened and np.array_equal(forked.x, again.x)
    assert softened_again(FleetProblem(sim.log, settings.replace(soften=[])), start) is start
    assert settings.replace(soften=[2, 3.0]).soften == (2, 3.0)
    got = process_fleet(sim.log, settings)
    assert [t["factor"] for t in got.summary["smoother"]["softened"]] == list(settings.soften)
    assert got.result.cost <= min(t["cost"] for t in got.summary["smoother"]["softened"]) + 1e-9


def test_the_fleets_chain_marginals_are_the_dense_inverse():
    """Every step's 9 x 9 block and the joints across steps against the inverse of the whole
    information matrix by a dense QR."""
    sim = _fleet_case(n=3, duration=20.0, spacing=10.0)  # measured 1.2e-11 (100 m apart, 6 s: 1.8e-10)
    settings = load_scenario("fleet-4").settings
    problem = FleetProblem(sim.log, settings)
    values = fleet_truth_optimum(problem, sim.truth).values
    dense = dense_joint(problem.graph, values)
    marginals = ChainMarginals(problem.graph, values, len(problem.grid), problem.layout)
    n, worst = len(problem.grid), 0.0
    for k in range(n):
        keys = [problem.key(j, k) for j in range(3)] + ([problem.key(2, k + 1), problem.key(0, k + 1)] if k < n - 1
                                                         else [])
        want = dense(keys)
        worst = max(worst, np.abs(marginals.joint(keys) - want).max() / np.abs(want).max())
    assert worst <= 1e-10


def test_process_of_a_fleet_log_writes_every_vehicle_and_reads_the_world_truth(tmp_path, capsys):
    from relloc.cli import main
    from relloc.fleet_pipeline import blind_spans

    sim = _fleet_case(n=3, duration=40.0, seed=2)
    write_fleet_log(sim.log, tmp_path / "log.csv")
    write_world_truth(sim.truth, tmp_path / "truth.csv")
    out = tmp_path / "out"
    assert main(["process", str(tmp_path / "log.csv"), "--truth", str(tmp_path / "truth.csv"), "--settings",
                 "fleet-4", "--frame", "2", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out.splitlines()
    summary = json.loads((out / "summary.json").read_text())
    frame_placement = next(p for p in summary["smoother"]["placements"] if p["vehicle"] == "2")
    assert any(line.startswith("vehicle 2 (the frame): ") for line in printed), printed  # a review's: not printed
    assert ("the search grew from it" in next(x for x in printed if x.startswith("vehicle 2 ("))) == (
        frame_placement["anchor"] is None)
    pair_rmse = [p["smoother_accuracy"]["position_rmse"] for p in summary["pairs"]]
    assert f"pairs: median smoother position RMSE {np.median(pair_rmse):.2f} m over the {len(pair_rmse)} pairs" \
        in printed and len(pair_rmse) > 1
    # blind: where a vehicle has no range to anyone (errors.png hatches these), the frame's too
    assert summary["blind"] == {name: {"spans": 0, "seconds": 0.0} for name in ("1", "2", "3")}  # ranged throughout
    # blind: further than 10 s from any of its ranges, to anyone, as the accuracy's seen/blind split
    three = sim.log.vehicles.index("3")
    mine = (sim.log.kind == RANGE) & ((sim.log.vehicle == three) | (sim.log.peer == three))
    gapped = sim.log.select(~(mine & (sim.log.t > 5.0) & (sim.log.t < 30.0)))
    grid = np.linspace(gapped.t[0], gapped.t[-1], 4001)
    for name in gapped.vehicles:
        spans, i = blind_spans(gapped, name), gapped.vehicles.index(name)
        seen = gapped.t[(gapped.kind == RANGE) & ((gapped.vehicle == i) | (gapped.peer == i))]
        inside = np.any((grid[:, None] > spans[:, 0]) & (grid[:, None] < spans[:, 1]), axis=1)
        far = np.min(np.abs(grid[:, None] - seen[None, :]), axis=1) > 10.0
        edge = np.any(np.isclose(grid[:, None], spans.ravel(), atol=0.02), axis=1)
        assert np.array_equal(inside[~edge], far[~edge]), name
        assert (len(spans) == 1) == (name == "3")  # vehicle 3's gap of 25 s: its middle 5 s
    assert blind_spans(gapped, "3")[0] == pytest.approx([15, 20], abs=0.5)  # 10 s after 5 s, 10 s before 30 s
    names = {p.name for p in out.iterdir()}
    assert {"smoother.csv", "filter.csv", "summary.json", "errors.png", "map.png", "smoother_1.tum",
            "smoother_3.tum", "truth_1.tum"} <= names
    rows = np.genfromtxt(out / "smoother.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert set(rows["vehicle"]) == {1, 3}  # every vehicle but the frame
    filtered = np.genfromtxt(out / "filter.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    files = {who: read_estimates(out / f"{who}.csv") for who in ("filter", "smoother")}
    for name, v in json.loads((out / "summary.json").read_text())["vehicles"].items():
        if "filter_hypothesis" in v:  # ranged to the frame: its own MHEKF's choice, when it led, each leader's score
            times = filtered["t"][filtered["vehicle"] == int(name)]
            assert v["filter_leads_from"] in times and v["filter_online_accuracy"]["mean_nees"] is None
            # the leaders are the final choice throughout exactly when it led from the first estimate
            same = v["filter_online_accuracy"]["position_rmse"] == pytest.approx(v["filter_accuracy"]["position_rmse"])
            assert same == (v["filter_leads_from"] == times[0]), v
            # the filter against the fleet's smoother, as the files hold them (CSV's 10 digits)
            got, want = v["filter_vs_smoother"], agreement(files["filter"][name], files["smoother"][name]).to_json()
            assert got.keys() == want.keys() and all(got[k] == pytest.approx(want[k], rel=1e-6) for k in got), name
            assert any(x.startswith(f"vehicle {name}: ") and f"filter {got['position_rms_apart']:.2f} m RMS from the "
                       "smoother, NEES" in x for x in printed), name
    order = np.lexsort((rows["vehicle"], rows["t"]))
    assert np.array_equal(order, np.arange(len(rows)))  # sorted by t, then vehicle
    # a review's find: filter.csv was in the pairs' order (the best ranged first: 1-3, then 1-2 here)
    assert main(["process", str(tmp_path / "log.csv"), "--settings", "fleet-4", "--frame", "1", "--out",
                 str(tmp_path / "out1"), "--no-progress"]) == 0
    rows = np.genfromtxt(tmp_path / "out1" / "filter.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert set(rows["vehicle"]) == {2, 3}
    assert np.array_equal(np.lexsort((rows["vehicle"], rows["t"])), np.arange(len(rows)))
    assert read_world_truth(tmp_path / "truth.csv").keys() == sim.truth.keys()


def test_a_fleet_with_one_range_in_a_hundred_is_processed_and_flagged(tmp_path, capsys):
    """A review's find: 99 % of each link's ranges lost (1-2 kept 5, 2-3 3, 3-4 1) ended in "the fleet's
    covariances are not finite", numpy's overflow warnings first: the undetermined vehicle 4 spoiled
    the others' marginals. Now each is held as the pair's regularised ones are, and flagged."""
    from relloc.cli import main

    assert main(["simulate", "fleet-4", "--out", str(tmp_path / "sim"), "--seed", "3", "--range-loss", "0.99"]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow on the way
        assert main(["process", str(tmp_path / "sim" / "log.csv"), "--truth", str(tmp_path / "sim" / "truth.csv"),
                     "--settings", "fleet-4", "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert all(v["ambiguous"] for v in summary["vehicles"].values())
    assert summary["vehicles"]["4"]["regularised"]
    rows = np.genfromtxt(tmp_path / "out" / "smoother.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    P = np.stack([[rows["cov_px_px"], rows["cov_px_py"]], [rows["cov_px_py"], rows["cov_py_py"]]]).transpose(2, 0, 1)
    assert np.all(np.isfinite(P)) and np.all(np.linalg.eigvalsh(P)[:, 0] > 0)
    nees = [v["smoother_accuracy"]["mean_nees"] for v in summary["vehicles"].values()]
    assert max(nees) < 10, nees  # the held covariances say how little is known


def test_a_truth_missing_a_vehicle_scores_the_others(tmp_path, capsys):
    """import bag writes the truth of the vehicles with a truth topic: process scored none (a review's
    find: "no truth rows of vehicle '3'"); without the frame vehicle's truth nothing can be scored."""
    from relloc.cli import main

    sim = _fleet_case(n=3, duration=20.0, seed=2)
    write_fleet_log(sim.log, tmp_path / "log.csv")
    # vehicle 3's rows as if its id were misspelt: a truth of a vehicle not in the log is warned of too
    write_world_truth({("33" if k == "3" else k): v for k, v in sim.truth.items()}, tmp_path / "truth.csv")
    out = tmp_path / "out"
    with pytest.warns(UserWarning, match="no truth rows of vehicle 3: not scored") as caught:
        assert main(["process", str(tmp_path / "log.csv"), "--truth", str(tmp_path / "truth.csv"), "--settings",
                     "fleet-4", "--frame", "2", "--out", str(out), "--no-progress"]) == 0
    assert any("truth rows of vehicle 33, not in the log (its: " in str(w.message) for w in caught)
    printed = capsys.readouterr()
    assert "vehicle 1: " in printed.out and "pair 1-2" in printed.out.replace("pair 2-1", "pair 1-2")
    summary = json.loads((out / "summary.json").read_text())
    assert "smoother_accuracy" in summary["vehicles"]["1"] and "smoother_accuracy" not in summary["vehicles"]["3"]
    assert all(("smoother_accuracy" in p) == ("3" not in (p["one"], p["two"])) for p in summary["pairs"])
    assert (out / "truth_1.tum").exists() and not (out / "truth_3.tum").exists()
    assert main(["process", str(tmp_path / "log.csv"), "--truth", str(tmp_path / "truth.csv"), "--settings",
                 "fleet-4", "--frame", "3", "--out", str(tmp_path / "out3"), "--no-progress"]) == 2
    assert "no truth rows of the frame vehicle '3'" in capsys.readouterr().err
    assert not (tmp_path / "out3").exists()


@pytest.mark.parametrize("args, message", [
    (["--frame", "9"], "--frame 9: no such vehicle"),
    (["--truth", "PAIRTRUTH"], "a fleet's truth is in the world form"),
])
def test_bad_fleet_options_are_one_line_and_write_nothing(tmp_path, capsys, args, message):
    from relloc.cli import main

    sim = _fleet_case(n=3, duration=6.0)
    write_fleet_log(sim.log, tmp_path / "log.csv")
    (tmp_path / "pair.csv").write_text("t,px,py,dpsi\n0,1,2,0\n")
    args = [str(tmp_path / "pair.csv") if a == "PAIRTRUTH" else a for a in args]
    assert main(["process", str(tmp_path / "log.csv"), "--out", str(tmp_path / "out"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_fleet_whose_ranges_join_it_only_in_groups_is_refused_before_the_work(tmp_path, capsys):
    from relloc.cli import main

    sim = _fleet_case(n=4, duration=6.0)
    log = sim.log
    r = log.kind == 1
    ends = np.sort(np.stack([log.vehicle, log.peer], axis=1), axis=1)
    across = r & ~(np.all(ends == [0, 1], axis=1) | np.all(ends == [2, 3], axis=1))
    write_fleet_log(log.select(~across), tmp_path / "log.csv")
    assert main(["process", str(tmp_path / "log.csv"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "only in separate groups (1, 2; 3, 4)" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def _fleet_runs(seeds):
    """fleet-4 (vehicle 4 never ranged to vehicle 1): per seed, whether the search reached the
    truth's optimum, each vehicle's mean NEES and position RMSE, and how many searches it took."""
    scenario = load_scenario("fleet-4")
    basin, nees, rmse, searches = [], [], [], []
    for seed in seeds:
        sim = simulate_fleet(scenario.fleet, seed)
        got = process_fleet(sim.log, scenario.settings, truth=sim.truth)
        basin.append(same_fleet_basin(got.result, fleet_truth_optimum(got.problem, sim.truth)))
        nees.append([v["smoother_accuracy"]["mean_nees"] for v in got.summary["vehicles"].values()])
        rmse.append([v["smoother_accuracy"]["position_rmse"] for v in got.summary["vehicles"].values()])
        searches.append(len(got.result.searches))
    return np.array(basin), np.array(nees), np.array(rmse), np.array(searches)


def test_the_search_reaches_the_right_basin_on_simulated_fleets():
    basin, _, _, searches = _fleet_runs(range(4))
    assert basin.all()
    assert (searches == 1).all()  # each first optimum within the cost the noise model allows


@pytest.mark.slow
def test_over_fifty_fleets_the_basin_share_and_the_nees():
    basin, nees, rmse, _ = _fleet_runs(range(50))
    low, _ = share_interval(basin.mean(), len(basin))
    assert low >= 0.9, f"right basin {basin.sum()} of {len(basin)}"
    lo, hi = nees_band(int(basin.sum()))  # per vehicle: its runs are independent, the vehicles of a run are not
    for vehicle, mean in zip("234", nees[basin].mean(axis=0)):
        assert lo <= mean <= hi, f"vehicle {vehicle}: mean NEES {mean:.2f} outside [{lo:.2f}, {hi:.2f}]"
    # vehicle 4, never ranged to the frame, within twice the fleet's median RMSE (issue 19's goal)
    assert np.median(rmse[:, 2]) <= 2.0 * np.median(rmse)


def test_the_right_optimums_cost_is_half_a_chi_square_of_the_graphs_degrees_of_freedom():
    """Chain.dof: ranges and heading priors over what odometry and the gauge fix. Over 20 fleets
    started from the truth (fleet-4: Gaussian ranges, heading rows), twice the pooled cost over the
    pooled dof sits in the chi-square's 99 % band (measured 1.003 against about 0.96-1.04)."""
    scenario = load_scenario("fleet-4")
    costs, dofs = [], []
    for seed in range(20):
        sim = simulate_fleet(scenario.fleet, seed)
        problem = FleetProblem(sim.log, scenario.settings)
        ranges = int(np.count_nonzero(sim.log.kind == RANGE))
        # a heading prior on each pair of the four holds 3 differences (a review's find: counted as 6)
        assert problem.dof == ranges + (4 - 1) - 3 * 3
        costs.append(fleet_truth_optimum(problem, sim.truth).cost)
        dofs.append(problem.dof)
    total = sum(dofs)
    print(f"twice the pooled cost over the pooled dof: {2 * sum(costs) / total:.3f}")
    assert chi2_quantile(0.005, total) <= 2 * sum(costs) <= chi2_quantile(0.995, total)
    assert all(cost <= cost_limit(dof) for cost, dof in zip(costs, dofs))


def test_a_search_whose_optimum_costs_over_the_limit_is_searched_again_from_the_next_pair(capsys):
    """Six vehicles on fleet-size's grid, seed 19: grown from the best-connected pair (2-4, whose
    ranges leave it two optima 21 m apart, 0.3 in cost), the search places vehicle 1 in another
    basin and ends at 1498 against the 834 the noise model allows; grown from the next pair it
    reaches the truth's optimum (690)."""
    scenario = load_scenario("fleet-size")
    sim = simulate_fleet(replace(scenario.fleet, n_vehicles=6), 19)
    got = process_fleet(sim.log, scenario.settings, truth=sim.truth)
    searches, fit = got.summary["smoother"]["searches"], got.summary["smoother"]["fit"]
    assert fit["limit"] == pytest.approx(cost_limit(got.problem.dof))
    assert searches[0]["pair"] == ["2", "4"] and searches[0]["cost"] > fit["limit"]
    assert searches[-1]["kept"] and searches[-1]["cost"] <= fit["limit"] and fit["fits"]
    assert [s["kept"] for s in searches].count(True) == 1 and got.result.cost == searches[-1]["cost"]
    assert same_fleet_basin(got.result, fleet_truth_optimum(got.problem, sim.truth))
    from relloc.cli import _searches_line

    _searches_line(got.summary["smoother"])
    out = capsys.readouterr()
    assert out.out.startswith("searched again: the optimum grown from pair 2-4 cost") and "(kept)" in out.out
    assert not out.err


def test_a_search_again_that_cannot_be_done_leaves_the_answers_found(monkeypatch, capsys):
    """Searched again (the limit forced to nothing), the second search raising: it is listed as
    failed, with its error, and the least cost of the others kept; the first search's error is the
    run's own."""
    from relloc.cli import _searches_line
    from relloc.fleet_pipeline import _candidates, pairwise_banks
    from relloc.smoother import fleet

    sim = _fleet_case(n=3, duration=20.0)
    settings = load_scenario("fleet-4").settings
    problem = FleetProblem(sim.log, settings)
    candidates = _candidates(pairwise_banks(sim.log, settings, "1", workers=1), settings)
    grown, calls = fleet._grown, []

    def second_fails(*args):
        calls.append(args[-1])  # the pair it grows from
        if len(calls) == 2:
            raise ValueError("no placement")
        return grown(*args)

    monkeypatch.setattr(fleet, "above_limit", lambda cost, dof: True)
    monkeypatch.setattr(fleet, "_grown", second_fails)
    result = fleet.smooth_fleet(problem, candidates, workers=1)
    searches = result.searches
    assert len(searches) == 3 and searches[1] == {"pair": searches[1]["pair"], "cost": None, "failed": "no placement",
                                                  "kept": False}
    assert calls == fleet.first_pairs(problem.links())[:3] and len(set(calls)) == 3
    costs = [searches[0]["cost"], searches[2]["cost"]]
    assert result.cost == min(costs)
    assert [s["kept"] for s in searches] == [costs[0] <= costs[1], False, costs[0] > costs[1]]
    _searches_line({"fit": {"limit": 0.0}, "searches": list(searches)})
    assert "failed (no placement)" in capsys.readouterr().out
    def first_fails(*args):
        raise ValueError("first")

    monkeypatch.setattr(fleet, "_grown", first_fails)
    with pytest.raises(ValueError, match="first"):
        fleet.smooth_fleet(problem, candidates, workers=1)


def test_a_vehicle_mostly_blind_is_warned_of_as_a_pair_is():
    """A review's: a fleet of two gave no blind-share warning where the same pair's log gives one.
    Vehicle 3's ranges stop at 5 s of 40: from 15 s on it is blind (62 %), the others are not."""
    sim = _fleet_case(n=3, duration=40.0, seed=2)
    three = sim.log.vehicles.index("3")
    mine = (sim.log.kind == RANGE) & ((sim.log.vehicle == three) | (sim.log.peer == three))
    log = sim.log.select(~(mine & (sim.log.t > 5.0)))
    with pytest.warns(UserWarning) as caught:
        processed = process_fleet(log, load_scenario("fleet-4").settings, frame="1", truth=sim.truth, workers=1)
    said = [str(w.message) for w in caught if "from any range of its" in str(w.message)]
    assert len(said) == 1 and said[0].startswith("vehicle 3: 6"), said
    assert processed.summary["blind"]["3"]["seconds"] == pytest.approx(25.0, abs=0.5)
