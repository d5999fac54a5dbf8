"""Fleet logs (docs/formats.md, "Fleets"): three or more vehicles with any ids, each range naming
its two ends; the world truth of a fleet; a fleet's pair as the pair Log the estimators read."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from relloc.geometry import interp_pose, relative_pose, wrap
from relloc.io.log import (  # the reader's and writer's parts, shared in io
    ESTIMATE_COLUMNS,
    LOG_COLUMNS,
    ODOM,
    RANGE,
    TRUTH_COLUMNS,
    VEHICLE_ID,
    VEHICLE_ID_RULE,
    Log,
    LogError,
    Truth,
    _csv_rows,
    _fail,
    _header,
    _number,
    _width,
    atomic_write,
    check_times,
    check_values,
    columns,
    estimate_fields,
    formatted,
    log_lines,
    read_rows,
    read_truth,
    text_lines,
    tidy_import,
    truth_records,
    warn_unlikely,
)

WORLD_TRUTH_COLUMNS = ("t", "vehicle", "x", "y", "psi")


def ordered(ids) -> tuple[str, ...]:
    """Vehicle ids in the frame's default order: numeric where every id is an integer, else text."""
    ids = set(ids)
    if all(re.fullmatch(r"-?[0-9]+", i) for i in ids):
        return tuple(sorted(ids, key=lambda i: (int(i), i)))  # "01" and "1": both, in one order
    return tuple(sorted(ids))


@dataclass(frozen=True)
class FleetLog:
    """One message a row, sorted by time; `vehicle` and `peer` index `vehicles` (peer -1 but on ranges)."""

    vehicles: tuple[str, ...]  # every vehicle with odometry, in ordered() order: the first is the default frame
    t: np.ndarray
    kind: np.ndarray
    vehicle: np.ndarray
    peer: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    range: np.ndarray
    psi: np.ndarray
    arrival: np.ndarray

    @staticmethod
    def from_rows(vehicles, t, kind, vehicle, peer, v, omega, rng, psi) -> "FleetLog":
        """A FleetLog from equal-length sequences, sorted stably by t: `vehicle` and `peer` are ids
        of `vehicles` (peer any value but on ranges), as an importer builds them."""
        names = ordered(vehicles)
        index = {name: i for i, name in enumerate(names)}
        kind_ = np.asarray(kind, dtype=np.int8)
        t_, v_, w_, r_, p_ = (np.asarray(a, dtype=float) for a in (t, v, omega, rng, psi))
        veh_ = np.array([index[name] for name in vehicle], dtype=int)
        peer_ = np.array([index[name] if k == RANGE else -1 for name, k in zip(peer, kind_)], dtype=int)
        order = np.argsort(t_, kind="stable")
        return FleetLog(names, t_[order], kind_[order], veh_[order], peer_[order], v_[order], w_[order], r_[order],
                        p_[order], t_[order].copy())

    @property
    def has_late(self) -> bool:
        return bool(np.any(self.arrival > self.t))

    def select(self, mask) -> "FleetLog":
        return FleetLog(self.vehicles, *(getattr(self, name)[mask] for name in list(self.__dataclass_fields__)[1:]))

    def frame(self, name: str | None = None) -> str:
        """The vehicle whose body frame holds the estimates: `name` (--frame), or the first id; of
        vehicles 1 and 2 alone, a pair log's, vehicle 2."""
        if name is None:
            return "2" if self.vehicles == ("1", "2") else self.vehicles[0]
        if name not in self.vehicles:
            raise LogError(f"--frame {name}: no such vehicle; the log's: {', '.join(self.vehicles)}")
        return name

    def ranged_pairs(self) -> list[tuple[str, str, int]]:
        """(a, b, number of ranges) of every pair that has ranges, the best connected first."""
        r = self.kind == RANGE
        lo, hi = np.minimum(self.vehicle[r], self.peer[r]), np.maximum(self.vehicle[r], self.peer[r])
        pairs, counts = np.unique(np.stack([lo, hi], axis=1), axis=0, return_counts=True)
        order = np.lexsort((pairs[:, 1], pairs[:, 0], -counts))
        return [(self.vehicles[pairs[i, 0]], self.vehicles[pairs[i, 1]], int(counts[i])) for i in order]

    def pair(self, one: str, two: str) -> Log:
        """The pair log of vehicle `one` (vehicle 1) and `two` (vehicle 2): their odometry and
        headings, and the ranges between them."""
        for name in (one, two):
            if name not in self.vehicles:
                raise LogError(f"no vehicle {name!r}; the log's: {', '.join(self.vehicles)}")
        if one == two:
            raise LogError(f"a pair of two vehicles, got {one!r} twice")
        a, b = self.vehicles.index(one), self.vehicles.index(two)
        own = (self.kind != RANGE) & np.isin(self.vehicle, (a, b))
        between = (self.kind == RANGE) & (((self.vehicle == a) & (self.peer == b)) |
                                          ((self.vehicle == b) & (self.peer == a)))
        keep = own | between
        vehicle = np.where(self.kind == RANGE, 0, np.where(self.vehicle == a, 1, 2))[keep]
        return Log(self.t[keep], self.kind[keep], vehicle.astype(np.int8), self.v[keep], self.omega[keep],
                   self.range[keep], self.psi[keep], self.arrival[keep])


