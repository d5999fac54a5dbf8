"""Dropout transformations, and both estimators carrying on through them."""

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest

from relloc import Settings, simulate
from relloc.cli import main
from relloc.evaluation.metrics import errors, rmse
from relloc.filter.arrival import as_received
from relloc.geometry import wrap
from relloc.io.log import ODOM, RANGE, read_log, write_log
from relloc.pipeline import process
from relloc.sim import dropouts as D
from relloc.sim.scenario import load_scenario
from relloc.studies.experiment import Params


def test_range_loss_is_seeded_pure_and_keeps_the_first_range():
    log = simulate(seed=0).log
    a, b = D.lose_ranges(log, 0.5, 7), D.lose_ranges(log, 0.5, 7)
    assert np.array_equal(a.t, b.t) and len(log) == 3005  # input untouched
    kept = np.count_nonzero(a.kind == RANGE) / np.count_nonzero(log.kind == RANGE)
    assert 0.45 < kept < 0.55
    assert a.t[np.argmax(a.kind == RANGE)] == log.t[np.argmax(log.kind == RANGE)]
    assert np.count_nonzero(a.kind == ODOM) == np.count_nonzero(log.kind == ODOM)
    with pytest.raises(ValueError):
        D.lose_ranges(log, 1.0, 0)


def test_bursts_remove_what_they_say_and_gaps_find_them():
    log = simulate(seed=0).log
    spans = D.burst_spans(log, 3, 10.0, seed=1)
    assert spans.shape == (3, 2) and np.allclose(spans[:, 1] - spans[:, 0], 10.0)
    first_range = log.t[np.argmax(log.kind == RANGE)]
    # no overlap, after the first range, inside the log, at any seed (seed 1's draws alone are
    # 10 s apart: a placement that let bursts overlap passed on it; at 124 of seeds 0-199 they would)
    for seed in range(100):
        s = D.burst_spans(log, 3, 10.0, seed)
        assert np.all(s[1:, 0] >= s[:-1, 1]) and s[0, 0] > first_range and s[-1, 1] <= log.t[-1], (seed, s)
    out = D.lose_bursts(log, spans, "both")
    for start, end in spans:
        inside = (out.t > start) & (out.t < end)
        assert not np.any(inside & (out.kind == RANGE))
        assert not np.any(inside & (out.kind == ODOM) & (out.vehicle == 1))
        assert np.any(inside & (out.kind == ODOM) & (out.vehicle == 2))
    found = D.gaps(out.t[out.kind == RANGE])
    assert len(found) == 3 and np.allclose(found[:, 0], spans[:, 0], atol=0.11)
    with pytest.raises(ValueError):
        D.burst_spans(log, 11, 10.0, seed=0)


