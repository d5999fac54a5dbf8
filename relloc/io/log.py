"""The contract log (docs/formats.md): a columnar Log, its strict reader and its writers."""

from __future__ import annotations

import csv
import fnmatch
import json
import math
import os
import re
import shutil
import tempfile
import warnings
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from relloc.geometry import interp_pose, relative_pose, wrap
from relloc.interrupts import held
from relloc.settings import Settings, for_log

ODOM, RANGE, HEADING = 0, 1, 2
TYPE_NAMES = {"odom": ODOM, "range": RANGE, "heading": HEADING}
LOG_COLUMNS = ("t", "type", "vehicle", "v", "omega", "range", "psi")
OPTIONAL_COLUMNS = ("arrival", "peer")  # peer: a fleet log's (docs/formats.md), empty in a pair log
# the value fields each row type needs, besides t
NEEDS = {ODOM: ("vehicle", "v", "omega"), RANGE: ("range",), HEADING: ("vehicle", "psi")}
EPOCH_CLOCK = 1e5  # [s] a log starting later than this keeps an epoch clock (a recording's): shown as time into it


def into_log(t: float, start: float) -> str:
    """A time as relloc prints it: the log's clock and, on an epoch clock, the seconds since `start`."""
    return f"t = {t:.10g} s" + (f" ({t - start:.1f} s into the log)" if abs(start) > EPOCH_CLOCK else "")


# plausibility limits of a log's values (docs/formats.md): beyond them a row is an error naming its
# line, not a number that overflows the filter and the graph
LIMITS = {"t": 1e12, "v": 1e3, "omega": 1e2, "range": 1e6, "psi": 1e3}  # |value| <= limit: s, m/s, rad/s, m, rad


class LogError(ValueError):
    """A log or truth file that breaks the contract; the message names file, line and column."""


@dataclass(frozen=True)
class Log:
    """One message a row, sorted by time. Fields a row type does not use are NaN (vehicle 0).

    `arrival` is when the message reached vehicle 2 (the optional `arrival` column; t where absent):
    later than t for a late message. Only an online estimator cares (the filter); the smoother uses t.
    """

    t: np.ndarray
    kind: np.ndarray
    vehicle: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    range: np.ndarray
    psi: np.ndarray
    arrival: np.ndarray

    @property
    def has_late(self) -> bool:
        return bool(np.any(self.arrival > self.t))

    def __len__(self) -> int:
        return len(self.t)

    def select(self, mask) -> "Log":
        return Log(*(getattr(self, name)[mask] for name in self.__dataclass_fields__))

    @property
    def has_headings(self) -> bool:
        h = self.kind == HEADING
        return bool(np.any(h & (self.vehicle == 1)) and np.any(h & (self.vehicle == 2)))

    def initial_heading(self) -> float | None:
        """The relative heading psi1 - psi2 at the first range (where both estimators start), from
        each vehicle's first heading row carried there by its odometry's turn rate, wrapped (the
        paper's erratum: not psi2 - psi1); None without heading rows of both vehicles."""
        if not self.has_headings:
            return None
        t0 = float(self.t[np.argmax(self.kind == RANGE)])
        at = {}
        for v in (1, 2):
            i = int(np.argmax((self.kind == HEADING) & (self.vehicle == v)))
            at[v] = float(self.psi[i]) + self.turned(v, float(self.t[i]), t0)
        return float(wrap(at[1] - at[2]))

    def turned(self, vehicle: int, a: float, b: float) -> float:
        return turned(self, vehicle, a, b)

    @staticmethod
    def from_rows(t, kind, vehicle, v, omega, rng, psi, arrival=None) -> "Log":
        """Build a Log from equal-length sequences, sorted stably by t; `kind` as ODOM, RANGE,
        HEADING or as the file's names ("odom", "range", "heading"); `rng` the ranges [m]."""
        t_, v_, w_, r_, p_ = (np.asarray(a, dtype=float) for a in (t, v, omega, rng, psi))
        a_ = t_.copy() if arrival is None else np.asarray(arrival, dtype=float)
        unknown = [k for k in kind if isinstance(k, str) and k not in TYPE_NAMES]
        if unknown:
            raise ValueError(f"unknown row type {unknown[0]!r} (one of {', '.join(TYPE_NAMES)})")
        kind_ = np.asarray([TYPE_NAMES[k] if isinstance(k, str) else k for k in kind], dtype=np.int8)
        veh_ = np.asarray(vehicle, dtype=np.int8)
        order = np.argsort(t_, kind="stable")
        return Log(t_[order], kind_[order], veh_[order], v_[order], w_[order], r_[order], p_[order], a_[order])


def record_times(log: "Log") -> np.ndarray:
    """The times a pair's filter records its estimates at (filter.csv's, and its scores'): vehicle
    2's odometry times from the first range on, and the last range's where it comes after them
    (vehicle 2's odometry held)."""
    ranges = np.flatnonzero(log.kind == RANGE)
    t0 = log.t[ranges[0]]
    times = np.unique(log.t[(log.kind == ODOM) & (log.vehicle == 2) & (log.t >= t0)])
    if not len(times) or log.t[ranges[-1]] > times[-1]:
        times = np.append(times, log.t[ranges[-1]])
    return times


def first_range(log) -> float:
    """The first range of a Log or a FleetLog (NaN where it has none): the scale of its geometry."""
    rows = np.flatnonzero(log.kind == RANGE)
    return float(log.range[rows[0]]) if len(rows) else math.nan


