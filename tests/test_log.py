"""The strict log reader, property-based: a valid log corrupted in a random way always ends in one
clean line naming the file and the line at fault, exit status 2, and no output file."""

import contextlib
import io
import math
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from relloc.cli import main
from relloc.geometry import wrap
from relloc.io.log import read_log, write_log
from relloc.sim.simulator import SimConfig, simulate

VALID = simulate(SimConfig(duration=2.0), seed=4).log
HEADER = "t,type,vehicle,v,omega,range,psi"
COLUMNS = HEADER.split(",")
# per row type, the fields that must hold a valid value (a corrupted one is always an error)
REQUIRED = {"odom": ("t", "type", "vehicle", "v", "omega"), "range": ("t", "type", "range"),
            "heading": ("t", "type", "vehicle", "psi")}


def valid_lines() -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        write_log(VALID, Path(tmp) / "log.csv")
        return (Path(tmp) / "log.csv").read_text().splitlines()


LINES = valid_lines()


def not_a_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return True
    return False


words = st.text(alphabet=st.characters(codec="utf-8", exclude_characters=",\"\r\n\x00\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"),
                min_size=1, max_size=8).filter(lambda w: w.strip() and not_a_number(w) and not w.lstrip().startswith("#"))


@st.composite
def corrupted(draw):
    """(file bytes, the 1-based line at fault) for one random corruption of one random data row."""
    lines = list(LINES)
    i = draw(st.integers(1, len(lines) - 1))
    fields = lines[i].split(",")
    kind = fields[1]
    how = draw(st.sampled_from(["cut", "swap", "text", "nan", "negative", "bytes", "vehicle"]))
    column = COLUMNS.index(draw(st.sampled_from(REQUIRED[kind])))
    if how == "cut":  # the row ends early, before its last comma
        last_comma = lines[i].rindex(",")
        lines[i] = lines[i][: draw(st.integers(0, last_comma))]
        if not lines[i].strip():
            lines[i] = ","
    elif how == "swap":  # the type trades places with a numeric field
        other = draw(st.sampled_from([c for c in REQUIRED[kind] if c != "type"]))
        j = COLUMNS.index(other)
        fields[1], fields[j] = fields[j], fields[1]
        lines[i] = ",".join(fields)
    elif how == "text":
        fields[column] = draw(words)
        lines[i] = ",".join(fields)
    elif how == "nan":
        fields[column if column != 1 else 0] = draw(st.sampled_from(["nan", "NaN", "inf", "-inf", "Infinity"]))
        lines[i] = ",".join(fields)
    elif how == "negative":  # a vehicle number at or below zero (a range may be: noise on a close pass)
        if kind == "range":
            fields[5] = draw(st.sampled_from(["-", "1e", "--1", "0x1"]))
        else:
            fields[2] = str(-draw(st.integers(0, 3)))
        lines[i] = ",".join(fields)
    elif how == "vehicle":
        if kind == "range":
            fields[1] = draw(st.sampled_from(["Range", "ranges", "rng", ""]))
        else:
            fields[2] = draw(st.sampled_from(["0", "3", "12", "1.0", "", "two"]))
        lines[i] = ",".join(fields)
    raw = [(line + "\n").encode() for line in lines]
    if how == "bytes":  # bytes that are not UTF-8, somewhere in the row
        bad = draw(st.sampled_from([b"\xff", b"\xfe\xff", b"\xc3\x28", b"\xa0\xa1", b"\xe2\x82", b"\x00"]))
        at = draw(st.integers(0, len(raw[i]) - 1))
        raw[i] = raw[i][:at] + bad + raw[i][at:]
    return b"".join(raw), i + 1


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(corrupted())
def test_any_corruption_is_one_clean_line_naming_its_line(case):
    data, line = case
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log.csv"
        log.write_bytes(data)
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            status = main(["process", str(log), "--out", str(Path(tmp) / "out")])
        message = err.getvalue()
        assert status == 2, message
        assert len(message.strip().splitlines()) == 1, message
        assert message.startswith(f"relloc: error: {log}:{line}:"), (message, data.splitlines()[line - 1])
        assert not (Path(tmp) / "out").exists()


@settings(max_examples=40, deadline=None)
@given(st.permutations(range(1, len(LINES))), st.integers(0, 5))
def test_shuffled_and_duplicated_rows_read_as_the_stably_sorted_log(order, copies):
    rows = [LINES[i] for i in order]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.csv"
        path.write_text("\n".join([LINES[0]] + rows + rows[:copies]) + "\n")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            log = read_log(path)
        write_log(log, Path(tmp) / "back.csv")
        back = (Path(tmp) / "back.csv").read_text().splitlines()
    if copies:
        assert len(caught) == 1 and f"dropped {copies} exact duplicate" in str(caught[0].message)
    else:
        assert not caught
    assert back[1:] == sorted(rows, key=lambda row: float(row.split(",")[0]))  # Python's sort is stable


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([0.0, -0.0, 1e16, 1e-5, 5e-324]),
                max_size=40))