def tidy_fleet(log: FleetLog, source) -> FleetLog:
    """An imported fleet log tidied by the pair importers' rules (relloc.io.log.tidy_import), each
    range held to the odometry of its own two ends."""
    return tidy_import(log, source, range(len(log.vehicles)), np.stack([log.vehicle, log.peer], axis=1))


def joined_groups(members, links) -> set[frozenset]:
    """The groups of `members` that the `links` (pairs of them) join, each with every member it reaches."""
    group = {m: {m} for m in members}  # the members each is joined to
    for a, b in links:
        if group[a] is not group[b]:
            joined = group[a] | group[b]
            for m in joined:
                group[m] = joined
    return {frozenset(g) for g in group.values()}


def check_fleet(log: FleetLog, source) -> None:
    """A fleet log the estimators can use: every vehicle has odometry and a range, the ranges join
    them all (no group ranges only among itself), and every ranged pair's log passes the pair
    checks (relloc.io.log.check_times)."""
    if not np.any(log.kind == RANGE):
        raise LogError(f"{source}: no range row at all")
    pairs = log.ranged_pairs()
    for i, name in enumerate(log.vehicles):
        if not np.any((log.kind == ODOM) & (log.vehicle == i)):
            raise LogError(f"{source}: no odom row for vehicle {name}")
        if not any(name in (a, b) for a, b, _ in pairs):
            raise LogError(f"{source}: vehicle {name} has no range to any other")
    groups = joined_groups(log.vehicles, [(a, b) for a, b, _ in pairs])
    if len(groups) > 1:
        listed = "; ".join(", ".join(ordered(g)) for g in sorted(groups, key=lambda g: ordered(g)))
        raise LogError(f"{source}: the ranges join the vehicles only in separate groups ({listed}): no estimate can "
                       "place one group in another's frame")
    for a, b, _ in pairs:
        check_times(log.pair(a, b), source)


