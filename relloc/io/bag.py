"""ROS bags -> a relloc Log (and Truth), read with the `rosbags` library: no ROS install needed.

`rosbags.highlevel.AnyReader` reads ROS 1 `.bag` files and ROS 2 bags (a folder with
`metadata.yaml`, or a bare `.db3` / `.mcap` file; sqlite3 or MCAP storage). Which topics hold what
is given by a small, strictly checked TOML topics file:

    [range]
    topic = "/uwb/tof/n_3/n_7/distance"
    field = "range"       # optional: "range" (sensor_msgs/msg/Range .range, the default)
                          #   or "data" (std_msgs/msg/Float32 or Float64 .data)
    [vehicle1]
    odom = "/cali/turtle01/odom"      # nav_msgs/msg/Odometry: twist.twist.linear.x -> v,
                                      #   twist.twist.angular.z -> omega
    heading = false                   # optional, default false: true writes one heading row,
                                      #   the yaw of the first odometry orientation
    truth = "/vrpn_client_node/turtlebot1_cap/pose"
                                      # optional: geometry_msgs/msg/PoseStamped,
                                      #   PoseWithCovarianceStamped or nav_msgs/msg/Odometry pose
    [vehicle2]
    odom = "/cali/turtle03/odom"
    truth = "/vrpn_client_node/turtlebot3_cap/pose"
    [time]
    stamp = "header"      # optional: "header" (the message's header stamp, the default; bag time for
                          #   a message type without a header) or "bag" (recording time)

A fleet (two or more vehicles, any ids) is named instead by one table per vehicle and one per
range topic with its two ends (a bag does not say which UWB node is on which robot):

    [vehicles.turtle01]   # the vehicle id, as in the fleet log
    odom = "/cali/turtle01/odom"      # heading and truth as above
    [vehicles.turtle03]
    odom = "/cali/turtle03/odom"
    [[ranges]]
    topic = "/uwb/tof/n_3/n_7/distance"
    one = "turtle01"      # the range's two ends, ids of [vehicles]
    two = "turtle03"
    field = "range"       # optional, as above

Times are seconds on the chosen clock, stamp sec + nanosec * 1e-9 (header stamps of a real robot
may be far from the recording time: keep every topic on one clock). x, y and yaw are taken in the
frames as recorded; relloc's vehicle frame is ROS's x forward, y left, yaw from x towards y.
"""

from __future__ import annotations

import difflib
import math
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Reader1Error
from rosbags.rosbag2 import ReaderError as Reader2Error
from rosbags.typesys import Stores, get_typestore

from relloc.io.fleet import FleetLog, check_fleet, pair_truth, tidy_fleet
from relloc.io.log import HEADING, ODOM, RANGE, VEHICLE_ID, VEHICLE_ID_RULE, Log, LogError, Truth
from relloc.io.toml import as_toml, read_toml, unknown_keys

RANGE_TYPES = {"range": ("sensor_msgs/msg/Range",), "data": ("std_msgs/msg/Float32", "std_msgs/msg/Float64")}
ODOM_TYPES = ("nav_msgs/msg/Odometry",)
TRUTH_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
               "nav_msgs/msg/Odometry")
STAMPS = ("header", "bag")
# table -> {key: (type, required)}
VEHICLE_SCHEMA = {"odom": (str, True), "heading": (bool, False), "truth": (str, False)}
SCHEMA = {
    "range": {"topic": (str, True), "field": (str, False)},
    "vehicle1": VEHICLE_SCHEMA,
    "vehicle2": VEHICLE_SCHEMA,
    "time": {"stamp": (str, False)},
}
REQUIRED_SECTIONS = ("range", "vehicle1", "vehicle2")
FLEET_SECTIONS = ("vehicles", "ranges")  # the fleet form: [vehicles.NAME] tables, [[ranges]] tables
FLEET_RANGE_SCHEMA = SCHEMA["range"] | {"one": (str, True), "two": (str, True)}


