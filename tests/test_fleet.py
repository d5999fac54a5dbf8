"""Fleet logs (docs/formats.md, "Fleets"): the reader, its errors, a fleet's pairs and its truth."""

from dataclasses import replace

import numpy as np
import pytest

from relloc.io.fleet import (
    ordered,
    pair_truth,
    read_any_truth,
    read_fleet_log,
    read_world_truth,
    write_fleet_log,
    write_world_truth,
)
from relloc.io.log import ODOM, RANGE, LogError, Truth, read_log, read_truth, write_log, write_truth
from relloc.sim.scenario import SCENARIO_DIR
from relloc.sim.simulator import simulate

EXAMPLE = """t,type,vehicle,v,omega,range,psi,peer
0.00,odom,r1,0.08,0.01,,,
0.00,odom,r2,0.05,-0.20,,,
0.00,odom,r3,0.07,0.00,,,
0.24,range,r1,,,2.31,,r3
0.31,range,r3,,,2.29,,r1
0.40,range,r2,,,4.02,,r1
0.50,odom,r2,0.06,-0.10,,,
"""


def test_the_formats_example_reads_and_gives_its_pairs(tmp_path):
    (tmp_path / "fleet.csv").write_text(EXAMPLE)
    fleet = read_fleet_log(tmp_path / "fleet.csv")
    assert fleet.vehicles == ("r1", "r2", "r3") and fleet.frame() == "r1" and fleet.frame("r3") == "r3"
    assert fleet.ranged_pairs() == [("r1", "r3", 2), ("r1", "r2", 1)]  # the best connected first
    pair = fleet.pair("r3", "r1")  # either order of a range's ends
    assert np.array_equal(pair.range[pair.kind == RANGE], [2.31, 2.29])
    assert np.array_equal(pair.vehicle[pair.kind == ODOM], [2, 1])  # r1 is vehicle 2, r3 vehicle 1
    other = fleet.pair("r2", "r1")
    assert np.array_equal(other.t[(other.kind == ODOM) & (other.vehicle == 1)], [0.0, 0.5])


def test_read_log_of_a_fleet_log_says_where_a_fleet_log_goes(tmp_path):
    """A walkthrough's find: relloc.read_log of a fleet log said only "must be 1 or 2"."""
    (tmp_path / "fleet.csv").write_text(EXAMPLE)
    with pytest.raises(LogError, match=r"fleet.csv:2: column 'vehicle': must be 1 or 2 for odom, got 'r1'; its peer "
                                       r"column makes it a fleet log, which read_fleet_log and relloc process read"):
        read_log(tmp_path / "fleet.csv")


def test_ids_order_numerically_when_all_are_integers():
    assert ordered(["10", "9", "2"]) == ("2", "9", "10")
    assert ordered(["r10", "r9", "r2"]) == ("r10", "r2", "r9")
    assert ordered(["1", "01", "2"]) == ordered(["2", "01", "1"]) == ("01", "1", "2")  # one order, whatever the hash
    assert ordered(["--1", "2"]) == ("--1", "2")  # not an integer: text order


def test_a_pair_log_reads_as_the_fleet_of_vehicles_1_and_2(tmp_path):
    sim = simulate(seed=1)
    write_log(sim.log, tmp_path / "log.csv")
    fleet = read_fleet_log(tmp_path / "log.csv")
    assert fleet.vehicles == ("1", "2") and fleet.ranged_pairs()[0][:2] == ("1", "2")
    back, direct = fleet.pair("1", "2"), read_log(tmp_path / "log.csv")
    for name in ("t", "kind", "vehicle", "v", "omega", "range", "psi", "arrival"):
        np.testing.assert_array_equal(getattr(back, name), getattr(direct, name), err_msg=name)


