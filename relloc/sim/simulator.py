"""A seeded simulator of two unicycles: a contract log with its truth.

The vehicles are integrated on a fine grid (1 kHz by default) from continuous speed and turn-rate
profiles, while the log carries those profiles sampled and held at the log rate plus noise, so a
filter meets honest model error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from relloc.geometry import relative_pose, wrap
from relloc.io.log import HEADING, ODOM, RANGE, Log, Truth
from relloc.workers import free_memory

KINDS = ("random", "circles")


@dataclass(frozen=True)
class SimConfig:
    kind: str = "random"  # "random": smooth random paths (paper fig. 4); "circles": hardware case (fig. 12)
    duration: float = 100.0  # [s]
    rate: float = 10.0  # odometry and range rate [Hz]
    separation: float = 100.0  # initial distance [m]
    speed: float = 5.0  # mean speed [m/s]
    speed_variation: float = 1.0  # amplitude of smooth speed changes [m/s]
    turn_rate: float = 0.05  # amplitude of the turns both vehicles share [rad/s]
    turn_rate_relative: float = 0.05  # amplitude of each vehicle's own turns [rad/s]
    heading_spread: float = math.radians(20.0)  # start headings north +- this (uniform) [rad]
    radius1: float = 0.6  # circles: vehicle 1's radius [m]
    radius2: float = 0.5  # circles: vehicle 2's radius [m]
    sigma_v: float = 0.1
    sigma_omega: float = 0.01
    sigma_rho: float = 1.0
    heading_sigma: float = math.radians(3.0) / math.sqrt(2.0)  # each vehicle's magnetometer noise [rad]
    headings: bool = True  # write heading rows
    outlier_share: float = 0.0  # share of ranges with a positive (non-line-of-sight) bias
    outlier_bias: float = 10.0  # mean of that bias, exponentially distributed [m]
    fine_rate: float = 1000.0  # integration rate [Hz]

    POSITIVE = ("duration", "rate", "fine_rate", "radius1", "radius2")  # above 0 (a circle of 0 m: a division by 0)

    def __post_init__(self):  # checked as made (a review's find: rate 0 simulated a log of NaN times)
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        for name in self.POSITIVE:
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)!r}")
        for name in ("separation", "sigma_v", "sigma_omega", "sigma_rho", "heading_sigma", "outlier_bias"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.outlier_share <= 1.0:
            raise ValueError(f"outlier_share must be in [0, 1], got {self.outlier_share!r}")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass(frozen=True)
class Simulation:
    log: Log
    truth: Truth
    t: np.ndarray  # sample times
    world: np.ndarray  # (T, 2, 3): [pn, pe, psi] of vehicle 1 and 2 at the sample times


def sines(amplitude: float, rng, n: int = 3):
    """A smooth random profile: `n` sines' wavenumbers, amplitudes and phases (periods 33-200 s)."""
    k = 2 * np.pi * rng.uniform(0.005, 0.03, n)
    a = amplitude * rng.uniform(0.3, 1.0, n) / 1.5
    p = rng.uniform(0, 2 * np.pi, n)
    return k, a, p


def random_profile(cfg: SimConfig, common, rng):
    """One vehicle on a smooth random path: v(t), omega(t) and the integral of omega; the turns
    `common` (sines()) are shared with the other vehicles, the rest are its own."""
    kv, av, pv = sines(cfg.speed_variation, rng)
    turns = [common, sines(cfg.turn_rate_relative, rng)]

    def v(t):
        return cfg.speed + np.sum(av * np.sin(kv * t[..., None] + pv), axis=-1)

    def w(t):
        return sum(np.sum(a * np.sin(k * t[..., None] + p), axis=-1) for k, a, p in turns)

    def w_int(t):
        return sum(np.sum(a / k * (np.cos(p) - np.cos(k * t[..., None] + p)), axis=-1) for k, a, p in turns)

    return v, w, w_int


def circle_profile(cfg: SimConfig, radius: float):
    """One vehicle on a circle of `radius` at the constant speed, anticlockwise seen with east right
    and north up."""
    w = -cfg.speed / radius
    return lambda t: np.full_like(t, cfg.speed), lambda t: np.full_like(t, w), lambda t: w * t


def _profiles(cfg: SimConfig, rng):
    """Per vehicle: functions v(t), omega(t) and the integral of omega, plus the start pose."""
    if cfg.kind == "circles":
        radii = (cfg.radius1, cfg.radius2)
        # both start at the top of their circles heading west; centres `separation` apart east-west
        starts = [(r, cfg.separation if i == 0 else 0.0, -math.pi / 2) for i, r in enumerate(radii)]
        return [circle_profile(cfg, r) for r in radii], starts
    common = sines(cfg.turn_rate, rng)
    out = [random_profile(cfg, common, rng) for _ in range(2)]
    starts = [(0.0, cfg.separation, rng.uniform(-1, 1) * cfg.heading_spread),
              (0.0, 0.0, rng.uniform(-1, 1) * cfg.heading_spread)]
    return out, starts


# a pair's peak memory (measured: 1000 s 106 MiB, 4000 s 314 MiB): both vehicles' fine profiles
# at once, and three log rows a sample built as Python floats
PAIR_BYTES = (2 * 32, 3 * 300)  # per fine step, per sample time