class BagError(LogError):
    """A bag or topics file that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class VehicleTopics:
    odom: str
    heading: bool = False
    truth: str | None = None


@dataclass(frozen=True)
class RangeTopic:
    """A range topic and its two ends, vehicle ids."""

    topic: str
    one: str
    two: str
    field: str = "range"


@dataclass(frozen=True)
class FleetTopics:
    """What a fleet topics file says: each vehicle's topics by id, each range topic's two ends.
    `pair`: made from a pair topics file (Topics.fleet), whose table names the messages use."""

    vehicles: dict[str, VehicleTopics]
    ranges: tuple[RangeTopic, ...]
    stamp: str = "header"
    path: Path | None = None
    pair: bool = False

    def key(self, vehicle: str | None = None, index: int = 0) -> str:
        """Where the file names a vehicle's topics, or (vehicle None) the index-th range topic."""
        if vehicle is not None:
            return f"[vehicle{vehicle}]" if self.pair else f"[vehicles.{vehicle}]"
        return "[range]" if self.pair else f"[[ranges]] #{index + 1}"


@dataclass(frozen=True)
class Topics:
    """What a topics file says: where the ranges, odometry and (optional) truth are in a bag."""

    range: str
    vehicle1: VehicleTopics
    vehicle2: VehicleTopics
    range_field: str = "range"
    stamp: str = "header"
    path: Path | None = None

    @property
    def has_truth(self) -> bool:
        return self.vehicle1.truth is not None and self.vehicle2.truth is not None

    def fleet(self) -> FleetTopics:
        """The same topics as the fleet of vehicles "1" and "2", the range between them."""
        return FleetTopics({"1": self.vehicle1, "2": self.vehicle2},
                           (RangeTopic(self.range, "1", "2", self.range_field),), self.stamp, self.path, pair=True)


def _checked(table: dict, label: str, schema: dict, path) -> dict:
    """A topics file's table, its keys checked against `schema`; `label` names it in messages."""
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise BagError(f"{path}: {label} unknown key(s) {unknown_keys(unknown, schema)}; known: {', '.join(sorted(schema))}")
    for key, (kind, required) in schema.items():
        if key not in table:
            if required:
                raise BagError(f"{path}: {label} missing key {key!r}")
            continue
        value = table[key]
        if not isinstance(value, kind) or (kind is str and not value.strip()):
            wanted = "true or false" if kind is bool else "a non-empty string"
            raise BagError(f"{path}: {label} {key} must be {wanted}, got {as_toml(value)}")
    return table


def _section(data: dict, name: str, path) -> dict:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise BagError(f"{path}: {name} must be a table [{name}], got {as_toml(table)}")
    return _checked(table, f"[{name}]", SCHEMA[name], path)


def _field(table: dict, label: str, path) -> str:
    field = table.get("field", "range")
    if field not in RANGE_TYPES:
        raise BagError(f"{path}: {label} field must be one of {', '.join(RANGE_TYPES)}, got {as_toml(field)}")
    return field


def _stamp(data: dict, path) -> str:
    stamp = _section(data, "time", path).get("stamp", "header")
    if stamp not in STAMPS:
        raise BagError(f"{path}: [time] stamp must be one of {', '.join(STAMPS)}, got {as_toml(stamp)}")
    return stamp


def load_topics(path) -> Topics | FleetTopics:
    """Read a topics file strictly: unknown or missing keys and wrong types raise BagError. The
    pair form ([range], [vehicle1], [vehicle2]) gives Topics, the fleet form FleetTopics."""
    path = Path(path)
    data = read_toml(path, BagError, "topics")
    unknown = sorted(set(data) - set(SCHEMA) - set(FLEET_SECTIONS))
    if unknown:
        raise BagError(f"{path}: unknown key(s) {unknown_keys(unknown, set(SCHEMA) | set(FLEET_SECTIONS))}; "
                       f"known: {', '.join(sorted(set(SCHEMA) | set(FLEET_SECTIONS)))}")
    if any(name in data for name in FLEET_SECTIONS):
        both = [f"[{name}]" for name in REQUIRED_SECTIONS if name in data]
        if both:
            raise BagError(f"{path}: {', '.join(both)} beside [vehicles.NAME] or [[ranges]]: a topics file "
                           "names a pair ([range], [vehicle1], [vehicle2]) or a fleet, not both")
        return _fleet_topics(data, path)
    for name in SCHEMA:  # a key where a table belongs, before the tables it leaves missing
        if name in data and not isinstance(data[name], dict):
            raise BagError(f"{path}: {name} must be a table [{name}], got {as_toml(data[name])}")
    for name in REQUIRED_SECTIONS:
        if name not in data:
            raise BagError(f"{path}: missing table [{name}]")
    rng, v1, v2 = (_section(data, name, path) for name in REQUIRED_SECTIONS)
    field, stamp = _field(rng, "[range]", path), _stamp(data, path)
    for what in ("odom", "truth"):
        if what in v1 and v1[what] == v2.get(what):
            raise BagError(f"{path}: [vehicle1] and [vehicle2] {what} are the same topic {as_toml(v1[what])}")
    return Topics(rng["topic"], VehicleTopics(**v1), VehicleTopics(**v2), field, stamp, path)


