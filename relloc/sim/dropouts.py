"""Dropouts as pure, seeded transformations Log -> Log, and the gaps they leave.

Each returns a new Log; the input is never changed. The first range is always kept (it seeds the
MHEKF); bursts never start before it.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, replace

import numpy as np

from relloc.io.log import ODOM, RANGE, Log

TARGETS = ("ranges", "odom1", "both")


def _first_range(log: Log) -> int:
    return int(np.argmax(log.kind == RANGE))


def lost(rows: np.ndarray, rate: float, seed, what: str = "range") -> np.ndarray:
    """Which of the `rows` (a mask) are lost: each but the first independently with probability
    `rate` (one draw per row of the mask, whether in it or not)."""
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"{what} loss rate must be in [0, 1), got {rate}")
    out = rows & (np.random.default_rng(seed).random(len(rows)) < rate)
    out[int(np.argmax(rows))] = False
    return out


def lose_ranges(log: Log, rate: float, seed) -> Log:
    """Each range but the first lost independently with probability `rate`."""
    return log.select(~lost(log.kind == RANGE, rate, seed))


def lose_odometry(log: Log, rate: float, seed, vehicle: int = 1) -> Log:
    """Each odometry message of `vehicle` but its first lost independently with probability `rate`."""
    return log.select(~lost((log.kind == ODOM) & (log.vehicle == vehicle), rate, seed, "odometry"))


def burst_spans(log: Log, count: int, length: float, seed) -> np.ndarray:
    """`count` non-overlapping spans (start, end) of `length` seconds after the first range."""
    t0, t1 = float(log.t[_first_range(log)]), float(log.t[-1])
    room = (t1 - t0) - count * length
    if count and room <= 0:
        raise ValueError(f"{count} burst{'s' * (count != 1)} of {length:g} s {'do' if count != 1 else 'does'} not fit "
                         f"in the {t1 - t0:.1f} s after the first range")
    rng = np.random.default_rng(seed)
    # spread the free time randomly between the bursts
    cuts = np.sort(rng.uniform(0.0, room, count))
    starts = t0 + 1e-9 + cuts + length * np.arange(count)
    return np.column_stack([starts, starts + length])


def lose_bursts(log: Log, spans: np.ndarray, what: str = "both") -> Log:
    """Remove the rows of `what` ("ranges", "odom1" or "both") whose time falls inside a span."""
    if what not in TARGETS:
        raise ValueError(f"unknown dropout target {what!r} (one of {', '.join(TARGETS)})")
    inside = np.zeros(len(log), bool)
    for start, end in np.asarray(spans, dtype=float).reshape(-1, 2):
        inside |= (log.t > start) & (log.t < end)
    hit = np.zeros(len(log), bool)
    if what in ("ranges", "both"):
        hit |= log.kind == RANGE
    if what in ("odom1", "both"):
        hit |= (log.kind == ODOM) & (log.vehicle == 1)
    return log.select(~(inside & hit))


def gaps(times: np.ndarray, factor: float = 3.0, min_seconds: float = 0.0) -> np.ndarray:
    """Spans (start, end) where messages at `times` stop for more than `factor` nominal periods
    and at least `min_seconds`."""
    times = np.unique(times)
    if len(times) < 3:
        return np.empty((0, 2))
    d = np.diff(times)
    long = (d > factor * np.median(d)) & (d >= min_seconds)
    return np.column_stack([times[:-1][long], times[1:][long]])


def delay(log, share: float, mean: float, seed: int, kinds=(RANGE, ODOM)):
    """A `share` of the rows of `kinds` (but the first range) of a Log or a FleetLog arrive late by
    an exponential delay of `mean` seconds; the measurement times stay, `arrival` records when each
    message came."""
    if not 0.0 <= share <= 1.0 or mean < 0:
        raise ValueError(f"late share must be in [0, 1] and mean delay >= 0, got {share}, {mean}")
    rng, n = np.random.default_rng(seed), len(log.t)
    late = np.isin(log.kind, kinds) & (rng.random(n) < share)
    late[_first_range(log)] = False
    return replace(log, arrival=log.arrival + np.where(late, rng.exponential(mean, n), 0.0))


BURST_LENGTH = 10.0  # a burst's length where none is given (relloc simulate --bursts, Dropouts) [s]
LATE_DELAY = 0.5  # a late message's mean delay where none is given (relloc simulate --late, Dropouts) [s]


@dataclass(frozen=True)
class Dropouts:
    """The dropouts of one run, each drawn from its own stream of the run's seed: `relloc simulate
    ... --seed S` and a sweep's run S apply them alike, so the two give the same log. The defaults
    are the command's (a review's find: Dropouts(late_share=0.2) made no message late, its delay 0);
    values are checked as it is made."""

    range_loss: float = 0.0  # share of ranges lost at random
    odom1_loss: float = 0.0  # share of vehicle 1's odometry messages lost at random
    burst_count: int = 0  # bursts of total loss
    burst_length: float = BURST_LENGTH  # each burst's length [s] (0: the bursts lose nothing)
    burst_target: str = "both"  # what a burst loses: ranges, odom1 or both
    late_share: float = 0.0  # share of ranges and odometry messages that arrive late
    late_delay: float = LATE_DELAY  # their mean delay [s], exponential

    def __post_init__(self):
        for name, low, high in (("range_loss", 0.0, 1.0), ("odom1_loss", 0.0, 1.0)):
            if not low <= getattr(self, name) < high:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)!r}")
        if not 0.0 <= self.late_share <= 1.0:
            raise ValueError(f"late_share must be in [0, 1], got {self.late_share!r}")
        if not (isinstance(self.burst_count, numbers.Integral) and self.burst_count >= 0):
            raise ValueError(f"burst_count must be a whole number >= 0, got {self.burst_count!r}")
        for name in ("burst_length", "late_delay"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.burst_target not in TARGETS:
            raise ValueError(f"burst_target must be one of {', '.join(TARGETS)}, got {self.burst_target!r}")

    def apply(self, log: Log, seed: int) -> Log:
        if self.range_loss:
            log = lose_ranges(log, self.range_loss, [seed, 1])
        if self.odom1_loss:
            log = lose_odometry(log, self.odom1_loss, [seed, 2], vehicle=1)
        if self.burst_count and self.burst_length:
            log = lose_bursts(log, burst_spans(log, self.burst_count, self.burst_length, [seed, 3]), self.burst_target)
        if self.late_share:
            log = delay(log, self.late_share, self.late_delay, [seed, 4])
        return log


PAPER_DROPOUTS = Dropouts(range_loss=0.5, burst_count=3, burst_length=10.0)  # the dropout case the docs quote
