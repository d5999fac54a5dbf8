"""MR.CLAM Dataset 6 as a fleet (relloc import mrclam --robots): every pair of the fleet log is the
pair importer's log, the world truth its truth; the command end to end; its errors.

The data is not part of the repository: skipped without it (failed under CI), as tests/test_mrclam.py."""

import itertools
import math

import numpy as np
import pytest
from mrclam_data import DATA

from relloc.cli import main
from relloc.geometry import wrap
from relloc.io.fleet import pair_truth, read_fleet_log, read_world_truth
from relloc.io.log import HEADING, ODOM, RANGE
from relloc.io.mrclam import ROBOTS, _barcodes, _table, read_mrclam, read_mrclam_fleet, vicon

FIELDS = ("t", "kind", "vehicle", "v", "omega", "range", "psi", "arrival")
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("mrclam_present")]  # real data


@pytest.fixture(scope="module")
def fleet():
    return read_mrclam_fleet(DATA, ROBOTS)


def assert_same_log(got, expected):
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name, strict=True)


@pytest.mark.parametrize("pair", list(itertools.combinations(ROBOTS, 2)))
def test_every_pair_of_the_fleet_is_the_pair_import(fleet, pair):
    log, records = fleet
    a, b = map(str, pair)
    expected, truth = read_mrclam(DATA, pair)
    assert_same_log(log.pair(a, b), expected)
    relative = pair_truth(records, a, b)
    np.testing.assert_array_equal(relative.t, truth.t)
    np.testing.assert_array_equal(relative.x, truth.x)


def test_each_range_names_its_observer_and_the_robot_it_saw(fleet):
    log, records = fleet
    assert log.vehicles == ("1", "2", "3", "4", "5")
    codes = _barcodes(DATA)
    for observer in ROBOTS:
        seen = _table(DATA / f"Robot{observer}_Measurement.dat", 4)
        for subject in set(ROBOTS) - {observer}:
            rows = ((log.kind == RANGE) & (log.vehicle == log.vehicles.index(str(observer)))
                    & (log.peer == log.vehicles.index(str(subject))))
            detections = seen[seen[:, 1] == codes[subject]]
            assert rows.sum() == len(detections) > 0  # Dataset 6 has no range <= 0
            np.testing.assert_array_equal(np.sort(log.range[rows]), np.sort(detections[:, 2]))
    assert np.all(log.peer[log.kind != RANGE] == -1) and not np.any(log.kind == HEADING)
    for name, record in zip(log.vehicles, vicon(DATA, ROBOTS)):
        np.testing.assert_array_equal(records[name], record)


def test_headings_in_the_order_of_robots_and_at_the_fleets_first_range():
    pair, _ = read_mrclam(DATA, (5, 2), 0.05, 3)
    log, records = read_mrclam_fleet(DATA, (5, 2), 0.05, 3)
    assert_same_log(log.pair("5", "2"), pair)  # robots (A, B) is the pair import exactly, headings too
    log, records = read_mrclam_fleet(DATA, ROBOTS, 0.05, 3)
    h = np.flatnonzero(log.kind == HEADING)
    assert len(h) == 5 and np.all(log.t[h] == log.t[np.argmax(log.kind == RANGE)])
    for i in h:
        g = records[log.vehicles[log.vehicle[i]]]
        true = np.interp(log.t[i], g[:, 0], np.unwrap(g[:, 3]))
        assert 0 < abs(wrap(log.psi[i] - true)) < 4 * 0.05