def odometry_scatter(log) -> tuple[float, float]:
    """The odometry's message-to-message scatter, the largest over the vehicles, of speed [m/s] and
    turn rate [rad/s]: the root of half the mean squared difference of a vehicle's successive
    readings (von Neumann's successive differences): the readings' white noise where the motion is
    smooth at the message rate (the motion's own change adds in squares), and where the readings
    step (commanded odometry) the steps, which a reading held until the next misses. NaN where no
    vehicle has two readings."""
    out = []
    for vehicle in np.unique(log.vehicle[log.kind == ODOM]):
        rows = (log.kind == ODOM) & (log.vehicle == vehicle)
        if np.count_nonzero(rows) > 1:
            out.append([np.sqrt(np.mean(np.diff(log.v[rows]) ** 2) / 2),
                        np.sqrt(np.mean(np.diff(log.omega[rows]) ** 2) / 2)])
    return tuple(float(x) for x in np.max(out, axis=0)) if out else (math.nan, math.nan)


def log_settings(log) -> Settings:
    """The settings of a Log or a FleetLog given none: settings.for_log's rule on its first range
    and its odometry's scatter."""
    return for_log(first_range(log), odometry_scatter(log))


def turned(log, vehicle: int, a: float, b: float) -> float:
    """A vehicle's heading change from time a to time b by its held turn rates (standing still
    before its first odom row, as the estimators take it), in a Log or a FleetLog."""
    rows = (log.kind == ODOM) & (log.vehicle == vehicle)
    tm, wm = log.t[rows], log.omega[rows]
    lo, hi = min(a, b), max(a, b)
    cuts = np.concatenate([[lo], tm[(tm > lo) & (tm < hi)], [hi]])
    j = np.searchsorted(tm, cuts[:-1], side="right") - 1
    total = float(np.sum(np.where(j >= 0, wm[np.maximum(j, 0)], 0.0) * np.diff(cuts)))
    return total if b >= a else -total


def world_records(record1: np.ndarray, record2: np.ndarray, source="truth") -> tuple[np.ndarray, np.ndarray]:
    """Two vehicles' motion-capture records (n, 4) of t, x, y, yaw on one clock: vehicle 2's record
    times that vehicle 1's record covers, and both poses there (T, 2, 3)."""
    r1, r2 = (r[np.argsort(r[:, 0], kind="stable")] for r in (record1, record2))
    t = r2[(r2[:, 0] >= r1[0, 0]) & (r2[:, 0] <= r1[-1, 0]), 0]
    if not len(t):
        raise LogError(f"{source}: the two vehicles' truth records do not overlap in time")
    return t, np.stack([interp_pose(t, r[:, 0], r[:, 1:]) for r in (r1, r2)], axis=-2)


@dataclass(frozen=True)
class Truth:
    """Vehicle 1's true pose in vehicle 2's frame at times t: x has shape (T, 3)."""

    t: np.ndarray
    x: np.ndarray

    @staticmethod
    def from_records(record1: np.ndarray, record2: np.ndarray, source="truth") -> "Truth":
        """From two vehicles' motion-capture records (n, 4) of t, x, y, yaw: vehicle 1's pose in
        vehicle 2's frame at vehicle 2's record times that vehicle 1's record covers."""
        t, world = world_records(record1, record2, source)
        return Truth(t, relative_pose(world))

    def covers(self, times) -> np.ndarray:
        """Which times lie inside the truth's span (outside it there is no truth to compare)."""
        times = np.asarray(times, dtype=float)
        return (times >= self.t[0]) & (times <= self.t[-1])

    def partly(self, times) -> str | None:
        """Where the truth covers under 99 % of `times` (a log's), how much: scores are over those
        times alone, a final error at the last of them (a review's: a truth of one row scored a
        100 s log without a word; MR.CLAM's Vicon ends 128 s before its logs)."""
        times = np.asarray(times, dtype=float)
        inside = self.covers(times)
        share = float(np.mean(inside)) if len(times) else 1.0
        if share >= 0.99:
            return None
        return (f"covers {int(np.count_nonzero(inside))} of the {len(times)} times estimated "
                f"({100 * share:.0f} %; the truth t = {self.t[0]:.10g} to {self.t[-1]:.10g} s, the estimates "
                f"{times.min():.10g} to {times.max():.10g} s)")

    PARTLY = "the scores are over those times alone, a final error at the last of them"  # after partly's

    def check_covers(self, times, source="truth") -> "Truth":
        """This truth, or an error where it covers none of `times` (a log's): there would be nothing
        to score, found before the work rather than after it."""
        times = np.asarray(times, dtype=float)
        if len(times) and not self.covers(times).any():
            raise LogError(f"{source}: the truth (t = {self.t[0]:.10g} to {self.t[-1]:.10g} s) covers none of the "
                           f"log's times (t = {times.min():.10g} to {times.max():.10g} s)")
        return self

    def at(self, times) -> np.ndarray:
        """Truth interpolated at the given times (heading unwrapped, then wrapped)."""
        out = interp_pose(times, self.t, self.x)
        out[..., 2] = wrap(out[..., 2])
        return out


def _fail(path, line, column, what) -> LogError:
    where = f"{path}:{line}" + (f": column '{column}'" if column else "")
    return LogError(f"{where}: {what}")


