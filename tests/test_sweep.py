"""Sweeps: strict sweep files, the resumable store, workers and Dask agreeing, the report."""

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

from relloc import progress as progress_module
from relloc.cli import main
from relloc.io.log import RANGE, read_log
from relloc.sim import dropouts
from relloc.sim.scenario import ScenarioError, load_scenario
from relloc.sim.simulator import simulate
from relloc.studies import experiment
from relloc.studies import sweep as sweep_module
from relloc.studies.experiment import Params
from relloc.studies.report import differences, report, stats
from relloc.studies.store import Store
from relloc.studies.sweep import load_sweep, params_key, run_sweep

TINY = """
name = "tiny"
description = "a short case for tests"

[simulation]
kind = "random"
duration = 20.0
rate = 5.0
separation = 50.0
sigma_v = 0.1
sigma_omega = 0.01
sigma_rho = 1.0

[estimator]
sigma_rho = 1.0
sigma_v = 0.1
sigma_omega = 0.01
p0_sigma_xy = 10.0
p0_sigma_dpsi = 0.0523599
top_k = 2

[sweep]
seeds = "0:5"
range_loss = [0.0, 0.5]
n_eta = 12
"""


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


def _csv(store_path, out):
    with Store(store_path, create=False) as store:
        report(store, out)
    return (out / "runs.csv").read_bytes()


def test_shipped_sweep_files_are_the_paper_case_along_their_axes():
    base = load_scenario("paper-mhekf")
    rate, bursts, hyp, late = (load_sweep(n) for n in ("dropout-rate", "dropout-bursts", "hypotheses", "dropout-late"))
    assert rate.axes == {"range_loss": tuple(round(0.1 * i, 1) for i in range(10))}
    assert bursts.axes == {"burst_length": (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0)}
    assert (bursts.fixed.burst_count, bursts.fixed.burst_target) == (3, "both")
    assert hyp.axes == {"n_eta": (6, 12, 18, 24, 36, 48, 72), "rule": ("chi", "likelihood")}
    assert late.axes == {"late_share": (0.0, 0.1, 0.2, 0.3, 0.5), "late": ("use", "drop")}
    assert late.fixed.late_delay == 1.0
    for sweep in (rate, bursts, hyp, late):
        assert sweep.scenario.sim == base.sim
        assert sweep.scenario.settings == base.settings.replace(n_eta=sweep.scenario.settings.n_eta)
        assert sweep.seeds == range(0, 20)
    assert len({rate.key, bursts.key, hyp.key, late.key}) == 4
    assert len(hyp.runs()) == 7 * 2 * 20


@pytest.mark.parametrize("edit, message", [
    (("n_eta = 12", "n_eta = 12\nburst_size = 3"), "[sweep] unknown key(s) burst_size"),
    (("[sweep]", "colour = 1\n[sweep]"), "unknown key(s) colour"),
    (("range_loss = [0.0, 0.5]", 'range_loss = "a lot"'), "range_loss must be a number, got \"a lot\""),
    (("range_loss = [0.0, 0.5]", "range_loss = true"), "range_loss must be a number, got true"),  # TOML's spelling
    (("range_loss = [0.0, 0.5]", "range_loss = [0.0, 1.0]"), "range_loss[1] must be in [0, 1)"),
    (("range_loss = [0.0, 0.5]", "range_loss = []"), "range_loss is an empty axis"),
    (("range_loss = [0.0, 0.5]", "range_loss = [0.5, 0.5]"), "range_loss repeats a value"),
    (("n_eta = 12", "n_eta = 2.5"), "n_eta must be a whole number >= 1, got 2.5"),
    (("n_eta = 12", 'rule = "best"'), "rule must be one of chi, likelihood, nis, got \"best\""),
    (("n_eta = 12", "burst_count = 2\nburst_length = [5.0, 10.0]"), "2 bursts of 10 s do not fit in the 20 s"),
    # the review's: lengths without a count ran the same runs twice, reported as two cases
    (("n_eta = 12", "burst_length = [2.0, 4.0]"), "burst_length is set but no run has burst_count set"),
    (("n_eta = 12", "burst_count = [0, 2]"), "burst_count is set but no run has burst_length set"),
    (("n_eta = 12", 'burst_target = ["both", "ranges"]'), "burst_target is set but no run has burst_count and "
                                                          "burst_length set"),
    (("n_eta = 12", "late_share = [0.1, 0.2]"), "late_share is set but no run has late_delay set"),
    (("n_eta = 12", 'n_eta = 12\nlate = ["use", "drop"]'), "late is set but no run has late_share and "
                                                                 "late_delay set"),
    (("n_eta = 12", 'late = "drop"'), "late is set but no run has late_share and late_delay set"),  # fixed too
    (("n_eta = 12", "late_share = 1.5\nlate_delay = 1.0"), "late_share must be in [0, 1], got 1.5"),
    (("n_eta = 12", 'late_share = 0.1\nlate_delay = 1.0\nlate = "keep"'), "late must be one of use, drop"),
    (('seeds = "0:5"', 'seeds = "5:5"'), "seeds 'A:B' need 0 <= A < B"),
    (("top_k = 2", "top_k = 2\nn_eta = 24"), "n_eta: also set in [estimator]"),
    (("[sweep]", "[nothing]"), "unknown key(s) nothing"),
])
def test_a_bad_sweep_file_is_a_clear_error_and_nothing_is_written(tmp_path, capsys, edit, message):
    path = tmp_path / "bad.toml"
    path.write_text(TINY.replace(*edit))
    with pytest.raises(ScenarioError) as err:
        load_sweep(path)
    assert message in str(err.value) and str(path) in str(err.value)
    with pytest.raises(ScenarioError) as err:  # the file's seeds too under --seeds (a review's: run without a word)
        load_sweep(path, "0:1")
    assert message in str(err.value)
    out = tmp_path / "results.sqlite"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert not out.exists()