def test_a_column_is_written_as_each_value_alone(values):
    """io.log.formatted, the estimate and TUM writers' column at once: each value's text as _fmt
    gives it (the shortest that reads back to the same float, NaN empty)."""
    from relloc.io.log import _fmt, formatted

    got = formatted(values)
    assert got == [_fmt(v) for v in values]
    assert all(text == "" if v != v else float(text) == v for text, v in zip(got, values))


def test_the_log_and_truth_writers_write_what_a_row_at_a_time_wrote():
    """The log, fleet log and truth writers format a column at once (io.log.log_lines, formatted):
    the same bytes as each value written alone with _fmt, row by row, on a pair log and a fleet log
    with late messages and a heading row's NaN fields, a pair truth, and a fleet's world truth
    with tied times (sorted by time, then the vehicles' order, each vehicle's tie in its order)."""
    from relloc.io.fleet import ordered, write_fleet_log, write_world_truth
    from relloc.io.log import RANGE, TYPE_NAMES, _fmt, write_truth
    from relloc.sim.dropouts import delay
    from relloc.sim.fleet import FleetConfig, simulate_fleet

    names = {code: name for name, code in TYPE_NAMES.items()}

    def rows(log, vehicle, peer=None):
        late = bool((log.arrival > log.t).any())
        for i in range(len(log.t)):
            fields = [_fmt(log.t[i]), names[int(log.kind[i])], vehicle(i)]
            fields += [_fmt(log.v[i]), _fmt(log.omega[i]), _fmt(log.range[i]), _fmt(log.psi[i])]
            if peer is not None:
                fields.append(peer(i))
            if late:
                fields.append(_fmt(log.arrival[i]) if log.arrival[i] > log.t[i] else "")
            yield ",".join(fields)

    sim = simulate(SimConfig(duration=5.0), seed=2)
    pair = delay(sim.log, 0.3, 0.2, seed=1)
    fleet_sim = simulate_fleet(FleetConfig(n_vehicles=3), seed=1)
    fleet = delay(fleet_sim.log, 0.3, 0.2, seed=1)
    world = {name: r.copy() for name, r in fleet_sim.truth.items()}
    first = ordered(world)[0]
    world[first] = np.concatenate([world[first][:3], world[first][2:3] + [0, 1, 2, 3], world[first][3:]])
    with tempfile.TemporaryDirectory() as tmp:
        write_log(pair, Path(tmp) / "log.csv")
        write_fleet_log(fleet, Path(tmp) / "fleet.csv")
        write_truth(sim.truth, Path(tmp) / "truth.csv")
        write_world_truth(world, Path(tmp) / "world.csv")
        got = {name: (Path(tmp) / f"{name}.csv").read_text().splitlines()[1:]
               for name in ("log", "fleet", "truth", "world")}
    assert pair.has_late and np.isnan(pair.psi).any() and np.isnan(fleet.psi).any()
    assert any(line.endswith(",") for line in got["log"])  # a message not late: its arrival empty
    assert got["log"] == list(rows(pair, lambda i: str(int(pair.vehicle[i])) if pair.vehicle[i] else ""))
    assert got["fleet"] == list(rows(fleet, lambda i: fleet.vehicles[fleet.vehicle[i]],
                                     lambda i: fleet.vehicles[fleet.peer[i]] if fleet.kind[i] == RANGE else ""))
    assert got["truth"] == [",".join(map(_fmt, (t, *x))) for t, x in zip(sim.truth.t, sim.truth.x)]
    world_rows = sorted(((float(r[0]), i, name, r) for i, name in enumerate(ordered(world)) for r in world[name]),
                        key=lambda row: (row[0], row[1]))
    assert len({row[0] for row in world_rows}) < len(world_rows)  # tied times
    assert got["world"] == [",".join([_fmt(r[0]), name, *map(_fmt, (r[1], r[2], wrap(r[3])))])
                            for _, _, name, r in world_rows]
    with tempfile.TemporaryDirectory() as tmp:  # a vehicle without rows, or none: the others, or the header
        write_world_truth({**world, "late": np.empty((0, 4))}, Path(tmp) / "world.csv")
        assert (Path(tmp) / "world.csv").read_text().splitlines()[1:] == got["world"]
        write_world_truth({}, Path(tmp) / "none.csv")
        assert (Path(tmp) / "none.csv").read_text() == "t,vehicle,x,y,psi\n"


