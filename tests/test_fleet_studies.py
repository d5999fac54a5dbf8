"""The fleet's Cramer-Rao bound (relloc.evaluation.bound.fleet_cramer_rao) and fleet sweeps
(relloc.studies: a sweep file with a [fleet] table, its runs, store and report)."""

import csv
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from relloc.evaluation.bound import cramer_rao, fleet_cramer_rao
from relloc.evaluation.metrics import rms_sigmas
from relloc.fleet_pipeline import process_fleet
from relloc.sim.fleet import simulate_fleet
from relloc.sim.scenario import load_scenario
from relloc.smoother.fleet import FleetProblem
from relloc.smoother.graph import Problem
from relloc.studies.experiment import FLEET_METRICS
from relloc.studies.store import Store


def test_report_markdown_takes_one_page_an_option_and_leaves_the_store_to_its_place():
    """A walkthrough's find: `relloc report --out DIR --markdown PAGE STORE` took STORE for a page
    and then asked for a store."""
    from relloc.cli import parser

    args = parser().parse_args(["report", "--out", "d", "--markdown", "a.md", "t.sqlite"])
    assert args.results == "t.sqlite" and args.markdown == ["a.md"]
    args = parser().parse_args(["report", "t.sqlite", "--out", "d", "--markdown", "a.md", "--markdown", "b.md"])
    assert args.markdown == ["a.md", "b.md"]
    assert parser().parse_args(["report", "t.sqlite", "--out", "d"]).markdown == []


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
    """fleet-4 (vehicles 3 and 4 never ranged to the frame), 8 seeds: the bound is positive definite; the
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


FLEET_SIZE = Path(__file__).resolve().parent.parent / "scenarios" / "fleet-size.toml"


def _tiny_fleet(tmp_path) -> Path:
    """fleet-size cut to 2 seeds of 30 s, fleets of 2 and 3."""
    text = FLEET_SIZE.read_text().replace('seeds = "0:10"', 'seeds = "0:2"').replace("duration = 100.0", "duration = 30.0")
    text = text.replace("n_vehicles = [2, 3, 4, 5, 6, 7, 8]", "n_vehicles = [2, 3]").replace('name = "fleet-size"',
                                                                                            'name = "tiny-fleet"')
    path = tmp_path / "tiny-fleet.toml"
    path.write_text(text)
    return path


def test_a_tiny_fleet_sweep_through_the_cli_stores_its_runs_and_reports_them(tmp_path, capsys):
    from relloc.cli import main

    path, out = _tiny_fleet(tmp_path), tmp_path / "s.sqlite"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("4 runs done")
    with Store(out, create=False) as store:
        runs = store.runs()
    assert sorted((r.params["n_vehicles"], r.seed) for r in runs) == [(2, 0), (2, 1), (3, 0), (3, 1)]
    for r in runs:
        m = r.metrics
        assert r.status == "ok" and set(FLEET_METRICS) <= set(m), r.error
        n = r.params["n_vehicles"]
        assert m["ranged_pairs"] == (1 if n == 2 else 3) and m["unranged_vehicles"] == 0  # all in radio range here
        assert all(math.isfinite(m[k]) for k in FLEET_METRICS if k != "unranged_position_rmse")
        assert math.isnan(m["unranged_position_rmse"])  # no vehicle out of the frame's reach
        assert len(m["vehicle_position_rmse"]) == len(m["vehicle_bound_rms"]) == n - 1
        assert m["fleet_over_pairwise"] == pytest.approx(m["fleet_pair_rmse"] / m["pairwise_pair_rmse"])
        # the fleet's graph holds each pair's and more: its bound on the pairs is the pair graph's alone or less
        assert m["bound_pair_rms"] <= m["pairwise_bound_pair_rms"] * (1 + 1e-9)
        if n == 2:  # the one pair is vehicle 1 in the frame's frame: the same error and bound either way
            assert m["fleet_pair_rmse"] == pytest.approx(m["fleet_position_rmse"], rel=1e-12)
            assert m["bound_pair_rms"] == pytest.approx(m["bound_position_rms"], rel=1e-12)
            assert m["pairwise_bound_pair_rms"] == pytest.approx(m["bound_pair_rms"], rel=1e-6)
    # again: every run is in the store under its parameters, none done twice
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("0 runs done")
    page = tmp_path / "page.md"
    page.write_text("# A page\n\n<!-- table:sweep-tiny-fleet begin (written by relloc report) -->\nold\n"
                    "<!-- table:sweep-tiny-fleet end -->\n")
    assert main(["report", str(out), "--out", str(tmp_path / "rep"), "--markdown", str(page)]) == 0
    with open(tmp_path / "rep" / "runs.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["n_vehicles"] for r in rows] == ["2", "2", "3", "3"] and "filter_position_rmse" not in rows[0]
    assert not {"odom1_loss", "burst_count", "burst_target", "late_share"} & set(rows[0])  # a pair's dropouts'
    assert "range_loss" in rows[0]
    summary = (tmp_path / "rep" / "summary.md").read_text()
    for n in ("2", "3"):
        group = [r for r in rows if r["n_vehicles"] == n]
        line = next(x for x in summary.splitlines() if x.startswith(f"| {n} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == "2" and cells[2] == f"{np.median([float(r['fleet_pair_rmse']) for r in group]):.2f}"
        assert cells[4] == f"{np.median([float(r['pairwise_pair_rmse']) for r in group]):.2f}"
        assert cells[-2] == f"{np.mean([float(r['fleet_searches']) > 1 for r in group]):.0%}"  # searched again
    assert (tmp_path / "rep" / "tiny-fleet-n_vehicles.png").stat().st_size > 10_000
    written = page.read_text()  # the summary's table along the first axis, on the page
    assert "old" not in written and next(x for x in summary.splitlines() if x.startswith("| 3 |")) in written
    assert "4 runs, 0 failed" in written and "*Measured on" in written
    page.write_text("# no markers\n")
    assert main(["report", str(out), "--out", str(tmp_path / "rep2"), "--markdown", str(page)]) == 2
    assert "no table markers for sweep-tiny-fleet" in capsys.readouterr().err


@pytest.mark.parametrize("edit, message", [
    (("n_vehicles = [2, 3]", "n_vehicles = [1, 3]"), "[sweep] n_vehicles[0] must be a whole number >= 2, got 1"),
    (("n_vehicles = [2, 3]", "n_vehicles = [2, 3.5]"), "[sweep] n_vehicles[1] must be a whole number >= 2, got 3.5"),
    (("n_vehicles = [2, 3]", "n_vehicles = 300"), "[sweep] n_vehicles must be at most 255, got 300"),
    (("n_vehicles = [2, 3]", "n_vehicles = [2, 3]\nodom1_loss = 0.2"), "[sweep] odom1_loss is a pair sweep's only"),
    (("n_vehicles = [2, 3]", 'n_vehicles = [2, 3]\nlate = "drop"'), "[sweep] late is a pair sweep's only"),
    (("n_vehicles = [2, 3]", 'n_vehicles = [2, 3]\nrule = "best"'), "[sweep] rule must be one of chi, likelihood"),
    (("n_vehicles = [2, 3]", "n_vehicles = [2, 3]\nrange_loss = [0.5, 1.0]"), "[sweep] range_loss[1] must be in [0, 1)"),
])
def test_a_bad_fleet_sweep_file_is_one_line_naming_the_file_and_key(tmp_path, capsys, edit, message):
    from relloc.cli import main

    path = _tiny_fleet(tmp_path)
    path.write_text(path.read_text().replace(*edit))
    out = tmp_path / "s.sqlite"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and str(path) in lines[0], lines
    assert not out.exists()


def test_a_pair_sweep_refuses_a_fleets_size(tmp_path, capsys):
    from relloc.cli import main

    path = tmp_path / "pair.toml"
    path.write_text((FLEET_SIZE.parent / "dropout-rate.toml").read_text() + "n_vehicles = [2, 3]\n")
    assert main(["sweep", str(path), "--out", str(tmp_path / "s.sqlite")]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{path}: [sweep] n_vehicles is a fleet's: the scenario has no [fleet] table" in err
    assert len(err.splitlines()) == 1
