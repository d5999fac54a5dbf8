"""Ranges no motion explains (relloc.io.gross): left out before the work, counted and warned of."""

import argparse
import json
import warnings

import numpy as np
import pytest

from relloc.cli import _settings, main
from relloc.io.gross import gross, gross_rows, without_gross
from relloc.io.log import RANGE, write_log, write_truth
from relloc.sim.fleet import simulate_fleet
from relloc.sim.scenario import load_scenario
from relloc.sim.simulator import simulate


def test_a_spike_is_gross_and_a_jump_the_motion_explains_is_not():
    t = np.array([0.0, 1.0, 2.0, 3.0, 63.0, 64.0, 65.0])
    r = np.array([100.0, 101.0, 900.0, 102.0, 500.0, 501.0, 502.0])  # a spike at 2 s; 60 s blind, then 400 m on
    ends = np.tile([1, 2], (len(t), 1))
    speeds = np.array([0.0, 5.0, 5.0])  # 10 m/s apart at most: 60 s explains 400 m
    assert gross(t, r, ends, speeds, 1.0).tolist() == [False, False, True, False, False, False, False]
    assert not gross(t, r, ends, np.zeros(3), 50.0).any()  # within 20 sigma_rho of its neighbours
    first = np.array([5000.0, 101.0, 102.0, 103.0])  # the first range (the MHEKF's circle) against the next two
    assert gross(t[:4], first, ends[:4], speeds, 1.0).tolist() == [True, False, False, False]
    assert gross(t[:4], first[::-1], ends[:4], speeds, 1.0).tolist() == [False, False, False, True]  # the last
    two = np.array([100.0, 101.0, 900.0, 800.0, 102.0, 103.0, 104.0])  # two bad in a row (a review's: kept,
    assert gross(np.arange(7.0), two, ends, speeds, 1.0).tolist() == [False, False, True, True, False, False, False]
    two[4:] = 500.0, 501.0, 502.0  # every hypothesis diverged), but not where the motion could explain them
    assert not gross(t, two, ends, speeds, 1.0).any()
    three = np.array([100.0, 101.0, 900.0, 900.0, 900.0, 102.0, 103.0])
    assert gross(np.arange(7.0), three, ends, speeds, 1.0).tolist() == [False, False, True, True, True, False, False]
    four = np.array([100.0, 101.0, 900.0, 900.0, 900.0, 900.0, 102.0, 103.0])  # longer: the kernel's
    assert not gross(np.arange(8.0), four, np.tile([1, 2], (8, 1)), speeds, 1.0).any()
    second = np.array([100.0, 900.0, 900.0, 102.0, 103.0, 104.0])  # the first is judged by the next two, unless bad
    assert gross(np.arange(6.0), second, ends[:6], speeds, 1.0).tolist() == [False, True, True, False, False, False]
    # a second review's: two bad readings that agree made the good ones between them a run
    for bad in ([100.0, 100.2, 0.0, 100.1, 100.0, 0.0, 100.3, 100.2],  # two sentinels three apart: them alone
                [100.0, 100.2, 0.0, 100.1, 100.0, 0.0, 100.3, 100.2, 0.0, 100.1, 100.2, 0.0, 100.0]):
        flags = gross(np.arange(len(bad)) * 0.1, np.array(bad), np.tile([1, 2], (len(bad), 1)), speeds, 1.0)
        assert np.flatnonzero(flags).tolist() == [i for i, r in enumerate(bad) if r == 0.0]
    for short in ([0.0, 100.0, 100.1, 0.0], [100.0, 0.0, 0.1, 100.1]):  # four readings, two and two: no telling
        assert not gross(np.arange(4) * 0.1, np.array(short), ends[:4], speeds, 1.0).any(), short
    five = np.array([0.0, 100.0, 100.1, 100.2, 0.0])  # three that agree: the two others go
    assert gross(np.arange(5) * 0.1, five, ends[:5], speeds, 1.0).tolist() == [True, False, False, False, True]
    # ranges of other links are not neighbours
    mixed = np.array([[1, 2], [1, 2], [2, 3], [1, 2], [1, 2], [1, 2], [1, 2]])
    assert not gross(t, r, mixed, np.full(4, 5.0), 1.0)[2]


