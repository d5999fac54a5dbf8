"""relloc.io.bag: ROS 1 / ROS 2 (sqlite3, MCAP) bags read message by message into a Log and Truth."""

import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from relloc.geometry import wrap
from relloc.io.bag import BagError, FleetTopics, load_topics, read_bag, read_fleet_bag
from relloc.io.fleet import pair_truth, read_fleet_log, read_world_truth
from relloc.io.log import HEADING, ODOM, RANGE, LogError

FIXTURE = Path(__file__).parent / "fixtures" / "tiers-short"
T0 = 1_700_000_000  # header stamps [s]; bag time is 0.25 s later
LAG_NS = 250_000_000
RANGES = [3.0, 3.25, math.nan, 4.5, math.inf, -1.0, 0.0, 0.05, 60.0, 5.125, 49.5]  # float32-exact
VALID = [3.0, 3.25, 4.5, 5.125, 49.5]  # min_range 0.1, max_range 50 drop 0.05 and 60
TOPICS = """
[range]
topic = "/uwb/range"
[vehicle1]
odom = "/v1/odom"
heading = true
truth = "/v1/pose"
[vehicle2]
odom = "/v2/odom"
truth = "/v2/pose"
"""


def quat(yaw):
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def stamp_ns(k, base_ns):
    return base_ns + k * 100_000_000 + 1234  # odd nanoseconds, to test sec + nanosec * 1e-9


class Msgs:
    """Message builders for one typestore (ROS 1 headers have a seq field)."""

    def __init__(self, store, ros1):
        self.T, self.ros1 = store.types, ros1

    def header(self, ns):
        sec, nsec = divmod(ns, 10**9)
        extra = {"seq": 0} if self.ros1 else {}
        return self.T["std_msgs/msg/Header"](**extra, stamp=self.T["builtin_interfaces/msg/Time"](sec, nsec),
                                             frame_id="map")

    def pose(self, x, y, yaw):
        T = self.T
        return T["geometry_msgs/msg/Pose"](T["geometry_msgs/msg/Point"](x, y, 0.0),
                                           T["geometry_msgs/msg/Quaternion"](*quat(yaw)))

    def range(self, ns, value):
        return self.T["sensor_msgs/msg/Range"](self.header(ns), 2, 0.1, 0.1, 50.0, value)

    def odom(self, ns, v, omega, yaw):
        T = self.T
        twist = T["geometry_msgs/msg/Twist"](T["geometry_msgs/msg/Vector3"](v, 0.0, 0.0),
                                             T["geometry_msgs/msg/Vector3"](0.0, 0.0, omega))
        return T["nav_msgs/msg/Odometry"](
            self.header(ns), "base_link",
            T["geometry_msgs/msg/PoseWithCovariance"](self.pose(0.0, 0.0, yaw), np.zeros(36)),
            T["geometry_msgs/msg/TwistWithCovariance"](twist, np.zeros(36)))

    def pose_stamped(self, ns, x, y, yaw):
        return self.T["geometry_msgs/msg/PoseStamped"](self.header(ns), self.pose(x, y, yaw))


def expected_messages():
    """What the synthetic bags hold: {topic: [(header ns, payload)]}."""
    rng = np.random.default_rng(3)
    base = T0 * 10**9
    out = {"/uwb/range": [(stamp_ns(k, base) + 37_000_000, r) for k, r in enumerate(RANGES)]}
    for name in ("/v1/odom", "/v2/odom"):
        out[name] = [(stamp_ns(k, base) + (5_000_000 if name == "/v2/odom" else 0),
                      (rng.normal(), rng.normal(), 3.0 + 0.1 * k)) for k in range(12)]
    # truth: vehicle 2 still at (1, 1) facing +y; vehicle 1 ahead of it, moving away and turning.
    # vehicle 2's truth starts earlier and ends later than vehicle 1's: only the overlap is kept.
    out["/v1/pose"] = [(base + k * 50_000_000, (1.0, 3.0 + 0.1 * k, math.pi / 2 + 0.02 * k)) for k in range(20)]
    out["/v2/pose"] = [(base - 200_000_000 + k * 30_000_000, (1.0, 1.0, math.pi / 2)) for k in range(50)]
    out["/empty"] = []
    out["/ranges64"] = [(stamp_ns(k, base), 2.0 + k) for k in range(3)]
    return out