def test_import_command_writes_the_fleet_log_and_world_truth(fleet, tmp_path, capsys):
    out, truth_out = tmp_path / "fleet.csv", tmp_path / "world.csv"
    assert main(["import", "mrclam", str(DATA), "--robots", "3,1,4", "--out", str(out), "--truth", str(truth_out),
                 "--odom-rate", "5"]) == 0
    log, records = read_fleet_log(out), read_world_truth(truth_out)
    expected, expected_records = read_mrclam_fleet(DATA, (3, 1, 4), odom_rate=5.0)
    assert log.vehicles == expected.vehicles == ("1", "3", "4") and sorted(records) == ["1", "3", "4"]
    for name in FIELDS + ("peer",):
        np.testing.assert_array_equal(getattr(log, name), getattr(expected, name), err_msg=name)
    for name, record in expected_records.items():
        np.testing.assert_array_equal(records[name], record)
    assert log.ranged_pairs() == [("1", "3", 508), ("3", "4", 308), ("1", "4", 209)]  # the dataset's README counts
    odom = {name: int(np.sum((log.kind == ODOM) & (log.vehicle == i))) for i, name in enumerate(log.vehicles)}
    assert all(0.5 * 887 * 5 < n <= 887 * 5 + 1 for n in odom.values())  # about 5 Hz over the 888 s
    printed = capsys.readouterr().out
    assert printed.startswith("imported robots 3, 1, 4: ranges 1025 (1-3 508, 3-4 308, 1-4 209), ")
    assert all(f"odom {name} {n}," in printed for name, n in odom.items()) and "headings 0" in printed


@pytest.mark.parametrize("robots, expected", [
    ("1,1,2", "--robots 1,1,2: two or more different robots of 1..5"),
    ("1,9", "--robots 1,9: two or more different robots of 1..5"),
    ("2", "--robots 2: two or more different robots of 1..5"),
    ("1,two", "expected robot numbers like 1,2,3, got '1,two'"),
])
def test_bad_robots_are_one_line(tmp_path, capsys, robots, expected):
    try:
        status = main(["import", "mrclam", str(DATA), "--robots", robots, "--out", str(tmp_path / "log.csv")])
    except SystemExit as stop:  # argparse's own error for a malformed value
        status = stop.code
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and expected in err[0], err
    assert not (tmp_path / "log.csv").exists()


def test_pair_and_robots_exclude_each_other(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["import", "mrclam", str(DATA), "--pair", "1,2", "--robots", "1,2,3", "--out", str(tmp_path / "l.csv")])
    assert stop.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_a_robot_without_files_is_one_line_naming_the_file(tmp_path, capsys):
    folder = tmp_path / "two-robots"
    folder.mkdir()
    for path in DATA.iterdir():
        if not path.name.startswith("Robot3_"):
            (folder / path.name).symlink_to(path)
    assert main(["import", "mrclam", str(folder), "--robots", "1,2,3", "--out", str(tmp_path / "log.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"relloc: error: {folder / 'Robot3_Measurement.dat'}: no such file (is this an MR.CLAM dataset "
                   "folder?)"]
    assert not (tmp_path / "log.csv").exists()
    assert main(["import", "mrclam", str(folder), "--robots", "1,2", "--out", str(tmp_path / "log.csv")]) == 0


def test_the_fleets_range_counts_sum_the_pairs(fleet):
    log, _ = fleet
    counts = {(a, b): n for a, b, n in log.ranged_pairs()}
    assert len(counts) == 10 and sum(counts.values()) == np.sum(log.kind == RANGE) == 3988
    assert math.isclose(log.t[-1] - log.t[0], 887.9, abs_tol=0.1)


def test_the_five_robots_reach_the_optimum_of_the_vicon_start(fleet):
    """Issue 19's goal: all five robots as one fleet with --settings mrclam end in the optimum their
    graph reaches from the Vicon start (the search alone ends 1.3 above it: fleet.softened_again).
    The accuracy is then that optimum's (docs/real-data.md's fleet table, by benchmarks/bench_fleet.py)."""
    from relloc.evaluation.basin import fleet_truth_optimum, same_fleet_basin
    from relloc.fleet_pipeline import process_fleet
    from relloc.sim.scenario import load_scenario

    log, truth = fleet
    got = process_fleet(log, load_scenario("mrclam").settings, truth=truth)
    best = fleet_truth_optimum(got.problem, truth)
    assert same_fleet_basin(got.result, best), f"cost {got.result.cost:.2f} against {best.cost:.2f} from Vicon"
    assert got.result.cost == pytest.approx(best.cost, abs=0.01)