def _fleet_topics(data: dict, path: Path) -> FleetTopics:
    """The fleet form: [vehicles.NAME] tables (two or more) and [[ranges]] tables, each range's
    ends vehicles of the file and every vehicle an end of some range."""
    tables = data.get("vehicles")
    if not isinstance(tables, dict) or not all(isinstance(t, dict) for t in tables.values()):
        raise BagError(f"{path}: a fleet needs [vehicles.NAME] tables, one per vehicle")
    vehicles, taken = {}, {}
    for name, table in tables.items():
        label = f"[vehicles.{name}]"
        if not VEHICLE_ID.fullmatch(name):
            raise BagError(f"{path}: {label}: a vehicle id is {VEHICLE_ID_RULE} characters")
        vehicles[name] = VehicleTopics(**_checked(table, label, VEHICLE_SCHEMA, path))
        for what in ("odom", "truth"):  # one vehicle's each (a truth topic given twice wrote all zeros)
            topic = getattr(vehicles[name], what)
            if topic is not None and (what, topic) in taken:
                raise BagError(f"{path}: [vehicles.{taken[what, topic]}] and {label} {what} are the same topic "
                               f"{as_toml(topic)}")
            taken[what, topic] = name
    if len(vehicles) < 2:
        raise BagError(f"{path}: [vehicles.NAME] names {len(vehicles)} vehicle(s): a fleet needs two or more")
    tables = data.get("ranges")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise BagError(f"{path}: a fleet needs [[ranges]] tables, one per range topic")
    ranges = []
    for i, table in enumerate(tables):
        label = f"[[ranges]] #{i + 1}"
        _checked(table, label, FLEET_RANGE_SCHEMA, path)
        for end in ("one", "two"):
            if table[end] not in vehicles:
                raise BagError(f"{path}: {label} {end} {as_toml(table[end])} is not a vehicle of the file "
                               f"({', '.join(vehicles)})")
        if table["one"] == table["two"]:
            raise BagError(f"{path}: {label} one and two are the same vehicle {as_toml(table['one'])}")
        earlier = [j for j, r in enumerate(ranges) if r.topic == table["topic"]]
        if earlier:
            raise BagError(f"{path}: {label} topic {as_toml(table['topic'])} is [[ranges]] #{earlier[0] + 1}'s too")
        ranges.append(RangeTopic(table["topic"], table["one"], table["two"], _field(table, label, path)))
    for name in vehicles:
        if not any(name in (r.one, r.two) for r in ranges):
            raise BagError(f"{path}: [vehicles.{name}]: no [[ranges]] table names it (one or two)")
    return FleetTopics(vehicles, tuple(ranges), _stamp(data, path), path)


def _seconds(sec: int, nanosec: int) -> float:
    return sec + nanosec * 1e-9


def _yaw(q) -> float:
    """Yaw (about z, from x towards y) of a geometry_msgs Quaternion."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _why(err: Exception) -> str:
    """rosbags' error text on one short line (some quote whole message definitions)."""
    text = " ".join(str(err).split())
    return text if len(text) <= 160 else text[:157] + "..."


def _open(bag: Path):
    if not bag.exists():
        raise BagError(f"{bag}: no such bag file or folder")
    if bag.is_dir() and not (bag / "metadata.yaml").exists():
        raise BagError(f"{bag}: not a ROS 2 bag folder (no metadata.yaml)")
    try:
        # the default typestore only serves bags without message definitions (ROS 2 before Iron)
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except (AnyReaderError, OSError) as err:
        raise BagError(f"{bag}: not a readable bag: {_why(err)}") from None
    return reader


