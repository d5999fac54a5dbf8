"""MR.CLAM Dataset 6 (beside the checkout, or $RELLOC_MRCLAM): the importer, and all 10 robot pairs end to end.

The data is not part of the repository. Under CI (the CI variable set, as .ci/run does) a missing
folder fails these tests; elsewhere they are skipped with the reason."""

import itertools
import math
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
from mrclam_data import DATA

from relloc.cli import main
from relloc.geometry import wrap
from relloc.io.log import HEADING, ODOM, RANGE, read_log, read_truth
from relloc.io.mrclam import ROBOTS, _table, binned_odometry, odometry_lead, odometry_scales, range_errors, read_mrclam
from relloc.sim.scenario import load_scenario
from relloc.studies.real_data import evaluate_pair

PAIRS = list(itertools.combinations(ROBOTS, 2))
# robot-to-robot range counts, both directions together (the dataset's README)
RANGE_COUNTS = {(1, 2): 312, (1, 3): 508, (1, 4): 209, (1, 5): 452, (2, 3): 397, (2, 4): 341, (2, 5): 623,
                (3, 4): 308, (3, 5): 480, (4, 5): 358}
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("mrclam_present")]  # real data


@pytest.mark.parametrize("pair", PAIRS)
def test_every_pair_imports_with_the_datasets_range_counts(pair):
    log, truth = read_mrclam(DATA, pair)
    assert np.sum(log.kind == RANGE) == RANGE_COUNTS[pair]
    assert not np.any(log.kind == HEADING)  # no magnetometer by default
    assert 1.2e9 < log.t[0] < log.t[-1] < 1.3e9  # the dataset's own Unix-epoch clock
    e = range_errors(log, truth)
    # what the data's README reports against Vicon: a median error of 0.00 to +0.13 m
    assert len(e) > 0.85 * RANGE_COUNTS[pair] and -0.01 <= np.median(e) <= 0.13


def test_thinned_odometry_keeps_distance_and_turn_and_the_dropouts():
    raw = _table(DATA / "Robot3_Odometry.dat", 3)
    t, v, w = binned_odometry(raw[:, 0], raw[:, 1], raw[:, 2], 10.0)
    assert 0.5 * len(raw) / 10 < len(t) < len(raw) / 5  # about 10 Hz from about 100 Hz
    knots_raw = np.append(raw[:, 0], raw[-1, 0] + np.median(np.diff(raw[:, 0])))
    knots = np.append(t, knots_raw[-1])
    for column, thinned in ((1, v), (2, w)):
        assert math.isclose(np.sum(raw[:, column] * np.diff(knots_raw)), np.sum(thinned * np.diff(knots)),
                            rel_tol=1e-9, abs_tol=1e-9)
    # the longest silence of the raw odometry (about 1 s) is still there
    assert np.max(np.diff(t)) >= np.max(np.diff(raw[:, 0])) - 0.1


def test_mrclam_settings_hold_the_fleets_measured_odometry_scales():
    """The commanded odometry overstates the Vicon motion by a few per cent on every robot;
    scenarios/mrclam.toml applies the five robots' mean."""
    scales = np.array([odometry_scales(DATA, robot) for robot in ROBOTS])
    assert np.all((0.9 < scales) & (scales < 1.0))
    settings = load_scenario("mrclam").settings
    assert abs(settings.speed_scale - scales[:, 0].mean()) < 1e-3 and abs(settings.turn_scale - scales[:, 1].mean()) < 1e-3


def test_every_robots_commands_lead_its_vicon_motion_by_a_fifth_of_a_second():
    """The commands' lead found by fitting them to the Vicon motion over 2 s stretches (what the
    calibration table of docs/real-data.md applies as a time offset): 0.2-0.3 s on every robot,
    and not the edge of the lags searched."""
    leads = [odometry_lead(DATA, robot) for robot in ROBOTS]
    assert all(0.15 <= lead <= 0.35 for lead in leads), leads


