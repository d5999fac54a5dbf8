"""Property tests of a user's files: a valid log or settings file edited at random either runs to
finite, valid outputs or ends in one line naming what was wrong and status 2; never a traceback,
never a NaN in an output file (issue 21)."""

import contextlib
import io
import json
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from relloc.cli import main
from relloc.io.log import NUMBER, write_log
from relloc.sim.simulator import SimConfig, simulate

SIM = simulate(SimConfig(duration=6.0, rate=5.0, separation=30.0), seed=7)
# derandomized: the same examples every run, so a run is reproducible and its time known
FUZZ = settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def _lines() -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        write_log(SIM.log, Path(tmp) / "log.csv")
        return (Path(tmp) / "log.csv").read_text().splitlines()


LINES = _lines()
EXTREMES = ["0", "-0", "1e-300", "-1e-300", "999.9", "-1000", "1000.5", "99", "-100.1", "1e6", "1000001", "5e11",
            "1e13", "3", "-7.5", "12", "0.0001"]


def _run(args) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = main(args)
    return status, err.getvalue()


def _finite_csv(path: Path, sep: str = ",", header: bool = True) -> np.ndarray:
    rows = path.read_text().splitlines()[1 if header else 0:]
    data = np.array([[float(x) for x in row.split(sep)] for row in rows])
    assert len(data) and np.isfinite(data).all(), path.name
    return data


def _check_outputs(out: Path, names) -> None:
    for name in names:
        if name.endswith(".csv"):
            data = _finite_csv(out / name)
            assert (data[:, [4, 7, 9]] > 0).all(), f"{name}: a variance <= 0"
        elif name.endswith(".tum"):
            _finite_csv(out / name, " ", header=False)
        elif name == "summary.json":
            json.loads((out / name).read_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


@st.composite
def edited_log(draw) -> bytes:
    """The valid log with a few random edits: a field, a row, bytes, the order, duplicates, extremes."""
    lines = list(LINES)
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(1, len(lines) - 1))
        how = draw(st.sampled_from(["extreme", "delete", "duplicate", "near-duplicate", "shuffle", "time", "bytes",
                                    "cut", "empty-field", "header"]))
        fields = lines[i].split(",")
        fields += [""] * (7 - len(fields))  # an earlier edit may have cut this line short
        if how == "extreme":
            j = draw(st.sampled_from([0, 3, 4, 5, 6]))
            fields[j] = draw(st.sampled_from(EXTREMES))
            lines[i] = ",".join(fields)
        elif how == "delete" and len(lines) > 2:
            del lines[i]
        elif how == "duplicate":
            lines.insert(draw(st.integers(1, len(lines))), lines[i])
        elif how == "near-duplicate":
            j = draw(st.sampled_from([3, 4, 5, 6]))
            fields[j] = fields[j] and fields[j] + "1"
            lines.insert(i + 1, ",".join(fields))
        elif how == "shuffle":
            body = lines[1:]
            order = draw(st.permutations(range(len(body))))
            lines = [lines[0]] + [body[k] for k in order]
        elif how == "time" and NUMBER.fullmatch(fields[0]):
            fields[0] = repr(float(fields[0]) + draw(st.sampled_from([-100.0, -1.0, 0.1, 3.0, 1e4])))
            lines[i] = ",".join(fields)
        elif how == "bytes":
            lines[i] = lines[i][: draw(st.integers(0, len(lines[i])))] + draw(st.sampled_from(["\x00", "\ufffd", ";", '"']))
        elif how == "cut":
            lines[i] = lines[i][: draw(st.integers(0, len(lines[i])))]
        elif how == "empty-field":
            fields[draw(st.integers(0, 6))] = ""
            lines[i] = ",".join(fields)
        elif how == "header":
            lines[0] = draw(st.sampled_from(["t,type,vehicle,v,omega,range", "t,type,vehicle,v,omega,range,psi,extra",
                                             "t,type,vehicle,v,omega,psi,range", "t,t,type,vehicle,v,omega,range,psi"]))
    return ("\n".join(lines) + "\n").encode()