def _one_per_stamp(pose: np.ndarray, bag: Path, topic: str) -> np.ndarray:
    """Truth poses (t, x, y, psi) sorted by stamp, the first of each stamp kept with a warning for
    the others: a truth file holds one pose a time (io.log.truth_records refuses two)."""
    pose = pose[np.argsort(pose[:, 0], kind="stable")]
    again = np.flatnonzero(pose[1:, 0] == pose[:-1, 0]) + 1
    if len(again):
        warnings.warn(f"{bag}: dropped {len(again)} truth pose(s) on {topic} at a stamp already seen (the first "
                      "kept)", stacklevel=3)
        pose = np.delete(pose, again, axis=0)
    return pose


def _messages(reader, bag: Path, topics: FleetTopics, key: str, topic: str, types: tuple[str, ...]):
    """Yield (bag time [s], header time [s] or None, message) of one topic, after checking it."""
    where = f"{bag}: {key} topic {as_toml(topic)}"
    source = f" (topics file {topics.path})" if topics.path else ""
    info = reader.topics.get(topic)
    if info is None:
        near = sorted(name for name, i in reader.topics.items() if i.msgtype in types)
        close = difflib.get_close_matches(topic, near, n=8, cutoff=0.0)  # the nearest names first
        hint = f"; {' or '.join(types)} topics there: {', '.join(close)}{', ...' if len(near) > 8 else ''}" \
            if near else f"; the bag has no {' or '.join(types)} topic"
        raise BagError(f"{where} is not in the bag{hint}{source}")
    if info.msgtype not in types:
        raise BagError(f"{where} has type {info.msgtype or 'mixed'}, expected {' or '.join(types)}{source}")
    count = 0
    try:
        for connection, stamp, raw in reader.messages(connections=info.connections):
            msg = reader.deserialize(raw, connection.msgtype)
            head = getattr(msg, "header", None)
            count += 1
            yield _seconds(*divmod(stamp, 10**9)), _seconds(head.stamp.sec, head.stamp.nanosec) if head else None, msg
    except (AnyReaderError, Reader1Error, Reader2Error) as err:
        raise BagError(f"{where}: cannot read a message: {_why(err)}") from None
    if not count:
        raise BagError(f"{where} has no messages{source}")


def _one_clock(times: dict, bag: Path, topics: FleetTopics) -> None:
    """Every topic's times on the others' clock: a topic whose times all lie more than the log's
    length outside the middle topics' span, or whose stamps are all one (never set: 0), is a
    BagError naming it (a robot's unset header stamps, or bag time beside header stamps, would
    otherwise make a log of 1.6e9 s that processes as blind throughout)."""
    spans = {where: (min(t), max(t), len(set(t))) for where, t in times.items() if t}
    start = float(np.median([a for a, _, _ in spans.values()]))
    end = float(np.median([b for _, b, _ in spans.values()]))
    slack = max(end - start, 1.0)
    for (key, topic), (a, b, distinct) in spans.items():
        alone = distinct == 1 and len(times[key, topic]) > 1
        if alone or b < start - slack or a > end + slack:
            what = (f"every one of its {len(times[key, topic])} messages has the stamp {a:.10g} s: its stamps are not set"
                    if alone else f"its times ({a:.10g} to {b:.10g} s) are far outside most topics' ({start:.10g} "
                    f"to {end:.10g} s): another clock")
            # stamp = "bag" is every topic's arrival at the recorder: a way out, not always a good one
            # (TIERS' header stamps are one clock, 48 days behind its recording times)
            hint = ('; leave the topic out, or [time] stamp = "bag" takes every topic\'s recording time (when each '
                    'message reached the recorder) instead' if topics.stamp == "header" else "")
            source = f" (topics file {topics.path})" if topics.path else ""
            raise BagError(f"{bag}: {key} topic {as_toml(topic)}: {what}{hint}{source}")


class _Rows:
    """Columns for FleetLog.from_rows."""

    def __init__(self):
        self.cols = {name: [] for name in ("t", "kind", "vehicle", "peer", "v", "omega", "rng", "psi")}

    def add(self, t, kind, vehicle, peer="", v=math.nan, omega=math.nan, rng=math.nan, psi=math.nan):
        for name, value in zip(self.cols, (t, kind, vehicle, peer, v, omega, rng, psi)):
            self.cols[name].append(value)

    def log(self, vehicles) -> FleetLog:
        return FleetLog.from_rows(vehicles, **self.cols)