# a number as a log writes one: ASCII digits, an optional point and exponent (float() would also take
# "1_00", " 1", Unicode digits and "infinity")
NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)
NON_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.ASCII | re.IGNORECASE)
MAX_LINE_BYTES = 65536  # a longer line is not a log's (a row of numbers is about a hundred bytes)


def _number(text, path, line, column, limit: float = math.inf) -> float:
    """A field's finite number, within +-limit (a log's LIMITS)."""
    if not NUMBER.fullmatch(text):
        what = "not finite" if NON_FINITE.fullmatch(text) else "not a number"
        raise _fail(path, line, column, f"{what}: {text!r}")
    value = float(text)
    if not math.isfinite(value):
        raise _fail(path, line, column, f"not finite: {text!r}")
    if abs(value) > limit:
        raise _fail(path, line, column, f"{value:g} is beyond the plausible |{column}| <= {limit:g}")
    return value


def _csv_rows(path):
    """Yield (line number, fields) of a CSV file's non-comment, non-blank lines, read a line at a
    time: a binary file is refused at its first NUL byte, an over-long line before it is all read."""
    try:
        handle = open(path, "rb")
    except OSError as err:
        raise LogError(f"{path}: cannot read: {err.strerror}") from None
    with handle:
        head = handle.peek(8192)[:8192]
        if b"\x00" in head:  # refused from its first bytes, not after reading it all
            line = head[: head.index(b"\x00")].count(b"\n") + 1
            raise LogError(f"{path}:{line}: not a text file (NUL bytes)")
        number = 0
        while True:
            raw = handle.readline(MAX_LINE_BYTES + 1)
            if not raw:
                return
            number += 1
            if b"\x00" in raw:
                raise LogError(f"{path}:{number}: not a text file (NUL bytes)")
            if len(raw) > MAX_LINE_BYTES:
                raise LogError(f"{path}:{number}: not a log line (longer than {MAX_LINE_BYTES} bytes)")
            try:
                line = raw.decode("utf-8-sig" if number == 1 else "utf-8").rstrip("\r\n")
            except UnicodeDecodeError:
                raise LogError(f"{path}:{number}: not UTF-8 text") from None
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            if "\r" in line:  # csv would fail on it with its own error
                raise LogError(f"{path}:{number}: a carriage return inside a line (old Mac line endings?): "
                               "lines end with a newline")
            yield number, next(csv.reader([line])) if '"' in line else line.split(",")  # csv's split where unquoted


def columns(path) -> tuple[str, ...]:
    """The header's column names of a CSV file (a log or a truth): which form it is in."""
    for _, fields in _csv_rows(path):
        return tuple(f.strip() for f in fields)
    raise LogError(f"{path}: empty file (no header)")


def _header(rows, path, required, optional=(), lenient=False):
    """Each column's index. A column that is neither required nor optional is an error (a misspelt
    optional column would otherwise be ignored), or with `lenient` a warning."""
    try:
        line, header = next(rows)
    except StopIteration:
        raise LogError(f"{path}: empty file (no header row)") from None
    header = [name.strip() for name in header]
    missing = [name for name in required if name not in header]
    if missing:
        strange = [name for name in header if name not in required and name not in optional]
        raise _fail(path, line, None, f"header lacks column(s) {', '.join(missing)}"
                    + (f" (it has {', '.join(map(repr, strange))}, "
                       f"{'which is not one of its' if len(strange) == 1 else 'which are not its'} columns)"
                       if strange else ""))
    repeated = sorted({name for name in header if header.count(name) > 1})
    if repeated:
        raise _fail(path, line, None, f"header repeats column(s) {', '.join(repeated)}")
    unknown = [name for name in header if name not in required and name not in optional]
    if unknown:
        what = (f"unknown column(s) {', '.join(map(repr, unknown))}; known: "
                f"{', '.join(tuple(required) + tuple(optional))}")
        if not lenient:
            raise _fail(path, line, None, what + " (--lenient ignores them)")
        warnings.warn(f"{path}:{line}: {what}: ignored", stacklevel=3)
    return {name: header.index(name) for name in header}, len(header), header


def _width(fields, width, path, line) -> None:
    if len(fields) != width:
        what = "short" if len(fields) < width else "long"
        raise _fail(path, line, None, f"{what} row: {len(fields)} fields, header has {width}")


# a fleet log's vehicle ids (docs/formats.md), at most 64 characters: each names output files
# (smoother_ID.tum), and 250 of them made a name too long to write, after all the work (a review's find)
VEHICLE_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}", re.ASCII)
VEHICLE_ID_RULE = "letters, digits, _ - ., at most 64"


class Row(NamedTuple):  # a tuple: half a million built in 0.34 s, against 1.45 s as a frozen dataclass
    """One data row of a log, checked: its line, time, kind, ends (vehicle, peer: ids, "" where
    none), values (NaN where the type has none) and arrival."""

    line: int
    t: float
    kind: int
    vehicle: str
    peer: str
    v: float
    omega: float
    range: float
    psi: float
    arrival: float


NONPOSITIVE_SHARE = 0.5  # over this share of a log's ranges at or below zero is warned of (read_rows)