def test_a_store_that_cannot_be_written_is_one_line_naming_out_before_anything(tiny, tmp_path, capsys):
    (tmp_path / "a-file").write_text("")
    for out, message in ((tmp_path, "is a folder; give the file to write"),
                         (tmp_path / "a-file" / "s.sqlite", "is not a folder")):
        assert main(["sweep", str(tiny), "--out", str(out)]) == 2
        printed = capsys.readouterr()  # the review's: the header, then "not a relloc result store"
        assert printed.out == "" and printed.err.startswith(f"relloc: error: --out {out}: ") and message in printed.err
        assert len(printed.err.splitlines()) == 1


def test_a_run_depends_only_on_its_inputs_and_drops_what_it_says(tiny):
    sweep = load_sweep(tiny)
    p0, seed = sweep.runs()[0]
    a = experiment.run(sweep.scenario.sim, sweep.scenario.settings, p0, seed)
    b = experiment.run(sweep.scenario.sim, sweep.scenario.settings, p0, seed)
    assert a["status"] == "ok" and a["metrics"] == b["metrics"]
    assert all(np.isfinite(v) for v in a["metrics"].values())
    half = experiment.run(sweep.scenario.sim, sweep.scenario.settings, replace(p0, range_loss=0.5), seed)["metrics"]
    assert a["metrics"]["ranges"] == 101 and 35 < half["ranges"] < 66
    assert a["metrics"]["hypotheses"] == 12
    assert params_key(replace(p0, range_loss=0)) == params_key(replace(p0, range_loss=0.0))


def test_a_runs_online_filter_metric_is_each_times_leader_scored_against_the_truth():
    """filter_online_*: the error of what a running MHEKF showed (each record time's leader), beside
    the end choice's over the whole run; seed 1 of the paper case, where the winner leads from 46.6 s."""
    case = load_scenario("paper-mhekf")
    sim = simulate(case.sim, 1)
    ev = experiment.evaluate(sim, sim.log, case.settings)
    bank, m = ev.bank, ev.metrics
    assert np.array_equal(bank.t, sim.truth.t)
    lead = bank.leaders()
    error = np.linalg.norm(bank.x[np.arange(len(bank.t)), lead, :2] - sim.truth.x[:, :2], axis=1)
    assert m["filter_online_position_rmse"] == pytest.approx(np.sqrt(np.mean(error**2)), rel=1e-9)
    end = np.linalg.norm(bank.x[:, bank.winner(), :2] - sim.truth.x[:, :2], axis=1)
    assert m["filter_position_rmse"] == pytest.approx(np.sqrt(np.mean(end**2)), rel=1e-9)
    after = bank.t >= bank.leads_from()
    assert bank.leads_from() == pytest.approx(46.6) and np.array_equal(error[after], end[after])
    assert m["filter_online_position_rmse"] > 2 * m["filter_position_rmse"]  # 13.87 m against 5.42 m