def _valid_range(msg, value: float) -> bool:
    if not math.isfinite(value) or value <= 0:
        return False
    low, high = getattr(msg, "min_range", 0.0), getattr(msg, "max_range", 0.0)
    return not ((low > 0 and value < low) or (high > 0 and value > high))


def read_bag(bag_path, topics: Topics) -> tuple[Log, Truth | None]:
    """Read ranges, both vehicles' odometry and (if both truth topics are given) truth from a bag
    (read_fleet_bag of the fleet of vehicles 1 and 2, as a pair)."""
    pair = topics.fleet()
    if not topics.has_truth:  # one truth topic: no pair's truth, so not read
        pair = replace(pair, vehicles={n: replace(v, truth=None) for n, v in pair.vehicles.items()})
    fleet, world = read_fleet_bag(bag_path, pair)
    return fleet.pair("1", "2"), (pair_truth(world, "1", "2", Path(bag_path)) if topics.has_truth else None)


def read_fleet_bag(bag_path, topics: FleetTopics) -> tuple[FleetLog, dict[str, np.ndarray] | None]:
    """Read every range topic (between its two ends), each vehicle's odometry and the truth poses
    of the vehicles with a truth topic (the world form: id -> (n, 4) t, x, y, yaw; None if none)."""
    bag = Path(bag_path)
    reader = _open(bag)
    rows = _Rows()
    no_header = set()
    times = {}  # (key, topic) -> the times taken, for the one-clock check

    def read(key, topic, types):
        taken = times.setdefault((key, topic), [])
        for bag_t, head_t, msg in _messages(reader, bag, topics, key, topic, types):
            if topics.stamp == "header" and head_t is None:
                no_header.add(topic)
            taken.append(head_t if topics.stamp == "header" and head_t is not None else bag_t)
            yield taken[-1], msg

    try:
        for i, rt in enumerate(topics.ranges):
            total = dropped = 0
            for t, msg in read(topics.key(index=i), rt.topic, RANGE_TYPES[rt.field]):
                value = float(getattr(msg, rt.field))
                total += 1
                if _valid_range(msg, value):
                    rows.add(t, RANGE, rt.one, rt.two, rng=value)
                else:
                    dropped += 1
            if dropped:
                warnings.warn(f"{bag}: dropped {dropped} of {total} range message(s) on {rt.topic}: "
                              "not finite, <= 0 or outside [min_range, max_range]", stacklevel=2)
        poses = {}
        for vehicle, vt in topics.vehicles.items():
            bad, first = 0, None
            for t, msg in read(f"{topics.key(vehicle)} odom", vt.odom, ODOM_TYPES):
                if first is None or t < first[0]:
                    first = (t, msg.pose.pose.orientation)
                v, omega = msg.twist.twist.linear.x, msg.twist.twist.angular.z
                if math.isfinite(v) and math.isfinite(omega):
                    rows.add(t, ODOM, vehicle, v=v, omega=omega)
                else:
                    bad += 1
            if vt.heading:
                rows.add(first[0], HEADING, vehicle, psi=_yaw(first[1]))
            if bad:
                warnings.warn(f"{bag}: dropped {bad} odometry message(s) on {vt.odom}: non-finite twist",
                              stacklevel=2)
            if vt.truth is not None:
                pose = []
                for t, msg in read(f"{topics.key(vehicle)} truth", vt.truth, TRUTH_TYPES):
                    p = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
                    pose.append((t, p.position.x, p.position.y, _yaw(p.orientation)))
                poses[vehicle] = _one_per_stamp(np.asarray(pose).reshape(-1, 4), bag, vt.truth)
    finally:
        reader.close()
    _one_clock(times, bag, topics)
    if no_header:
        warnings.warn(f"{bag}: {', '.join(sorted(no_header))} have no header: used bag time, which may be "
                      "another clock than the header stamps", stacklevel=2)
    log = tidy_fleet(rows.log(topics.vehicles), bag)
    try:
        check_fleet(log, bag)
    except LogError as err:
        raise BagError(str(err)) from None
    return log, poses or None