def read_rows(path, lenient: bool = False, fleet: bool = False):
    """Yield a log's rows (Row), each checked as its own: any fault raises LogError naming file, line
    and column; exact duplicate rows are dropped with a warning. A pair log's vehicles are 1 and 2
    and its ranges name no end; a fleet log's (`fleet`) vehicles are any ids, and a range names both
    its ends, in `vehicle` and `peer`, or neither (then it is between 1 and 2)."""
    rows = _csv_rows(path)
    index, width, _ = _header(rows, path, LOG_COLUMNS, OPTIONAL_COLUMNS, lenient)
    seen = set()
    duplicates = 0
    for line, fields in rows:
        _width(fields, width, path, line)
        get = {name: fields[index[name]].strip() for name in index}
        get.setdefault("peer", "")
        type_name = get["type"]
        if type_name not in TYPE_NAMES:
            raise _fail(path, line, "type", f"unknown type {type_name!r} (odom, range or heading)")
        kind = TYPE_NAMES[type_name]
        if get["peer"] and not fleet:
            raise _fail(path, line, "peer", "a fleet log (a range naming its peer): this reads pair logs; "
                        "relloc process reads fleet logs too")
        if get["peer"] and kind != RANGE:
            raise _fail(path, line, "peer", f"only a range row names a peer, got {get['peer']!r} on "
                        f"{_a(type_name)} row")
        t = _number(get["t"], path, line, "t", LIMITS["t"])
        if fleet and kind == RANGE and (get["vehicle"] or get["peer"]):  # a fleet range names both its ends
            needs, ends = NEEDS[kind] + ("vehicle",), ("vehicle", "peer")
        else:
            needs = NEEDS[kind]
            ends = ("vehicle",) if "vehicle" in needs else ()
        for end in ends:
            if fleet and not VEHICLE_ID.fullmatch(get[end]):
                raise _fail(path, line, end, f"a vehicle id ({VEHICLE_ID_RULE}) for {type_name}, got {get[end]!r}")
            if not fleet and get[end] not in ("1", "2"):  # a review's: say where a fleet log goes
                hint = ("; its peer column makes it a fleet log, which read_fleet_log and relloc process read"
                        if "peer" in index else "")
                raise _fail(path, line, end, f"must be 1 or 2 for {type_name}, got {get[end]!r}{hint}")
        if fleet and kind == RANGE and get["vehicle"] and get["vehicle"] == get["peer"]:
            raise _fail(path, line, "peer", f"a range between vehicle {get['vehicle']!r} and itself")
        values = {"v": math.nan, "omega": math.nan, "range": math.nan, "psi": math.nan}
        for name in LOG_COLUMNS[2:]:
            if name in needs:
                if name != "vehicle":  # a range at or below zero is noise, not a fault
                    values[name] = _number(get[name], path, line, name, LIMITS[name])
            elif get[name]:  # a value where the row type has none: a row of another type, or a shifted one
                raise _fail(path, line, name, f"{_a(type_name)} row leaves {name} empty, got {get[name]!r}")
        key = tuple(fields)
        if key in seen:
            duplicates += 1
            continue
        seen.add(key)
        arrival = t
        if "arrival" in index and get["arrival"]:
            arrival = _number(get["arrival"], path, line, "arrival", LIMITS["t"])
            if arrival < t:
                raise _fail(path, line, "arrival", f"a message cannot arrive ({arrival}) before it was measured ({t})")
        yield Row(line, t, kind, get["vehicle"] if ends else "", get["peer"] if len(ends) == 2 else "",
                  values["v"], values["omega"], values["range"], values["psi"], arrival)
    if duplicates:
        warnings.warn(f"{path}: dropped {duplicates} exact duplicate row(s)", stacklevel=3)


def warn_unlikely(log, path) -> None:
    """Warnings of what a file may hold but is seldom meant, used as it is (a fuzz's finds): over
    NONPOSITIVE_SHARE of the ranges at or below zero (every range negated passed as close passes),
    and a message arriving after the last measurement by more than the whole log's span (an arrival
    of 1e12 s moved the answer 42 m unsaid). A Log's or a FleetLog's, read_log's and read_fleet_log's."""
    ranges = log.range[log.kind == RANGE]
    nonpositive = int(np.count_nonzero(ranges <= 0))
    if nonpositive > NONPOSITIVE_SHARE * len(ranges):
        warnings.warn(f"{path}: {nonpositive} of its {len(ranges)} ranges are at or below zero: noise on close "
                      "passes makes a few, not that many (a sign flipped, or another column?); used as measured",
                      stacklevel=3)
    first, last = float(log.t.min()), float(log.t.max())
    late = float(log.arrival.max()) - last
    if late > max(last - first, 1.0):
        warnings.warn(f"{path}: a message arrives {late:.6g} s after the log's last measurement (t = {last:.10g} "
                      "s), longer than the whole log: arrival times on another clock or in other units?", stacklevel=3)


def read_log(path, lenient: bool = False) -> Log:
    """Read a contract pair log strictly: any fault raises LogError naming file, line and column.
    `lenient`: a column the contract does not know is a warning, not an error."""
    rows = list(read_rows(path, lenient))
    log = Log.from_rows([r.t for r in rows], [r.kind for r in rows], [int(r.vehicle or 0) for r in rows],
                        [r.v for r in rows], [r.omega for r in rows], [r.range for r in rows], [r.psi for r in rows],
                        [r.arrival for r in rows])
    check_log(log, path)
    check_times(log, path, np.asarray([r.line for r in rows])[np.argsort([r.t for r in rows], kind="stable")])
    warn_unlikely(log, path)
    return log


