"""Scenario and settings files: the paper's hold Table I; a settings file may hold any subset."""

import json
import math
import re
from dataclasses import asdict

import pytest

from relloc.cli import main
from relloc.settings import Settings
from relloc.sim.scenario import SCENARIO_DIR, ScenarioError, load_scenario, paper_scenarios


def test_paper_scenarios_hold_table_one():
    cases = paper_scenarios()
    assert set(cases) == {"paper-single", "paper-mhekf", "paper-hardware"}
    single, mhekf, hard = cases["paper-single"], cases["paper-mhekf"], cases["paper-hardware"]
    assert (single.settings.p0_sigma_xy, single.settings.n_eta) == (100.0, 1)
    assert (mhekf.settings.p0_sigma_xy, mhekf.settings.n_eta, mhekf.sim.rate) == (10.0, 36, 10.0)
    assert (hard.settings.p0_sigma_xy, hard.settings.sigma_rho, hard.sim.rate, hard.sim.kind) == (0.01, 0.01, 50.0, "circles")
    for case, deg in ((single, 3.0), (mhekf, 3.0), (hard, 0.03)):
        assert math.isclose(math.degrees(case.settings.p0_sigma_dpsi), deg, rel_tol=1e-4)
        assert case.settings.alpha == 0.7 and case.settings.c == 3.0
        assert case.sim.sigma_rho == case.settings.sigma_rho
    assert abs(2 * math.pi * 100 / mhekf.settings.n_eta - 17.45) < 0.01  # Table I's 17.4 m


def test_a_name_finds_the_shipped_file(tmp_path, monkeypatch):
    assert load_scenario("paper-mhekf").name == "paper-mhekf"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "fleet-size").mkdir()  # a report's folder named after its sweep, where the sweep is run again
    assert load_scenario("fleet-size").name == "fleet-size"


def test_a_settings_file_may_hold_any_subset_of_the_settings(tmp_path):
    """Only [estimator] and the fields to change, no name: the rest are Settings' defaults, and
    relloc process runs with them (issue: a settings file had to repeat every field)."""
    path = tmp_path / "mine.toml"
    path.write_text("[estimator]\nsigma_rho = 0.2\n")
    scenario = load_scenario(path)
    assert scenario.name == "mine" and scenario.sim is None
    assert scenario.settings == Settings(sigma_rho=0.2)
    assert main(["simulate", "paper-mhekf", "--seed", "2", "--out", str(tmp_path / "sim")]) == 0
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--settings", str(path), "--n-eta", "12",
                 "--out", str(tmp_path / "out")]) == 0
    used = json.loads((tmp_path / "out" / "summary.json").read_text())["settings"]
    assert used == json.loads(json.dumps({**asdict(Settings(sigma_rho=0.2)), "n_eta": 12}))  # soften: a list


@pytest.mark.parametrize("text, message", [
    ("[estimator]\nsigma_rh = 0.2\n", "[estimator] unknown key(s) sigma_rh"),
    ("[estimator]\nsigma_rho = \"wide\"\n", "[estimator] sigma_rho must be a number"),
    ("[estimator]\nsoften = [2.0, 0.5]\n", "soften must be a list of numbers in [1, 1e+06], got [2.0, 0.5]"),
    ("[estimator]\nsoften = 2.0\n", "[estimator] soften must be a list of numbers, got 2.0"),
    ('name = "x"\n', "neither an [estimator] nor a [simulation] table"),
    # a review's: say what to do
    ("[estimator]\nsigma_roh = 0.2\n", "[estimator] unknown key(s) sigma_roh (did you mean sigma_rho?); known: "),
    ("sigma_rho = 0.2\n[estimator]\n", "(sigma_rho is a key of [estimator] or [simulation]: put it under that table's header)"),
    ("[estimator]\nsigma_rho = -0.2\n", "[estimator] sigma_rho must be a number in [1e-06, 1e+06], got -0.2"),
    ("[estimator]\nsigma_rho = 0.0\n", "[estimator] sigma_rho must be a number in [1e-06, 1e+06], got 0.0"),
    # a fuzz's: these overflowed (sigma_rho 1e155), or failed every solve without naming the key (slip 0)
    ("[estimator]\nsigma_rho = 1e155\n", "[estimator] sigma_rho must be a number in [1e-06, 1e+06], got 1e+155"),
    ("[estimator]\nspeed_scale = 1e300\n", "[estimator] speed_scale must be a number > 0 and <= 1e+06, got 1e+300"),
    ("[estimator]\nslip = 0.0\n", "[estimator] slip must be a number > 0 and <= 1e+06, got 0.0"),
    ("[estimator]\ngap_accel = 1e200\n", "[estimator] gap_accel must be a number in [0, 1e+06], got 1e+200"),
])
def test_a_bad_settings_file_names_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value)


@pytest.mark.parametrize("key, value, message", [
    ("duration", "-5.0", "duration must be a finite number > 0, got -5.0"),  # as 0's (it said ">= 0")
    ("duration", "0.0", "duration must be a finite number > 0, got 0.0"),
    ("radius1", "0.0", "radius1 must be a finite number > 0, got 0.0"),  # a fuzz's: a ZeroDivisionError
    ("sigma_v", "-1.0", "sigma_v must be >= 0, got -1.0"),
])
def test_a_bad_simulation_value_names_the_file_and_the_key(tmp_path, key, value, message):
    text = (SCENARIO_DIR / "paper-hardware.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", text, count=1))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(err.value) == f"{path}: [simulation] {message}"


def test_values_the_work_derives_are_not_held_to_a_given_values_bounds():
    """A review's find: a fleet's softer solve takes sigma_rho ten times wider, and at sigma_rho
    1e6 (allowed) that failed the bound of 1e6 mid-solve."""
    from relloc.sim.simulator import simulate
    from relloc.smoother.graph import Problem

    given = Settings(sigma_rho=1e6)
    wider = given.derived(sigma_rho=1e7)
    assert wider.sigma_rho == 1e7 and given.sigma_rho == 1e6 and wider.sigma_v == given.sigma_v
    with pytest.raises(TypeError, match="no field 'sigma_roh'"):
        given.derived(sigma_roh=1.0)
    with pytest.raises(ValueError, match="sigma_rho must be a number in"):
        given.replace(sigma_rho=1e7)  # a given value still is
    problem = Problem(simulate(seed=1).log, given)
    assert problem.softened(10.0).settings.sigma_rho == 1e7
    assert problem.softened(10.0).range_factors[0].noiseModel().sigmas()[0] == 1e7
