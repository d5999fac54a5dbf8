"""A seeded fleet of N unicycles: a fleet log (docs/formats.md, "Fleets") with its world truth.

Each vehicle moves as relloc.sim.simulator moves one (its profiles, integration and odometry noise);
the fleet adds where they start (a grid), and which pairs range when: within a communication
radius, while the link is in line of sight (seen and unseen spells, a two-state Markov process per
link), less a share of each link's ranges lost at random.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from relloc.geometry import wrap
from relloc.io.fleet import FleetLog
from relloc.io.log import HEADING, ODOM, RANGE
from relloc.settings import MOST_VEHICLES
from relloc.sim.dropouts import Dropouts, delay, lost
from relloc.sim.simulator import (
    SimConfig,
    check_kind,
    circle_profile,
    integrate,
    measure_ranges,
    odometry,
    random_profile,
    sample_times,
    sines,
)


@dataclass(frozen=True)
class FleetConfig:
    """A fleet's case. `motion` is each vehicle's (kind, speeds, turns, duration, odometry rate,
    noise, headings, outliers), as for a pair; its `separation` is not used: the fleet starts on a
    grid, vehicle 1 at the origin, rows of `columns` vehicles `spacing` apart east, rows `spacing` apart
    south, all heading north (+- heading_spread). Circles: odd ids on radius1, even on radius2."""

    motion: SimConfig = field(default_factory=SimConfig)
    n_vehicles: int = 4  # ids "1".."N"
    spacing: float = 100.0  # start grid pitch [m]
    columns: int | None = None  # vehicles per grid row (None: ceil(sqrt(n_vehicles)))
    radius: float = math.inf  # communication radius [m]: no range beyond it
    range_rate: float | None = None  # each link's range rate [Hz] (None: the odometry rate, which it must divide)
    seen_mean: float = 30.0  # mean line-of-sight spell of a link [s]
    unseen_mean: float = 0.0  # mean blocked spell of a link [s] (0: always in sight)
    loss: float = 0.0  # share of each link's ranges lost at random (never its first)

    def __post_init__(self):  # each bound its own message, with the value (a review's: they were lumped)
        if not (isinstance(self.n_vehicles, numbers.Integral) and 2 <= self.n_vehicles <= MOST_VEHICLES):
            raise ValueError(f"n_vehicles must be a whole number in [2, {MOST_VEHICLES}], got {self.n_vehicles}")
        if self.columns is not None and not (isinstance(self.columns, numbers.Integral) and self.columns >= 1):
            raise ValueError(f"columns must be a whole number >= 1, got {self.columns}")
        for name in ("spacing", "radius", "seen_mean") + (("range_rate",) if self.range_rate is not None else ()):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.unseen_mean >= 0:
            raise ValueError(f"unseen_mean must be >= 0, got {self.unseen_mean}")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")
        if self.range_rate is not None:
            step = self.motion.rate / self.range_rate
            if not (step >= 1 and abs(step - round(step)) < 1e-9 * step):
                raise ValueError(f"range_rate {self.range_rate:g} Hz must divide the odometry rate "
                                 f"{self.motion.rate:g} Hz")

    @property
    def range_step(self) -> int:
        """Odometry samples between two ranges of a link."""
        return 1 if self.range_rate is None else round(self.motion.rate / self.range_rate)


@dataclass(frozen=True)
class FleetSimulation:
    log: FleetLog
    truth: dict[str, np.ndarray]  # id -> (T, 4) t, x, y, psi: world poses (x north, y east), write_world_truth's form
    windows: dict[tuple[str, str], np.ndarray]  # (a, b) -> the link's line-of-sight spans (start, end) [s]


def links(n: int) -> list[tuple[int, int]]:
    """Every pair of n vehicles' indices (a < b), in the order of their streams of a seed."""
    return [(a, b) for a in range(n) for b in range(a + 1, n)]


