"""The library as a script uses it: what it is given is checked as a file's contents are (a review
of the Python API found NaN, unsorted rows and wrong types each running on to a wrong answer or an
error from deep inside)."""

from dataclasses import replace

import numpy as np
import pytest

import relloc
from relloc.io.log import ODOM, RANGE, LogError


@pytest.fixture(scope="module")
def sim():
    return relloc.simulate(seed=1)


@pytest.mark.parametrize("change, message", [
    (lambda log: replace(log, range=np.where(np.arange(len(log.t)) == np.flatnonzero(log.kind == RANGE)[50], np.nan,
                                             log.range)), "range is not finite (nan)"),
    (lambda log: replace(log, v=np.where(np.arange(len(log.t)) == np.flatnonzero(log.kind == ODOM)[7], np.inf, log.v)),
     "v is not finite (inf)"),
    (lambda log: replace(log, t=np.where(np.arange(len(log.t)) == 9, np.nan, log.t)), "t is not finite"),
    (lambda log: log.select(np.random.default_rng(0).permutation(len(log.t))), "rows not sorted by t"),
    (lambda log: replace(log, arrival=log.t - 1.0), "arrival -1.0: before t"),
])
def test_a_log_built_in_python_is_checked_as_a_file_is(sim, change, message):
    bad = change(sim.log)
    for run in (lambda: relloc.process(bad, relloc.Settings()), lambda: relloc.run_mhekf(bad, relloc.Settings()),
                lambda: relloc.write_log(bad, "never-written.csv")):
        with pytest.raises(LogError, match=r"row index \d+ \(t = .*\): " + message.replace("(", r"\(").replace(")", r"\)")):
            run()


def test_a_fleet_log_built_in_python_is_checked_too():
    from relloc.sim.fleet import FleetConfig, simulate_fleet

    fleet = simulate_fleet(FleetConfig(n_vehicles=3, motion=relloc.SimConfig(duration=10.0)), 0).log
    bad = replace(fleet, omega=np.where(np.arange(len(fleet.t)) == 3, np.nan, fleet.omega))
    with pytest.raises(LogError, match=r"row index 3 .*: omega is not finite"):
        relloc.process_fleet(bad, relloc.Settings())
    with pytest.raises(TypeError, match="a pair's Log goes to process"):
        relloc.process_fleet(relloc.simulate(seed=1).log, relloc.Settings())


@pytest.mark.parametrize("call, message", [
    (lambda s: relloc.process("log.csv"), "process: log must be a Log (read_log), got str"),
    (lambda s: relloc.process(s), "process: log must be a Log (read_log), got Simulation"),
    (lambda s: relloc.process(s.log, s.truth), "process: settings must be a Settings (Settings()), got Truth"),
    (lambda s: relloc.process(s.log, relloc.Settings(), s.truth.x), "truth must be a Truth (read_truth) or None, got ndarray"),
    (lambda s: relloc.simulate(5), "simulate takes a SimConfig"),
])
def test_a_wrong_argument_is_named(sim, call, message):
    with pytest.raises(TypeError) as err:
        call(sim)
    assert message in str(err.value)


@pytest.mark.parametrize("make, message", [
    (lambda: relloc.Settings(coordinates="polr"), "coordinates must be one of cartesian, polar, got 'polr'"),
    (lambda: relloc.Settings(second_order="no"), "second_order must be True or False, got 'no'"),  # it switched it on
    (lambda: relloc.Settings(late="ignore"), "late must be one of use, drop"),
    (lambda: relloc.SimConfig(rate=0.0), "rate must be a finite number > 0, got 0.0"),
    (lambda: relloc.SimConfig(kind="circle"), "kind must be one of random, circles"),
    (lambda: relloc.SimConfig(sigma_rho=-1.0), "sigma_rho must be a finite number >= 0"),
])
def test_settings_and_cases_are_checked_as_they_are_made(make, message):
    with pytest.raises(ValueError) as err:
        make()
    assert message in str(err.value)


def test_dropouts_have_the_commands_defaults_and_are_checked():
    from relloc.sim.dropouts import BURST_LENGTH, LATE_DELAY, Dropouts

    log = relloc.simulate(seed=1).log
    late = Dropouts(late_share=0.2).apply(log, 3)  # made no message late: its delay was 0
    assert Dropouts().late_delay == LATE_DELAY and np.mean(late.arrival > late.t) > 0.1
    assert Dropouts().burst_length == BURST_LENGTH and len(Dropouts(burst_count=3).apply(log, 3).t) < len(log.t)
    for kwargs, message in (({"range_loss": 1.2}, "range_loss must be in [0, 1)"),
                            ({"burst_target": "odom2"}, "burst_target must be one of ranges, odom1, both")):
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace(")", r"\)")):
            Dropouts(**kwargs)


def test_the_api_pages_examples_run_as_written(tmp_path, monkeypatch):
    """docs/api.md's code blocks, in order, in one namespace, from a folder holding a simulated
    log.csv and truth.csv: what the page shows works."""
    import re
    from pathlib import Path

    page = (Path(__file__).parent.parent / "docs" / "api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", page, re.S)
    assert len(blocks) == 4
    sim = relloc.simulate(seed=2)
    monkeypatch.chdir(tmp_path)
    relloc.write_log(sim.log, "log.csv")
    relloc.write_truth(sim.truth, "truth.csv")
    space = {}
    for block in blocks:
        exec(compile(block, "docs/api.md", "exec"), space)  # noqa: S102 - the page's own examples
    assert (tmp_path / "out" / "summary.json").exists() and (tmp_path / "fleet-out" / "summary.json").exists()
    assert len(space["rows"]) == 20 and all(np.isfinite(r[2:]).all() for r in space["rows"])
    assert space["smoothed"].position_rmse < space["filtered"].position_rmse
    best = space["result"].choice.best  # smoother.csv read back as it was written
    upper = np.triu_indices(3)  # the file holds the upper triangle
    assert np.array_equal(space["t"], best.t) and np.array_equal(space["P"][:, *upper], best.P[:, *upper])
    assert np.allclose(space["x"], best.x, rtol=0, atol=1e-12)  # the heading as written: wrapped