def check_values(log, path="log") -> None:
    """The values a Log or a FleetLog built in Python may carry that a file could not: times that
    are not finite or not sorted, a late arrival before its measurement, an unknown row type, an
    odom row's speed or turn rate, a range or a heading that is not finite (a review's find: one NaN
    range made every hypothesis diverge and the smoother end 95 m off without a word). Each names
    the row (its index in the log)."""
    def fail(rows, what):
        i = int(np.flatnonzero(rows)[0])
        raise LogError(f"{path}: row index {i} (t = {float(log.t[i])!r}): {what}")

    t = np.asarray(log.t, dtype=float)
    if not np.all(np.isfinite(t)):
        fail(~np.isfinite(t), "t is not finite")
    if np.any(np.diff(t) < 0):
        fail(np.append(np.diff(t) < 0, False), "rows not sorted by t (Log.from_rows and read_log sort them)")
    if not np.all(log.arrival >= t):  # NaN too
        fail(~(log.arrival >= t), f"arrival {float(log.arrival[~(log.arrival >= t)][0])!r}: before t, or not finite")
    known = np.isin(log.kind, (ODOM, RANGE, HEADING))
    if not known.all():
        fail(~known, f"row type {int(log.kind[~known][0])} is none of odom {ODOM}, range {RANGE}, heading {HEADING}")
    for kind, name, values in ((ODOM, "v", log.v), (ODOM, "omega", log.omega), (RANGE, "range", log.range),
                               (HEADING, "psi", log.psi)):
        bad = (log.kind == kind) & ~np.isfinite(values)
        if bad.any():
            fail(bad, f"{name} is not finite ({float(values[bad][0])!r})")
    # and within a file's limits (a fuzz's find: simulate and import wrote logs read_log then refused)
    for kind, name, values, limit in (
            (None, "t", t, LIMITS["t"]), (None, "arrival", log.arrival, LIMITS["t"]), (ODOM, "v", log.v, LIMITS["v"]),
            (ODOM, "omega", log.omega, LIMITS["omega"]), (RANGE, "range", log.range, LIMITS["range"]),
            (HEADING, "psi", log.psi, LIMITS["psi"])):
        bad = (True if kind is None else log.kind == kind) & (np.abs(values) > limit)
        if np.any(bad):
            fail(bad, f"{name} {float(values[bad][0]):g} is beyond the plausible |{name}| <= {limit:g}")
    for name in getattr(log, "vehicles", ()):  # a FleetLog's ids, as a file's
        if not VEHICLE_ID.fullmatch(str(name)):
            raise LogError(f"{path}: vehicle {str(name)[:80]!r}: a vehicle id is {VEHICLE_ID_RULE} characters")


def check_log(log: Log, path="log") -> None:
    """A log the estimator can use: values a file could hold (check_values), the vehicles 1 and 2,
    at least one range and odometry of both vehicles."""
    if len(log) == 0:
        raise LogError(f"{path}: no data rows")
    check_values(log, path)
    wrong = (log.kind != RANGE) & ~np.isin(log.vehicle, (1, 2))
    if wrong.any():
        i = int(np.flatnonzero(wrong)[0])
        raise LogError(f"{path}: row index {i} (t = {float(log.t[i])!r}): vehicle {int(log.vehicle[i])}, not 1 or 2 (a fleet "
                       "log is a FleetLog: read_fleet_log, process_fleet)")
    if not np.any(log.kind == RANGE):
        raise LogError(f"{path}: no range row at all")
    for vehicle in (1, 2):
        if not np.any((log.kind == ODOM) & (log.vehicle == vehicle)):
            raise LogError(f"{path}: no odom row for vehicle {vehicle}")


def _repeated_odometry(log: Log, vehicle: int) -> tuple[np.ndarray, np.ndarray]:
    """A vehicle's odom rows, and the positions among them whose next row has the same t."""
    rows = np.flatnonzero((log.kind == ODOM) & (log.vehicle == vehicle))
    return rows, np.flatnonzero(np.diff(log.t[rows]) == 0)


def check_times(log: Log, path="log", lines=None) -> None:
    """A log's times make sense: some time between its rows, no range before all odometry (the
    motion before it is unknown), one odom row per vehicle and time.
    `lines`: each (sorted) row's line in the file, for the message."""
    def where(i) -> str:
        return f"line {lines[i]}" if lines is not None else f"row {i + 1} (sorted by t)"

    def at(i) -> str:
        return f"{path}:{lines[i]}" if lines is not None else f"{path}: {where(i)}"

    if log.t[-1] == log.t[0]:
        raise LogError(f"{path}: every row is at t = {_time(log.t[0])} s: no time to estimate over")
    first = {}
    for vehicle in (1, 2):
        odom, same = _repeated_odometry(log, vehicle)
        if len(same):
            i, j = odom[same[0]], odom[same[0] + 1]
            raise LogError(f"{at(j)}: vehicle {vehicle} has two different odom rows at t = {_time(log.t[j])} s "
                           f"(the other: {where(i)})")
        first[vehicle] = odom[0]
    begin = min(first.values(), key=lambda i: log.t[i])
    early = np.flatnonzero((log.kind == RANGE) & (log.t < log.t[begin]))
    if len(early):
        raise LogError(f"{at(early[0])}: a range at t = {_time(log.t[early[0]])} s, before any odom row (the first: "
                       f"{where(begin)}, t = {_time(log.t[begin])} s): the motion before then is unknown")