def test_a_changed_base_case_in_the_same_store_is_said_and_reported_apart(tiny, tmp_path, capsys):
    """A review: a sweep file edited and run into the same store began silently, and the report
    showed two sections of one name with nothing saying how they differ."""
    store = tmp_path / "s.sqlite"
    assert main(["sweep", str(tiny), "--out", str(store), "--seeds", "0:1", "--workers", "1", "--no-progress"]) == 0
    assert "another base case" not in capsys.readouterr().out
    tiny.write_text(TINY.replace("sigma_rho = 1.0\n\n[estimator]", "sigma_rho = 0.5\n\n[estimator]"))  # the simulation's
    assert main(["sweep", str(tiny), "--out", str(store), "--seeds", "0:1", "--workers", "1", "--no-progress"]) == 0
    assert "the store also holds tiny with another base case" in capsys.readouterr().out
    assert main(["report", str(store), "--out", str(tmp_path / "rep")]) == 0
    summary = (tmp_path / "rep" / "summary.md").read_text()
    assert summary.count("Differs from tiny-") == 2 and "simulation.sigma_rho 0.5 (there 1.0)" in summary
    assert "simulation.sigma_rho 1.0 (there 0.5)" in summary and "estimator.sigma_rho" not in summary


def test_base_cases_of_one_name_differ_in_what_their_key_hashes(tiny):
    """A review: runs of another results version were kept apart and reported with nothing said."""
    d = load_sweep(tiny).definition()
    older = {k: v for k, v in d.items() if k != "version"}  # an older relloc's definition: version 1
    assert differences({**d, "version": 2}, {"tiny-abc": older}) == "Differs from tiny-abc in results version 2 (there 1)"
    assert differences(d, {"tiny-abc": {**d, "fixed": {}}}) == "Differs from tiny-abc in nothing its definition records"


def test_a_sweeps_missing_runs_are_its_own_not_its_base_cases(tiny, tmp_path):
    """A review: after 10 runs of seeds 0:5, Ctrl-C in a sweep of seeds 5:6 said "10 of 2 runs"."""
    with Store(tmp_path / "s.sqlite") as store:
        run_sweep(load_sweep(tiny), store, workers=1, progress=False)
        later = load_sweep(tiny, seeds="5:6")
        assert later.key == load_sweep(tiny).key and later.missing(store.done(later.key)) == later.runs()
        assert load_sweep(tiny, seeds="3:6").missing(store.done(later.key)) == later.runs()


def test_a_report_of_an_unfinished_sweep_says_what_is_missing(tiny, tmp_path):
    """A review: a report of 10 of 16 runs said "10 runs", one case absent, another half there."""
    sweep = load_sweep(tiny)
    with Store(tmp_path / "s.sqlite") as store:
        run_sweep(sweep, store, workers=1, progress=False)
    lost = params_key(replace(sweep.fixed, range_loss=0.5))
    with sqlite3.connect(tmp_path / "s.sqlite") as db:
        db.execute("DELETE FROM runs WHERE params = ? AND seed >= 2", (lost,))
    with Store(tmp_path / "s.sqlite", create=False) as store, pytest.warns(UserWarning) as warned:
        report(store, tmp_path / "rep")
    said = "7 of the 10 runs its sweep asks for (seeds 0:5): range_loss 0.5 has 2 of 5 seeds; the same `relloc sweep`"
    assert said in (tmp_path / "rep" / "summary.md").read_text() and said in str(warned[0].message)
    with Store(tmp_path / "s.sqlite", create=False) as store:
        run_sweep(sweep, store, workers=1, progress=False)  # the same file goes on: finished, nothing said
    with Store(tmp_path / "s.sqlite", create=False) as store, warnings.catch_warnings():
        warnings.simplefilter("error")
        report(store, tmp_path / "rep")
    assert "Not finished" not in (tmp_path / "rep" / "summary.md").read_text()