def write_bag(path, kind):
    """Write the synthetic bag as 'ros1', 'sqlite3' or 'mcap'; payloads via the typestore's serialiser."""
    store = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    m = Msgs(store, kind == "ros1")
    serialize = store.serialize_ros1 if kind == "ros1" else store.serialize_cdr
    build = {
        "/uwb/range": ("sensor_msgs/msg/Range", lambda ns, r: m.range(ns, r)),
        "/v1/odom": ("nav_msgs/msg/Odometry", lambda ns, p: m.odom(ns, *p)),
        "/v2/odom": ("nav_msgs/msg/Odometry", lambda ns, p: m.odom(ns, *p)),
        "/v1/pose": ("geometry_msgs/msg/PoseStamped", lambda ns, p: m.pose_stamped(ns, *p)),
        "/v2/pose": ("geometry_msgs/msg/PoseStamped", lambda ns, p: m.pose_stamped(ns, *p)),
        "/empty": ("nav_msgs/msg/Odometry", None),
        "/ranges64": ("std_msgs/msg/Float64", lambda ns, r: store.types["std_msgs/msg/Float64"](r)),
    }
    if kind == "ros1":
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    msgs = expected_messages()
    with writer:
        conns = {topic: writer.add_connection(topic, typ, typestore=store) for topic, (typ, _) in build.items()}
        stream = sorted((ns + LAG_NS, topic, payload) for topic, items in msgs.items() for ns, payload in items)
        for bag_ns, topic, payload in stream:
            typ, make = build[topic]
            writer.write(conns[topic], bag_ns, serialize(make(bag_ns - LAG_NS, payload), typ))
    return path


def seconds(ns):
    sec, nsec = divmod(ns, 10**9)
    return sec + nsec * 1e-9


@pytest.fixture(scope="module", params=["sqlite3", "mcap", "ros1"])
def bag(request, tmp_path_factory):
    name = "synthetic.bag" if request.param == "ros1" else "synthetic"
    return write_bag(tmp_path_factory.mktemp(request.param) / name, request.param)


@pytest.fixture()
def topics_file(tmp_path):
    def make(text=TOPICS):
        path = tmp_path / "topics.toml"
        path.write_text(text)
        return path
    return make