def test_import_command_writes_a_contract_log_with_emulated_headings(tmp_path):
    out, truth_out = tmp_path / "log.csv", tmp_path / "truth.csv"
    assert main(["import", "mrclam", str(DATA), "--pair", "2,5", "--out", str(out), "--truth", str(truth_out),
                 "--heading-sigma", "0.05", "--seed", "3"]) == 0
    log, truth = read_log(out), read_truth(truth_out)
    assert np.sum(log.kind == RANGE) == RANGE_COUNTS[(2, 5)]
    assert np.sum((log.kind == ODOM) & (log.vehicle == 1)) > 5000
    headings = np.flatnonzero(log.kind == HEADING)
    assert len(headings) == 2 and log.t[headings[0]] == log.t[np.argmax(log.kind == RANGE)]
    vicon = {robot: _table(DATA / f"Robot{robot}_Groundtruth.dat", 4) for robot in (2, 5)}
    for i in headings:
        g = vicon[2 if log.vehicle[i] == 1 else 5]
        g = g[np.argsort(g[:, 0])]
        true = np.interp(log.t[i], g[:, 0], np.unwrap(g[:, 3]))
        assert 0 < abs(wrap(log.psi[i] - true)) < 4 * 0.05
    assert len(truth.t) > 10000 and np.all(np.abs(truth.x[:, 2]) <= np.pi)


@pytest.mark.parametrize("pair, expected", [("3,3", "two different robots"), ("1,9", "two different robots"),
                                            ("1", "expected two robot numbers")])
def test_bad_pairs_are_clear_errors(tmp_path, capsys, pair, expected):
    try:
        status = main(["import", "mrclam", str(DATA), "--pair", pair, "--out", str(tmp_path / "log.csv")])
    except SystemExit as stop:  # argparse's own error for a malformed value
        status = stop.code
    assert status == 2 and expected in capsys.readouterr().err
    assert not (tmp_path / "log.csv").exists()


def _evaluate(pair):
    return evaluate_pair(DATA, pair, load_scenario("mrclam").settings)


def test_all_ten_pairs_end_to_end():
    """relloc process on every pair, ranges only, against Vicon. The figures asserted are those
    measured (docs/real-data.md, written by benchmarks/mrclam_table.py): the goal of a 0.5 m median is not met."""
    with ProcessPoolExecutor(2) as pool:
        rows = list(pool.map(_evaluate, PAIRS))
    smoother = np.array([r["smoother_position_rmse"] for r in rows])
    filt = np.array([r["filter_position_rmse"] for r in rows])
    assert np.all(np.isfinite(smoother)) and np.all(np.isfinite(filt))
    assert np.median(smoother) < np.median(filt)
    # margins for other machines and library versions: 10 % on the RMSE, one pair on the basin
    assert np.median(smoother) <= 1.1 * MEASURED_MEDIAN_RMSE
    assert sum(r["right_basin"] for r in rows) >= MEASURED_RIGHT_BASIN - 1
    # why the 0.5 m goal is out of reach: every pair's Cramer-Rao bound (at the Vicon trajectories,
    # with the settings' noise) is above it; and the error is not only in the blind periods
    bound = np.array([r["bound_position_rms"] for r in rows])
    assert np.all(bound > 0.5) and abs(np.median(bound) / MEASURED_MEDIAN_BOUND - 1) < 0.1
    seen = np.median([r["smoother_position_rmse_seen"] for r in rows])
    assert seen > 0.5 and seen <= 1.1 * MEASURED_MEDIAN_SEEN


MEASURED_MEDIAN_RMSE = 0.91  # m, benchmarks/results/mrclam.json, "ranges only" (1.05 before the restarts across gaps, 0.94 before the odometry kept a cut message's variance)
MEASURED_MEDIAN_BOUND = 0.62  # m, RMS position sigma of the bound, median over the pairs (0.51-0.95 m)
MEASURED_MEDIAN_SEEN = 0.85  # m, RMSE within 10 s of a range, median over the pairs (0.94 m further)
MEASURED_RIGHT_BASIN = 10  # of 10 (9 with the paper's rate noise in the filter: 2-5 out; 6 before the restarts across gaps)


def test_a_bin_of_equal_commands_keeps_the_command_as_written():
    """Each bin's mean summed on its own and rounded at 1e-12: a review's log read
    0.08599999999999998 where every command of the bin was 0.086 (the difference of a running sum)."""
    t = 1248444187.0 + 0.0103 * np.arange(2000)  # an epoch clock, about 100 Hz
    v, w = np.full(len(t), 0.086), np.full(len(t), -0.398)
    kept, mean_v, mean_w = binned_odometry(t, v, w, 10.0)
    assert len(kept) < len(t) / 5 and set(mean_v.tolist()) == {0.086} and set(mean_w.tolist()) == {-0.398}