def test_estimators_carry_on_through_dropouts():
    """Half the ranges lost plus three 10 s bursts of lost ranges and vehicle-1 odometry."""
    sim = simulate(seed=3)
    log = D.PAPER_DROPOUTS.apply(sim.log, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = process(log, Settings(n_eta=36), sim.truth)
    best = result.choice.best
    assert np.all(np.isfinite(best.P)) and np.all(np.linalg.eigvalsh(best.P) > 0)
    v2 = np.unique(log.t[(log.kind == ODOM) & (log.vehicle == 2)])
    assert np.array_equal(best.t, v2)  # every output row, through the gaps too
    pos, _ = rmse(errors(best.t, best.x, sim.truth))
    assert pos < 3.0  # measured 2.10 m (no dropouts: 1.00 m)
    # inside a burst the covariance is wider than at the same time without the dropouts
    full = process(sim.log, Settings(n_eta=36)).choice.best
    spans = D.gaps(log.t[(log.kind == ODOM) & (log.vehicle == 1)])
    mid = np.searchsorted(best.t, spans.mean(axis=1))
    assert np.array_equal(full.t, best.t)
    assert np.all(np.linalg.det(best.P[mid]) > 2 * np.linalg.det(full.P[mid]))


def test_late_messages_filter_policies_and_the_smoother_ignores_them(tmp_path):
    from relloc import read_log, run_mhekf, write_log
    from relloc.smoother.solve import choose

    sim = simulate(seed=1)
    late = D.delay(sim.log, 0.2, 0.5, seed=2)
    assert late.has_late and np.array_equal(late.t, sim.log.t)
    assert np.mean(late.arrival[late.kind == RANGE] > late.t[late.kind == RANGE]) > 0.15
    write_log(late, tmp_path / "late.csv")
    back = read_log(tmp_path / "late.csv")
    assert np.array_equal(back.arrival, late.arrival)  # the optional arrival column round-trips
    settings = Settings(n_eta=36)
    for policy in ("use", "drop"):
        s = settings.replace(late=policy)
        received = as_received(late, policy)
        assert np.all(np.diff(received.t) >= 0)
        a = run_mhekf(late, s)
        # the filter on the late log is the filter on the log as received, times as it met them
        b = run_mhekf(replace(received, arrival=received.t.copy()), s)
        np.testing.assert_array_equal(a.x, b.x)
    dropped = as_received(late, "drop")
    assert len(dropped) < len(late)
    # the smoother places every message at its measurement time: lateness changes nothing
    bank = run_mhekf(sim.log, settings)
    on_time, delayed = choose(sim.log, bank, settings).best, choose(late, bank, settings).best
    np.testing.assert_allclose(on_time.x, delayed.x, atol=1e-9)


def test_the_smoothers_starts_are_the_filter_on_the_log_in_time_order():
    """A review's find: an arrival column alone changed the filter's candidates, so the smoother's
    start, and sent a fleet's vehicle to another basin (163 m off). Offline every message is at hand
    at its time: the smoother starts from the MHEKF on the log in time order, and its answer is the
    on-time log's; filter.csv stays the online filter's. Here paper case seed 1, 30 % of messages
    2 s late on average: the online candidates are 6, 5, 3, the on-time log's 8, 9, 11."""
    from relloc.pipeline import process, run_mhekf

    sim = simulate(seed=1)
    late = D.delay(sim.log, 0.3, 2.0, seed=2)
    settings = Settings()
    online = run_mhekf(late, settings, covariances=False)
    on_time = run_mhekf(sim.log, settings, covariances=False)
    top = settings.top_k, "chi", settings.candidate_spacing
    assert online.candidates(*top) != on_time.candidates(*top)
    a, b = process(late, settings), process(sim.log, settings)
    assert sorted(c.hypothesis for c in a.choice.candidates) == sorted(on_time.candidates(*top))
    np.testing.assert_array_equal(a.choice.best.x, b.choice.best.x)
    assert a.summary.smoother.cost == b.summary.smoother.cost
    assert not np.array_equal(a.bank.x, b.bank.x) and a.summary.filter.hypothesis == online.winner("chi")


def test_the_second_filter_run_is_named_on_its_progress_bar(capsys):
    """Where messages arrived late the MHEKF runs twice (as met, then in time order): the second
    bar says which it is (both read "filter")."""
    from relloc.filter.mhekf import offline_bank, run_mhekf

    late = D.delay(simulate(seed=1).log, 0.3, 2.0, seed=2)
    settings = Settings(n_eta=4)
    bank = run_mhekf(late, settings, covariances=False)
    capsys.readouterr()
    assert offline_bank(late, bank, settings, progress=True) is not bank
    assert "filter, in time order" in capsys.readouterr().err
    assert offline_bank(simulate(seed=1).log, bank, settings, progress=True) is bank  # on time: the bank itself


def test_as_received_on_a_small_example():
    from relloc.io.log import Log

    # ranges measured at 0, 1, 2, 3; the one of t = 1 arrives at 2.5
    log = Log.from_rows([0, 1, 2, 3], [RANGE] * 4, [0] * 4, [np.nan] * 4, [np.nan] * 4, [10, 11, 12, 13],
                        [np.nan] * 4, arrival=[0, 2.5, 2, 3])
    use = as_received(log, "use")
    assert use.range.tolist() == [10, 12, 11, 13] and use.t.tolist() == [0, 2, 2, 3]  # taken at 2 (latest time met)
    drop = as_received(log, "drop")
    assert drop.range.tolist() == [10, 12, 13]
    with pytest.raises(ValueError):
        as_received(log, "wait")


def test_odometry_loss_is_seeded_and_touches_only_that_vehicle():
    log = simulate(seed=0).log
    out = D.lose_odometry(log, 0.3, [5, 2], vehicle=1)
    assert np.array_equal(out.t, D.lose_odometry(log, 0.3, [5, 2], vehicle=1).t)
    mine = lambda lg: (lg.kind == ODOM) & (lg.vehicle == 1)  # noqa: E731
    kept = np.count_nonzero(mine(out)) / np.count_nonzero(mine(log))
    assert 0.65 < kept < 0.75
    assert out.t[np.argmax(mine(out))] == log.t[np.argmax(mine(log))]  # the first message stays
    assert np.count_nonzero(out.kind == RANGE) == np.count_nonzero(log.kind == RANGE)
    assert np.count_nonzero((out.kind == ODOM) & (out.vehicle == 2)) == np.count_nonzero((log.kind == ODOM) & (log.vehicle == 2))
    with pytest.raises(ValueError):
        D.lose_odometry(log, 1.0, 0)


def test_simulate_with_dropouts_gives_the_sweeps_run_with_that_seed(tmp_path):
    """`relloc simulate --range-loss R --bursts N ... --seed S` writes the log a sweep's run S
    estimates from: one way of seeding dropouts."""
    assert main(["simulate", "paper-mhekf", "--seed", "3", "--range-loss", "0.5", "--bursts", "2",
                 "--burst-length", "5", "--burst-target", "ranges", "--out", str(tmp_path)]) == 0
    written = read_log(tmp_path / "log.csv")
    params = Params(range_loss=0.5, burst_count=2, burst_length=5.0, burst_target="ranges")
    swept = params.dropouts.apply(simulate(load_scenario("paper-mhekf").sim, 3).log, 3)
    assert len(written) == len(swept) < len(simulate(load_scenario("paper-mhekf").sim, 3).log)
    for name in ("t", "kind", "vehicle"):
        assert np.array_equal(getattr(written, name), getattr(swept, name)), name
    assert np.allclose(written.range, swept.range, equal_nan=True, rtol=1e-12)


def test_ranges_at_or_below_zero_are_noisy_measurements(tmp_path):
    """The paper's hardware case (1 cm range noise) with a close pass made closer: ranges of
    -0.003 m and 0 m in the log are read, used as measured and counted; the smoother stays within
    2 cm, the filter where it is without them (issue: such a log was refused as corrupt). NaN and
    text stay errors (test_cli)."""
    scenario = load_scenario("paper-hardware")
    sim = simulate(scenario.sim, 1)
    rng = sim.log.kind == RANGE
    closest = np.flatnonzero(rng)[np.argsort(sim.log.range[rng])[:3]]  # the close pass's three shortest
    measured = sim.log.range.copy()
    measured[closest] = (-0.003, 0.0, -0.001)
    write_log(replace(sim.log, range=measured), tmp_path / "log.csv")
    log = read_log(tmp_path / "log.csv")
    assert np.count_nonzero(log.range[log.kind == RANGE] <= 0) == 3
    assert main(["process", str(tmp_path / "log.csv"), "--settings", "paper-hardware", "--out", str(tmp_path / "out"),
                 "--no-progress"]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["nonpositive_ranges"] == 3
    result, plain = (process(x, scenario.settings, sim.truth) for x in (log, sim.log))
    assert result.summary.smoother.accuracy.position_rmse < 0.02  # measured 3.4 mm (3.6 mm without them)
    # the paper's EKF over the whole run: 11.8 cm on this seed with and without them
    assert abs(result.summary.filter.accuracy.position_rmse - plain.summary.filter.accuracy.position_rmse) < 1e-3


def test_the_heading_rows_are_carried_to_the_first_range_by_the_turn_rates():
    """Heading rows at t = 0 and the first range 60 s later: the relative heading at that range
    (where the filter and the smoother start from it) is the truth's there, to the odometry's noise,
    not the one at t = 0 (a helper's finding while measuring mostly blind logs)."""
    sim = simulate(seed=2)
    log = sim.log.select((sim.log.kind != RANGE) | (sim.log.t >= 60.0))
    t0 = float(log.t[np.argmax(log.kind == RANGE)])
    truth = float(sim.truth.at([t0])[0, 2])
    at_zero = float(sim.truth.at([0.0])[0, 2])
    rows = sim.log.initial_heading()  # at t = 0: the heading rows' own noise
    assert abs(float(wrap(truth - at_zero))) > 0.5  # the vehicles turned apart meanwhile
    # the error at the first range is the rows' own, plus 60 s of turn-rate noise (0.035 rad sd)
    assert abs(float(wrap((log.initial_heading() - truth) - (rows - at_zero)))) < 0.1
    assert log.turned(1, t0, 0.0) == -log.turned(1, 0.0, t0)


@pytest.mark.parametrize("options, message", [
    (["--burst-length", "5"], "--burst-length without --bursts: no burst is lost"),
    (["--burst-target", "odom1"], "--burst-target without --bursts"),
    (["--late-delay", "1"], "--late-delay without --late: no message is late"),
    (["--late", "0.3", "--late-delay", "0"], "--late with --late-delay 0: no message is late"),
    (["--bursts", "1", "--burst-length", "200"], "1 burst of 200 s does not fit"),
])
def test_simulate_options_that_change_nothing_are_errors(tmp_path, capsys, options, message):
    """A review's find: these wrote a log with no dropout at all, where a sweep file refuses them."""
    from relloc.cli import main

    assert main(["simulate", "paper-mhekf", "--out", str(tmp_path / "sim"), *options]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and not (tmp_path / "sim").exists()