def test_written_headings_are_wrapped_where_the_given_ones_are_not(tmp_path):
    """A user's truth may carry its heading unwrapped (a cumulative yaw), MR.CLAM's Vicon -3.1416:
    the TUM file and a fleet's world truth are written wrapped (a review's find: 644 of 3001 rows
    of truth.tum had qw < 0), the same rotation."""
    from relloc.io.fleet import write_world_truth
    from relloc.io.log import write_tum

    t = np.linspace(0.0, 10.0, 11)
    x = np.column_stack([t, -t, np.linspace(-7.0, 9.0, 11)])
    write_tum(t, x, tmp_path / "a.tum")
    rows = np.loadtxt(tmp_path / "a.tum")
    assert np.all(rows[:, 7] >= 0)
    np.testing.assert_allclose(2 * np.arctan2(rows[:, 6], rows[:, 7]), wrap(x[:, 2]), atol=1e-12)
    write_world_truth({"1": np.column_stack([t, t, t, x[:, 2]]), "2": [[0.5, 0.0, 0.0, -3.1416]]}, tmp_path / "w.csv")
    psi = np.loadtxt(tmp_path / "w.csv", delimiter=",", skiprows=1, usecols=4)
    assert np.all(np.abs(psi) <= math.pi) and psi[1] == pytest.approx(-3.1416 + 2 * math.pi)


@pytest.mark.parametrize("share, warned", [(0.1, False), (0.5, False), (0.6, True), (1.0, True)])
def test_a_log_whose_ranges_are_mostly_at_or_below_zero_is_warned_of(tmp_path, share, warned):
    """A fuzz's find: every range negated (-100 to -150 m) passed as "noise on close passes", the
    answer 32 m off; a few such ranges are noise, most are a sign or a column gone wrong."""
    from dataclasses import replace

    from relloc.io.log import RANGE

    log = simulate(SimConfig(duration=20.0), seed=1).log
    ranges = np.flatnonzero(log.kind == RANGE)
    flipped = ranges[: int(round(share * len(ranges)))]
    values = log.range.copy()
    values[flipped] = -values[flipped]
    write_log(replace(log, range=values), tmp_path / "log.csv")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read = read_log(tmp_path / "log.csv")
    said = [str(w.message) for w in caught]
    assert np.array_equal(read.range, values, equal_nan=True)  # used as measured either way
    assert any(f"{len(flipped)} of its {len(ranges)} ranges are at or below zero" in m for m in said) == warned, said


def test_an_arrival_long_after_the_logs_end_is_warned_of(tmp_path):
    """A fuzz's find: one range arriving at 1e12 s (the log ends at 20 s), taken in at the end,
    moved the filter's answer 42 m without a word; a late message arriving after the whole log's
    span is more likely a clock in other units."""
    from dataclasses import replace

    from relloc.io.log import RANGE

    log = simulate(SimConfig(duration=20.0), seed=1).log
    k = int(np.flatnonzero(log.kind == RANGE)[3])
    for arrival, warned in ((log.t[k] + 5.0, False), (1e12, True)):
        late = log.arrival.copy()
        late[k] = arrival
        write_log(replace(log, arrival=late), tmp_path / "log.csv")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert read_log(tmp_path / "log.csv").arrival.max() == max(arrival, log.t[-1])
        said = [str(w.message) for w in caught if "after the log's last measurement" in str(w.message)]
        assert len(said) == warned, said


def test_a_truth_beyond_pi_is_warned_of_and_a_pairs_fleet_form_truth_names_the_vehicles_it_leaves(tmp_path):
    """A fuzz's finds: a pair truth in degrees (dpsi up to 50) scored a heading RMSE of 90 degrees
    without a word; a world-form truth of vehicles 1-4 for a pair log left 3 and 4 out unsaid."""
    from relloc.cli import _pair_truth
    from relloc.io.log import read_truth, write_truth

    sim = simulate(SimConfig(duration=20.0), seed=1)
    write_truth(sim.truth, tmp_path / "truth.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_truth(tmp_path / "truth.csv")
    lines = (tmp_path / "truth.csv").read_text().splitlines()
    rounded = lines[:2] + [",".join(lines[2].split(",")[:3] + ["-3.1416"])] + lines[3:]  # as MR.CLAM's Vicon
    (tmp_path / "rounded.csv").write_text("\n".join(rounded) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_truth(tmp_path / "rounded.csv")
    degrees = [lines[0]] + [",".join(x.split(",")[:3] + [repr(math.degrees(float(x.split(",")[3])))])
                            for x in lines[1:]]
    (tmp_path / "degrees.csv").write_text("\n".join(degrees) + "\n")
    with pytest.warns(UserWarning, match=r"degrees.csv: dpsi reaches .*, beyond \+-pi .* in degrees\?"):
        read_truth(tmp_path / "degrees.csv")
    write_log(sim.log, tmp_path / "log.csv")
    world = ["t,vehicle,x,y,psi"] + [f"{t:.9f},{v},{x:.9f},{y:.9f},{p:.9f}" for k, t in enumerate(sim.t)
                                     for v, (x, y, p) in zip("1234", [*sim.world[k], *sim.world[k]])]
    (tmp_path / "world.csv").write_text("\n".join(world) + "\n")
    with pytest.warns(UserWarning, match=r"world.csv: truth rows of vehicles 3, 4, not in the log \(a pair's: 1, "
                                         r"2\): not used"):
        _pair_truth(tmp_path / "world.csv", read_log(tmp_path / "log.csv"))