@pytest.mark.parametrize("name", ["paper-mhekf", "paper-hardware", "dropout-rate"])
def test_simulated_logs_have_no_gross_range(name):
    scenario = load_scenario(name)
    for seed in range(10):
        log = simulate(scenario.sim, seed).log
        assert without_gross(log, scenario.settings.sigma_rho)[1] == 0, seed


def test_one_range_of_90_km_is_left_out_and_the_answer_is_the_logs_without_it(tmp_path):
    """One corrupt range drove every hypothesis of the filter to diverge (433 m RMSE against 4.7 m)."""
    sim = simulate(load_scenario("paper-mhekf").sim, seed=1)
    log = sim.log
    spiked = log.select(np.ones(len(log.t), bool))
    at = np.flatnonzero(log.kind == RANGE)[299]
    spiked.range[at] = 90000.0
    keep = np.ones(len(log.t), bool)
    keep[at] = False
    write_log(log.select(keep), tmp_path / "clean.csv")  # the log without that range
    write_log(spiked, tmp_path / "spiked.csv")
    write_truth(sim.truth, tmp_path / "truth.csv")
    summaries = {}
    for name in ("clean", "spiked"):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert main(["process", str(tmp_path / f"{name}.csv"), "--truth", str(tmp_path / "truth.csv"), "--out",
                         str(tmp_path / name), "--settings", "paper-mhekf", "--no-progress"]) == 0
        said = [str(w.message) for w in caught if "no motion explains" in str(w.message)]
        assert said == ([] if name == "clean" else [
            f"{tmp_path / 'spiked.csv'}: 1 range(s) no motion explains left out (each, alone or in a run of up to 3, "
            f"jumps from the readings beside it on its link by more than the vehicles could move): "
            f"t = {log.t[at]:.13g} s: 90000 m"])
        summaries[name] = json.loads((tmp_path / name / "summary.json").read_text())
    clean, spiked = summaries["clean"], summaries["spiked"]
    assert (clean["gross_ranges"], spiked["gross_ranges"]) == (0, 1)
    for who in ("filter", "smoother"):
        assert spiked[who]["accuracy"] == clean[who]["accuracy"]
    assert spiked["smoother"]["cost"] == clean["smoother"]["cost"]