def _a(type_name: str) -> str:
    """'an odom', 'a range', 'a heading'."""
    return f"{'an' if type_name[0] in 'aeiou' else 'a'} {type_name}"


def _time(t: float) -> str:
    return repr(round(float(t), 6))


def tidy_import(log, source, vehicles=(1, 2), ends=None):
    """An imported log made one that check_times accepts, each change warned of: of odometry
    messages sharing a time stamp, the last (the one the estimators hold; the earlier ones hold
    for no time); ranges before any odometry of their two ends dropped. A pair Log's ranges are
    between vehicles 1 and 2; a fleet log (relloc.io.fleet.tidy_fleet) gives its `vehicles` and
    each row's two `ends` ((n, 2), read on range rows only)."""
    keep = np.ones(len(log.t), dtype=bool)
    first = {}
    for vehicle in vehicles:
        rows, same = _repeated_odometry(log, vehicle)
        keep[rows[same]] = False
        first[vehicle] = log.t[rows[0]] if len(rows) else np.inf
    if not keep.all():
        warnings.warn(f"{source}: kept the last of odometry messages sharing a time stamp "
                      f"({int((~keep).sum())} dropped)", stacklevel=2)
    ranges = np.flatnonzero(log.kind == RANGE)
    ends = np.broadcast_to((1, 2), (len(log.t), 2)) if ends is None else ends
    start = [min(first.get(one, np.inf), first.get(two, np.inf)) for one, two in ends[ranges]]
    early = ranges[log.t[ranges] < np.asarray(start, dtype=float)]
    if len(early):
        warnings.warn(f"{source}: dropped {len(early)} range(s) before any odometry", stacklevel=2)
    keep[early] = False
    return log.select(keep)


def _fmt(value) -> str:
    """A float as the shortest text that reads back to the same value; NaN as an empty field."""
    return "" if value != value else repr(float(value))


def formatted(values) -> list[str]:
    """Each of an array's values as _fmt writes it, a column at once (an hour's estimates: a few
    million values)."""
    values = np.asarray(values, dtype=float)
    out = list(map(repr, values.tolist()))
    for i in np.flatnonzero(np.isnan(values)):
        out[i] = ""
    return out


def _umask() -> int:
    """The process's umask: from /proc where Linux gives it, else by setting it and setting it back."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextmanager
def atomic_write(path, binary: bool = False):
    """Open a text (or binary) file that appears at `path` only once fully written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's file is 0600: give it the mode a plain open() would
        with (os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", newline="", encoding="utf-8")) as handle:
            yield handle
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _can_write(folder: Path) -> bool:
    """Whether a folder can be made in `folder`, by making one and removing it: os.access says yes
    to root everywhere (a review's find: --out /proc/x ran the work, then failed)."""
    try:
        made = tempfile.mkdtemp(prefix=".relloc-check-", dir=folder)
    except OSError:
        return False
    try:
        os.rmdir(made)
    except OSError:  # made but not removed (a folder one can add to and not delete from): writable
        pass
    return True


def _writable_above(path: Path, option: str) -> None:
    above = path.parent
    while not above.exists():
        above = above.parent
    if not above.is_dir():
        raise ValueError(f"{option} {path}: {above} is not a folder")
    if not _can_write(above):
        raise ValueError(f"{option} {path}: cannot write in {above}")


def check_out(out, names=(), reads=None) -> Path:
    """An output folder a run can write `names` into (fnmatch patterns too: a fleet's TUM files),
    checked before the run's work: a ValueError naming --out where it is a file, lies under one,
    cannot be written, holds a folder where an output file goes, or where an output would replace a
    file the run reads (`reads`: {what it is, its path}; a review's: the log as --out's smoother.csv
    was overwritten, and the next run failed on it)."""
    if not str(out).strip():  # Path("") is the working folder (a review's find: --out '' wrote there)
        raise ValueError("--out is empty: give the folder to write into")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    if not out.exists():
        _writable_above(out, "--out")
    elif not _can_write(out):
        raise ValueError(f"--out {out}: cannot write in it")
    there = list(out.iterdir()) if out.is_dir() else []
    for entry in there:  # the patterns too (a review's: smoother_2.tum a folder failed after the work)
        if entry.is_dir() and any(fnmatch.fnmatchcase(entry.name, name) for name in names):
            raise ValueError(f"--out {out}: {entry} is a folder, where the output file {entry.name} goes")
    # each output's file as it would be written: a name (on a file system blind to case, whatever
    # case the file has), or an existing file a pattern matches
    targets = [out / name for name in names if not any(c in name for c in "*?[")] + [
        entry for entry in there if any(fnmatch.fnmatchcase(entry.name, name) for name in names)]
    for what, path in (reads or {}).items():
        path = Path(path)
        for target in targets if path.is_file() else ():  # the same file, however reached (a link)
            if target.is_file() and os.path.samefile(target, path):
                raise ValueError(f"--out {out}: an output would replace {path}, {what}, which this command "
                                 "reads; write to another folder")
    return out


def check_file_out(path, option: str = "--out", in_place: bool = False) -> Path:
    """An output file a run can write, checked before the run's work (a ValueError naming the option);
    in_place: one written where it is (a result store), not replaced whole, so it must be writable."""
    if not str(path).strip():
        raise ValueError(f"{option} is empty: give the file to write")
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; give the file to write")
    _writable_above(path, option)
    if in_place and path.exists():
        try:  # tried, as _can_write tries a folder: opened to append, nothing written
            open(path, "ab").close()
        except OSError as e:
            raise ValueError(f"{option} {path}: cannot write it ({e.strerror or e})") from None
    return path


@contextmanager
def staged_folder(out, names=None, leftovers=()):
    """A temporary folder inside `out` (so on its file system, a mount point's too) that a run writes
    its outputs into. Once the run is done, each of `names` it wrote is moved into `out` (names
    None: every file it wrote), and each file named in `leftovers` that this run did not write is
    removed (an earlier run's of the same command: a fleet's per-vehicle files; no other file: a
    review's find, a user's own truth.tum and map.png were removed for their names); if the run
    fails, nothing of it reaches `out` (made for it: removed again)."""
    out = check_out(out, names or ())
    made = not out.exists()
    with held():  # Ctrl-C waits until the staging folder is made, moved in, or removed
        out.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".relloc-staging.", suffix=".tmp", dir=out))
    try:
        yield staging
        with held():
            wrote = {p.name for p in staging.iterdir()}
            for name in sorted(wrote) if names is None else names:
                if name in wrote:
                    os.replace(staging / name, out / name)
            for name in leftovers:
                if name not in wrote and (out / name).is_file():
                    (out / name).unlink()
            made = False
    finally:
        with held():
            shutil.rmtree(staging, ignore_errors=True)
            if made:
                with suppress(OSError):
                    out.rmdir()