def test_a_late_message_sweep_runs_as_simulate_late_and_keeps_older_keys(tiny, tmp_path, monkeypatch, capsys):
    """Late messages as sweep axes (late_share, late_delay, the filter's late policy): each run's log
    is `relloc simulate --late S --late-delay D --seed N`'s, what the filter meets changes with the
    policy, and a run without late messages keeps the key it had before these parameters existed."""
    assert params_key(Params(range_loss=0.5)) == json.dumps(
        {"burst_count": 0, "burst_length": 0.0, "burst_target": "both", "n_eta": None, "odom1_loss": 0.0,
         "outlier_share": None, "range_loss": 0.5, "rule": "chi"}, sort_keys=True)
    path = tmp_path / "late.toml"
    path.write_text(TINY.replace("range_loss = [0.0, 0.5]", 'late_share = [0.0, 0.3]\nlate_delay = 2.0\n'
                                                             'late = ["use", "drop"]'))
    sweep = load_sweep(path, seeds="0:2")
    assert len(sweep.runs()) == 6  # share 0: one case, whatever the policy (a second review: the same runs twice)
    # and its key the base case's: late axes added to a sweep reuse its runs
    base = replace(sweep.fixed, late_share=0.0, late_delay=0.0, late=None)
    assert params_key(replace(sweep.fixed, late_share=0.0, late="drop")) == params_key(base)
    assert "late" not in params_key(base)
    seen = {}
    real = experiment.evaluate

    def spy(sim, log, settings, rule="chi"):
        seen[int(np.count_nonzero(log.arrival > log.t)), settings.late] = log
        return real(sim, log, settings, rule)

    monkeypatch.setattr(experiment, "evaluate", spy)
    with Store(tmp_path / "late.sqlite") as store:
        assert run_sweep(sweep, store, workers=1, progress=False).failed == 0
        keys = {params for params, _ in store.done(sweep.key)}
    assert {k for k, _ in seen} >= {0} and len({k for k, _ in seen}) > 1  # runs with and without late messages
    assert {policy for _, policy in seen} == {"use", "drop"}
    assert {json.loads(k).get("late_share", "left out") for k in keys} == {0.3, "left out"}  # at 0, not in the key
    # a run's log is relloc simulate's with the same dropouts and seed
    assert main(["simulate", str(path), "--seed", "1", "--late", "0.3", "--late-delay", "2", "--out",
                 str(tmp_path / "sim")]) == 0
    simulated = read_log(tmp_path / "sim" / "log.csv")
    late = dropouts.Dropouts(late_share=0.3, late_delay=2.0).apply(simulate(sweep.scenario.sim, 1).log, 1)
    np.testing.assert_allclose(simulated.arrival, late.arrival, rtol=0, atol=1e-9)
    capsys.readouterr()
    drawn = {}
    from relloc.evaluation import plots
    real_plot = plots.sweep_axis
    monkeypatch.setattr(plots, "sweep_axis", lambda series, *a: drawn.update({a[0]: series}) or real_plot(series, *a))
    assert main(["report", str(tmp_path / "late.sqlite"), "--out", str(tmp_path / "rep")]) == 0
    along = drawn["share of messages that arrive late"]  # the run without late messages starts each policy's line
    assert sorted(along) == ["late drop", "late use"] and all(x == [0.0, 0.3] for x, _ in along.values())
    with open(tmp_path / "rep" / "runs.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert {r["late_share"] for r in rows} == {"0.0", "0.3"}
    assert {r["late_delay"] for r in rows} == {"0.0", "2.0"}
    assert {(r["late_share"], r["late"]) for r in rows} == {("0.0", ""), ("0.3", "use"), ("0.3", "drop")}
    summary = (tmp_path / "rep" / "summary.md").read_text()
    assert "### by late_share" in summary and "### by late\n" in summary and "### by late_delay" not in summary and (tmp_path / "rep" / "tiny-late_share.png").exists()
    # a store of runs without late messages gives the columns it gave before
    with Store(tmp_path / "plain.sqlite") as store:
        run_sweep(load_sweep(tiny, seeds="0:1"), store, workers=1, progress=False)
    assert main(["report", str(tmp_path / "plain.sqlite"), "--out", str(tmp_path / "rep2")]) == 0
    header = (tmp_path / "rep2" / "runs.csv").read_text().splitlines()[0]
    assert "late" not in header and "n_vehicles" not in header


def test_runs_with_outliers_are_keyed_by_the_gross_range_rule(tmp_path):
    """Which NLOS ranges io.gross leaves out changes a run's metrics (a review: resuming a sweep of
    outliers mixed two rules' runs): a sweep with outliers hashes the rule's version, one without
    keeps the hash it had."""
    import hashlib

    from relloc.io import gross

    def old_key(sweep):
        base = {"name": sweep.scenario.name, "simulation": asdict(sweep.scenario.sim),
                "estimator": asdict(sweep.scenario.settings), "version": sweep_module.RESULTS_VERSION}
        return hashlib.sha256(json.dumps(base, sort_keys=True).encode()).hexdigest()[:16]

    plain = tmp_path / "plain.toml"
    plain.write_text(TINY)
    outliers = tmp_path / "outliers.toml"
    outliers.write_text(TINY.replace("n_eta = 12", "n_eta = 12\noutlier_share = [0.0, 0.2]"))
    assert load_sweep(plain).key == old_key(load_sweep(plain))
    sweep = load_sweep(outliers)
    assert sweep.key != old_key(sweep) and sweep.definition()["gross_rule"] == gross.RULE
    assert "gross_rule" not in load_sweep(plain).definition()
    assert differences(sweep.definition(), {"old": {**sweep.definition(), "gross_rule": None}}) == (
        f"Differs from old in gross-range rule {gross.RULE} (there unset)")

    # the same for late messages: the smoother's starts changed (filter.mhekf.offline_bank)
    late = tmp_path / "late.toml"
    late.write_text(TINY.replace("n_eta = 12", "n_eta = 12\nlate_share = [0.0, 0.2]\nlate_delay = 1.0"))
    sweep = load_sweep(late)
    assert sweep.key != old_key(sweep) and sweep.definition()["late_starts"] == sweep_module.LATE_STARTS
    assert "late_starts" not in load_sweep(plain).definition()
    assert differences(sweep.definition(), {"old": {**sweep.definition(), "late_starts": None}}) == (
        f"Differs from old in late messages' smoother starts {sweep_module.LATE_STARTS} (there unset)")


def test_serial_and_pool_agree_and_a_second_run_does_only_what_is_missing(tiny, tmp_path):
    sweep = load_sweep(tiny)
    with Store(tmp_path / "a.sqlite") as a, Store(tmp_path / "b.sqlite") as b:
        first = run_sweep(sweep, a, workers=1, progress=False)
        assert (first.done, first.skipped, first.failed) == (10, 0, 0)
        assert run_sweep(sweep, b, workers=2, progress=False).done == 10
        again = run_sweep(sweep, a, workers=2, progress=False)
        assert (again.done, again.skipped) == (0, 10)
        more = run_sweep(load_sweep(tiny, seeds="0:7"), a, workers=1, progress=False)
        assert (more.done, more.skipped) == (4, 10)
        assert a.db.execute("SELECT count(*) FROM runs").fetchone()[0] == 14
    csv_a, csv_b = (_csv(tmp_path / f"{n}.sqlite", tmp_path / f"r{n}") for n in "ab")
    assert csv_b.count(b"\n") == 11
    seed = csv_b.splitlines()[0].split(b",").index(b"seed")
    assert [line for line in csv_a.splitlines() if line.split(b",")[seed] not in (b"5", b"6")] == csv_b.splitlines()

def test_dask_local_cluster_gives_the_same_runs_csv(tiny, tmp_path):
    distributed = pytest.importorskip("distributed")
    with Store(tmp_path / "serial.sqlite") as store:
        run_sweep(load_sweep(tiny), store, workers=1, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert main(["sweep", str(tiny), "--out", str(tmp_path / "dask.sqlite"), "--scheduler",
                     cluster.scheduler_address, "--no-progress"]) == 0
    assert _csv(tmp_path / "dask.sqlite", tmp_path / "rd") == _csv(tmp_path / "serial.sqlite", tmp_path / "rs")


def test_a_sweep_killed_part_way_then_run_again_gives_the_uninterrupted_runs_csv(tiny, tmp_path):
    text = TINY.replace('seeds = "0:5"', 'seeds = "0:12"')
    tiny.write_text(text)
    killed = tmp_path / "killed.sqlite"
    cmd = [sys.executable, "-m", "relloc.cli", "sweep", str(tiny), "--out", str(killed), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    stored, deadline = 0, time.monotonic() + 120
    while stored < 4 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
        if killed.exists():
            try:
                stored = sqlite3.connect(killed).execute("SELECT count(*) FROM runs").fetchone()[0]
            except sqlite3.OperationalError:  # not created yet
                pass
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    with Store(killed, create=False) as store:
        left = len(store.runs())
    assert 4 <= left < 24, left  # killed part way
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    with Store(tmp_path / "whole.sqlite") as store:
        run_sweep(load_sweep(tiny), store, workers=1, progress=False)
    assert _csv(killed, tmp_path / "rk") == _csv(tmp_path / "whole.sqlite", tmp_path / "rw")


def test_report_tables_match_runs_csv_and_failed_runs_are_counted(tiny, tmp_path, monkeypatch, capsys):
    real = experiment.evaluate

    def flaky(sim, log, settings, rule="chi"):
        if np.count_nonzero(log.kind == RANGE) % 2 == 0:
            raise ValueError("a graph that cannot be solved")
        return real(sim, log, settings, rule)

    monkeypatch.setattr(experiment, "evaluate", flaky)
    out = tmp_path / "r.sqlite"
    assert main(["sweep", str(tiny), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert main(["report", str(out), "--out", str(tmp_path / "rep")]) == 0
    with open(tmp_path / "rep" / "runs.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 10 and [r["seed"] for r in rows[:5]] == ["0", "1", "2", "3", "4"]
    failed = [r for r in rows if r["status"] == "failed"]
    assert 1 <= len(failed) <= 4 and all(r["range_loss"] == "0.5" for r in failed)  # 101 ranges without loss
    assert all("cannot be solved" in r["error"] and r["smoother_position_rmse"] == "" for r in failed)
    summary = (tmp_path / "rep" / "summary.md").read_text()
    for loss in ("0.0", "0.5"):
        group = [r for r in rows if r["range_loss"] == loss]
        ok = [float(r["smoother_position_rmse"]) for r in group if r["status"] == "ok"]
        online = [float(r["filter_online_position_rmse"]) for r in group if r["status"] == "ok"]
        success = sum(r["smoother_right_basin"] == "1" for r in group) / len(group)
        line = next(x for x in summary.splitlines() if x.startswith(f"| {loss} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == str(len(group)) and cells[-1] == str(len(group) - len(ok))
        assert cells[4] == f"{np.median(online):.2f}"
        assert cells[5] == f"{np.median(ok):.2f}" and cells[10] == f"{success:.0%}"
        done = [r for r in group if r["status"] == "ok"]  # the filter's flag: in the basin, then outside
        shares = [[r["filter_ambiguous"] == "1" for r in done if r["filter_right_basin"] == inside]
                  for inside in ("1", "0")]
        assert cells[9] == " / ".join(f"{np.mean(x):.0%}" if x else "-" for x in shares), cells
        assert cells[-2] == f"{sum(r['smoother_misfit'] == '1' for r in group) / len(group):.0%}"
    assert (tmp_path / "rep" / "tiny-range_loss.png").stat().st_size > 10_000
    # again into the same folder: a plot an earlier report listed and this one does not draw goes; a user's stays
    rep = tmp_path / "rep"
    (rep / "renamed-range_loss.png").write_bytes(b"an earlier report's")
    (rep / "mine.png").write_bytes(b"the user's")
    (rep / "summary.md").write_text(summary + "\n![renamed along range_loss](renamed-range_loss.png)\n")
    assert main(["report", str(out), "--out", str(rep)]) == 0
    assert sorted(p.name for p in rep.iterdir()) == ["mine.png", "runs.csv", "summary.md", "tiny-range_loss.png"]
    # a summary.md of the user's (not a report's): the images it links to stay (a review's find)
    (rep / "summary.md").write_text("# my notes\n![](mine.png)\n![](tiny-range_loss.png)\n")
    (rep / "tiny-range_loss.png").unlink()
    assert main(["report", str(out), "--out", str(rep)]) == 0
    assert sorted(p.name for p in rep.iterdir()) == ["mine.png", "runs.csv", "summary.md", "tiny-range_loss.png"]
    assert "failed" in capsys.readouterr().err
    # fixed: --retry-failed does those runs again, and only those
    monkeypatch.setattr(experiment, "evaluate", real)
    assert main(["sweep", str(tiny), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("0 runs done")
    assert main(["sweep", str(tiny), "--out", str(out), "--workers", "1", "--no-progress", "--retry-failed"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith(f"{len(failed)} runs done")
    with Store(out, create=False) as store:
        assert all(r.status == "ok" for r in store.runs()) and len(store.runs()) == 10


def test_stats_count_a_failed_run_as_no_success():
    from relloc.studies.store import Run

    ok = {m: 1.0 for m in experiment.METRICS}
    runs = [Run("s", "k", {}, 0, "ok", "", ok, 1.0), Run("s", "k", {}, 1, "failed", "x", {m: float("nan") for m in ok}, 1.0)]
    s = stats(runs)
    assert s["smoother_right_basin"] == 0.5 and s["smoother_position_rmse_median"] == 1.0 and s["failed"] == 1


def test_the_store_refuses_what_is_not_a_store(tmp_path, capsys):
    assert main(["report", str(tmp_path / "none.sqlite"), "--out", str(tmp_path / "rep")]) == 2
    assert "no such result store" in capsys.readouterr().err and not (tmp_path / "none.sqlite").exists()
    text = tmp_path / "notes.sqlite"
    text.write_text("not a database at all, just some words " * 40)
    assert main(["report", str(text), "--out", str(tmp_path / "rep")]) == 2
    assert "not a relloc result store" in capsys.readouterr().err
    other = tmp_path / "other.sqlite"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.commit()
    assert main(["sweep", "dropout-rate", "--out", str(other), "--seeds", "0:1"]) == 2
    assert "not a relloc result store" in capsys.readouterr().err


def test_progress_shows_runs_done_and_the_time_left(tiny, tmp_path, capsys):
    with Store(tmp_path / "p.sqlite") as store:
        run_sweep(load_sweep(tiny, seeds="0:2"), store, workers=1, progress=True)
    err = capsys.readouterr().err
    assert "tiny: 100%" in err and "4/4" in err and "run/s" in err and "<00:00" in err


def test_off_a_terminal_progress_is_a_line_now_and_then(tiny, tmp_path, capsys, monkeypatch):
    """A sweep run as a job (its stderr a log file) says how far it is, in plain lines, not a bar's redraws."""
    monkeypatch.setattr(progress_module, "LINE_SECONDS", 1e-6)
    with Store(tmp_path / "p.sqlite") as store:
        run_sweep(load_sweep(tiny, seeds="0:2"), store, workers=1, progress=None)
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert "\r" not in err
    assert lines[-1].startswith("tiny: 4 of 4 runs (100 %), 00:0") and lines[-1].endswith("about 00:00 left")
    assert len(lines) == len(set(lines)) >= 2  # each refresh once
    with Store(tmp_path / "q.sqlite") as store:
        run_sweep(load_sweep(tiny, seeds="0:2"), store, workers=1, progress=False)
    assert capsys.readouterr().err == ""
    # resumed, the lines count the whole sweep's runs, those already stored from the start (a
    # review's find: "3 of 8 runs" under a header of 20)
    with Store(tmp_path / "p.sqlite") as store:
        run_sweep(load_sweep(tiny, seeds="0:3"), store, workers=1, progress=None)
    lines = capsys.readouterr().err.splitlines()
    assert lines[-1].startswith("tiny: 6 of 6 runs (100 %), ") and not any(" of 2 runs" in x for x in lines), lines


def test_off_a_terminal_every_long_bar_writes_a_line_now_and_then_whatever_its_postfix(capsys, monkeypatch):
    """A walkthrough's find: off a terminal only a sweep said how far it was (a fleet's 4.5 minutes
    said nothing); every bar does now, once LINE_SECONDS have passed, and a postfix set each step
    (the smoother's hypothesis) forces no line (it wrote one a step)."""
    from relloc.progress import bar

    monkeypatch.setattr(progress_module, "LINE_SECONDS", 0.3)
    steps = bar(20, "step", "smoother", None)
    for i in range(20):
        time.sleep(0.05)
        steps.set_postfix_str(f"hypothesis {i}")
        steps.update()
    steps.close()
    lines = capsys.readouterr().err.splitlines()
    assert 1 <= len(lines) <= 6 and all(x.startswith("smoother: ") and " of 20 steps (" in x for x in lines), lines
    short = bar(3, "round", "noise from the log", None)  # done within LINE_SECONDS: no line
    for _ in range(3):
        short.set_postfix(sigma_rho="0.1 m")
        short.update()
    short.close()
    assert capsys.readouterr().err == ""


def _session(sid: int) -> list[int]:
    """The live processes of a session (a sweep started with start_new_session: it and its workers)."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            alive.append(int(stat.parent.name))
    return alive


def _stored(path) -> int:
    try:
        return sqlite3.connect(path).execute("SELECT count(*) FROM runs").fetchone()[0]
    except sqlite3.OperationalError:  # not created yet
        return 0


def _sweep_until(tiny, tmp_path, runs: int, duration: float = 120.0):
    """`relloc sweep` of 40 runs of `duration` s on 2 workers in its own session, once `runs` of them
    are stored (runs of 120 s take about 1.5 s each here)."""
    tiny.write_text(TINY.replace('seeds = "0:5"', 'seeds = "0:20"').replace("duration = 20.0", f"duration = {duration}"))
    out = tmp_path / "s.sqlite"
    cmd = [sys.executable, "-m", "relloc.cli", "sweep", str(tiny), "--out", str(out), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    while _stored(out) < runs and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None and len(_session(proc.pid)) >= 3, "the sweep and its two workers"
    return proc, out


def test_ctrl_c_stops_the_workers_within_seconds_and_keeps_every_finished_run(tiny, tmp_path):
    """Issue 21: Ctrl-C (SIGINT to the process group, as a terminal sends it) once printed
    `interrupted` while both workers carried on with every queued run for 45 s."""
    proc, out = _sweep_until(tiny, tmp_path, 1, duration=900.0)  # runs of about 10 s each
    before = _stored(out)
    os.killpg(proc.pid, signal.SIGINT)
    sent = time.monotonic()
    _, stderr = proc.communicate(timeout=60)
    assert time.monotonic() - sent < 4, "the sweep waited for its runs in progress"
    assert proc.returncode == 130 and stderr.strip().splitlines()[-1] == "relloc: interrupted", stderr
    deadline = time.monotonic() + 5
    while _session(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _session(proc.pid) == [], "a worker outlived the sweep"
    with Store(out, create=False) as store:
        runs = store.runs()
    assert before <= len(runs) < 40 and all(r.status == "ok" for r in runs)
    # what is kept and how to go on, before the interrupt's line (a review: it said only "interrupted")
    assert stderr.strip().splitlines() == [f"relloc: {len(runs)} of 40 runs are in {out}; the same command goes on "
                                           "from there", "relloc: interrupted"], stderr


def test_a_killed_sweep_leaves_no_orphan(tiny, tmp_path):
    """Issue 21: after SIGKILL of the sweep, its workers and the resource tracker lived on for minutes."""
    proc, _ = _sweep_until(tiny, tmp_path, 1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    while _session(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _session(proc.pid) == [], "orphans of the killed sweep"


def crashing_run(sim_config, settings, p, seed):
    """experiment.run, except that seed 2's worker dies of a segfault and seed 3 runs out of memory."""
    if seed == 2:
        os.kill(os.getpid(), signal.SIGSEGV)
    if seed == 3:
        def no_memory(*args, **kwargs):
            raise MemoryError("cannot allocate the bank")
        real, experiment.evaluate = experiment.evaluate, no_memory
        try:
            return experiment.run(sim_config, settings, p, seed)
        finally:
            experiment.evaluate = real
    return experiment.run(sim_config, settings, p, seed)


def test_a_worker_crash_is_that_runs_failure_and_the_sweep_goes_on(tiny, tmp_path):
    sweep = load_sweep(tiny, "0:6")
    with Store(tmp_path / "crash.sqlite") as store:
        outcome = run_sweep(sweep, store, workers=2, progress=False, runner=crashing_run)
        runs = {(r.params["range_loss"], r.seed): r for r in store.runs()}
    with Store(tmp_path / "serial.sqlite") as store:
        run_sweep(sweep, store, workers=1, progress=False)
        serial = {(r.params["range_loss"], r.seed): r for r in store.runs()}
    assert len(runs) == 12 and outcome.done == 12 and outcome.failed == 4
    for (loss, seed), r in runs.items():
        if seed == 2:
            assert r.status == "failed" and "the worker process died" in r.error
        elif seed == 3:
            assert r.status == "failed" and r.error == "MemoryError: cannot allocate the bank"
        else:
            assert r.status == "ok" and json.dumps(r.metrics) == json.dumps(serial[loss, seed].metrics)


def test_a_sweep_plot_draws_the_filter_online_and_one_legend_under_several_series(monkeypatch, tmp_path):
    from relloc.evaluation import plots

    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, rect=None: figures.append(fig))

    def point(online):
        s = {f"{name}_{q}": 1.0 for name in ("filter_position_rmse", "smoother_position_rmse") for q in ("median", "p90")}
        s.update(filter_online_position_rmse_median=online, filter_online_position_rmse_p90=online,
                 bound_position_rms_median=0.5, filter_right_basin=0.4, smoother_right_basin=1.0)
        return s

    plots.sweep_axis({"late drop": ([0, 1], [point(20.0)] * 2), "late use": ([0, 1], [point(30.0)] * 2)},
                     "share", "two series", tmp_path / "a.png")
    plots.sweep_axis({"": ([0, 1], [point(20.0)] * 2)}, "share", "one", tmp_path / "b.png")
    plots.sweep_axis({"": ([0, 1], [point(float("nan"))] * 2)}, "share", "an older store", tmp_path / "c.png")
    two, one, older = ([t.get_text() for t in legend.get_texts()] for legend in (
        figures[0].legends[0], figures[1].axes[0].get_legend(), figures[2].axes[0].get_legend()))
    online = "filter online (each time's leader), median"
    assert [x for x in two if x.startswith(online)] == [f"{online} (late drop)", f"{online} (late use)"]
    assert len(two) == 8 and all(ax.get_legend() is None for ax in figures[0].axes)
    assert online in one and len(one) == 4 and online not in older and len(older) == 3
    drawn = {line.get_label(): line.get_ydata() for line in figures[1].axes[0].lines}
    assert list(drawn[online]) == [20.0, 20.0]


def test_a_runs_filter_nees_vs_smoother_is_relloc_process_s():
    """runs.csv's filter_nees_vs_smoother is summary.json's filter_vs_smoother.filter_nees of relloc
    process on the same log (a review's find: recording another figure under it passed every test)."""
    from relloc import process, simulate
    from relloc.sim.scenario import load_scenario
    from relloc.studies.experiment import evaluate

    scenario = load_scenario("paper-mhekf")
    sim = simulate(scenario.sim, 2)
    row = evaluate(sim, sim.log, scenario.settings).metrics
    summary = process(sim.log, scenario.settings).summary
    assert row["filter_nees_vs_smoother"] == pytest.approx(summary.filter_vs_smoother.filter_nees, rel=1e-9)
    assert row["filter_nees_vs_smoother"] > 100  # seed 2: the filter 30 m off, outside its region throughout