def _starts(cfg: FleetConfig, rng):
    """Each vehicle's profiles and start pose (pn, pe, psi)."""
    m, n = cfg.motion, cfg.n_vehicles
    columns = cfg.columns or math.ceil(math.sqrt(n))
    grid = [(-(i // columns) * cfg.spacing, (i % columns) * cfg.spacing) for i in range(n)]
    if m.kind == "circles":  # at the top of each circle heading west, as the pair's
        radii = [m.radius1 if i % 2 == 0 else m.radius2 for i in range(n)]
        return [circle_profile(m, r) for r in radii], [(pn + r, pe, -math.pi / 2) for (pn, pe), r in zip(grid, radii)]
    common = sines(m.turn_rate, rng)
    profiles = [random_profile(m, common, rng) for _ in range(n)]
    return profiles, [(pn, pe, rng.uniform(-1, 1) * m.heading_spread) for pn, pe in grid]


def link_windows(duration: float, seen_mean: float, unseen_mean: float, rng) -> np.ndarray:
    """A link's line-of-sight spans (start, end) in [0, duration]: spells seen and unseen in turn,
    exponential with those means, begun in the stationary state (seen with seen / (seen + unseen))."""
    if unseen_mean == 0:
        return np.array([[0.0, duration]])
    seen = rng.random() < seen_mean / (seen_mean + unseen_mean)
    t, spans = 0.0, []
    while t < duration:
        length = rng.exponential(seen_mean if seen else unseen_mean)
        if seen:
            spans.append((t, min(t + length, duration)))
        t, seen = t + length, not seen
    return np.array(spans).reshape(-1, 2)


def inside(t: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """Which times fall in one of the sorted, disjoint spans (none where there are none: a link
    never in sight over a short run)."""
    if not len(spans):
        return np.zeros(np.shape(t), bool)
    i = np.searchsorted(spans[:, 0], t, side="right") - 1
    return (i >= 0) & (t <= spans[np.maximum(i, 0), 1])


def lose_link_ranges(log: FleetLog, rate: float, seed) -> FleetLog:
    """Each link's ranges but its first lost independently with probability `rate`, each link from
    its own stream of `seed` (a list of ints)."""
    if not rate:
        return log
    r = log.kind == RANGE
    lo, hi = np.minimum(log.vehicle, log.peer), np.maximum(log.vehicle, log.peer)
    gone = np.zeros(len(log.t), bool)
    for i, (a, b) in enumerate(links(len(log.vehicles))):
        gone |= lost(r & (lo == a) & (hi == b), rate, [*seed, i])
    return log.select(~gone)


def apply_dropouts(drops: Dropouts, log: FleetLog, seed: int) -> FleetLog:
    """A run's dropouts on a fleet log, from the streams Dropouts.apply draws them from: ranges lost
    per link, late messages; vehicle 1's odometry loss and bursts are a pair log's and refused."""
    if drops.odom1_loss or drops.burst_count:
        raise ValueError("--odom1-loss and --bursts are a pair's dropouts: a fleet's links come and go by its "
                         "[fleet] windows (seen_mean, unseen_mean) and loss")
    log = lose_link_ranges(log, drops.range_loss, [seed, 1])
    return delay(log, drops.late_share, drops.late_delay, [seed, 4]) if drops.late_share else log


def simulate_fleet(cfg: FleetConfig = FleetConfig(), seed: int = 0) -> FleetSimulation:
    """The fleet's log, world truth and link windows; each part drawn from its own stream of `seed`."""
    m = cfg.motion
    check_kind(m.kind)
    ids = tuple(str(i + 1) for i in range(cfg.n_vehicles))
    profiles, starts = _starts(cfg, np.random.default_rng([seed, 0]))
    # one vehicle's fine profile at a time, rows built as arrays: measured 80-90 kB a simulated second
    # at 10 Hz for 4-16 vehicles (a review's), against 106 kB estimated for four
    rows = cfg.n_vehicles + len(links(cfg.n_vehicles)) / cfg.range_step  # odometry, the links' turns
    tf, ts = sample_times(m, (96, rows * 200))
    world = np.stack([integrate(p, s, tf, ts) for p, s in zip(profiles, starts)], axis=1)  # (T, N, 3)
    noise = np.random.default_rng([seed, 1])
    parts = []  # (t, kind, vehicle, peer, v, omega, range, psi) column blocks, in the order rows tie at one t

    def block(t, kind, vehicle, peer=-1, v=np.nan, w=np.nan, r=np.nan, p=np.nan):
        parts.append(np.broadcast_arrays(t, kind, vehicle, peer, v, w, r, p))

    n = cfg.n_vehicles
    if m.headings:
        block(0.0, HEADING, np.arange(n), p=wrap(world[0, :, 2] + noise.normal(0, m.heading_sigma, n)))
    v_meas, w_meas = odometry(m, profiles, ts, noise)
    block(ts[:, None], ODOM, np.arange(n)[None, :], v=v_meas, w=w_meas)
    windows = {}
    step = cfg.range_step
    for i, (a, b) in enumerate(links(n)):
        k = np.arange(i % step, len(ts), step)  # the links take turns within a range period
        spans = link_windows(m.duration, cfg.seen_mean, cfg.unseen_mean, np.random.default_rng([seed, 2, i]))
        windows[ids[a], ids[b]] = spans
        rho = np.hypot(world[k, a, 0] - world[k, b, 0], world[k, a, 1] - world[k, b, 1])
        on = (rho <= cfg.radius) & inside(ts[k], spans)
        ends = np.where(np.arange(len(k)) % 2 == 0, a, b)[on]  # the two ends take turns to start a range
        block(ts[k][on], RANGE, ends, a + b - ends, r=measure_ranges(m, rho[on], np.random.default_rng([seed, 3, i])))
    t, kind, vehicle, peer, v, w, r, p = (np.concatenate([np.ravel(c[j]) for c in parts]) for j in range(8))
    log = FleetLog.from_rows(ids, t, kind, [ids[i] for i in vehicle], [ids[i] for i in peer], v, w, r, p)
    truth = {ids[i]: np.column_stack([ts, world[:, i, 0], world[:, i, 1], wrap(world[:, i, 2])]) for i in range(n)}
    return FleetSimulation(lose_link_ranges(log, cfg.loss, [seed, 4]), truth, windows)
