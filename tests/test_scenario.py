"""The paper's scenario files hold Table I."""

import math

from relloc.sim.scenario import load_scenario, paper_scenarios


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


def test_a_name_finds_the_shipped_file():
    assert load_scenario("paper-mhekf").name == "paper-mhekf"