def read_fleet_log(path, lenient: bool = False) -> FleetLog:
    """Read a fleet log (or a pair log, as the fleet of vehicles 1 and 2) strictly: any fault raises
    LogError naming file, line and column."""
    rows = list(read_rows(path, lenient, fleet=True))
    if not rows:
        raise LogError(f"{path}: no data rows")
    ends = [(r.vehicle, r.peer) if r.kind != RANGE or r.vehicle else ("1", "2") for r in rows]
    vehicles = ordered(e[0] for r, e in zip(rows, ends) if r.kind == ODOM)
    for r, (one, two) in zip(rows, ends):
        for column, end in (("vehicle", one), ("peer", two)) if r.kind == RANGE else (("vehicle", one),):
            if end not in vehicles:
                raise _fail(path, r.line, column if r.vehicle else None,
                            f"vehicle {end!r} has no odom row" + ("" if r.vehicle else " (a range naming no ends is "
                                                                  "between vehicles 1 and 2)"))
    if len(vehicles) < 2:
        raise LogError(f"{path}: odometry of {len(vehicles)} vehicle(s): a fleet needs two or more")
    if not any(r.kind == RANGE for r in rows):
        raise LogError(f"{path}: no range row at all")
    order = np.argsort([r.t for r in rows], kind="stable")
    rows, ends = [rows[i] for i in order], [ends[i] for i in order]
    last, first = {}, {}  # each vehicle's last odom row so far, and its first: (t, line)
    for r, (one, _) in zip(rows, ends):
        if r.kind == ODOM:
            if last.get(one, (None,))[0] == r.t:
                raise _fail(path, r.line, None, f"vehicle {one} has two different odom rows at t = {r.t!r} s "
                            f"(the other: line {last[one][1]})")
            last[one] = (r.t, r.line)
            first.setdefault(one, (r.t, r.line))
    for r, (one, two) in zip(rows, ends):  # here, where the lines are known (check_fleet's pair checks: rows)
        if r.kind == RANGE and r.t < min(first[one][0], first[two][0]):
            t, line = min(first[one], first[two])
            raise _fail(path, r.line, None, f"a range at t = {r.t!r} s, before any odom row of its two ends (the "
                        f"first: line {line}, t = {t!r} s): the motion before then is unknown")
    index = {name: i for i, name in enumerate(vehicles)}
    column = {name: np.array([getattr(r, name) for r in rows])
              for name in ("t", "v", "omega", "range", "psi", "arrival")}
    fleet = FleetLog(vehicles, column["t"], np.array([r.kind for r in rows], dtype=np.int8),
                     np.array([index[e[0]] for e in ends]),
                     np.array([index[e[1]] if r.kind == RANGE else -1 for r, e in zip(rows, ends)]),
                     column["v"], column["omega"], column["range"], column["psi"], column["arrival"])
    warn_unlikely(fleet, path)
    return fleet


def read_world_truth(path) -> dict[str, np.ndarray]:
    """A fleet's truth in the world form (t, vehicle, x, y, psi): each vehicle's (n, 4) record of
    t, x, y, psi, sorted by t."""
    rows = _csv_rows(path)
    index, width, _ = _header(rows, path, WORLD_TRUTH_COLUMNS)
    records, lines = {}, {}
    for line, fields in rows:
        _width(fields, width, path, line)
        vehicle = fields[index["vehicle"]].strip()
        if not VEHICLE_ID.fullmatch(vehicle):
            raise _fail(path, line, "vehicle", f"a vehicle id ({VEHICLE_ID_RULE}), got {vehicle!r}")
        records.setdefault(vehicle, []).append(
            [_number(fields[index[c]].strip(), path, line, c) for c in ("t", "x", "y", "psi")])
        lines.setdefault(vehicle, []).append(line)
    if not records:
        raise LogError(f"{path}: no data rows")
    return {v: truth_records(r, lines[v], path, f" of vehicle {v}") for v, r in records.items()}


def read_any_truth(path):
    """A truth CSV in either form (docs/formats.md): the pair's (a Truth), or the world form (each
    vehicle's records, read_world_truth's), told apart by the header."""
    header = columns(path)
    if "type" in header and "vehicle" in header:  # a review's: a log given as --truth named only the world form
        raise LogError(f"{path}: a log, not a truth file: a truth CSV's header is {','.join(TRUTH_COLUMNS)} (a pair's) "
                       f"or {','.join(WORLD_TRUTH_COLUMNS)} (a fleet's)")
    return read_world_truth(path) if "vehicle" in header else read_truth(path)


