"""The command line as a user runs it: demo, simulate, filter, and clean errors for bad input."""

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from relloc.cli import _table, main
from relloc.evaluation import plots
from relloc.evaluation.agreement import agreement
from relloc.evaluation.metrics import RuleSummary
from relloc.filter.bank import check_finite
from relloc.io.log import (
    ESTIMATE_COLUMNS,
    HEADING,
    ODOM,
    PROCESS_OUTPUTS,
    RANGE,
    Log,
    LogError,
    first_range,
    log_settings,
    read_estimates,
    read_log,
    record_times,
    write_log,
)
from relloc.pipeline import strict_json
from relloc.settings import Settings
from relloc.sim.scenario import load_scenario
from relloc.sim.simulator import SimConfig, simulate

ROOT = Path(__file__).resolve().parent.parent


def relloc(*args, cwd):
    return subprocess.run([sys.executable, "-m", "relloc.cli", *args], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONWARNINGS": "error::RuntimeWarning"})


DEMO_FILES = ("log.csv", "truth.csv", "filter.csv", "smoother.csv", "summary.json", "errors.png", "paths.png",
              "fig02.png", "fig04.png", "fig07.png", "fig08.png", "fig09.png", "fig10.png")


def check_demo(run, out: Path) -> None:
    """The demo's files are there and its table puts filter against smoother, each scored."""
    assert run.returncode == 0, run.stderr
    for name in DEMO_FILES:
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    rows = {line.split()[0]: line.split() for line in run.stdout.splitlines() if line.split()[:1] in (["filter"], ["smoother"])}
    for name in ("filter", "smoother"):  # hypothesis, position RMSE, heading RMSE, NEES, right basin
        hyp, pos, hdg, nees, basin = rows[name][1:6]
        accuracy = summary[name]["accuracy"]
        assert int(hyp) == summary[name]["hypothesis"]
        assert float(pos) == pytest.approx(accuracy["position_rmse"], abs=0.006)
        assert float(hdg) == pytest.approx(math.degrees(accuracy["heading_rmse"]), abs=0.006)
        assert float(nees) == pytest.approx(accuracy["mean_nees"], abs=0.006)
        assert basin in ("yes", "no")
    # the paper's case, seed 1: the smoother in the right basin and better than the filter
    assert rows["smoother"][5] == "yes"
    assert summary["smoother"]["accuracy"]["position_rmse"] < summary["filter"]["accuracy"]["position_rmse"]
    assert "chi" in run.stdout and "likelihood" in run.stdout and str(out) in run.stdout
    assert "\nright basin: the filter's final position within 5 m of the truth" in run.stdout  # the legend
    online = next(line for line in run.stdout.splitlines() if line.startswith("online: "))  # a running MHEKF's
    assert online.endswith(f"position RMSE {summary['filter']['online_accuracy']['position_rmse']:.2f} m")
    # beside the NEES against the truth, what a log without it shows (measured: 3.70 against 4.56)
    assert (f"\nwithout the truth, the filter's NEES with the smoother for it: "
            f"{summary['filter_vs_smoother']['filter_nees']:.2f} (") in run.stdout


def test_demo_runs_from_a_clean_folder(tmp_path):
    run = relloc("demo", cwd=tmp_path)
    check_demo(run, tmp_path / "relloc-demo")
    assert run.stderr == ""


def test_simulate_then_filter_writes_the_contract_file(tmp_path, capsys):
    assert main(["simulate", "paper-mhekf", "--seed", "3", "--out", str(tmp_path / "sim")]) == 0
    capsys.readouterr()
    assert main(["filter", str(tmp_path / "sim" / "log.csv"), "--out", str(tmp_path / "est"),
                 "--truth", str(tmp_path / "sim" / "truth.csv"), "--settings", "paper-mhekf"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("settings: paper-mhekf\n")  # which settings, as process says
    assert "\nonline: hypothesis " in printed and "each time's leader: position RMSE" in printed  # as process
    with open(tmp_path / "est" / "filter.csv") as handle:
        rows = list(csv.reader(handle))
    assert tuple(rows[0]) == ESTIMATE_COLUMNS
    data = np.array(rows[1:], dtype=float)
    log_rows = list(csv.DictReader(open(tmp_path / "sim" / "log.csv")))
    v2_times = sorted({float(r["t"]) for r in log_rows if r["type"] == "odom" and r["vehicle"] == "2"})
    assert np.array_equal(data[:, 0], v2_times)  # one row per vehicle-2 odom message, sorted
    assert np.all(np.abs(data[:, 3]) <= np.pi)
    assert np.all(data[:, [4, 7, 9]] > 0)  # variances


def test_process_by_the_likelihood_rule_picks_filter_csv_and_the_smoothers_candidates_by_it(tmp_path, capsys):
    """relloc process --rule (as relloc filter's): paper case seed 5, where the chi-count's winner
    (10) and the likelihood's (9) differ, and so do their top three."""
    from relloc.cli import parser
    from relloc.pipeline import run_mhekf

    assert main(["simulate", "paper-mhekf", "--seed", "5", "--out", str(tmp_path / "sim")]) == 0
    log = read_log(tmp_path / "sim" / "log.csv")
    settings = load_scenario("paper-mhekf").settings
    bank = run_mhekf(log, settings, False, covariances=False)
    bank = bank.with_covariances(log, settings, [bank.winner("likelihood")])
    chi, likelihood = (bank.candidates(settings.top_k, r, settings.candidate_spacing) for r in ("chi", "likelihood"))
    assert bank.winner("chi") != bank.winner("likelihood") and set(chi) != set(likelihood)
    assert parser().parse_args(["process", "x", "--out", "o", "--rule", "nis"]).rule == "likelihood"  # the old name
    capsys.readouterr()
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--settings", "paper-mhekf", "--rule", "nis",
                 "--truth", str(tmp_path / "sim" / "truth.csv"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    f = summary["filter"]
    # filter.csv's hypothesis, as a fleet's filter_hypothesis (a review's: it was the chi-count's)
    assert f["rule"] == "likelihood" and f["hypothesis"] == f["hypothesis_nis"] == bank.winner("likelihood")
    assert f["chi_count"] == bank.chi[-1, bank.winner("likelihood")] and f["leads_from"] == bank.leads_from("likelihood")
    assert sorted(c["hypothesis"] for c in summary["smoother"]["candidates"]) == sorted(likelihood)
    assert f"online: hypothesis {bank.winner('likelihood')} leads from " in printed
    rows = np.loadtxt(tmp_path / "out" / "filter.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(rows[:, 1:4], bank.estimate("likelihood")[1], rtol=0, atol=1e-9)
    with pytest.raises(SystemExit):
        main(["process", str(tmp_path / "sim" / "log.csv"), "--rule", "best", "--out", str(tmp_path / "o2")])
    assert "invalid choice: 'best'" in capsys.readouterr().err and not (tmp_path / "o2").exists()

HEAD = "t,type,vehicle,v,omega,range,psi\n0,odom,1,1,0,,\n"
BAD_LOGS = {
    "unknown type": ("t,type,vehicle,v,omega,range,psi\n0,odom,1,1,0,,\n0,odom,2,1,0,,\n0.1,rnage,,,,5,\n", ":4: column 'type'"),
    "not a number": ("t,type,vehicle,v,omega,range,psi\n0,odom,1,fast,0,,\n", ":2: column 'v'"),
    "vehicle 3": ("t,type,vehicle,v,omega,range,psi\n0,odom,3,1,0,,\n", ":2: column 'vehicle'"),
    "missing column": ("t,type,vehicle,v,omega,range\n0,odom,1,1,0,\n", ":1: header lacks column(s) psi"),
    "misspelt column": ("t,type,vehicle,v,omgea,range,psi\n0,odom,1,1,0,,\n",
                        ":1: header lacks column(s) omega (it has 'omgea', which is not one of its columns)"),
    "short row": ("t,type,vehicle,v,omega,range,psi\n0,odom,1\n", ":2: short row"),
    "no range": ("t,type,vehicle,v,omega,range,psi\n0,odom,1,1,0,,\n0,odom,2,1,0,,\n", "no range row"),
    "no odometry of vehicle 1": ("t,type,vehicle,v,omega,range,psi\n0,odom,2,1,0,,\n0,range,,,,5,\n", "no odom row for vehicle 1"),
    "empty": ("", "empty file"),
    "nan": ("t,type,vehicle,v,omega,range,psi\nnan,odom,1,1,0,,\n", ":2: column 't': not finite"),
    # issue 21's rows that were accepted silently
    "misspelt optional column": ("t,type,vehicle,v,omega,range,psi,arival\n0,odom,1,1,0,,,\n",
                                 ":1: unknown column(s) 'arival'"),
    "long row": (HEAD + "0,odom,2,1,0,,,7\n", ":3: long row: 8 fields, header has 7"),
    "odom row with a range": (HEAD + "0,odom,2,1,0,5,\n", ":3: column 'range': an odom row leaves range empty"),
    "range row with a vehicle": (HEAD + "0,odom,2,1,0,,\n0.1,range,1,,,5,\n",
                                 ":4: column 'vehicle': a range row leaves vehicle empty"),
    "two vehicle-2 odom rows at one t": (HEAD + "0,odom,2,1,0,,\n0.1,range,,,,5,\n0,odom,2,2,0,,\n",
                                         ":5: vehicle 2 has two different odom rows at t = 0.0 s (the other: line 3)"),
    "all rows at one t": (HEAD + "0,odom,2,1,0,,\n0,range,,,,5,\n", "every row is at t = 0.0 s"),
    "ranges before odometry": ("t,type,vehicle,v,omega,range,psi\n0,range,,,,5,\n10,odom,1,1,0,,\n10,odom,2,1,0,,\n"
                               "10.1,range,,,,5,\n", ":2: a range at t = 0.0 s, before any odom row (the first: line 3"),
    "a fleet log": ("t,type,vehicle,v,omega,range,psi,peer\n0,odom,1,1,0,,,\n0,odom,2,1,0,,,\n0.1,range,1,,,5,,3\n",
                    "log.csv: a fleet log (a peer column): relloc filter reads pair logs; relloc process reads fleet logs"),
    "underscore digits": (HEAD + "0,odom,2,1_00,0,,\n", ":3: column 'v': not a number: '1_00'"),
    "unicode digits": (HEAD + "0,odom,2,\u0661,0,,\n", ":3: column 'v': not a number"),
    "carriage returns only": ("t,type,vehicle,v,omega,range,psi\r0,odom,1,1,0,,\r", ":1: a carriage return inside a line"),
}


@pytest.mark.parametrize("case", sorted(BAD_LOGS))
def test_bad_logs_end_in_one_clear_line(tmp_path, case):
    text, expected = BAD_LOGS[case]
    (tmp_path / "log.csv").write_text(text)
    run = relloc("filter", "log.csv", "--out", "est", cwd=tmp_path)
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("relloc: error: log.csv") and expected in lines[0], run.stderr
    assert not (tmp_path / "est" / "filter.csv").exists()


def test_binary_log_is_refused(tmp_path):
    (tmp_path / "log.csv").write_bytes(b"t,type\n\xff\xfe\x00\x01")
    run = relloc("filter", "log.csv", "--out", "est", cwd=tmp_path)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1 and "not a text file" in run.stderr


def test_a_huge_sparse_or_one_line_file_is_refused_from_its_first_bytes(tmp_path):
    """Issue 21: a 2 GB sparse file was read whole (2.2 GB of memory, 24 s) before its error."""
    with open(tmp_path / "sparse.csv", "wb") as handle:
        handle.truncate(2 * 1024**3)  # all NUL, no disk used
    (tmp_path / "one-line.csv").write_bytes(b"t,type,vehicle,v,omega,range,psi\n" + b"1" * 50_000_000)
    for name, expected in (("sparse.csv", "sparse.csv:1: not a text file (NUL bytes)"),
                           ("one-line.csv", "one-line.csv:2: not a log line (longer than 65536 bytes)")):
        code = ("import sys; from relloc.cli import main; status = main(sys.argv[1:]); "  # peak memory, in kB
                "print(next(line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM'))); "
                "sys.exit(status)")
        run = subprocess.run([sys.executable, "-c", code, "process", name, "--out", "out"], cwd=tmp_path,
                             capture_output=True, text=True)
        assert run.returncode == 2 and run.stderr.strip() == f"relloc: error: {expected}", run.stderr
        assert int(run.stdout) < 200_000, "kB: the file was read whole"  # the interpreter and numpy: ~30 MB


def test_lenient_turns_an_unknown_column_into_a_warning(tmp_path):
    text = ("t,type,vehicle,v,omega,range,psi,note\n0,odom,1,1,0,,,a\n0,odom,2,1,0,,,b\n0.1,range,,,,5,,c\n"
            "0.2,odom,1,1,0,,,\n0.2,odom,2,1,0,,,\n0.3,range,,,,5.1,,\n")
    (tmp_path / "log.csv").write_text(text)
    run = relloc("filter", "log.csv", "--out", "est", "--lenient", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert "relloc: warning: log.csv:1: unknown column(s) 'note'" in run.stderr and (tmp_path / "est" / "filter.csv").exists()


BAD_SCENARIOS = {
    "unknown key": ('name = "x"\n[simulation]\nkind = "random"\nduration = 10.0\nrate = 10.0\nsigma_v = 0.1\n'
                    'sigma_omega = 0.01\nsigma_rho = 1.0\nspeeed = 3.0\n[estimator]\n', "unknown key(s) speeed"),
    "missing key": ('name = "x"\n[simulation]\nkind = "random"\n[estimator]\n', "missing key(s) duration"),
    "wrong type": ('name = "x"\n[simulation]\nkind = "random"\nduration = "long"\nrate = 10.0\nsigma_v = 0.1\n'
                   'sigma_omega = 0.01\nsigma_rho = 1.0\n[estimator]\n', "duration must be a number"),
    "unknown option": ('name = "x"\n[simulation]\nkind = "random"\nduration = 10.0\nrate = 10.0\nsigma_v = 0.1\n'
                       'sigma_omega = 0.01\nsigma_rho = 1.0\n[estimator]\nsigma_rho = 1.0\nsigma_v = 0.1\n'
                       'sigma_omega = 0.01\np0_sigma_xy = 10.0\np0_sigma_dpsi = 0.05\ncoordinates = "spherical"\n',
                       "coordinates must be one of cartesian, polar"),
    "not toml": ("name = \n", "not valid TOML"),
    "no such file": (None, "no such scenario file"),
}


def test_a_settings_name_of_no_shipped_scenario_lists_the_shipped_ones(tmp_path):
    """A scenario named, of none shipped (`paper`): the names there are, in one line; --version says the version."""
    run = relloc("simulate", "paper", "--out", "o", cwd=tmp_path)
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert "paper: no such scenario file, nor one of that name in scenarios/ (" in run.stderr
    assert "paper-hardware, paper-mhekf, paper-single" in run.stderr
    run = relloc("--version", cwd=tmp_path)
    assert run.returncode == 0 and re.fullmatch(r"relloc \d+\.\d+\.\d+\n", run.stdout), run.stdout


@pytest.mark.parametrize("command", ["filter", "process"])
def test_a_misspelt_settings_name_is_the_error_before_the_log_is_read(tmp_path, capsys, command):
    """A review's: relloc process of a fleet log read the log and truth, printed its fleet line and
    loaded GTSAM before it found --settings nosuch (6 s)."""
    (tmp_path / "log.csv").write_text("t,type,vehicle,v,omega,range,psi,peer\nnot a log\n")
    assert main([command, str(tmp_path / "log.csv"), "--settings", "nosuch", "--out", str(tmp_path / "o")]) == 2
    printed = capsys.readouterr()
    assert printed.out == "" and printed.err.startswith("relloc: error: nosuch: no such scenario file"), printed
    assert not (tmp_path / "o").exists()


def test_times_on_an_epoch_clock_are_printed_as_time_into_the_log_too():
    from relloc.io.log import into_log

    assert into_log(1248444190.25, 1248444187.156) == "t = 1248444190 s (3.1 s into the log)"  # a recording's
    assert into_log(46.6, 0.0) == "t = 46.6 s"  # a simulation's clock starts at 0


@pytest.mark.parametrize("case", sorted(BAD_SCENARIOS))
def test_bad_scenarios_end_in_one_clear_line(tmp_path, case):
    text, expected = BAD_SCENARIOS[case]
    if text is not None:
        (tmp_path / "s.toml").write_text(text)
    run = relloc("simulate", "s.toml", "--out", "sim", cwd=tmp_path)
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "s.toml" in lines[0] and expected in lines[0], run.stderr
    assert not (tmp_path / "sim").exists()


BAD_OPTIONS = [  # (command, the option the one line names)
    (["filter", "log.csv", "--out", "o", "--n-eta", "0"], "--n-eta"),
    (["process", "log.csv", "--out", "o", "--n-psi", "0"], "--n-psi"),
    (["filter", "log.csv", "--out", "o", "--n-eta", "-1"], "--n-eta"),
    (["process", "log.csv", "--out", "o", "--n-psi", "-1"], "--n-psi"),
    (["filter", "log.csv", "--out", "o", "--n-eta", "100000000"], "--n-eta"),
    (["import", "mrclam", "data", "--pair", "1,2", "--out", "l.csv", "--odom-rate", "-5"], "--odom-rate"),
    (["import", "mrclam", "data", "--pair", "1,2", "--out", "l.csv", "--heading-sigma", "-1"], "--heading-sigma"),
    (["simulate", "paper-mhekf", "--out", "o", "--outliers", "-1"], "--outliers"),
    (["simulate", "paper-mhekf", "--out", "o", "--burst-length", "-3"], "--burst-length"),
    (["simulate", "paper-mhekf", "--out", "o", "--range-loss", "1"], "--range-loss"),
    (["simulate", "paper-mhekf", "--out", "o", "--late", "nan"], "--late"),
    (["sweep", "dropout-rate", "--out", "s.sqlite", "--workers", "0"], "--workers"),
]


@pytest.mark.parametrize("command, option", BAD_OPTIONS, ids=[" ".join(c[:1] + c[-2:]) for c, _ in BAD_OPTIONS])
def test_bad_options_end_in_one_line_naming_the_option(tmp_path, command, option):
    (tmp_path / "log.csv").write_text("t,type,vehicle,v,omega,range,psi\n0,odom,1,1,0,,\n")
    run = relloc(*command, cwd=tmp_path)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(lines) == 1 and f"argument {option}:" in lines[0], run.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv"]  # nothing written


def test_import_mrclam_refuses_a_seed_without_heading_noise(tmp_path, capsys):
    """A review's: --seed without --heading-sigma was accepted, though it changes nothing (simulate
    refuses its no-op options the same way)."""
    out = tmp_path / "l.csv"
    assert main(["import", "mrclam", str(tmp_path), "--pair", "1,2", "--out", str(out), "--seed", "3"]) == 2
    err = capsys.readouterr().err
    assert err == "relloc: error: --seed without --heading-sigma: no heading noise is drawn, so it changes nothing\n"
    assert not out.exists()


def test_a_bank_too_large_for_memory_is_refused_before_it_is_built(tmp_path):
    """--n-eta within its bound, but with --n-psi a bank no machine holds: one line, at once."""
    assert main(["simulate", "paper-single", "--seed", "1", "--out", str(tmp_path)]) == 0
    run = relloc("filter", "log.csv", "--out", "o", "--n-eta", "100000", "--n-psi", "3600", cwd=tmp_path)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(lines) == 1 and "use fewer hypotheses (n_eta, n_psi)" in lines[0], run.stderr
    assert not (tmp_path / "o").exists()


BAD_SETTINGS = ["sigma_rho = 0", "sigma_rho = nan", "sigma_rho = inf", "sigma_rho = 1e-300", "p0_sigma_xy = 0",
                "alpha = 1.5", "speed_scale = 0", "slip = -1.0"]


@pytest.mark.parametrize("line", BAD_SETTINGS)
def test_settings_values_are_checked_at_load(tmp_path, line):
    """A settings file's sigma of 0, nan, inf or 1e-300 (and other out-of-range values): one line
    naming the file and the key, exit 2, nothing written, before any filtering."""
    (tmp_path / "bad.toml").write_text(f"[estimator]\n{line}\n")
    assert main(["simulate", "paper-single", "--seed", "1", "--out", str(tmp_path)]) == 0
    for command in ("filter", "process"):  # process once hung in the marginals, or wrote `cost nan`
        run = relloc(command, "log.csv", "--settings", "bad.toml", "--out", "o", cwd=tmp_path)
        lines = run.stderr.strip().splitlines()
        key = line.split()[0]
        assert run.returncode == 2 and len(lines) == 1, run.stderr
        assert "bad.toml: [estimator] " + key + " must be" in lines[0], lines[0]
        assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["1e300", "-1e308", "5000"])
def test_an_implausible_odometry_value_is_an_error_naming_its_line(tmp_path, value):
    """v = 1e300 once overflowed the filter and wrote NaN and negative variances with exit 0."""
    assert main(["simulate", "paper-single", "--seed", "1", "--out", str(tmp_path)]) == 0
    lines = (tmp_path / "log.csv").read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if ",odom,1," in line and i > 20)
    fields = lines[row].split(",")
    fields[3] = value
    lines[row] = ",".join(fields)
    (tmp_path / "log.csv").write_text("\n".join(lines) + "\n")
    run = relloc("process", "log.csv", "--out", "o", cwd=tmp_path)
    err = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(err) == 1, run.stderr
    assert f"log.csv:{row + 1}: column 'v'" in err[0] and "plausible" in err[0], err[0]
    assert not (tmp_path / "o").exists()


def test_summary_json_is_strict_and_says_why_a_value_is_null():
    nulls = {}
    out = strict_json({"a": {"b": math.nan, "c": [1.0, math.inf]}, "d": 2}, nulls=nulls)
    assert out == {"a": {"b": None, "c": [1.0, None]}, "d": 2}
    assert nulls == {"a.b": "not a finite number (nan)", "a.c[1]": "not a finite number (inf)"}
    json.loads(json.dumps(out, allow_nan=False))


def test_a_numerical_failure_is_an_error_not_a_nan_output():
    t, x, P = np.arange(3.0), np.zeros((3, 3)), np.broadcast_to(np.eye(3), (3, 3, 3)).copy()
    P[2, 1, 1] = math.nan
    with pytest.raises(ValueError, match="the smoother's estimate or covariance is not finite from t = 2 s on"):
        check_finite("the smoother", t, x, P)


def test_the_printed_table_wraps_the_heading():
    """A heading that went round many times is printed wrapped, as filter.csv holds it (it was
    printed as 4126.33 deg)."""
    bank = type("Bank", (), {"n": 1, "n_ranges": np.array([5]), "diverged": np.array([False]), "rho0": 3.0, "t0": 0.0,
                             "t": np.array([0.0])})
    rule = RuleSummary("chi", 0, 1.0, np.array([1.0, 2.0, math.radians(4126.33)]))
    row = _table(bank, [rule]).splitlines()[-1].split()
    assert float(row[-1]) == pytest.approx(4126.33 - 11 * 360, abs=0.01)


def test_process_into_an_earlier_out_leaves_no_stale_file_and_a_failure_leaves_it_as_it_was(tmp_path, monkeypatch):
    """Twice into one --out, first with --truth, then without: truth.tum goes (it once stayed). A
    run that fails while writing leaves the folder as the last good run left it, and no staging folder."""
    assert main(["simulate", "paper-mhekf", "--seed", "3", "--out", str(tmp_path / "sim")]) == 0
    log, truth, out = str(tmp_path / "sim" / "log.csv"), str(tmp_path / "sim" / "truth.csv"), tmp_path / "out"
    quick = ["--no-progress", "--no-auto-noise", "--no-calibrate"]  # what is written where is the test, not the noise
    assert main(["process", log, "--truth", truth, "--out", str(out), "--n-eta", "12", *quick]) == 0
    assert (out / "truth.tum").exists()
    assert main(["process", log, "--out", str(out), "--n-eta", "12", *quick]) == 0
    assert not (out / "truth.tum").exists() and (out / "smoother.tum").exists()
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken(*args, **kwargs):
        raise ValueError("the disk is full")

    monkeypatch.setattr(plots, "relative_paths", broken)
    assert main(["process", log, "--truth", truth, "--out", str(out), "--n-eta", "24", *quick]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "sim"]


def test_process_removes_what_an_earlier_fleet_run_wrote_and_keeps_other_files(tmp_path):
    """A pair's run into a folder where a fleet's run was: the fleet's per-vehicle files (those of
    the vehicles its summary.json names) and map go (evo would read them as this run's); a file of
    the user's stays, whatever its name."""
    assert main(["simulate", "paper-mhekf", "--seed", "3", "--out", str(tmp_path / "sim")]) == 0
    out = tmp_path / "out"
    out.mkdir()
    earlier = ["smoother_3.tum", "filter_3.tum", "truth_4.tum", "map.png"]
    mine = ["notes.txt", "smoother_3.tum.bak", "truth_gt.tum", "smoother_9.tum"]
    for name in earlier + mine:
        (out / name).write_text("an earlier run's")
    # a summary of before they listed their outputs: every name a run of either kind writes
    (out / "summary.json").write_text(json.dumps({"frame": "1", "vehicles": {"3": {}, "4": {}}, "settings": {}}))
    quick = ["--n-eta", "12", "--no-progress", "--no-auto-noise", "--no-calibrate"]
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--out", str(out), *quick]) == 0
    names = {p.name for p in out.iterdir()}
    assert names == (set(PROCESS_OUTPUTS) - {"truth.tum"}) | set(mine)
    summary = json.loads((out / "summary.json").read_text())
    assert "vehicles" not in summary and summary["outputs"] == sorted(set(PROCESS_OUTPUTS) - {"truth.tum"})
    # a review's find: a user's truth.tum and map.png went for their names, where no relloc run wrote them
    own = tmp_path / "own"
    own.mkdir()
    for name in ("truth.tum", "map.png", "smoother_3.tum", "notes.txt"):
        (own / name).write_text("the user's")
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--out", str(own), *quick]) == 0
    assert {p.name for p in own.iterdir()} == set(PROCESS_OUTPUTS) | {"map.png", "smoother_3.tum", "notes.txt"}
    assert (own / "truth.tum").read_text() == "the user's"
    # again, over the summary of its own run: what it lists goes where not written again, no other file
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--out", str(own), *quick]) == 0
    assert {p.name for p in own.iterdir()} == set(PROCESS_OUTPUTS) | {"map.png", "smoother_3.tum", "notes.txt"}
    assert (own / "map.png").read_text() == "the user's" == (own / "truth.tum").read_text()
    (own / "summary.json").write_text(json.dumps({"vehicles": {"3": {}}}))  # not relloc's: no settings
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--out", str(own), *quick]) == 0
    assert (own / "smoother_3.tum").exists() and (own / "map.png").exists()


def test_process_and_filter_refuse_an_output_that_would_replace_what_they_read(tmp_path, capsys):
    """A review's find: the log as --out's smoother.csv and the truth as its filter.csv were both
    overwritten (exit 0), and the next run failed on them; now one line before any work, as import's."""
    assert main(["simulate", "paper-mhekf", "--seed", "3", "--out", str(tmp_path / "sim")]) == 0
    same = tmp_path / "same"
    same.mkdir()
    (same / "smoother.csv").write_bytes((tmp_path / "sim" / "log.csv").read_bytes())
    (same / "filter.csv").write_bytes((tmp_path / "sim" / "truth.csv").read_bytes())
    (same / "truth_4.tum").write_bytes((tmp_path / "sim" / "log.csv").read_bytes())
    before = {p.name: p.read_bytes() for p in same.iterdir()}
    capsys.readouterr()
    for command, log, truth, what in (("process", "smoother.csv", None, "the log"),
                                      ("process", "truth_4.tum", None, "the log"),  # a fleet's name
                                      ("filter", "smoother.csv", "filter.csv", "the truth")):
        args = [command, str(same / log), "--out", str(same), "--no-progress"]
        assert main(args + (["--truth", str(same / truth)] if truth else [])) == 2
        err = capsys.readouterr().err
        replaced = same / (truth or log)
        assert err.startswith(f"relloc: error: --out {same}: an output would replace {replaced}, {what}"), err
    assert {p.name: p.read_bytes() for p in same.iterdir()} == before
    # reached through a link (a review's find: it passed)
    (tmp_path / "link.csv").symlink_to(same / "smoother.csv")
    assert main(["process", str(tmp_path / "link.csv"), "--out", str(same), "--no-progress"]) == 2
    assert f"an output would replace {tmp_path / 'link.csv'}, the log" in capsys.readouterr().err
    # a folder where a fleet's per-vehicle file goes: before the work (it failed after it, half moved in)
    (same / "smoother_2.tum").mkdir()
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--out", str(same), "--no-progress"]) == 2
    assert f"{same / 'smoother_2.tum'} is a folder, where the output file smoother_2.tum goes" in capsys.readouterr().err


def test_a_truth_that_covers_none_of_the_log_is_one_line_before_any_work(tmp_path, capsys):
    assert main(["simulate", "paper-mhekf", "--seed", "3", "--out", str(tmp_path / "sim")]) == 0
    truth = tmp_path / "sim" / "truth.csv"
    lines = truth.read_text().splitlines()
    shifted = tmp_path / "shifted.csv"
    shifted.write_text("\n".join([lines[0]] + [f"{float(line.split(',')[0]) + 1000:g},{line.split(',', 1)[1]}"
                                                for line in lines[1:]]) + "\n")
    for command in ("process", "filter"):
        capsys.readouterr()
        assert main([command, str(tmp_path / "sim" / "log.csv"), "--truth", str(shifted), "--out",
                     str(tmp_path / command), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{shifted}: the truth (t = 1000 to 1100 s) covers none of the log's" in err
        assert not (tmp_path / command).exists()
    # a truth of the log's start only, before its first range: it covers none of what is scored
    sim = simulate(load_scenario("paper-mhekf").sim, seed=3)
    write_log(sim.log.select((sim.log.kind != RANGE) | (sim.log.t >= 20.0)), tmp_path / "late.csv")
    early = tmp_path / "early.csv"
    early.write_text("\n".join([lines[0]] + [line for line in lines[1:] if float(line.split(",")[0]) < 15]) + "\n")
    for command in ("process", "filter"):
        capsys.readouterr()
        assert main([command, str(tmp_path / "late.csv"), "--truth", str(early), "--out", str(tmp_path / command),
                     "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "covers none of the log's times (t = 20 to 100 s)" in err, err
        assert not (tmp_path / command).exists()
    # a truth of the first half only: scored over it, and said so (a review's: a one-row truth scored without a word)
    half = tmp_path / "half.csv"
    half.write_text("\n".join([lines[0]] + [line for line in lines[1:] if float(line.split(",")[0]) <= 50]) + "\n")
    log = read_log(tmp_path / "sim" / "log.csv")
    times = record_times(log)
    inside = int(np.count_nonzero(times <= 50.0))
    with pytest.warns(UserWarning) as caught:
        assert main(["filter", str(tmp_path / "sim" / "log.csv"), "--truth", str(half), "--out", str(tmp_path / "h"),
                     "--no-progress"]) == 0
    said = [str(w.message) for w in caught]
    assert (f"{half}: the truth covers {inside} of the {len(times)} times estimated ({100 * inside / len(times):.0f} "
            "%; the truth t = 0 to 50 s, the estimates 0 to 100 s): the scores are over those times alone, a final "
            "error at the last of them") in said, said


@pytest.mark.parametrize("make, message", [
    (lambda d: (d / "out").write_text("x"), "exists and is not a folder"),
    (lambda d: (d / "afile").write_text("x"), "afile is not a folder"),
    (lambda d: (d / "out" / "summary.json").mkdir(parents=True), "is a folder, where the output file summary.json goes"),
])
def test_a_bad_out_is_one_line_before_any_work(tmp_path, make, message):
    assert main(["simulate", "paper-single", "--seed", "1", "--out", str(tmp_path)]) == 0
    make(tmp_path)
    target = "afile/sub" if "afile" in message else "out"
    run = relloc("process", "log.csv", "--out", target, cwd=tmp_path)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(lines) == 1 and message in lines[0], run.stderr


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
def test_an_out_that_cannot_be_made_is_refused_as_root_too():
    """A review's find: the check asked os.access, which says yes to root anywhere, so --out /proc/x
    ran the work and then failed without naming --out. The check makes a folder and removes it."""
    from relloc.io.log import check_out

    with pytest.raises(ValueError, match=r"^--out /proc/relloc-out: cannot write in /proc$"):
        check_out("/proc/relloc-out")
    with pytest.raises(ValueError, match=r"^--out /proc: cannot write in it$"):
        check_out("/proc")


def test_a_store_that_cannot_be_opened_to_write_is_refused_before_the_sweep(tmp_path, monkeypatch):
    """A sweep's store is written in place: before any run it is opened to append, nothing
    written (tried, as --out's folder is by _can_write); the refusal is simulated here, as the
    tests may run as root, who can write any file of tmp_path."""
    import relloc.io.log as io_log

    store = tmp_path / "s.sqlite"
    store.write_bytes(b"x")
    assert io_log.check_file_out(store, in_place=True) == store and store.read_bytes() == b"x"

    def refused(path, mode="r", *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(io_log, "open", refused, raising=False)
    with pytest.raises(ValueError, match=r"^--out .*s\.sqlite: cannot write it \(Permission denied\)$"):
        io_log.check_file_out(store, in_place=True)


@pytest.mark.slow
def test_ctrl_c_at_any_moment_of_process_is_one_line_and_130(tmp_path):
    """Issue 21: Ctrl-C in the first two seconds of `relloc process` once gave, one try in seven, a
    traceback from inside `import gtsam` or numba's llvmlite; later ones left some outputs behind.
    (From 0.5 s on: the interpreter's own start, before relloc's first line, is Python's; a loaded
    machine may take a few tenths of a second over it.) Python's fault handler on: a crash shows
    where it was in the message. Interrupted inside numba's first compilation, one try in about 30
    ended by numba's "RuntimeError: no compiled object yet", or an llvmlite finaliser's error after
    the one line, or "free(): double free" (SIGABRT) as the interpreter collected llvmlite's objects
    at exit (CI saw SIGSEGV twice); now the interrupt is the command's whatever error it became,
    finalisers' errors after it are dropped, and the process ends without the teardown (40 of 40)."""
    assert main(["simulate", "paper-mhekf", "--seed", "2", "--out", str(tmp_path / "sim")]) == 0
    env = dict(os.environ, PYTHONFAULTHANDLER="1")
    endings = []
    warm = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.4, 1.6, 1.8, 2.1, 2.4, 2.9, 3.5, 4.2)
    cold = (1.5, 2.0, 2.5, 3.0, 3.5)  # with numba's cache empty: inside its first compilation
    for i, delay in enumerate(warm + cold):
        out = tmp_path / f"out{i}"
        cache = {"NUMBA_CACHE_DIR": str(tmp_path / f"numba{i}")} if i >= len(warm) else {}
        proc = subprocess.Popen([sys.executable, "-m", "relloc", "process", str(tmp_path / "sim" / "log.csv"),
                                 "--out", str(out), "--n-eta", "36", "--no-progress"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                env={**env, **cache})
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGINT)  # as a terminal sends it: to the process group
        _, stderr = proc.communicate(timeout=120)
        endings.append(proc.returncode)
        if proc.returncode == 130:
            assert stderr == "relloc: interrupted\n", (delay, stderr)
            # nothing, or (interrupted once the outputs were moved in, while printing) all of them
            written = sorted(p.name for p in out.iterdir()) if out.exists() else []
            assert written in ([], sorted(set(PROCESS_OUTPUTS) - {"truth.tum"})), (delay, written)
        else:  # finished before the interrupt
            assert proc.returncode == 0 and "Traceback" not in stderr, (delay, stderr)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no staging folder left
    assert endings.count(130) >= 8 and endings[len(warm):] == [130] * len(cold), endings


def test_a_command_shows_its_warnings_and_not_unclosed_files():
    """Ctrl-C inside numba's first compilation left a .pyc it was reading unclosed, and the command's
    'always' filter printed Python's ResourceWarning for it above `relloc: interrupted` (found with
    numba's cache emptied before each interrupt); Python itself ignores these by default. (In a
    process of its own: pytest records the warnings of the tests it runs.)"""
    script = """if True:
        import sys, warnings
        import relloc.cli as cli

        def command(args):
            warnings.warn("unclosed file <_io.BufferedReader name='x.pyc'>", ResourceWarning)
            warnings.warn("3 ranges dropped", UserWarning)
            warnings.warn("3 ranges dropped", UserWarning)  # each time, not once
            return 0

        cli.cmd_demo = command
        sys.exit(cli.main(["demo"]))
    """
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and run.stderr == "relloc: warning: 3 ranges dropped\n" * 2, run.stderr


@pytest.mark.parametrize("args, message", [
    (["simulate", "paper-single", "--out", "afile"], "--out afile: exists and is not a folder"),
    (["simulate", "paper-single", "--out", "afile/sub"], "--out afile/sub: afile is not a folder"),
    (["filter", "log.csv", "--out", "afile"], "--out afile: exists and is not a folder"),
    (["import", "mrclam", "nowhere", "--pair", "1,2", "--out", "adir"], "--out adir: is a folder; give the file"),
    (["import", "mrclam", "nowhere", "--pair", "1,2", "--out", "afile/log.csv"], "afile is not a folder"),
    (["import", "mrclam", "nowhere", "--pair", "1,2", "--out", "l.csv", "--truth", "adir"], "--truth adir: is a folder"),
    (["demo", "--out", "afile"], "--out afile: exists and is not a folder"),
    (["figures", "--out", "afile"], "--out afile: exists and is not a folder"),
    (["report", "r.sqlite", "--out", "afile"], "--out afile: exists and is not a folder"),
])
def test_every_command_checks_its_out_before_any_work(tmp_path, args, message):
    """Issue 21: `--out` an existing file or under one, `import --out` a folder: a traceback, after the work."""
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    run = relloc(*args, cwd=tmp_path)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and lines == [f"relloc: error: {message}"] or (
        run.returncode == 2 and len(lines) == 1 and message in lines[0]), run.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "afile"]


@pytest.mark.parametrize("row, message", [
    ("1.0 5 2.5", "Robot1_Measurement.dat:3: 3 fields, expected 4"),
    ("1.0 5 x 0.1", "Robot1_Measurement.dat:3: not a number in '1.0 5 x 0.1'"),
    ("1.0 5 inf 0.1", "Robot1_Measurement.dat:3: not finite: '1.0 5 inf 0.1'"),
])
def test_a_fault_in_an_mrclam_table_names_its_file_and_line(tmp_path, capsys, row, message):
    """The tables are read by numpy's parser; a fault is found again line by line, to be named."""
    (tmp_path / "Barcodes.dat").write_text("# subject barcode\n1 5\n2 14\n")
    (tmp_path / "Robot1_Measurement.dat").write_text(f"# t subject range bearing\n0.5 14 2.0 0.1\n{row}\n")
    assert main(["import", "mrclam", str(tmp_path), "--pair", "1,2", "--out", str(tmp_path / "log.csv")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "log.csv").exists()


def test_an_mrclam_barcode_on_two_subjects_is_an_error_and_a_byte_order_mark_no_fault(tmp_path, capsys):
    """A fuzz's finds: Barcodes.dat giving robot 2 robot 1's barcode was read without a word (robot
    2's sightings went to robot 1), and a UTF-8 byte-order mark was "not text"."""
    from relloc.io.mrclam import _barcodes

    (tmp_path / "Barcodes.dat").write_bytes(b"\xef\xbb\xbf# subject barcode\n1 5\n2 14\n")
    assert _barcodes(tmp_path) == {1: 5, 2: 14}
    (tmp_path / "Barcodes.dat").write_text("# subject barcode\n1 5\n2 5\n")
    assert main(["import", "mrclam", str(tmp_path), "--pair", "1,2", "--out", str(tmp_path / "log.csv")]) == 2
    assert "Barcodes.dat: barcode 5 is both subject 1's and 2's" in capsys.readouterr().err


def test_an_import_whose_log_no_file_may_hold_names_the_data_not_out(tmp_path, capsys):
    """A fuzz's find: an MR.CLAM odometry time of 1e13 s was imported, and process then refused the
    log naming the imported file; now the import refuses it, naming the data folder."""
    tables = {"Barcodes.dat": "1 5\n2 14\n", "Robot1_Odometry.dat": "0.0 0.1 0.0\n0.5 0.1 0.0\n1e13 0.1 0.0\n",
              "Robot2_Odometry.dat": "0.0 0.1 0.0\n0.5 0.1 0.0\n", "Robot1_Measurement.dat": "0.6 14 2.0 0.1\n",
              "Robot2_Measurement.dat": "0.7 5 2.0 0.1\n", "Robot1_Groundtruth.dat": "0.0 0 0 0\n1.0 0.1 0 0\n",
              "Robot2_Groundtruth.dat": "0.0 0 0 0\n1.0 0.1 0 0\n"}
    for name, text in tables.items():
        (tmp_path / name).write_text("# a header\n" + text)
    assert main(["import", "mrclam", str(tmp_path), "--pair", "1,2", "--out", str(tmp_path / "log.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"relloc: error: {tmp_path}: the imported log: row index ") and "t 1e+13 is beyond" in err
    assert not (tmp_path / "log.csv").exists()


def test_simulate_writes_both_files_or_neither(tmp_path, monkeypatch):
    from relloc import cli

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device", "truth.csv")

    monkeypatch.setattr(cli, "write_truth", broken)
    assert main(["simulate", "paper-single", "--out", str(tmp_path / "sim")]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_full_disk_without_a_file_named_names_the_output(tmp_path, monkeypatch, capsys):
    """A review's find: the disk full while writing said only 'No space left on device'."""
    from relloc import cli

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cli, "write_truth", full)
    assert main(["simulate", "paper-single", "--out", str(tmp_path / "sim")]) == 2
    assert capsys.readouterr().err == f"relloc: error: --out {tmp_path / 'sim'}: No space left on device\n"


def test_a_mostly_blind_log_warns_and_says_its_blind_share(tmp_path):
    """Issue 21: odometry with ranges only at the start was processed with `dropouts: spans 0` and
    no word that nearly all of it is blind (the smoother's crawl there: tests/test_smoother.py)."""
    from relloc.io.log import write_log
    from relloc.sim.scenario import load_scenario

    sim = simulate(replace(load_scenario("paper-mhekf").sim, duration=600.0), seed=1)
    ranges = sim.log.t[sim.log.kind == RANGE]
    blind = sim.log.select((sim.log.kind != RANGE) | (sim.log.t <= ranges[0] + 5.0))
    summaries = {}
    for name, log in (("ranged", sim.log), ("blind", blind)):
        write_log(log, tmp_path / f"{name}.csv")
        # the share and the warning are the log's, not the noise estimate's or the calibration's: both off
        run = relloc("process", f"{name}.csv", "--out", name, "--n-eta", "12", "--no-progress", "--no-auto-noise",
                     "--no-calibrate", cwd=tmp_path)
        assert run.returncode == 0, run.stderr
        summaries[name] = json.loads((tmp_path / name / "summary.json").read_text())
        assert ("% of the estimates are more than 10 s from any range" in run.stderr) == (name == "blind")
        assert re.search(r"smoother: hypothesis \d+ chosen of \d+ candidates smoothed", run.stdout)
    assert summaries["ranged"]["blind_share"] == 0.0
    assert summaries["blind"]["blind_share"] == pytest.approx((600 - 5 - 10) / 600, abs=0.002)
    spans = summaries["blind"]["dropouts"]
    assert spans["spans"] == 1 and spans["seconds"] == pytest.approx(595.0, abs=1.0)  # from the last range on


@pytest.mark.parametrize("buffered", [True, False])
def test_a_closed_stdout_ends_a_command_quietly_not_as_an_out_error(tmp_path, buffered, monkeypatch, capsys):
    """A review's find: `relloc process ... | head -1` ended in "relloc: error: --out DIR: Broken
    pipe" and status 2 after writing every output; now quietly, with a closed pipe's status.
    Buffered (a pipe's default), the prints fail at the end, after the work; unbuffered, at the
    first, before it (a second review's find: the interpreter's own last flush then gave 120)."""
    from relloc.cli import STDOUT_GONE

    write_log(simulate(seed=1).log, tmp_path / "log.csv")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"} | ({} if buffered else
                                                                             {"PYTHONUNBUFFERED": "1"})
    read, write = os.pipe()
    os.close(read)  # the reader gone before the first line
    run = subprocess.run([sys.executable, "-m", "relloc.cli", "filter", "log.csv", "--out", "est", "--n-eta", "12"],
                         cwd=tmp_path, stdout=write, stderr=subprocess.PIPE, text=True, env=env)
    os.close(write)
    assert run.returncode == STDOUT_GONE == 141 and run.stderr == ""
    if buffered:  # the work done, its output whole
        assert read_estimates(tmp_path / "est" / "filter.csv")[0].size
    else:  # it printed before its work, so it stopped there, with nothing half-written
        assert not (tmp_path / "est").exists() or not list((tmp_path / "est").iterdir())
    # a broken pipe of another file is the command's error, not a closed stdout
    from relloc import cli

    def fifo_gone(args):
        raise BrokenPipeError(32, "Broken pipe", "out.fifo")

    monkeypatch.setattr(cli, "cmd_filter", fifo_gone)
    assert cli.main(["filter", "log.csv", "--out", "est"]) == 2
    assert "relloc: error: out.fifo: Broken pipe" in capsys.readouterr().err


def test_relloc_filter_refuses_a_filter_that_is_not_finite_and_warns_where_every_hypothesis_diverged(tmp_path):
    """A fuzz's finds: `relloc filter` of ranges of 1e-300 m wrote filter.csv with blank covariance
    cells, exit 0 (`process` refused it); and a bank whose every hypothesis diverged said so only
    as a count."""
    log = simulate(seed=1).log
    write_log(replace(log, range=np.where(log.kind == RANGE, 1e-300, log.range)), tmp_path / "tiny.csv")
    run = subprocess.run([sys.executable, "-m", "relloc.cli", "filter", "tiny.csv", "--out", "est", "--n-eta", "12"],
                         cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 2, run.stderr
    assert "relloc: error: the filter's estimate or covariance is not finite from t = 0 s on" in run.stderr
    assert not (tmp_path / "est" / "filter.csv").exists()
    from relloc.filter.mhekf import run_mhekf

    fine = run_mhekf(log, Settings(n_eta=12), False)
    assert not fine.diverged.all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fine.checked("chi")
    tight = run_mhekf(log, Settings(n_eta=12, sigma_rho=0.05), False)  # the log's is 1 m
    with pytest.warns(UserWarning, match="every one of the 12 hypotheses diverged"):
        t, x, P = tight.checked("chi")
    assert np.array_equal(x, tight.estimate("chi")[1])


def test_a_simulation_whose_log_no_file_may_hold_is_refused_naming_the_scenario(tmp_path):
    """A fuzz's find: speed 5000 m/s simulated a log that process then refused (|v| <= 1000), and an
    import wrote times of 1e13 s; now check_values holds a log to a file's limits, and simulate and
    import say so before writing, naming the scenario or the data."""
    from relloc.io.log import check_values

    text = (ROOT / "scenarios" / "paper-hardware.toml").read_text()
    (tmp_path / "fast.toml").write_text(re.sub(r"(?m)^speed = .*$", "speed = 5000.0", text))
    run = relloc("simulate", "fast.toml", "--out", "sim", cwd=tmp_path)
    assert run.returncode == 2 and not (tmp_path / "sim").exists()
    assert run.stderr.startswith("relloc: error: fast.toml: the simulated log: row index ")
    assert "is beyond the plausible |v| <= 1000" in run.stderr
    log = simulate(seed=1).log
    for name, change, said in (("t", {"t": log.t + 2e12, "arrival": log.arrival + 2e12}, "t 2e+12 is beyond"),
                               ("range", {"range": np.where(log.kind == RANGE, 2e6, log.range)}, "range 2e+06")):
        with pytest.raises(LogError, match=f"row index .*: {re.escape(said)}"):
            check_values(replace(log, **change), "x")


def test_a_sigma_beyond_any_logs_ranges_is_printed_as_undetermined():
    from relloc.cli import _sigma_said

    assert _sigma_said(1.634) == "1.63 m" and _sigma_said(1e6) == "1000000.00 m"
    assert _sigma_said(40950941839973.71) == _sigma_said(None) == "over 1e+06 m (undetermined)"


def test_ranges_mostly_at_or_below_zero_are_not_called_noise(tmp_path, capsys):
    """A review's find: a log of every range negated was warned of, and then its line still said
    "(noise on close passes)"."""
    log = simulate(SimConfig(duration=20.0), seed=1).log
    write_log(replace(log, range=np.where(log.kind == RANGE, -log.range, log.range)), tmp_path / "neg.csv")
    with pytest.warns(UserWarning, match="ranges are at or below zero"):
        assert main(["process", str(tmp_path / "neg.csv"), "--out", str(tmp_path / "o"), "--n-eta", "12",
                     "--no-auto-noise", "--no-calibrate", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "ranges at or below zero (over half of them: see the warning) used as measured" in out
    assert "noise on close passes" not in out


def test_dropout_spans_of_ranges_and_odometry_that_stop_are_their_union():
    from relloc.pipeline import dropout_spans

    sim = simulate(seed=1)  # 100 s
    log = sim.log
    stop = ((log.kind == RANGE) & (log.t > 5.0)) | ((log.kind == ODOM) & (log.vehicle == 1) & (log.t > 60.0))
    spans = dropout_spans(log.select(~stop))
    assert spans.shape == (1, 2) and spans[0, 1] == 100.0 and spans[0, 0] == pytest.approx(5.0, abs=0.11)


def test_errors_png_hatches_the_dropouts_or_where_they_are_most_of_the_log_the_blind_stretches(monkeypatch, tmp_path):
    """A walkthrough's find: on MR.CLAM, whose ranges are camera sightings that come and go, the
    dropouts' hatching covered about 90 % of the pair's errors.png; where dropouts cover over half
    of the span, the stretches over 10 s from any range are hatched instead (the fleet's plot's)."""
    from relloc.evaluation.plots import BLIND_LABEL
    from relloc.pipeline import dropout_spans, hatched_spans

    log = simulate(seed=1).log  # 100 s, a range a second
    burst = log.select(~((log.kind == RANGE) & (log.t > 40.0) & (log.t < 55.0)))
    t = np.linspace(0.0, 100.0, 1001)
    spans, label = hatched_spans(dropout_spans(burst), burst.t[burst.kind == RANGE], t)
    assert label == "dropout" and spans == pytest.approx(np.array([[40.0, 55.0]]), abs=1.01)
    # ranges in sightings: three of every 30 s, the gaps between them dropouts (most of the 100 s)
    sighted = log.select((log.kind != RANGE) | (log.t % 30.0 < 2.5))
    ranges = sighted.t[sighted.kind == RANGE]
    assert np.sum(np.diff(dropout_spans(sighted), axis=1)) > 50.0
    spans, label = hatched_spans(dropout_spans(sighted), ranges, t)
    assert label == BLIND_LABEL == "over 10 s from any range"
    gaps = np.flatnonzero(np.diff(ranges) > 20.0)  # 2.4 to 30.4 s, and so on
    assert len(gaps) == 3 and spans == pytest.approx(np.column_stack([ranges[gaps] + 10.0, ranges[gaps + 1] - 10.0]))
    # and write_outputs draws them so
    drawn = {}
    monkeypatch.setattr(plots, "filter_vs_smoother", lambda *args, **kwargs: drawn.update(spans=args[4], **kwargs))
    from relloc.pipeline import process, write_outputs

    write_outputs(process(sighted, Settings(n_eta=12)), tmp_path)
    assert drawn["span_label"] == BLIND_LABEL and drawn["spans"] == pytest.approx(spans, abs=0.2)


def test_a_vehicles_odometry_that_starts_late_stops_early_or_pauses_is_warned_of_and_counted(capsys):
    """A review's find: vehicle 2's odometry stopping at 50 s of 100 (smoother.csv then ended at
    50 s), or vehicle 1's starting at 50 s (taken to stand still before it: 79 m RMSE), passed
    without a word and were no dropouts; now each is warned of, naming the vehicle and the span,
    as is a pause over 10 s of the frame's own (vehicle 2's), and counted (either vehicle's
    odometry, from the log's start too)."""
    from relloc.pipeline import dropout_spans, odometry_gaps

    log = simulate(seed=1).log  # 100 s
    odom = log.kind == ODOM
    cases = {"stops": (odom & (log.vehicle == 2) & (log.t > 50.0), "2", 50.0, 100.0, ", to the log's end"),
             "starts late": (odom & (log.vehicle == 1) & (log.t < 50.0), "1", 0.0, 50.0, ""),
             "pauses": (odom & (log.vehicle == 2) & (log.t > 30.0) & (log.t < 60.0), "2", 30.0, 60.0, "")}
    # vehicle 1's odometry pausing is the link's dropout: counted, not warned of
    paused = log.select(~(odom & (log.vehicle == 1) & (log.t > 30.0) & (log.t < 60.0)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert odometry_gaps(paused, {1: "1", 2: "2"}, 2, "log.csv") == []
    assert dropout_spans(paused) == pytest.approx(np.array([[30.0, 60.0]]), abs=0.11)
    # the threshold: 10 s (the frame's pauses of 9 and 11 s), and heading rows before the odometry
    # are no stretch of it (a review's find: the time to the first odometry was counted from them)
    for pause, warned in ((9.0, False), (11.0, True)):
        gapped = log.select(~(odom & (log.vehicle == 2) & (log.t > 40.0) & (log.t < 40.0 + pause)))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert len(odometry_gaps(gapped, {1: "1", 2: "2"}, 2, "log.csv")) == warned
        assert len(caught) == warned, pause
    late = log.select(log.t >= 20.0)
    headed = Log.from_rows([0.0, 0.0, *late.t], [HEADING, HEADING, *late.kind], [1, 2, *late.vehicle],
                           [np.nan, np.nan, *late.v], [np.nan, np.nan, *late.omega], [np.nan, np.nan, *late.range],
                           [0.1, 0.2, *late.psi])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert odometry_gaps(headed, {1: "1", 2: "2"}, 2, "log.csv") == [] and len(dropout_spans(headed)) == 0
    for case, (cut, name, start, end, to_end) in cases.items():
        gapped = log.select(~cut)
        with pytest.warns(UserWarning) as caught:
            found = odometry_gaps(gapped, {1: "1", 2: "2"}, 2, "log.csv")
        assert len(found) == 1 and found[0][0] == name and found[0][1:] == pytest.approx((start, end), abs=0.11), case
        said = str(caught[0].message)
        assert said.startswith(f"log.csv: vehicle {name}'s odometry has no message from t = ") and \
            f"s ({end - start:.1f} s{to_end}): " in said, said
        assert ("stand still" in said) == (case == "starts late") and ("have none there" in said) == (name == "2")
        spans = dropout_spans(gapped)
        assert spans.shape == (1, 2) and spans[0] == pytest.approx((start, end), abs=0.11), case
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert odometry_gaps(log, {1: "1", 2: "2"}, 2, "log.csv") == [] and len(dropout_spans(log)) == 0


def test_process_without_settings_uses_the_logs_and_says_so(tmp_path, capsys):
    """No --settings: each guess's position sigma a tenth of the first range, a Huber kernel, and
    sigma_rho from the log (--auto-noise on; --no-auto-noise and a log too short to leave ranges
    out keep the paper's); printed first, and summary.json names the source."""
    assert main(["simulate", "paper-hardware", "--seed", "1", "--out", str(tmp_path / "sim")]) == 0
    log = read_log(tmp_path / "sim" / "log.csv")
    capsys.readouterr()
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["settings_source"] == "log" and s["settings"]["range_kernel"] == "huber"
    assert s["settings"]["p0_sigma_xy"] == pytest.approx(0.1 * first_range(log), rel=1e-12)
    # simulated with sigma_rho 0.01 m; the paper's default is 1 m, its odometry noise kept
    assert 0.008 < s["auto_noise"]["sigma_rho"] == s["settings"]["sigma_rho"] < 0.012, s["auto_noise"]
    # the log's odometry scatter (0.01 m/s, 0.001 rad/s, as simulated) is under the paper's sigmas
    assert s["settings"]["sigma_v"] == Settings().sigma_v and s["settings"]["sigma_omega"] == Settings().sigma_omega
    assert s["seconds"]["auto_noise"] > 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("settings: none given, the log's") and f"{0.1 * first_range(log):.3g} m" in first
    assert "sigma_rho from the log" in first and f"sigma_v {Settings().sigma_v:.3g} m/s" in first

    short = tmp_path / "short.csv"  # 0.5 s: too few ranges to leave out
    write_log(log.select(log.t <= log.t[log.kind == RANGE][0] + 0.5), short)
    for path, options in ((tmp_path / "sim" / "log.csv", ["--no-auto-noise"]), (short, [])):
        assert main(["process", str(path), "--out", str(tmp_path / "plain"), "--no-progress", *options]) == 0
        s = json.loads((tmp_path / "plain" / "summary.json").read_text())
        assert "auto_noise" not in s and s["settings"]["sigma_rho"] == Settings().sigma_rho
        first = capsys.readouterr().out.splitlines()[0]
        assert "the paper's sigma_rho" in first and ("too few ranges" in first) == (path == short)


def test_a_settings_file_of_one_field_says_what_it_leaves_at_relloc_defaults_and_turns_off(tmp_path, capsys):
    """A review's find: a file of sigma_rho alone took every other field from relloc.Settings (the
    paper's 100 m case: each guess 10 m, no kernel) and turned auto-noise and calibration off, all
    without a word; the first line now says where those defaults differ from the log's and what is off."""
    assert main(["simulate", "paper-hardware", "--seed", "1", "--out", str(tmp_path / "sim")]) == 0
    log = str(tmp_path / "sim" / "log.csv")
    own = log_settings(read_log(log))
    part = tmp_path / "part.toml"
    part.write_text("[estimator]\nsigma_rho = 0.02\n")
    capsys.readouterr()
    assert main(["process", log, "--out", str(tmp_path / "out"), "--settings", str(part), "--no-progress"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith(f"settings: {part}; where it leaves relloc's defaults (the paper's case), the log's "
                            f"differ: p0_sigma_xy 10 m (the log's {own.p0_sigma_xy:.3g} m), range_kernel none (the "
                            "log's huber)"), first
    assert first.endswith("; off: auto-noise (--auto-noise to turn on), calibrate (--calibrate to turn on)"), first
    assert main(["process", log, "--out", str(tmp_path / "out"), "--settings", "paper-hardware", "--calibrate",
                 "--no-progress"]) == 0  # the hardware case's own file: its sigmas the log's scale
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("settings: paper-hardware") and "p0_sigma_xy" not in first
    assert first.endswith("; off: auto-noise (--auto-noise to turn on)"), first
    assert main(["filter", log, "--out", str(tmp_path / "f"), "--settings", str(part), "--no-progress"]) == 0
    first = capsys.readouterr().out.splitlines()[0]  # a filter has no kernel and no calibration
    assert "p0_sigma_xy 10 m" in first and "range_kernel" not in first and "off:" not in first
    # what a file sets, or an option, is not a default left (a review's: paper-mhekf sets p0_sigma_xy = 10)
    assert main(["filter", log, "--out", str(tmp_path / "f"), "--settings", "paper-mhekf", "--no-progress"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "settings: paper-mhekf"
    assert main(["process", log, "--out", str(tmp_path / "k"), "--settings", str(part), "--kernel", "none",
                 "--no-auto-noise", "--no-calibrate", "--no-progress"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "p0_sigma_xy 10 m" in first and "range_kernel" not in first

def test_process_says_when_the_filters_choice_took_the_lead(tmp_path, capsys):
    """filter.csv shows the hypothesis chosen at the end throughout: process says from when it led, and
    with a truth how each time's leader (a running MHEKF's answer) scores; summary.json has both."""
    assert main(["simulate", "paper-mhekf", "--seed", "1", "--out", str(tmp_path / "sim")]) == 0
    sim = tmp_path / "sim"
    for truth in (["--truth", str(sim / "truth.csv")], []):
        capsys.readouterr()
        assert main(["process", str(sim / "log.csv"), "--out", str(tmp_path / "out"), "--settings", "paper-mhekf",
                     "--no-progress", *truth]) == 0
        f = json.loads((tmp_path / "out" / "summary.json").read_text())["filter"]
        line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("online: "))
        assert line.startswith(f"online: hypothesis {f['hypothesis']} leads from t = {f['leads_from']:.10g} s")
        times = np.loadtxt(tmp_path / "out" / "filter.csv", delimiter=",", skiprows=1)[:, 0]
        assert f["leads_from"] in times and f["leads_from"] > times[0]  # seed 1: from 46.6 s
        if truth:
            online = f["online_accuracy"]
            assert line.endswith(f"each time's leader: position RMSE {online['position_rmse']:.2f} m")
            # the leaders before 46.6 s lie elsewhere on the 100 m circle: 13.87 m against 5.42 m
            assert online["mean_nees"] is None and online["position_rmse"] > 2 * f["accuracy"]["position_rmse"]
        else:
            assert "online_accuracy" not in f and "RMSE" not in line


def test_small_things_a_new_user_met(tmp_path, capsys):
    """A review's finds: a --truth that is not there named as the option, before the work; a settings
    file with a byte-order mark read (the CSV files are) and a folder named as one; heading rows of
    one vehicle warned of (the relative heading needs both: they were left unused without a word)."""
    assert main(["simulate", "paper-mhekf", "--seed", "1", "--out", str(tmp_path / "sim")]) == 0
    log = str(tmp_path / "sim" / "log.csv")
    capsys.readouterr()
    for truth, message in (("nope.csv", "--truth nope.csv: no such file"),
                           (str(tmp_path), f"--truth {tmp_path}: a folder, not a truth file")):
        assert main(["process", log, "--truth", truth, "--out", str(tmp_path / "o"), "--settings", "nope"]) == 2
        assert message in capsys.readouterr().err  # before the settings (misspelt here) and the log
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf[estimator]\nsigma_rho = 2.0\n")
    assert main(["filter", log, "--out", str(tmp_path / "f"), "--settings", str(bom), "--no-progress"]) == 0
    assert main(["filter", log, "--out", str(tmp_path / "f"), "--settings", str(tmp_path)]) == 2
    assert f"{tmp_path}: a folder, not a scenario file" in capsys.readouterr().err
    one = tmp_path / "one.csv"  # the paper case's heading rows, vehicle 1's alone
    one.write_text("".join(line for line in Path(log).read_text().splitlines(keepends=True) if ",heading,2," not in line))
    with pytest.warns(UserWarning, match=f"{one}: heading rows of vehicle 1 only: the relative heading needs both"):
        assert main(["filter", str(one), "--out", str(tmp_path / "f1"), "--settings", "paper-mhekf",
                     "--no-progress"]) == 0


def test_process_shows_its_warnings_after_the_lines_on_the_work(tmp_path):
    """The smoother's fit warning had come before the lines of the stages it follows (the filter's,
    auto-noise's): `relloc process` now shows the warnings raised during the work last."""
    from relloc import SimConfig, simulate

    still = SimConfig(duration=60.0, separation=10.0, speed=0.0, speed_variation=0.0, turn_rate=0.0,
                      turn_rate_relative=0.0, sigma_v=0.01, sigma_omega=0.001, sigma_rho=0.1, headings=False)
    write_log(simulate(still, seed=1).log, tmp_path / "still.csv")
    (tmp_path / "tight.toml").write_text("[estimator]\nsigma_rho = 0.01\np0_sigma_xy = 1.0\n")  # ten times too tight
    run = subprocess.run([sys.executable, "-m", "relloc.cli", "process", "still.csv", "--out", "out",
                          "--settings", "tight.toml", "--no-progress"], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = run.stdout.splitlines()
    assert run.returncode == 0, run.stdout
    warned = [i for i, x in enumerate(lines) if x.startswith("relloc: warning: ")]
    fit = [i for i in warned if lines[i].startswith("relloc: warning: the smoother's optimum costs")]
    wrote = [i for i, x in enumerate(lines) if "; wrote " in x]
    assert len(fit) == len(wrote) == 1 and wrote[0] < min(warned), run.stdout
    assert warned == list(range(len(lines) - len(warned), len(lines)))  # all of them, last


def test_process_scores_the_filter_against_the_smoother_without_truth(tmp_path, capsys):
    """The paper case, seed 2, no truth: the filter ends 30 m from the smoother, which lies outside
    its 99 % region throughout; summary.json's filter_vs_smoother is that of filter.csv against
    smoother.csv, and the line printed says it."""
    assert main(["simulate", "paper-mhekf", "--seed", "2", "--out", str(tmp_path / "sim")]) == 0
    capsys.readouterr()
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--settings", "paper-mhekf", "--out",
                 str(tmp_path / "out"), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    got = json.loads((tmp_path / "out" / "summary.json").read_text())["filter_vs_smoother"]
    want = agreement(read_estimates(tmp_path / "out" / "filter.csv"),
                     read_estimates(tmp_path / "out" / "smoother.csv")).to_json()
    assert got.keys() == want.keys() and all(got[k] == pytest.approx(want[k], rel=1e-6) for k in got)
    assert got["final_position_apart"] > 20 and got["outside_share"] > 0.9 and got["filter_nees"] > 100
    assert (f"filter against smoother: {got['position_rms_apart']:.2f} m and "
            f"{math.degrees(got['heading_rms_apart']):.2f} deg RMS apart") in printed


def test_small_mistakes_of_a_new_user_are_one_clear_line(tmp_path, capsys):
    """A review's finds: no command named only 'command' (now the commands there are); --out ''
    wrote into the working folder, --truth '' and --settings '' were taken for none; a --settings
    file setting no estimator key gave relloc's defaults without a word. Each exits 2 with one
    line, and writes nothing."""
    for argv, said in (([], "the following arguments are required: command (one of simulate, filter, process, "),
                       (["import"], "the following arguments are required: source (one of mrclam, bag; ")):
        with pytest.raises(SystemExit) as ended:
            main(argv)
        err = capsys.readouterr().err
        assert ended.value.code == 2 and said in err and err.count("\n") == 1, err
    assert main(["simulate", "paper-mhekf", "--seed", "1", "--out", str(tmp_path / "sim")]) == 0
    log = str(tmp_path / "sim" / "log.csv")
    empty = tmp_path / "empty.toml"
    empty.write_text("[estimator]\n")
    capsys.readouterr()
    before = sorted(p.name for p in Path.cwd().iterdir())
    for argv, said in ((["process", log, "--out", ""], "relloc: error: --out is empty: give the folder to write into"),
                       (["import", "mrclam", str(tmp_path), "--pair", "1,2", "--out", ""], "relloc: error: --out is empty"),
                       (["process", log, "--out", str(tmp_path / "o"), "--settings", str(empty)],
                        f"relloc: error: --settings {empty}: sets no key of an [estimator] table"),
                       (["filter", log, "--out", str(tmp_path / "o"), "--truth", ""], "relloc: error: --truth is empty"),
                       (["process", log, "--out", str(tmp_path / "o"), "--settings", " "],
                        "relloc: error: --settings is empty")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(said) and err.count("\n") == 1, err
    assert sorted(p.name for p in Path.cwd().iterdir()) == before and not (tmp_path / "o").exists()