BAD = {
    "range to a vehicle without odometry": ("0.3,range,r1,,,2.0,,r4\n",
                                            ":9: column 'peer': vehicle 'r4' has no odom row"),
    "range between a vehicle and itself": ("0.3,range,r2,,,2.0,,r2\n",
                                           ":9: column 'peer': a range between vehicle 'r2' and itself"),
    "peer on an odom row": ("0.6,odom,r1,0.1,0.0,,,r2\n", ":9: column 'peer': only a range row names a peer"),
    "a range naming one end": ("0.3,range,r1,,,2.0,,\n", ":9: column 'peer': a vehicle id"),
    "a bad id": ("0.6,odom,r 1,0.1,0.0,,,\n", ":9: column 'vehicle': a vehicle id"),
    # a review's: 250 characters made smoother_ID.tum a name too long to write, after the work
    "an id of 65 characters": ("0.6,odom," + "r" * 65 + ",0.1,0.0,,,\n",
                               ":9: column 'vehicle': a vehicle id (letters, digits, _ - ., at most 64)"),
    "two odom rows of a vehicle at one t": ("0.5,odom,r2,0.07,-0.10,,,\n",
                                            ":9: vehicle r2 has two different odom rows"),
    # a review's: it named "row 1 (sorted by t)", not the file's line
    "a range before its ends' odometry": ("-0.5,range,r1,,,2.0,,r2\n",
                                          ":9: a range at t = -0.5 s, before any odom row of its two ends (the first: "
                                          "line 2, t = 0.0 s)"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_fleet_input_names_its_line_and_column(tmp_path, case):
    row, expected = BAD[case]
    (tmp_path / "fleet.csv").write_text(EXAMPLE + row)
    with pytest.raises(LogError) as err:
        read_fleet_log(tmp_path / "fleet.csv")
    assert str(err.value).startswith(str(tmp_path / "fleet.csv")) and expected in str(err.value), str(err.value)


def test_a_fleet_built_in_python_has_its_ids_checked_as_a_files(tmp_path):
    from relloc.fleet_pipeline import process_fleet
    from relloc.io.log import check_values

    (tmp_path / "fleet.csv").write_text(EXAMPLE)
    fleet = read_fleet_log(tmp_path / "fleet.csv")
    check_values(fleet)  # the file's ids pass
    long = replace(fleet, vehicles=("r" * 64, "s" * 65, "r3"))
    with pytest.raises(LogError, match=r"vehicle 's{65}': a vehicle id is letters, digits, _ - ., at most 64 characters"):
        process_fleet(long)


def test_an_unknown_frame_names_the_vehicles(tmp_path):
    (tmp_path / "fleet.csv").write_text(EXAMPLE)
    fleet = read_fleet_log(tmp_path / "fleet.csv")
    with pytest.raises(LogError, match="--frame r9: no such vehicle; the log's: r1, r2, r3"):
        fleet.frame("r9")
    with pytest.raises(LogError, match="no vehicle 'r9'; the log's: r1, r2, r3"):
        fleet.pair("r1", "r9")
    with pytest.raises(LogError, match="got 'r1' twice"):
        fleet.pair("r1", "r1")


def test_world_truth_gives_each_pairs_relative_truth(tmp_path):
    sim = simulate(seed=2)
    lines = ["t,vehicle,x,y,psi"]
    for name, k in (("b", 0), ("a", 1)):  # world poses (T, 2, 3): vehicle 1 first
        lines += [f"{float(t)!r},{name},{float(x)!r},{float(y)!r},{float(p)!r}"
                  for t, (x, y, p) in zip(sim.t, sim.world[:, k])]
    (tmp_path / "truth.csv").write_text("\n".join(lines) + "\n")
    records = read_world_truth(tmp_path / "truth.csv")
    truth = pair_truth(records, "b", "a")
    expected = Truth.from_records(np.column_stack([sim.t, sim.world[:, 0]]), np.column_stack([sim.t, sim.world[:, 1]]))
    np.testing.assert_allclose(truth.x, expected.x)
    with pytest.raises(LogError, match=r"no truth rows of vehicle 'c' \(its: a, b\)"):
        pair_truth(records, "c", "a")


def test_truth_rows_at_one_time_are_one_row_or_an_error(tmp_path):
    """A review's find: two different truth rows at one t were taken silently (the scores took either)."""
    pair = "t,px,py,dpsi\n0,1,2,0.5\n1,1,2,0.5\n1,1,2,0.5\n2,1,2,0.5\n"
    (tmp_path / "pair.csv").write_text(pair)
    with pytest.warns(UserWarning, match="dropped 1 exact duplicate truth row"):
        assert read_truth(tmp_path / "pair.csv").t.tolist() == [0.0, 1.0, 2.0]
    (tmp_path / "pair.csv").write_text(pair.replace("1,1,2,0.5\n2", "1,1,2,0.0\n2"))
    with pytest.raises(LogError, match=r"pair.csv:4: two different truth rows at t = 1.0 s \(the other: line 3\)"):
        read_truth(tmp_path / "pair.csv")
    world = "t,vehicle,x,y,psi\n0,a,0,0,0\n0,b,1,1,0\n1,a,0,0,0\n1,b,1,1,0\n1,a,0,0,0.3\n"
    (tmp_path / "world.csv").write_text(world)
    with pytest.raises(LogError, match=r"world.csv:6: two different truth rows of vehicle a at t = 1.0 s "
                                       r"\(the other: line 4\)"):
        read_world_truth(tmp_path / "world.csv")
    (tmp_path / "world.csv").write_text(world.replace("0,0,0.3", "0,0,0"))
    with pytest.warns(UserWarning, match="dropped 1 exact duplicate truth row.* of vehicle a"):
        assert len(read_world_truth(tmp_path / "world.csv")["a"]) == 2


def test_filter_takes_a_pair_logs_truth_in_the_world_form(tmp_path, capsys):
    """formats.md says a pair log's truth may be in the world form: process took it, filter refused it
    (a review's find). The filter's errors against it are those against the pair's form."""
    from relloc.cli import main

    sim = simulate(seed=2)
    write_log(sim.log, tmp_path / "log.csv")
    write_truth(sim.truth, tmp_path / "pair.csv")
    lines = ["t,vehicle,x,y,psi"] + [f"{float(t)!r},{name},{float(x)!r},{float(y)!r},{float(p)!r}"
                                     for name, k in (("1", 0), ("2", 1)) for t, (x, y, p) in zip(sim.t, sim.world[:, k])]
    (tmp_path / "world.csv").write_text("\n".join(lines) + "\n")
    printed = {}
    for name in ("pair", "world"):
        assert main(["filter", str(tmp_path / "log.csv"), "--truth", str(tmp_path / f"{name}.csv"), "--settings",
                     "paper-mhekf", "--out", str(tmp_path / "f"), "--no-progress"]) == 0
        printed[name] = [line for line in capsys.readouterr().out.splitlines() if "filtered in" not in line]
    assert printed["pair"] == printed["world"] and any("RMSE" in line for line in printed["pair"])


def test_a_log_given_as_truth_says_so(tmp_path):
    (tmp_path / "log.csv").write_text("t,type,vehicle,v,omega,range,psi\n0,odom,1,1,0,,\n")
    with pytest.raises(LogError, match="log.csv: a log, not a truth file: a truth CSV's header is t,px,py,dpsi "
                                       r"\(a pair's\) or t,vehicle,x,y,psi \(a fleet's\)"):
        read_any_truth(tmp_path / "log.csv")


def test_a_written_fleet_log_and_truth_read_back_as_they_were(tmp_path):
    path = tmp_path / "fleet.csv"
    path.write_text(EXAMPLE)
    log = read_fleet_log(path)
    write_fleet_log(log, tmp_path / "again.csv")
    again = read_fleet_log(tmp_path / "again.csv")
    assert again.vehicles == log.vehicles
    for name in ("t", "kind", "vehicle", "peer", "v", "omega", "range", "psi"):
        np.testing.assert_array_equal(getattr(again, name), getattr(log, name))
    records = {"r2": np.array([[0.0, 1.0, 2.0, 0.5], [1.0, 1.5, 2.0, 0.6]]), "r1": np.array([[0.5, 0.0, 0.0, 0.0]])}
    write_world_truth(records, tmp_path / "truth.csv")
    back = read_world_truth(tmp_path / "truth.csv")
    assert sorted(back) == ["r1", "r2"]
    for name, r in records.items():
        np.testing.assert_allclose(back[name], r)


def test_an_imported_fleet_is_tidied_by_the_pair_rules_each_range_by_its_own_ends():
    from relloc.io.fleet import FleetLog, check_fleet, tidy_fleet

    nan = np.nan
    rows = [  # t, kind, vehicle, peer, v, omega, range
        (0.0, ODOM, "r1", "", 0.1, 0.0, nan), (1.0, ODOM, "r2", "", 0.1, 0.0, nan), (1.0, ODOM, "r3", "", 0.1, 0.0, nan),
        (0.5, RANGE, "r1", "r2", nan, nan, 2.0),  # before r2's odometry, after r1's: kept, as in the pair r1, r2
        (0.6, RANGE, "r3", "r2", nan, nan, 3.0),  # before either end's odometry: dropped
        (2.0, ODOM, "r2", "", 0.2, 0.0, nan), (2.0, ODOM, "r2", "", 0.3, 0.0, nan),  # one stamp twice: the last kept
        (2.5, RANGE, "r2", "r3", nan, nan, 3.5), (3.0, ODOM, "r1", "", 0.1, 0.0, nan),
    ]
    t, kind, vehicle, peer, v, omega, rng = zip(*rows)
    fleet = FleetLog.from_rows(("r3", "r1", "r2"), t, kind, vehicle, peer, v, omega, rng, [nan] * len(rows))
    assert fleet.vehicles == ("r1", "r2", "r3") and np.all(np.diff(fleet.t) >= 0)
    with pytest.warns(UserWarning) as caught:
        tidy = tidy_fleet(fleet, "src")
    assert sorted(str(w.message) for w in caught) == [
        "src: dropped 1 range(s) before any odometry",
        "src: kept the last of odometry messages sharing a time stamp (1 dropped)"]
    assert tidy.range[tidy.kind == RANGE].tolist() == [2.0, 3.5]
    assert tidy.v[(tidy.kind == ODOM) & (tidy.vehicle == 1)].tolist() == [0.1, 0.3]
    check_fleet(tidy, "src")  # every ranged pair passes check_times
    untidied = fleet.select(~((fleet.kind == ODOM) & (fleet.t == 2.0) & (fleet.v == 0.2)))
    with pytest.raises(LogError, match=r"^src: row 1 \(sorted by t\): a range at t = 0.6 s, before any odom row"):
        check_fleet(untidied, "src")  # the pair r2, r3: its range before its odometry
    with pytest.raises(LogError, match="^src: vehicle r3 has no range to any other$"):
        check_fleet(tidy.select(~((tidy.kind == RANGE) & (tidy.range == 3.5))), "src")
    with pytest.raises(LogError, match="^src: no range row at all$"):
        check_fleet(tidy.select(tidy.kind != RANGE), "src")


def test_a_fleet_truth_covering_part_of_the_log_is_warned_of_once(tmp_path):
    """As a pair's (a review's find: the fleet's warning had no test): the truth's first half of a
    fleet of four, one warning naming each vehicle it covers in part."""
    from relloc.cli import main

    text = (SCENARIO_DIR / "fleet-4.toml").read_text().replace("duration = 100.0", "duration = 40.0")
    (tmp_path / "short.toml").write_text(text)
    assert main(["simulate", str(tmp_path / "short.toml"), "--seed", "1", "--out", str(tmp_path / "sim")]) == 0
    lines = (tmp_path / "sim" / "truth.csv").read_text().splitlines()
    half = tmp_path / "half.csv"
    half.write_text("\n".join([lines[0]] + [x for x in lines[1:] if float(x.split(",")[0]) <= 20.0]) + "\n")
    with pytest.warns(UserWarning) as caught:
        assert main(["process", str(tmp_path / "sim" / "log.csv"), "--truth", str(half), "--settings", "fleet-4",
                     "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    said = [str(w.message) for w in caught if "the truth of vehicle" in str(w.message)]
    # the three covered alike in one clause (a walkthrough's find: MR.CLAM's four repeated one text)
    assert len(said) == 1 and said[0].startswith(f"{half}: the truth of vehicles 2, 3, 4 covers "), said
    assert said[0].count(" covers ") == 1 and "the scores are over those" in said[0]
