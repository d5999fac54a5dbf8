"""The strict log reader, property-based: a valid log corrupted in a random way always ends in one
clean line naming the file and the line at fault, exit status 2, and no output file."""

import contextlib
import io
import tempfile
import warnings
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from relloc.cli import main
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
