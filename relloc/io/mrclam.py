"""MR.CLAM (UTIAS multi-robot dataset) into a contract log: robot A is vehicle 1, robot B vehicle 2;
or two or more robots into a fleet log, each robot's number its vehicle id.

Ranges are the camera's robot-to-robot detections in both robots' measurement files (bearing
ignored); odometry is the commanded velocity, thinned to one message per 1/odom_rate seconds
(each kept message carrying the mean until the next, so the integral is kept; a bin without a
message stays empty, so dropouts stay dropouts); times stay on the dataset's Unix-epoch clock. Truth is
robot A's Vicon pose in robot B's frame; a fleet's, each robot's Vicon record (the world form).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from relloc.geometry import interp_pose, wrap
from relloc.io.fleet import FleetLog, check_fleet, pair_truth, tidy_fleet
from relloc.io.log import HEADING, ODOM, RANGE, Log, LogError, Truth

ROBOTS = (1, 2, 3, 4, 5)


def _table(path: Path, columns: int) -> np.ndarray:
    """A whitespace-separated numeric file with `#` comments; a fault names file and line."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"{path}: no such file (is this an MR.CLAM dataset folder?)") from None
    except OSError as err:
        raise LogError(f"{path}: cannot read: {err.strerror}") from None
    raw = raw.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte-order mark an editor added: no fault of the data
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise LogError(f"{path}:{line}: not text") from None
    try:  # numpy's parser; where it refuses or finds a value not finite, the scan below says where
        with warnings.catch_warnings():  # a table of comments only: the scan's error, not numpy's warning
            warnings.simplefilter("ignore")
            table = np.loadtxt(text.splitlines(), comments="#", ndmin=2)
        if table.shape[0] and table.shape[1] == columns and np.isfinite(table).all():
            return table
    except ValueError:
        pass
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != columns:
            raise LogError(f"{path}:{number}: {len(fields)} fields, expected {columns}")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise LogError(f"{path}:{number}: not a number in {line.strip()!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise LogError(f"{path}:{number}: not finite: {line.strip()!r}")
        rows.append(values)
    if not rows:
        raise LogError(f"{path}: no data rows")
    return np.asarray(rows)


def binned_odometry(t, v, w, rate: float):
    """Held (t, v, w) messages thinned to the first message of each 1/rate-second bin.

    Each kept message gets the mean of the held signal until the next kept one, so every
    interval's distance and turn are kept exactly; a bin without a message stays empty, so
    a dropout stays a dropout. rate <= 0 keeps every message.
    """
    t, v, w = (np.asarray(a, dtype=float) for a in (t, v, w))
    if rate <= 0 or len(t) < 2:
        return t, v, w
    knots = np.append(t, t[-1] + float(np.median(np.diff(t))))
    keep = np.flatnonzero(np.diff(np.floor(t * rate), prepend=-np.inf) > 0)
    edges = knots[np.append(keep, len(t))]
    dt = np.diff(knots)
    # each bin summed on its own (not as differences of one running sum) and rounded at 1e-12,
    # so a bin of equal commands keeps the command as written (0.086, not 0.08599999999999998)
    means = [np.round(np.add.reduceat(values * dt, keep) / np.diff(edges), 12) for values in (v, w)]
    return t[keep], means[0], means[1]


def _barcodes(folder: Path) -> dict[int, int]:
    """Each subject's barcode; one barcode on two subjects is an error (a fuzz's find: robot 2 given
    robot 1's, its sightings went to robot 1 without a word)."""
    table = _table(folder / "Barcodes.dat", 2)
    subjects = {}  # each barcode's subject
    for subject, code in table.astype(int):
        if code in subjects:
            raise LogError(f"{folder / 'Barcodes.dat'}: barcode {code} is both subject {subjects[code]}'s and "
                           f"{subject}'s")
        subjects[code] = subject
    return {int(subject): int(code) for code, subject in subjects.items()}


def _ranges(measurements: np.ndarray, subject: int, codes: dict[int, int]) -> np.ndarray:
    """(t, range) of one robot's detections (its Measurement table) of `subject`, the bearing dropped."""
    hit = measurements[:, 1] == codes[subject]
    return measurements[hit][:, [0, 2]]


def vicon(folder: Path, pair) -> list[np.ndarray]:
    """The robots' (`pair`, any number) Vicon records (t, x, y, yaw), sorted by time."""
    vicon = [_table(folder / f"Robot{robot}_Groundtruth.dat", 4) for robot in pair]
    return [g[np.argsort(g[:, 0], kind="stable")] for g in vicon]


def read_mrclam_fleet(folder, robots, heading_sigma: float | None = None, seed: int = 0,
                      odom_rate: float = 10.0) -> tuple[FleetLog, dict[str, np.ndarray]]:
    """Robots `robots` (two or more) as vehicles "1".."5": the fleet log, each range from its
    observer (vehicle) to the robot it saw (peer), and each robot's Vicon record (world truth).

    With heading_sigma, one heading row per robot at the fleet's first range, its Vicon heading
    plus Gaussian noise of that sigma (an emulated magnetometer; drawn in the order of `robots`);
    otherwise none. Rows at one time keep the order of `robots`, so that robots = (A, B) is the
    pair import (read_mrclam) exactly.
    """
    folder = Path(folder)
    robots = tuple(robots)
    if len(robots) < 2 or len(set(robots)) != len(robots) or not set(robots) <= set(ROBOTS):
        raise LogError(f"--robots {','.join(map(str, robots))}: two or more different robots of "
                       f"{ROBOTS[0]}..{ROBOTS[-1]}")
    if not folder.is_dir():
        raise LogError(f"{folder}: not a folder")
    codes = _barcodes(folder)
    for robot in robots:
        if robot not in codes:
            raise LogError(f"{folder / 'Barcodes.dat'}: no barcode for robot {robot}")
    seen = {robot: _table(folder / f"Robot{robot}_Measurement.dat", 4) for robot in robots}
    ends, ranges = [], []
    for observer in robots:
        for subject in robots:
            if subject != observer:
                found = _ranges(seen[observer], subject, codes)
                ranges.append(found)
                ends += [(str(observer), str(subject))] * len(found)
    ranges, ends = np.concatenate(ranges), np.array(ends, dtype=str).reshape(-1, 2)
    if np.any(ranges[:, 1] <= 0):
        warnings.warn(f"{folder}: dropped {int(np.sum(ranges[:, 1] <= 0))} range(s) <= 0", stacklevel=2)
        ranges, ends = ranges[ranges[:, 1] > 0], ends[ranges[:, 1] > 0]
    if not len(ranges):
        raise LogError(f"{folder}: robots {', '.join(map(str, robots[:-1]))} and {robots[-1]} never see each other")
    names = [str(robot) for robot in robots]
    records = dict(zip(names, vicon(folder, robots)))

    t, kind, vehicle, peer, v, w, rng, psi = ([] for _ in range(8))

    def add(tt, k, veh, pr="", vv=np.nan, ww=np.nan, rr=np.nan, pp=np.nan):
        n = np.size(tt)
        for seq, value in ((t, tt), (kind, k), (vehicle, veh), (peer, pr), (v, vv), (w, ww), (rng, rr), (psi, pp)):
            seq.append(np.broadcast_to(value, (n,)))

    for robot, name in zip(robots, names):
        raw = _table(folder / f"Robot{robot}_Odometry.dat", 3)
        raw = raw[np.argsort(raw[:, 0], kind="stable")]
        tt, vv, ww = binned_odometry(raw[:, 0], raw[:, 1], raw[:, 2], odom_rate)
        add(tt, ODOM, name, vv=vv, ww=ww)
    add(ranges[:, 0], RANGE, ends[:, 0], ends[:, 1], rr=ranges[:, 1])
    if heading_sigma is not None:
        t0 = float(ranges[:, 0].min())
        noise = np.random.default_rng(seed).normal(0.0, heading_sigma, len(robots))
        for robot, name, e in zip(robots, names, noise):
            g = records[name]
            if not g[0, 0] <= t0 <= g[-1, 0]:
                raise LogError(f"{folder}: no Vicon heading of robot {robot} at the first range (t = {t0})")
            add(t0, HEADING, name, pp=float(wrap(interp_pose([t0], g[:, 0], g[:, 1:])[0, 2] + e)))
    log = FleetLog.from_rows(names, *(np.concatenate(seq) for seq in (t, kind, vehicle, peer, v, w, rng, psi)))
    log = tidy_fleet(log, folder)
    check_fleet(log, folder)
    return log, records


def read_mrclam(folder, pair: tuple[int, int], heading_sigma: float | None = None, seed: int = 0,
                odom_rate: float = 10.0) -> tuple[Log, Truth]:
    """Robots `pair` = (A, B) as vehicles 1 and 2: the contract log and A's Vicon pose in B's frame
    (the fleet import of the two robots, read_mrclam_fleet, as a pair).

    With heading_sigma, one heading row per robot at the first range, its Vicon heading plus
    Gaussian noise of that sigma (an emulated magnetometer); otherwise none.
    """
    a, b = pair
    if a == b or a not in ROBOTS or b not in ROBOTS:
        raise LogError(f"--pair {a},{b}: two different robots of {ROBOTS[0]}..{ROBOTS[-1]}")
    fleet, records = read_mrclam_fleet(folder, pair, heading_sigma, seed, odom_rate)
    return fleet.pair(str(a), str(b)), pair_truth(records, str(a), str(b), Path(folder))


def range_errors(log: Log, truth: Truth) -> np.ndarray:
    """Measured range minus the Vicon distance, at the ranges the truth covers."""
    rows = (log.kind == RANGE) & truth.covers(log.t)
    x = truth.at(log.t[rows])
    return log.range[rows] - np.hypot(x[:, 0], x[:, 1])


def _motion_windows(folder, robot: int, window: float, step: float, lags, least: float = 0.2) -> list:
    """For each lag: the commanded and the Vicon (distance, turn) over `window`-second stretches
    (those that command `least` m or rad), the command taken `lag` seconds before the motion.
    Vicon is resampled every `step` seconds for the path length (its jitter would lengthen it);
    the turn is the unwrapped Vicon heading's change."""
    folder = Path(folder)
    od, gt = _table(folder / f"Robot{robot}_Odometry.dat", 3), _table(folder / f"Robot{robot}_Groundtruth.dat", 4)
    t = od[:, 0]
    held = np.minimum(np.diff(t), 0.5)  # a gap's last command is not held through it
    commanded = [np.concatenate([[0.0], np.cumsum(od[:-1, c] * held)]) for c in (1, 2)]  # at each t
    edge = max(abs(lag) for lag in lags)
    ts = np.arange(max(t[0], gt[0, 0]) + edge, min(t[-1], gt[-1, 0]) - edge, step)
    xs, ys = np.interp(ts, gt[:, 0], gt[:, 1]), np.interp(ts, gt[:, 0], gt[:, 2])
    heading = np.concatenate([[0.0], np.cumsum(wrap(np.diff(gt[:, 3])))])
    seen = [np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))]), np.interp(ts, gt[:, 0], heading)]
    n = int(round(window / step))
    out = []
    for lag in lags:
        pairs = []
        for cmd, vic in zip(commanded, seen):
            c = np.interp(ts - lag, t, cmd)
            a, b = c[n:] - c[:-n], vic[n:] - vic[:-n]
            use = np.abs(a) > least
            pairs.append((a[use], b[use]))
        out.append(pairs)
    return out


def odometry_scales(folder, robot: int, window: float = 5.0, step: float = 0.5) -> tuple[float, float]:
    """(distance, turn) scale of a robot's Vicon motion against its commanded odometry: the
    least-squares ratio over `window`-second stretches."""
    (distance, turn), = _motion_windows(folder, robot, window, step, [0.0])
    return tuple(float(np.sum(a * b) / np.sum(a * a)) for a, b in (distance, turn))


def odometry_lead(folder, robot: int, window: float = 2.0, step: float = 0.05) -> float:
    """Seconds by which a robot's commanded odometry leads its Vicon motion: the lag (in steps of
    `step`, within a second) whose scaled commands fit the motion best over short stretches."""
    lags = np.arange(-1.0, 1.0 + step / 2, step)
    misfit = []
    for channels in _motion_windows(folder, robot, window, step, lags, least=0.1):
        misfit.append(sum(np.sum((b - a * np.sum(a * b) / np.sum(a * a)) ** 2) / np.sum(b * b) for a, b in channels))
    return round(float(lags[int(np.nanargmin(misfit))]), 6)