def test_a_gross_first_range_does_not_size_the_defaults():
    """The defaults' guesses are sized from the first range (settings.for_log): from the first of
    those motion explains, not a corrupt one (9 km a guess for a 90 km reading)."""
    log = simulate(load_scenario("paper-mhekf").sim, seed=1).log
    first = np.flatnonzero(log.kind == RANGE)[0]
    spiked = log.select(np.ones(len(log.t), bool))
    spiked.range[first] = 90000.0
    keep = np.ones(len(log.t), bool)
    keep[first] = False
    args = argparse.Namespace(settings=None, n_eta=None, n_psi=None)
    assert _settings(args, spiked, None) == _settings(args, log.select(keep), None) != _settings(args, log, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert without_gross(spiked, 1.0)[1] == 1
    assert len(caught) == 1


def test_jumps_next_to_each_other_are_kept_and_their_link_named():
    """Readings jumping back and forth, or a good one between two bad: no telling which are the bad,
    so none is left out (all 8 of 10, or the good 100.1 with the two zeros, were)."""
    ends, speeds = np.tile([1, 2], (10, 1)), np.ones(3)
    erratic = []
    assert not gross(np.arange(10) * 0.1, np.array([10.0, 40.0] * 5), ends, speeds, 1.0, erratic).any()
    assert erratic == [(1, 2, 8)]
    sentinel = np.array([100.0, 100.2, 0.0, 100.1, 0.0, 100.3, 100.2])
    assert not gross(np.arange(7) * 0.1, sentinel, ends[:7], speeds, 1.0).any()
    one = sentinel.copy()
    one[4] = 100.0  # one zero alone: it goes
    assert gross(np.arange(7) * 0.1, one, ends[:7], speeds, 1.0).tolist() == [False, False, True] + [False] * 4
    both = np.concatenate([sentinel, [100.1, 100.2, 5000.0, 100.3, 100.2]])  # and a spike alone on the same link
    erratic = []
    flags = gross(np.arange(12) * 0.1, both, np.tile([1, 2], (12, 1)), speeds, 1.0, erratic)
    assert np.flatnonzero(flags).tolist() == [9] and erratic == [(1, 2, 3)]


def test_a_fleets_gross_range_is_its_links_and_counted():
    from relloc.fleet_pipeline import process_fleet

    scenario = load_scenario("fleet-4")
    cfg = scenario.fleet
    sim = simulate_fleet(type(cfg)(**{**cfg.__dict__, "n_vehicles": 3, "radius": np.inf, "unseen_mean": 0.0,
                                     "motion": type(cfg.motion)(**{**cfg.motion.__dict__, "duration": 30.0})}), 0)
    log = sim.log
    ranges = np.flatnonzero(log.kind == RANGE)
    spiked = log.select(np.ones(len(log.t), bool))
    at = ranges[len(ranges) // 2]
    spiked.range[at] = 90000.0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cleaned, n = without_gross(spiked, scenario.settings.sigma_rho, "fleet.csv")
    a, b = (log.vehicles[i] for i in (log.vehicle[at], log.peer[at]))
    assert n == 1 and len(cleaned.t) == len(log.t) - 1 and not np.any(cleaned.range == 90000.0)
    assert [str(w.message).split(":")[0] for w in caught] == ["fleet.csv"] and {a, b} <= set(log.vehicles)
    assert without_gross(log, scenario.settings.sigma_rho)[1] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = process_fleet(spiked, scenario.settings, workers=1)
    assert got.summary["gross_ranges"] == 1 and len(got.fleet.t) == len(log.t) - 1


def test_auto_noise_leaves_out_what_no_motion_explains_at_the_noise_it_found():
    """A review's find: without settings the gross check ran at the paper's sigma_rho alone, so on
    ranges of 0.1 m noise a 22 m reading among 3 m ones was kept. Here the paper case with a
    sigma_rho five times its own given: a reading 60 m off passes the check at 5 m (100 m of
    margin) and not at the 1 m the noise estimate finds."""
    from relloc.pipeline import process
    from relloc.settings import Settings

    log = simulate(seed=1).log
    ranges = np.flatnonzero(log.kind == RANGE)
    bad = ranges[40]
    log.range[bad] += 60.0
    log.range[ranges[[80, 82]]] += 200.0  # two jumps with a good reading between: kept, warned of once
    given = Settings(sigma_rho=5.0)
    assert bad not in gross_rows(log, given.sigma_rho) and bad in gross_rows(log, 1.0)
    with pytest.warns(UserWarning) as caught:
        got = process(log, given, auto_noise=True)
    said = [str(w.message) for w in caught]
    assert [m for m in said if "no motion explains left out" in m] == [
        f"the log (at the sigma_rho estimated, {got.summary.settings.sigma_rho:.4g} m): 1 range(s) no motion "
        f"explains left out (each, alone or in a run of up to 3, jumps from the readings beside it on its link by "
        f"more than the vehicles could move): t = {log.t[bad]:.13g} s: {log.range[bad]:.6g} m"]
    assert len([m for m in said if "next to each other" in m]) == 1, said  # a review's: twice, word for word
    assert got.summary.gross_ranges == 1 and got.summary.settings.sigma_rho < 1.5
    assert process(log, given).summary.gross_ranges == 0
