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

Times are seconds on the chosen clock, stamp sec + nanosec * 1e-9 (header stamps of a real robot
may be far from the recording time: keep every topic on one clock). x, y and yaw are taken in the
frames as recorded; relloc's vehicle frame is ROS's x forward, y left, yaw from x towards y.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Reader1Error
from rosbags.rosbag2 import ReaderError as Reader2Error
from rosbags.typesys import Stores, get_typestore

from relloc.io.log import HEADING, ODOM, RANGE, Log, LogError, Truth, check_log, check_times, tidy_import
from relloc.io.toml import read_toml

RANGE_TYPES = {"range": ("sensor_msgs/msg/Range",), "data": ("std_msgs/msg/Float32", "std_msgs/msg/Float64")}
ODOM_TYPES = ("nav_msgs/msg/Odometry",)
TRUTH_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
               "nav_msgs/msg/Odometry")
STAMPS = ("header", "bag")
# section -> {key: (type, required)}
SCHEMA = {
    "range": {"topic": (str, True), "field": (str, False)},
    "vehicle1": {"odom": (str, True), "heading": (bool, False), "truth": (str, False)},
    "vehicle2": {"odom": (str, True), "heading": (bool, False), "truth": (str, False)},
    "time": {"stamp": (str, False)},
}
REQUIRED_SECTIONS = ("range", "vehicle1", "vehicle2")


class BagError(LogError):
    """A bag or topics file that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class VehicleTopics:
    odom: str
    heading: bool = False
    truth: str | None = None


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


def _section(data: dict, name: str, path) -> dict:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise BagError(f"{path}: {name} must be a table [{name}]")
    schema = SCHEMA[name]
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise BagError(f"{path}: [{name}] unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(schema))}")
    for key, (kind, required) in schema.items():
        if key not in table:
            if required:
                raise BagError(f"{path}: [{name}] missing key {key!r}")
            continue
        value = table[key]
        if not isinstance(value, kind) or (kind is str and not value.strip()):
            wanted = "true or false" if kind is bool else "a non-empty string"
            raise BagError(f"{path}: [{name}] {key} must be {wanted}, got {value!r}")
    return table


def load_topics(path) -> Topics:
    """Read a topics file strictly: unknown or missing keys and wrong types raise BagError."""
    path = Path(path)
    data = read_toml(path, BagError, "topics")
    unknown = sorted(set(data) - set(SCHEMA))
    if unknown:
        raise BagError(f"{path}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(SCHEMA))}")
    for name in REQUIRED_SECTIONS:
        if name not in data:
            raise BagError(f"{path}: missing table [{name}]")
    rng, v1, v2, time = (_section(data, name, path) for name in ("range", "vehicle1", "vehicle2", "time"))
    field = rng.get("field", "range")
    if field not in RANGE_TYPES:
        raise BagError(f"{path}: [range] field must be one of {', '.join(RANGE_TYPES)}, got {field!r}")
    stamp = time.get("stamp", "header")
    if stamp not in STAMPS:
        raise BagError(f"{path}: [time] stamp must be one of {', '.join(STAMPS)}, got {stamp!r}")
    if v1["odom"] == v2["odom"]:
        raise BagError(f"{path}: [vehicle1] and [vehicle2] odom are the same topic {v1['odom']!r}")
    if ("truth" in v1) != ("truth" in v2):
        raise BagError(f"{path}: truth needs a truth topic for both vehicles, "
                       f"only [{'vehicle1' if 'truth' in v1 else 'vehicle2'}] has one")
    return Topics(rng["topic"], VehicleTopics(**v1), VehicleTopics(**v2), field, stamp, path)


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


def _messages(reader, bag: Path, topics: Topics, key: str, topic: str, types: tuple[str, ...]):
    """Yield (bag time [s], header time [s] or None, message) of one topic, after checking it."""
    where = f"{bag}: {key} topic {topic!r}"
    source = f" (topics file {topics.path})" if topics.path else ""
    info = reader.topics.get(topic)
    if info is None:
        near = sorted(name for name, i in reader.topics.items() if i.msgtype in types)
        hint = f"; {' or '.join(types)} topics there: {', '.join(near[:8])}{', ...' if len(near) > 8 else ''}" \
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


class _Rows:
    """Columns for Log.from_rows."""

    def __init__(self):
        self.cols = {name: [] for name in ("t", "kind", "vehicle", "v", "omega", "rng", "psi")}

    def add(self, t, kind, vehicle=0, v=math.nan, omega=math.nan, rng=math.nan, psi=math.nan):
        for name, value in zip(self.cols, (t, kind, vehicle, v, omega, rng, psi)):
            self.cols[name].append(value)

    def log(self) -> Log:
        return Log.from_rows(**self.cols)


def _valid_range(msg, value: float) -> bool:
    if not math.isfinite(value) or value <= 0:
        return False
    low, high = getattr(msg, "min_range", 0.0), getattr(msg, "max_range", 0.0)
    return not ((low > 0 and value < low) or (high > 0 and value > high))


def read_bag(bag_path, topics: Topics) -> tuple[Log, Truth | None]:
    """Read ranges, both vehicles' odometry and (if both truth topics are given) truth from a bag."""
    bag = Path(bag_path)
    reader = _open(bag)
    rows = _Rows()
    no_header = set()

    def read(key, topic, types):
        for bag_t, head_t, msg in _messages(reader, bag, topics, key, topic, types):
            if topics.stamp == "header" and head_t is None:
                no_header.add(topic)
            yield (head_t if topics.stamp == "header" and head_t is not None else bag_t), msg

    try:
        total = dropped = 0
        for t, msg in read("[range]", topics.range, RANGE_TYPES[topics.range_field]):
            value = float(getattr(msg, topics.range_field))
            total += 1
            if _valid_range(msg, value):
                rows.add(t, RANGE, rng=value)
            else:
                dropped += 1
        if dropped:
            warnings.warn(f"{bag}: dropped {dropped} of {total} range message(s) on {topics.range}: "
                          "not finite, <= 0 or outside [min_range, max_range]", stacklevel=2)
        poses = {}
        for vehicle, vt in ((1, topics.vehicle1), (2, topics.vehicle2)):
            bad, first = 0, None
            for t, msg in read(f"[vehicle{vehicle}] odom", vt.odom, ODOM_TYPES):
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
            if topics.has_truth:
                pose = []
                for t, msg in read(f"[vehicle{vehicle}] truth", vt.truth, TRUTH_TYPES):
                    p = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
                    pose.append((t, p.position.x, p.position.y, _yaw(p.orientation)))
                poses[vehicle] = np.asarray(pose)
    finally:
        reader.close()
    if no_header:
        warnings.warn(f"{bag}: {', '.join(sorted(no_header))} have no header: used bag time, which may be "
                      "another clock than the header stamps", stacklevel=2)
    log = tidy_import(rows.log(), bag)
    try:
        check_log(log, bag)
        check_times(log, bag)
    except LogError as err:
        raise BagError(str(err)) from None
    return log, (Truth.from_records(poses[1], poses[2], bag) if topics.has_truth else None)