def frame_truth(records: dict[str, np.ndarray], frame: str, t0: float) -> dict[str, np.ndarray]:
    """Each vehicle's true poses (n, 3), at its own record times, in the frame vehicle's true pose at
    t0: the fleet graph's frame (its gauge holds the frame vehicle's first pose at the origin)."""
    rec = records[frame]
    origin = interp_pose([t0], rec[:, 0], rec[:, 1:])[0]
    return {name: relative_pose(np.stack([r[:, 1:], np.broadcast_to(origin, r[:, 1:].shape)], axis=-2))
            for name, r in records.items()}


def pair_truth(records: dict[str, np.ndarray], one: str, two: str, source="truth") -> Truth:
    """Vehicle `one`'s true pose in vehicle `two`'s frame from a fleet's world truth."""
    for name in (one, two):
        if name not in records:
            raise LogError(f"{source}: no truth rows of vehicle {name!r} (its: {', '.join(ordered(records))})")
    return Truth.from_records(records[one], records[two], source)



FLEET_LOG_COLUMNS = LOG_COLUMNS + ("peer",)


def write_fleet_log(log: FleetLog, path, source=None) -> None:
    """Write a fleet log (docs/formats.md, "Fleets"): each range names both ends; `arrival` only where
    some message is late. A log whose values no file may hold (check_values) is refused, named
    `source` (default: `path`)."""
    check_values(log, source or path)
    late = log.has_late
    ids = np.asarray(log.vehicles, dtype=object)
    peer = np.where(log.kind == RANGE, ids[np.where(log.kind == RANGE, log.peer, 0)], "")
    with atomic_write(path) as out:
        out.write(",".join(FLEET_LOG_COLUMNS + (("arrival",) if late else ())) + "\n")
        out.writelines(log_lines(log, ids[log.vehicle].tolist(), peer.tolist(), late))


def write_world_truth(records: dict[str, np.ndarray], path) -> None:
    """Write a fleet's truth in the world form: every vehicle's (t, x, y, psi) rows, sorted by t then
    id, psi wrapped (MR.CLAM's Vicon has -3.1416)."""
    names = ordered(records)
    given = [np.asarray(records[name], dtype=float).reshape(-1, 4) for name in names]  # (T, 4) each, T may be 0
    rows = np.concatenate([np.empty((0, 4)), *given])
    rows[:, 3] = wrap(rows[:, 3])
    which = np.repeat(np.arange(len(given)), [len(g) for g in given])
    order = np.lexsort((which, rows[:, 0]))  # stable: a vehicle's tied times in its order
    t, x, y, psi = map(formatted, rows[order].T)
    with atomic_write(path) as out:
        out.write(",".join(WORLD_TRUTH_COLUMNS) + "\n")
        out.writelines(text_lines((t, np.asarray(names, dtype=object)[which[order]].tolist(), x, y, psi)))


def write_fleet_estimates(estimates: dict, path) -> None:
    """A fleet estimate file (docs/formats.md, "Fleet estimates"): `estimates` maps a vehicle to
    its (t, x, P) in the frame; rows sorted by t, then vehicle (in the order given)."""
    lines, times, which = [], [], []
    for i, (name, (t, x, P)) in enumerate(estimates.items()):
        lines += [",".join((fields[0], name) + fields[1:]) + "\n" for fields in estimate_fields(t, x, P)]
        times.append(np.asarray(t, dtype=float))
        which.append(np.full(len(t), i))
    order = np.lexsort((np.concatenate(which), np.concatenate(times))) if lines else []  # stable: each in its order
    with atomic_write(path) as out:
        out.write(",".join(("t", "vehicle") + ESTIMATE_COLUMNS[1:]) + "\n")
        out.writelines(lines[k] for k in order)