def sample_times(cfg: SimConfig, bytes_per: tuple[float, float] = PAIR_BYTES) -> tuple[np.ndarray, np.ndarray]:
    """The fine integration grid and the log's sample times; a ValueError naming what to change
    where the case, at `bytes_per` fine step and sample time, would not fit in the memory the
    machine has free (a review's find: duration 1e9 s ended in a traceback, 7 TiB asked for, and
    rate 1e6 Hz ran on unchecked)."""
    need = cfg.duration * (cfg.fine_rate * bytes_per[0] + cfg.rate * bytes_per[1])
    free = free_memory()
    if free is not None and need > free:
        raise ValueError(f"simulating {cfg.duration:g} s at {cfg.rate:g} Hz ({cfg.fine_rate:g} Hz integrated) "
                         f"needs about {need / 2**30:.1f} GiB, more than the {free / 2**30:.1f} GiB free: shorten "
                         "duration or lower rate or fine_rate")
    tf = np.linspace(0.0, cfg.duration, int(round(cfg.duration * cfg.fine_rate)) + 1)
    return tf, np.arange(int(round(cfg.duration * cfg.rate)) + 1) / cfg.rate


def integrate(profile, start, tf: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """A vehicle's world poses (T, 3) [pn, pe, psi] at times ts: the position by the trapezoid rule
    on the fine grid tf, the heading exact."""
    v, _, w_int = profile
    pn0, pe0, psi0 = start
    psi = psi0 + w_int(tf)
    speed = v(tf)
    dt = np.diff(tf)

    def trapezoid(rate):
        return np.concatenate([[0.0], np.cumsum(0.5 * dt * (rate[1:] + rate[:-1]))])

    pn = pn0 + trapezoid(speed * np.cos(psi))
    pe = pe0 + trapezoid(speed * np.sin(psi))
    return np.stack([np.interp(ts, tf, pn), np.interp(ts, tf, pe), psi0 + w_int(ts)], axis=-1)


def odometry(cfg: SimConfig, profiles, ts: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """Measured speeds and turn rates (T, vehicles): the profiles at ts plus white noise."""
    v_true = np.stack([p[0](ts) for p in profiles], axis=1)
    w_true = np.stack([p[1](ts) for p in profiles], axis=1)
    return v_true + rng.normal(0, cfg.sigma_v, v_true.shape), w_true + rng.normal(0, cfg.sigma_omega, w_true.shape)


def measure_ranges(cfg: SimConfig, rho: np.ndarray, rng) -> np.ndarray:
    """Measured ranges of true ranges `rho`: noise, a share of non-line-of-sight outliers (never the
    first, which seeds the MHEKF), and never negative."""
    r_meas = rho + rng.normal(0, cfg.sigma_rho, rho.shape)
    outlier = rng.random(rho.shape) < cfg.outlier_share
    outlier[:1] = False
    r_meas = r_meas + np.where(outlier, rng.exponential(cfg.outlier_bias, rho.shape), 0.0)
    return np.abs(r_meas)  # a radio never reports a negative distance


def check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown trajectory kind {kind!r} (one of {', '.join(KINDS)})")


def simulate(cfg: SimConfig = SimConfig(), seed: int = 0) -> Simulation:
    """A pair's case simulated with `seed`: its log (odometry, ranges, headings as the case says)
    and the truth (vehicle 1 in vehicle 2's frame); the same seed, the same Simulation."""
    if not isinstance(cfg, SimConfig):
        raise TypeError(f"simulate takes a SimConfig (a scenario's .sim; load_scenario), got {type(cfg).__name__}")
    check_kind(cfg.kind)
    rng = np.random.default_rng(seed)
    profiles, starts = _profiles(cfg, rng)
    tf, ts = sample_times(cfg)
    world = np.stack([integrate(p, s, tf, ts) for p, s in zip(profiles, starts)], axis=1)
    truth = relative_pose(world)
    rho = np.hypot(world[:, 0, 0] - world[:, 1, 0], world[:, 0, 1] - world[:, 1, 1])

    t, kind, veh, vv, ww, rr, pp = [], [], [], [], [], [], []

    def add(tt, k, vehicle, v=np.nan, w=np.nan, r=np.nan, p=np.nan):
        t.append(tt), kind.append(k), veh.append(vehicle), vv.append(v), ww.append(w), rr.append(r), pp.append(p)

    if cfg.headings:
        for vehicle in (1, 2):
            add(0.0, HEADING, vehicle, p=float(wrap(world[0, vehicle - 1, 2] + rng.normal(0, cfg.heading_sigma))))
    v_meas, w_meas = odometry(cfg, profiles, ts, rng)
    r_meas = measure_ranges(cfg, rho, rng)
    for k in range(len(ts)):
        for vehicle in (1, 2):
            add(ts[k], ODOM, vehicle, v=v_meas[k, vehicle - 1], w=w_meas[k, vehicle - 1])
        add(ts[k], RANGE, 0, r=r_meas[k])
    log = Log.from_rows(t, kind, veh, vv, ww, rr, pp)
    return Simulation(log, Truth(ts, truth), ts, world)