PROCESS_OUTPUTS = ("filter.csv", "smoother.csv", "filter.tum", "smoother.tum", "truth.tum", "summary.json",
                   "errors.png", "paths.png")  # what relloc process writes into --out (truth.tum only with a truth)
ANY_PROCESS_OUTPUT = PROCESS_OUTPUTS + ("map.png", "smoother_*.tum", "filter_*.tum", "truth_*.tum")  # a fleet's too


def earlier_outputs(out) -> tuple[str, ...]:
    """The names of what an earlier relloc process wrote into `out` (a later run removes those it
    does not write again: a fleet's vehicle gone, a pair's run where a fleet's was, a truth.tum of a
    run with a truth): its summary.json's `outputs`; of a summary written before it listed them, a
    pair's names, a fleet's map, and a TUM file of each vehicle it names; none where `out` holds no
    summary.json of relloc's (a user's own files of those names stay)."""
    try:
        summary = json.loads((Path(out) / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):  # none, not JSON
        return ()
    if not isinstance(summary, dict) or "settings" not in summary:  # not a summary of relloc process
        return ()
    listed = summary.get("outputs")
    if isinstance(listed, list):
        return tuple(n for n in listed if isinstance(n, str) and n and Path(n).name == n)
    names = PROCESS_OUTPUTS + ("map.png",)
    vehicles = summary.get("vehicles")
    if isinstance(vehicles, dict):
        names += tuple(f"{kind}_{name}.tum" for name in vehicles for kind in ("smoother", "filter", "truth"))
    return names



def text_lines(columns):
    """Columns of field texts (each a list, one text a row) as a CSV file's lines."""
    return (",".join(fields) + "\n" for fields in zip(*columns))


def log_lines(log, vehicle: list, peer: list | None = None, late: bool = False):
    """A log's (or a fleet log's) rows as text lines, formatted a column at once: `vehicle` (and a
    fleet's `peer`) each row's id as written; `arrival` where `late`, empty where not late."""
    names = {code: name for name, code in TYPE_NAMES.items()}
    columns = [formatted(log.t), [names[k] for k in log.kind.tolist()], vehicle,
               *map(formatted, (log.v, log.omega, log.range, log.psi))]
    if peer is not None:
        columns.append(peer)
    if late:
        columns.append(formatted(np.where(log.arrival > log.t, log.arrival, np.nan)))
    return text_lines(columns)


def write_log(log: Log, path, source=None) -> None:
    """Write a contract log; the optional `arrival` column only where some message is late. A log
    whose values no file may hold (check_values) is refused, named `source` (default: `path`):
    read_log would refuse the file."""
    check_values(log, source or path)
    late = log.has_late
    with atomic_write(path) as out:
        out.write(",".join(LOG_COLUMNS + (("arrival",) if late else ())) + "\n")
        out.writelines(log_lines(log, [str(c) if c else "" for c in log.vehicle.astype(int).tolist()], late=late))


TRUTH_COLUMNS = ("t", "px", "py", "dpsi")


def write_truth(truth: Truth, path) -> None:
    """A pair's truth file (t,px,py,dpsi: vehicle 1 in vehicle 2's frame), written whole or not at all."""
    with atomic_write(path) as out:
        out.write(",".join(TRUTH_COLUMNS) + "\n")
        out.writelines(text_lines(map(formatted, (truth.t, *np.asarray(truth.x).T))))


def read_truth(path) -> Truth:
    """A pair's truth file read strictly (t,px,py,dpsi; a LogError names file, line and column).
    An estimate file (filter.csv, smoother.csv) is refused, naming read_estimates."""
    if "cov_px_px" in columns(path):
        raise LogError(f"{path}: an estimate file (filter.csv, smoother.csv), not a truth file: read_estimates "
                       "reads it")
    rows = _csv_rows(path)
    index, width, _ = _header(rows, path, TRUTH_COLUMNS)
    data, lines = [], []
    for line, fields in rows:
        _width(fields, width, path, line)
        data.append([_number(fields[index[c]].strip(), path, line, c) for c in TRUTH_COLUMNS])
        lines.append(line)
    if not data:
        raise LogError(f"{path}: no data rows")
    arr = truth_records(data, lines, path)
    # headings beyond +-pi (the format's are wrapped; 1e-3 over it, MR.CLAM's -3.1416 written to four
    # places) are taken as radians, and may be degrees (a fuzz's find: a truth in degrees scored 90
    # degrees unsaid)
    widest = float(arr[np.argmax(np.abs(arr[:, 3])), 3])
    if abs(widest) > math.pi + 1e-3:
        warnings.warn(f"{path}: dpsi reaches {widest:g}, beyond +-pi (the format's are wrapped): taken as radians; "
                      "in degrees?", stacklevel=2)
    return Truth(arr[:, 0], arr[:, 1:])


def truth_records(data: list, lines: list, path, whose: str = "") -> np.ndarray:
    """Truth rows (t first) sorted by t: an exact repeat dropped with a warning, two different
    rows at one time an error naming both lines (as the log's odometry: the scores would take
    either); `whose`: " of vehicle ID" in the messages."""
    arr, lines = np.asarray(data, dtype=float), np.asarray(lines)
    order = np.argsort(arr[:, 0], kind="stable")
    arr, lines = arr[order], lines[order]
    same = np.flatnonzero(arr[1:, 0] == arr[:-1, 0])
    differ = [i for i in same if not np.array_equal(arr[i], arr[i + 1])]
    if differ:
        i = differ[0]
        raise LogError(f"{path}:{lines[i + 1]}: two different truth rows{whose} at t = {_time(arr[i, 0])} s "
                       f"(the other: line {lines[i]})")
    if len(same):
        warnings.warn(f"{path}: dropped {len(same)} exact duplicate truth row(s){whose}", stacklevel=3)
        arr = np.delete(arr, same + 1, axis=0)
    return arr


ESTIMATE_COLUMNS = (
    "t", "px", "py", "dpsi",
    "cov_px_px", "cov_px_py", "cov_px_dpsi", "cov_py_py", "cov_py_dpsi", "cov_dpsi_dpsi",
)
COV_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # a symmetric 3 x 3's distinct entries, the cov_ columns'


def estimate_fields(t, x, P) -> list[tuple[str, ...]]:
    """An estimate file's fields, row by row (ESTIMATE_COLUMNS)."""
    columns = [t, x[:, 0], x[:, 1], wrap(x[:, 2])] + [P[:, i, j] for i, j in COV_ENTRIES]
    return list(zip(*map(formatted, columns)))


def write_estimates(t, x, P, path) -> None:
    """Write an estimate file (filter.csv / smoother.csv) exactly as docs/formats.md says."""
    with atomic_write(path) as out:
        out.write(",".join(ESTIMATE_COLUMNS) + "\n")
        for fields in estimate_fields(t, x, P):
            out.write(",".join(fields) + "\n")


def read_estimates(path):
    """An estimate file relloc wrote (filter.csv, smoother.csv; docs/formats.md) read strictly:
    (t, x (n, 3), P (n, 3, 3)) of a pair's, or of a fleet's (its `vehicle` column) a dict of those
    by vehicle id. An empty field (a value that was not finite) reads as NaN."""
    rows = _csv_rows(path)
    index, width, header = _header(rows, path, ESTIMATE_COLUMNS, optional=("vehicle",))
    data, names = [], []
    for line, fields in rows:
        _width(fields, width, path, line)
        data.append([math.nan if not fields[index[c]].strip() else _number(fields[index[c]].strip(), path, line, c)
                     for c in ESTIMATE_COLUMNS])
        if "vehicle" in index:
            names.append(fields[index["vehicle"]].strip())
    if not data:
        raise LogError(f"{path}: no data rows")
    arr = np.asarray(data, dtype=float)

    def triple(a):
        P = np.empty((len(a), 3, 3))
        for k, (i, j) in enumerate(COV_ENTRIES):
            P[:, i, j] = P[:, j, i] = a[:, 4 + k]
        return a[:, 0], a[:, 1:4], P

    if "vehicle" not in index:
        return triple(arr)
    names = np.asarray(names)
    return {name: triple(arr[names == name]) for name in dict.fromkeys(names.tolist())}


def write_tum(t, x, path) -> None:
    """A TUM trajectory file (`t x y z qx qy qz qw`, z = 0, the heading as a yaw quaternion), the
    format evo and most SLAM evaluation tools read: relative poses in vehicle 2's body frame. The
    heading is wrapped (a user's truth may not be), so that qw >= 0."""
    half = [0.5 * h for h in wrap(np.asarray(x[:, 2], dtype=float)).tolist()]
    zero = [_fmt(0.0)] * len(t)
    columns = zip(*map(formatted, (t, x[:, 0], x[:, 1])), zero, zero, zero,
                  formatted([math.sin(h) for h in half]), formatted([math.cos(h) for h in half]))
    with atomic_write(path) as out:
        out.writelines(" ".join(fields) + "\n" for fields in columns)