def _processed_or_one_line(data: bytes) -> None:
    """relloc process of a log's bytes: finite, valid outputs, or status 2, one error line (warnings
    aside) and nothing written."""
    with tempfile.TemporaryDirectory() as tmp:
        log, out = Path(tmp) / "log.csv", Path(tmp) / "out"
        log.write_bytes(data)
        status, message = _run(["process", str(log), "--out", str(out), "--n-eta", "12", "--no-progress"])
        if status == 0:
            _check_outputs(out, ("filter.csv", "smoother.csv", "filter.tum", "smoother.tum", "summary.json"))
        else:
            lines = [line for line in message.splitlines() if not line.startswith("relloc: warning:")]
            assert status == 2 and len(lines) == 1 and lines[0].startswith("relloc: error: "), message
            assert not out.exists()


@FUZZ
@given(edited_log())
def test_an_edited_log_runs_to_valid_outputs_or_is_one_line(data):
    _processed_or_one_line(data)


def test_a_row_whose_clock_is_off_by_days_runs_or_is_one_line():
    """A range row at t = 1e6 s or 5e11 s in a log of seconds (a clock glitch): the filter crosses the
    gap in at most bank.MAX_SUBSTEPS Euler steps (it stepped the whole gap at the range rate, for
    an hour, before), so the run ends: in valid outputs or one line."""
    for when in ("1e6", "5e11"):
        lines = list(LINES)
        fields = lines[5].split(",")
        assert fields[1] == "range"
        lines[5] = ",".join([when] + fields[1:])
        _processed_or_one_line(("\n".join(lines) + "\n").encode())


ESTIMATOR = {"sigma_rho": "1.0", "sigma_v": "0.1", "sigma_omega": "0.01", "p0_sigma_xy": "10.0",
             "p0_sigma_dpsi": "0.0523599", "alpha": "0.7", "c": "3.0", "n_eta": "12", "nn": "10", "coverage": "3",
             "top_k": "2", "range_kernel": '"huber"', "coordinates": '"polar"', "restart_gap": "30.0",
             "diverge_window": "100", "n_psi_auto": "12"}
VALUES = ["0", "-1", "1e-300", "1e300", "nan", "inf", "-inf", '"text"', "true", "[1, 2]", "2.5", "1000000000",
          "100001", "1", "0.5", '""', "{}", "3", "1e-7"]


@st.composite
def edited_settings(draw) -> str:
    table = dict(ESTIMATOR)
    extra = []
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(sorted(table)))
        how = draw(st.sampled_from(["value", "value", "delete", "misspell", "duplicate", "garbage"]))
        if how == "value":
            table[key] = draw(st.sampled_from(VALUES))
        elif how == "delete":
            table.pop(key, None)
        elif how == "misspell":
            table[key + "s"] = table.pop(key, "1")
        elif how == "duplicate":
            extra.append(f"{key} = 1.0")
        else:
            extra.append(draw(st.sampled_from(["= 3", "[estimator", "x = ", "\x00", "name = 3", "[simulation]"])))
        if not table:
            break
    body = "\n".join(f"{k} = {v}" for k, v in table.items())
    return f'name = "fuzz"\n[estimator]\n{body}\n' + "\n".join(extra) + "\n"


@FUZZ
@given(edited_settings())
def test_an_edited_settings_file_runs_to_valid_outputs_or_is_one_line(text):
    with tempfile.TemporaryDirectory() as tmp:
        log, path, out = Path(tmp) / "log.csv", Path(tmp) / "s.toml", Path(tmp) / "out"
        write_log(SIM.log, log)
        path.write_text(text)
        status, message = _run(["filter", str(log), "--settings", str(path), "--out", str(out), "--no-progress"])
        if status == 0:
            _check_outputs(out, ("filter.csv",))
        else:
            assert status == 2 and message.count("\n") == 1 and message.startswith(f"relloc: error: {path}"), message
            assert not out.exists()