def test_synthetic_bag_message_by_message(bag, topics_file):
    with pytest.warns(UserWarning, match=r"dropped 6 of 11 range message\(s\) on /uwb/range") as caught:
        log, truth = read_bag(bag, load_topics(topics_file()))
    assert len([w for w in caught if "dropped" in str(w.message)]) == 1
    msgs = expected_messages()
    r = log.kind == RANGE
    valid = [(ns, v) for ns, v in msgs["/uwb/range"] if v in VALID]
    assert log.range[r].tolist() == [v for _, v in valid]
    assert log.t[r].tolist() == [seconds(ns) for ns, _ in valid]
    assert np.all(log.vehicle[r] == 0) and np.all(np.isnan(log.v[r])) and np.all(np.isnan(log.psi[r]))
    for vehicle in (1, 2):
        o = (log.kind == ODOM) & (log.vehicle == vehicle)
        written = msgs[f"/v{vehicle}/odom"]
        assert o.sum() == len(written)
        assert log.t[o].tolist() == [seconds(ns) for ns, _ in written]
        assert log.v[o].tolist() == [p[0] for _, p in written]
        assert log.omega[o].tolist() == [p[1] for _, p in written]
        assert np.all(np.isnan(log.range[o]))
    h = log.kind == HEADING
    assert log.vehicle[h].tolist() == [1]  # heading = true for vehicle 1 only
    assert log.t[h][0] == seconds(msgs["/v1/odom"][0][0])
    assert log.psi[h][0] == pytest.approx(wrap(3.0), abs=1e-12)
    assert len(log) == len(valid) + 24 + 1
    # truth at vehicle 2's stamps inside vehicle 1's truth span: px = 2 + 2 (t - T0), py = 0
    t1 = [seconds(ns) for ns, _ in msgs["/v1/pose"]]
    t2 = np.array([seconds(ns) for ns, _ in msgs["/v2/pose"]])
    assert truth.t.tolist() == t2[(t2 >= t1[0]) & (t2 <= t1[-1])].tolist()
    dt = truth.t - T0
    np.testing.assert_allclose(truth.x[:, 0], 2.0 + 2.0 * dt, atol=1e-6)
    np.testing.assert_allclose(truth.x[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(truth.x[:, 2], 0.4 * dt, atol=1e-6)


def test_bag_time_and_data_field(bag, topics_file):
    text = TOPICS.replace('"/uwb/range"', '"/ranges64"\nfield = "data"') + '[time]\nstamp = "bag"\n'
    log, _ = read_bag(bag, load_topics(topics_file(text)))
    r = log.kind == RANGE
    assert log.range[r].tolist() == [2.0, 3.0, 4.0]
    assert log.t[r].tolist() == [seconds(ns + LAG_NS) for ns, _ in expected_messages()["/ranges64"]]
    o = (log.kind == ODOM) & (log.vehicle == 2)
    assert log.t[o].tolist() == [seconds(ns + LAG_NS) for ns, _ in expected_messages()["/v2/odom"]]


def test_headerless_topic_falls_back_to_bag_time_with_warning(bag, topics_file):
    text = TOPICS.replace('"/uwb/range"', '"/ranges64"\nfield = "data"')
    with pytest.warns(UserWarning, match="/ranges64 have no header: used bag time"):
        log, _ = read_bag(bag, load_topics(topics_file(text)))
    assert log.t[log.kind == RANGE][0] == seconds(expected_messages()["/ranges64"][0][0] + LAG_NS)


# --- the TIERS fixture -------------------------------------------------------------------------

def direct(topic):
    """(header stamp [s], message) of one fixture topic, read straight with rosbags."""
    with AnyReader([FIXTURE]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        out = []
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            out.append((msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, msg))
    return sorted(out, key=lambda x: x[0])


@pytest.fixture(scope="module")
def tiers():
    topics = load_topics(FIXTURE / "topics.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no range is invalid in the fixture
        return topics, *read_bag(FIXTURE, topics)


def test_tiers_fixture_is_small_and_licensed():
    size = sum(p.stat().st_size for p in FIXTURE.iterdir())
    assert size < 1_000_000
    assert "MIT License" in (FIXTURE / "LICENSE").read_text()


def test_tiers_message_by_message(tiers):
    topics, log, _ = tiers
    ranges = direct(topics.range)
    r = log.kind == RANGE
    assert r.sum() == len(ranges) == 67
    assert log.t[r].tolist() == [t for t, _ in ranges]
    assert log.range[r].tolist() == [m.range for _, m in ranges]
    for vehicle, vt in ((1, topics.vehicle1), (2, topics.vehicle2)):
        odom = direct(vt.odom)
        o = (log.kind == ODOM) & (log.vehicle == vehicle)
        assert o.sum() == len(odom) > 170
        assert log.t[o].tolist() == [t for t, _ in odom]
        assert log.v[o].tolist() == [m.twist.twist.linear.x for _, m in odom]
        assert log.omega[o].tolist() == [m.twist.twist.angular.z for _, m in odom]
    assert len(log) == 67 + 178 + 182 and not np.any(log.kind == HEADING)


def test_tiers_truth_is_plausible(tiers):
    topics, log, truth = tiers
    truth2 = direct(topics.vehicle2.truth)
    assert len(truth.t) > 500 and set(truth.t) <= {t for t, _ in truth2}
    r = (log.kind == RANGE) & (log.t >= truth.t[0]) & (log.t <= truth.t[-1])
    err = log.range[r] - np.hypot(*truth.at(log.t[r])[:, :2].T)
    # measured: median error +0.40 m (the UWB pair's bias, +0.36 m over the whole bag), spread 0.17 m
    # sd, truth distances 5.2-5.8 m. A wrong pair, robot or clock gives errors of a metre or more.
    assert abs(np.median(err)) < 0.6
    assert np.median(np.abs(err - np.median(err))) < 0.2
    # relative heading change from OptiTrack vs integrated odometry turn rates (measured: 3.5 mrad apart)
    turned = []
    for vehicle in (1, 2):
        o = (log.kind == ODOM) & (log.vehicle == vehicle)
        grid = np.linspace(truth.t[0], truth.t[-1], 20001)
        held = log.omega[o][np.clip(np.searchsorted(log.t[o], grid, side="right") - 1, 0, o.sum() - 1)]
        turned.append(np.trapezoid(held, grid))
    dpsi = np.unwrap(truth.x[:, 2])
    assert dpsi[-1] - dpsi[0] == pytest.approx(turned[0] - turned[1], abs=0.1)
    assert abs(dpsi[-1] - dpsi[0]) > 3.0  # the robots really turn relative to each other


# --- bad inputs -------------------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    (TOPICS + "[extra]\n", r"unknown key\(s\) extra"),
    (TOPICS.replace("heading = true", "heading = true\ncolour = 1"), r"\[vehicle1\] unknown key\(s\) colour"),
    (TOPICS.replace('topic = "/uwb/range"', ""), r"\[range\] missing key 'topic'"),
    (TOPICS.replace("heading = true", 'heading = "yes"'), r"\[vehicle1\] heading must be true or false"),
    (TOPICS.replace('odom = "/v2/odom"', "odom = 2"), r"\[vehicle2\] odom must be a non-empty string"),
    (TOPICS + '[time]\nstamp = "wall"\n', r"\[time\] stamp must be one of header, bag"),
    (TOPICS.replace('truth = "/v2/pose"', 'truth = "/v1/pose"'),
     r'\[vehicle1\] and \[vehicle2\] truth are the same topic "/v1/pose"'),  # a review's: all-zero truth
    ("[range\n", "not valid TOML"),
    ("range = 3\n", r"range must be a table \[range\], got 3"),  # a review's: it said "missing table [vehicle1]"
])
def test_bad_topics_file(topics_file, text, match):
    path = topics_file(text)
    with pytest.raises(BagError, match=match) as err:
        load_topics(path)
    assert str(err.value).startswith(f"{path}: ")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("old, new, match", [
    ('"/v2/odom"', '"/v2/odometry"', r'\[vehicle2\] odom topic "/v2/odometry" is not in the bag; '
                                     r"nav_msgs/msg/Odometry topics there: /v2/odom, /v1/odom, /empty"),  # the nearest first
    ('"/uwb/range"', '"/v1/odom"', r'\[range\] topic "/v1/odom" has type nav_msgs/msg/Odometry, '
                                   r"expected sensor_msgs/msg/Range"),
    ('"/v1/pose"', '"/uwb/range"', r'\[vehicle1\] truth topic "/uwb/range" has type sensor_msgs/msg/Range'),
    ('"/v1/odom"', '"/empty"', r'\[vehicle1\] odom topic "/empty" has no messages'),
])
def test_bad_topics_for_the_bag(bag, topics_file, old, new, match):
    path = topics_file(TOPICS.replace(old, new))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(BagError, match=match) as err:
            read_bag(bag, load_topics(path))
    assert str(err.value).startswith(f"{bag}: ") and str(err.value).endswith(f" (topics file {path})")


def test_not_a_bag(tmp_path, topics_file):
    topics = load_topics(topics_file())
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    fake = tmp_path / "fake.bag"
    fake.write_text("not a bag")
    folder = tmp_path / "folder"
    folder.mkdir()
    for path, match in [(text, "not a readable bag"), (fake, "not a readable bag"),
                        (folder, r"not a ROS 2 bag folder \(no metadata.yaml\)"),
                        (tmp_path / "missing", "no such bag file or folder"),
                        (topics_file(), "not a readable bag")]:
        with pytest.raises(BagError, match=match) as err:
            read_bag(path, topics)
        assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


def test_all_ranges_invalid_is_a_clean_error(tmp_path, topics_file):
    store = get_typestore(Stores.ROS2_HUMBLE)
    m = Msgs(store, ros1=False)
    path = tmp_path / "bad"
    with Writer2(path, version=9) as writer:
        conns = {t: writer.add_connection(t, typ, typestore=store) for t, typ in
                 [("/uwb/range", "sensor_msgs/msg/Range"), ("/v1/odom", "nav_msgs/msg/Odometry"),
                  ("/v2/odom", "nav_msgs/msg/Odometry")]}
        writer.write(conns["/uwb/range"], 1, store.serialize_cdr(m.range(1, math.nan), "sensor_msgs/msg/Range"))
        for topic in ("/v1/odom", "/v2/odom"):
            writer.write(conns[topic], 2, store.serialize_cdr(m.odom(2, 1.0, 0.0, 0.0), "nav_msgs/msg/Odometry"))
    text = "\n".join(line for line in TOPICS.splitlines() if not line.startswith("truth"))
    with pytest.warns(UserWarning, match="dropped 1 of 1"), pytest.raises(BagError, match="no range row at all") as err:
        read_bag(path, load_topics(topics_file(text)))
    assert isinstance(err.value, LogError) and str(err.value).startswith(f"{path}: ")


@pytest.mark.slow
def test_import_bag_then_process_as_a_user_would(tmp_path, capsys):
    """relloc import bag on the TIERS fixture, then relloc process on the log it wrote."""
    from relloc.cli import main

    log, truth = tmp_path / "log.csv", tmp_path / "truth.csv"
    assert main(["import", "bag", str(FIXTURE), "--topics", str(FIXTURE / "topics.toml"), "--out", str(log),
                 "--truth", str(truth)]) == 0
    assert "ranges 67" in capsys.readouterr().out
    settings = tmp_path / "uwb.toml"
    settings.write_text('name = "uwb"\n[estimator]\nsigma_rho = 0.15\nsigma_v = 0.05\nsigma_omega = 0.1\n'
                        'p0_sigma_xy = 0.5\np0_sigma_dpsi = 0.1\n')
    assert main(["process", str(log), "--truth", str(truth), "--settings", str(settings), "--out",
                 str(tmp_path / "out")]) == 0
    for name in ("filter.csv", "smoother.csv", "smoother.tum", "truth.tum", "summary.json"):
        assert (tmp_path / "out" / name).stat().st_size > 0, name
    rows = np.loadtxt(tmp_path / "out" / "smoother.csv", delimiter=",", skiprows=1)
    assert np.all(np.isfinite(rows)) and len(rows) == 182  # one row per vehicle-2 odometry message


def test_import_bag_errors_are_one_line(tmp_path, capsys):
    from relloc.cli import main

    assert main(["import", "bag", str(tmp_path / "missing.bag"), "--topics", str(FIXTURE / "topics.toml"),
                 "--out", str(tmp_path / "log.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.bag" in err[0] and not (tmp_path / "log.csv").exists()


def test_import_will_not_write_over_what_it_reads(tmp_path, capsys):
    """A review's find: --out naming the bag, its topics file or a dataset file replaced it with the log."""
    from relloc.cli import main

    bag = tmp_path / "tiers"
    shutil.copytree(FIXTURE, bag)
    topics = bag / "topics.toml"
    dataset = tmp_path / "mrclam"
    dataset.mkdir()
    (dataset / "Robot1_Odometry.dat").write_text("# not read: the check comes first\n")
    cases = [(["bag", str(bag), "--topics", str(topics)], ["--out", str(bag / "tiers-short.db3")]),
             (["bag", str(bag / "tiers-short.db3"), "--topics", str(topics)], ["--out", str(bag / "tiers-short.db3")]),
             (["bag", str(bag), "--topics", str(topics)], ["--out", str(tmp_path / "l.csv"), "--truth", str(topics)]),
             (["bag", str(bag), "--topics", str(topics)], ["--out", str(bag / "metadata.yaml")]),
             (["bag", str(bag), "--topics", str(topics)], ["--out", str(bag / "old.db3.zstd")]),  # file-compressed
             (["mrclam", str(dataset), "--pair", "1,2"], ["--out", str(dataset / "Robot1_Odometry.dat")])]
    (bag / "old.db3.zstd").write_bytes(b"a compressed storage file")
    before = {p: p.read_bytes() for p in [*bag.iterdir(), *dataset.iterdir()]}
    for source, outputs in cases:
        assert main(["import", *source, *outputs]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].endswith("a file this import reads; write to another file"), err
    assert {p: p.read_bytes() for p in [*bag.iterdir(), *dataset.iterdir()]} == before
    assert not (tmp_path / "l.csv").exists()
    assert main(["import", "bag", str(bag), "--topics", str(topics), "--out", str(bag / "log.csv")]) == 0  # beside: fine


def test_truth_poses_at_a_repeated_stamp_keep_the_first(tmp_path):
    """A second review's: two poses at one stamp were imported, and the truth file then refused (io.log)."""
    from relloc.io.bag import _one_per_stamp

    pose = np.array([[1.0, 0, 0, 0], [0.5, 1, 1, 0], [1.0, 9, 9, 0], [2.0, 2, 2, 0]])
    with pytest.warns(UserWarning, match=r"dropped 1 truth pose\(s\) on /a/pose at a stamp already seen"):
        kept = _one_per_stamp(pose, tmp_path, "/a/pose")
    assert kept.tolist() == [[0.5, 1, 1, 0], [1.0, 0, 0, 0], [2.0, 2, 2, 0]]


# --- fleet topics files ----------------------------------------------------------------------

FLEET_TIERS = """
[vehicles.turtle01]
odom = "/cali/turtle01/odom"
truth = "/vrpn_client_node/turtlebot1_cap/pose"
[vehicles.turtle03]
odom = "/cali/turtle03/odom"
truth = "/vrpn_client_node/turtlebot3_cap/pose"
[[ranges]]
topic = "/uwb/tof/n_3/n_7/distance"
one = "turtle03"
two = "turtle01"
"""


def test_the_fixture_as_a_fleet_is_the_pair_import(tiers, topics_file):
    """The TIERS fixture holds one UWB pair's ranges: its fleet form (named ends) gives the pair log."""
    _, pair, truth = tiers
    topics = load_topics(topics_file(FLEET_TIERS))
    assert isinstance(topics, FleetTopics) and list(topics.vehicles) == ["turtle01", "turtle03"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fleet, world = read_fleet_bag(FIXTURE, topics)
    assert fleet.vehicles == ("turtle01", "turtle03") and fleet.ranged_pairs() == [("turtle01", "turtle03", 67)]
    r = fleet.kind == RANGE
    assert np.all(fleet.vehicle[r] == 1) and np.all(fleet.peer[r] == 0)  # one = turtle03, two = turtle01
    log = fleet.pair("turtle01", "turtle03")
    for name in ("t", "kind", "vehicle", "v", "omega", "range", "psi", "arrival"):
        np.testing.assert_array_equal(getattr(log, name), getattr(pair, name), err_msg=name, strict=True)
    relative = pair_truth(world, "turtle01", "turtle03", FIXTURE)
    np.testing.assert_array_equal(relative.t, truth.t)
    np.testing.assert_array_equal(relative.x, truth.x)


def write_fleet_bag(path):
    """A ROS 2 bag of three vehicles a, b, c: odometry of each (c's every 0.2 s), ranges a-b and
    b-c on two topics, truth of a and b only. Returns what it wrote: {topic: [(ns, payload)]}."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    m = Msgs(store, ros1=False)
    base = T0 * 10**9
    msgs = {f"/{v}/odom": [(base + k * step, (0.1 * k, -0.01 * k, 0.5 * i)) for k in range(n)]
            for i, (v, n, step) in enumerate((("a", 10, 10**8), ("b", 10, 10**8), ("c", 5, 2 * 10**8)))}
    msgs["/uwb/ab"] = [(base + 50_000_000 + k * 10**8, 2.0 + 0.25 * k) for k in range(8)]
    msgs["/uwb/bc"] = [(base + 120_000_000 + k * 2 * 10**8, 4.0 + 0.5 * k) for k in range(4)]
    msgs["/a/pose"] = [(base + k * 50_000_000, (0.1 * k, 0.0, 0.0)) for k in range(20)]
    msgs["/b/pose"] = [(base + k * 50_000_000, (0.0, 2.0, math.pi / 2)) for k in range(20)]
    types = {"odom": "nav_msgs/msg/Odometry", "uwb": "sensor_msgs/msg/Range", "pose": "geometry_msgs/msg/PoseStamped"}
    make = {"odom": lambda ns, p: m.odom(ns, *p), "uwb": m.range, "pose": lambda ns, p: m.pose_stamped(ns, *p)}
    kind = {topic: next(k for k in types if k in topic) for topic in msgs}
    with Writer2(path, version=9) as writer:
        conns = {t: writer.add_connection(t, types[kind[t]], typestore=store) for t in msgs}
        for ns, topic, payload in sorted((ns, t, p) for t, items in msgs.items() for ns, p in items):
            writer.write(conns[topic], ns, store.serialize_cdr(make[kind[topic]](ns, payload), types[kind[topic]]))
    return msgs


FLEET_ABC = """
[vehicles.c]
odom = "/c/odom"
heading = true
[vehicles.a]
odom = "/a/odom"
truth = "/a/pose"
[vehicles.b]
odom = "/b/odom"
truth = "/b/pose"
[[ranges]]
topic = "/uwb/ab"
one = "a"
two = "b"
[[ranges]]
topic = "/uwb/bc"
one = "c"
two = "b"
"""


def test_a_three_vehicle_bag_message_by_message(tmp_path, topics_file):
    msgs = write_fleet_bag(tmp_path / "fleet")
    fleet, world = read_fleet_bag(tmp_path / "fleet", load_topics(topics_file(FLEET_ABC)))
    assert fleet.vehicles == ("a", "b", "c")
    index = {name: i for i, name in enumerate(fleet.vehicles)}
    for topic, one, two in (("/uwb/ab", "a", "b"), ("/uwb/bc", "c", "b")):
        rows = (fleet.kind == RANGE) & (fleet.vehicle == index[one]) & (fleet.peer == index[two])
        assert fleet.t[rows].tolist() == [seconds(ns) for ns, _ in msgs[topic]]
        assert fleet.range[rows].tolist() == [r for _, r in msgs[topic]]
    assert np.sum(fleet.kind == RANGE) == 12 and fleet.ranged_pairs() == [("a", "b", 8), ("b", "c", 4)]
    for name in ("a", "b", "c"):
        o = (fleet.kind == ODOM) & (fleet.vehicle == index[name])
        assert fleet.t[o].tolist() == [seconds(ns) for ns, _ in msgs[f"/{name}/odom"]]
        assert fleet.v[o].tolist() == [p[0] for _, p in msgs[f"/{name}/odom"]]
        assert fleet.omega[o].tolist() == [p[1] for _, p in msgs[f"/{name}/odom"]]
    h = fleet.kind == HEADING
    assert fleet.vehicle[h].tolist() == [index["c"]] and fleet.psi[h][0] == pytest.approx(1.0, abs=1e-12)
    assert sorted(world) == ["a", "b"]  # truth where a vehicle has a truth topic
    np.testing.assert_allclose(world["a"][:, 1], [0.1 * k for k in range(20)], atol=1e-12)
    # b at (0, 2) facing +y sees a, moving along x from (0, 0), behind it and to its right
    x = pair_truth(world, "a", "b").x
    np.testing.assert_allclose(x[:, 0], -2.0, atol=1e-9)
    np.testing.assert_allclose(x[:, 1], -np.array([0.1 * k for k in range(20)]), atol=1e-9)
    with pytest.raises(LogError, match="no truth rows of vehicle 'c'"):
        pair_truth(world, "c", "b")


def test_import_bag_of_a_fleet_writes_a_fleet_log_and_world_truth(tmp_path, topics_file, capsys):
    from relloc.cli import main

    write_fleet_bag(tmp_path / "fleet")
    log, truth = tmp_path / "log.csv", tmp_path / "truth.csv"
    assert main(["import", "bag", str(tmp_path / "fleet"), "--topics", str(topics_file(FLEET_ABC)), "--out", str(log),
                 "--truth", str(truth)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith(f"imported vehicles a, b, c of {tmp_path / 'fleet'}: ranges 12 (a-b 8, b-c 4), "
                              "odom a 10, odom b 10, odom c 5, headings 1, 0.9 s;"), printed
    fleet, expected = read_fleet_log(log), read_fleet_bag(tmp_path / "fleet", load_topics(topics_file(FLEET_ABC)))
    for name in ("t", "kind", "vehicle", "peer", "v", "omega", "range", "psi"):
        np.testing.assert_array_equal(getattr(fleet, name), getattr(expected[0], name), err_msg=name)
    world = read_world_truth(truth)
    assert sorted(world) == ["a", "b"]
    np.testing.assert_allclose(world["b"], expected[1]["b"])
    no_truth = topics_file(FLEET_ABC.replace('truth = "/a/pose"\n', "").replace('truth = "/b/pose"\n', ""))
    assert main(["import", "bag", str(tmp_path / "fleet"), "--topics", str(no_truth), "--out", str(tmp_path / "l2.csv"),
                 "--truth", str(tmp_path / "t2.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"relloc: error: {no_truth}: --truth needs a truth topic for a vehicle at least"]
    assert not (tmp_path / "l2.csv").exists()


@pytest.mark.parametrize("old, new, match", [
    ('two = "turtle01"', 'two = "turtle05"',
     r'\[\[ranges\]\] #1 two "turtle05" is not a vehicle of the file \(turtle01, turtle03\)'),
    ('two = "turtle01"', 'two = "turtle03"', r'\[\[ranges\]\] #1 one and two are the same vehicle "turtle03"'),
    ('two = "turtle01"\n', "", r"\[\[ranges\]\] #1 missing key 'two'"),
    ('two = "turtle01"', 'two = "turtle01"\nnode = 7', r"\[\[ranges\]\] #1 unknown key\(s\) node"),
    ('two = "turtle01"', 'two = "turtle01"\nfield = "value"', r"\[\[ranges\]\] #1 field must be one of range, data"),
    ('two = "turtle01"', 'two = "turtle01"\n[[ranges]]\ntopic = "/uwb/tof/n_3/n_7/distance"\none = "turtle01"\n'
                         'two = "turtle03"', r'\[\[ranges\]\] #2 topic "/uwb/tof/n_3/n_7/distance" is \[\[ranges\]\] #1\'s'),
    ('"/cali/turtle03/odom"', '"/cali/turtle01/odom"',
     r"\[vehicles.turtle01\] and \[vehicles.turtle03\] odom are the same topic"),
    ("turtlebot3_cap", "turtlebot1_cap", r"\[vehicles.turtle01\] and \[vehicles.turtle03\] truth are the same topic"),
    ("[vehicles.turtle03]", "[vehicles.turtle03]\ncolour = 1", r"\[vehicles.turtle03\] unknown key\(s\) colour"),
    ("[vehicles.turtle03]", '[vehicles."turtle 03"]', r"\[vehicles.turtle 03\]: a vehicle id is letters"),
    ("[[ranges]]", "[vehicles.turtle05]\nodom = \"/cali/turtle05/odom\"\n[[ranges]]",
     r"\[vehicles.turtle05\]: no \[\[ranges\]\] table names it"),
    ("[[ranges]]", "[range]\ntopic = \"/uwb\"\n[[ranges]]", r"\[range\] beside \[vehicles.NAME\] or \[\[ranges\]\]"),
    ("[[ranges]]", "[vehicles2]\n[[ranges]]", r"unknown key\(s\) vehicles2"),
])
def test_bad_fleet_topics_file(topics_file, old, new, match):
    assert old in FLEET_TIERS
    path = topics_file(FLEET_TIERS.replace(old, new))
    with pytest.raises(BagError, match=match) as err:
        load_topics(path)
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


@pytest.mark.parametrize("text, match", [
    ('[vehicles.a]\nodom = "/a"\n[[ranges]]\ntopic = "/r"\none = "a"\ntwo = "a"\n', "names 1 vehicle"),
    ('[[ranges]]\ntopic = "/r"\none = "a"\ntwo = "b"\n', r"a fleet needs \[vehicles.NAME\] tables"),
    ('[vehicles.a]\nodom = "/a"\n[vehicles.b]\nodom = "/b"\n', r"a fleet needs \[\[ranges\]\] tables"),
    ('ranges = 3\n[vehicles.a]\nodom = "/a"\n[vehicles.b]\nodom = "/b"\n', r"a fleet needs \[\[ranges\]\] tables"),
])
def test_a_fleet_topics_file_needs_vehicles_and_ranges(topics_file, text, match):
    with pytest.raises(BagError, match=match):
        load_topics(topics_file(text))


def test_a_fleet_topic_not_in_the_bag_names_its_table(tmp_path, topics_file):
    write_fleet_bag(tmp_path / "fleet")
    path = topics_file(FLEET_ABC.replace('"/uwb/bc"', '"/uwb/cb"'))
    with pytest.raises(BagError, match=r'\[\[ranges\]\] #2 topic "/uwb/cb" is not in the bag; sensor_msgs/msg/Range '
                                       r"topics there: /uwb/bc, /uwb/ab") as err:  # the nearest first
        read_fleet_bag(tmp_path / "fleet", load_topics(path))
    assert str(err.value).endswith(f"(topics file {path})")
    path = topics_file(FLEET_ABC.replace('"/b/pose"', '"/b/odom"').replace('"/a/odom"', '"/a/pose"'))
    with pytest.raises(BagError, match=r'\[vehicles.a\] odom topic "/a/pose" has type geometry_msgs/msg/PoseStamped'):
        read_fleet_bag(tmp_path / "fleet", load_topics(path))


def test_a_topic_on_another_clock_is_an_error_naming_it(tmp_path):
    """A review's, on the whole TIERS bag: turtle05's odometry has every header stamp 0, and a
    headerless topic falls back to bag time 48 days off the header stamps; both were imported (a
    log of 1.6e9 s, processed as blind throughout)."""
    from relloc.io.bag import FleetTopics, _one_clock

    topics = FleetTopics({}, (), "header", tmp_path / "topics.toml")
    good = {("[[ranges]] #1", "/uwb/a"): [100.0 + 0.1 * k for k in range(170)],
            ("[vehicles.a] odom", "/a/odom"): [99.5 + 0.05 * k for k in range(350)],
            ("[vehicles.b] odom", "/b/odom"): [100.2 + 0.05 * k for k in range(340)]}
    _one_clock(good, tmp_path / "bag", topics)  # on one clock: nothing said
    zero = {**good, ("[vehicles.c] odom", "/c/odom"): [0.0] * 338}
    with pytest.raises(BagError, match=r'bag: \[vehicles.c\] odom topic "/c/odom": every one of its 338 messages '
                                       r'has the stamp 0 s: its stamps are not set; leave the topic out, or \[time\] '
                                       r'stamp = "bag" takes every topic\'s recording time \(when each message reached '
                                       r"the recorder\) instead \(topics file .*topics.toml\)$"):
        _one_clock(zero, tmp_path / "bag", topics)
    late = {**good, ("[[ranges]] #2", "/uwb/b"): [100.0 + 48 * 86400 + 0.1 * k for k in range(170)]}
    with pytest.raises(BagError, match=r'\[\[ranges\]\] #2 topic "/uwb/b": its times \(4147300 to 4147316.9 s\) '
                                       r"are far outside most topics' \(100.1 to 117.05 s\): another clock"):
        _one_clock(late, tmp_path / "bag", topics)
    slow = {**good, ("[vehicles.a] truth", "/a/pose"): [110.0 + 0.01 * k for k in range(2000)]}  # within: kept
    _one_clock(slow, tmp_path / "bag", topics)


def test_a_pair_topics_file_with_one_truth_topic_imports_the_log_alone(bag, topics_file, tmp_path, capsys):
    """A review's: one truth topic made the file an error, though --truth alone needs both (formats.md)."""
    from relloc.cli import main

    full, _ = read_bag(bag, load_topics(topics_file()))
    path = topics_file(TOPICS.replace('truth = "/v2/pose"', ""))  # the same file, rewritten
    log, truth = read_bag(bag, load_topics(path))
    assert truth is None and np.array_equal(log.t, full.t) and np.array_equal(log.range, full.range, equal_nan=True)
    out = tmp_path / "out.csv"
    assert main(["import", "bag", str(bag), "--topics", str(path), "--out", str(out), "--truth",
                 str(tmp_path / "t.csv")]) == 2
    assert "--truth needs a truth topic for both vehicles" in capsys.readouterr().err and not out.exists()
