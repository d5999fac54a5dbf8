"""Estimator settings: noise levels and MHEKF choices, defaulting to the paper's MHEKF case with
relloc's consistent filter (polar state, held odometry noise); the paper's scenario files name the
paper's own (coordinates = "cartesian", input_noise = "rate")."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields, replace

CHOICES = {"coordinates": ("cartesian", "polar"), "input_noise": ("rate", "held"),
           "range_kernel": ("none", "huber", "cauchy"), "late": ("use", "drop")}  # the settings that name an option


PAPER_FILTER = {"coordinates": "cartesian", "input_noise": "rate"}  # the paper's own EKF (the paper's scenario files)


RULES = ("chi", "likelihood")  # selection rules: the chi-count of small residuals, the range log-likelihood
RULE_ALIASES = {"nis": "likelihood"}  # the name it had before, still accepted


def rule_name(rule: str) -> str:
    """A selection rule's name, its old alias mapped; unknown names are an error."""
    rule = RULE_ALIASES.get(rule, rule)
    if rule not in RULES:
        raise ValueError(f"unknown selection rule {rule!r} (one of {', '.join(RULES)})")
    return rule


def check_choice(settings: "Settings", name: str) -> str:
    """The setting `name`'s value, or a ValueError naming it and its options."""
    value = getattr(settings, name)
    if value not in CHOICES[name]:
        raise ValueError(f"unknown {name} {value!r} (one of {', '.join(CHOICES[name])})")
    return value


MOST_VEHICLES = 255  # a fleet's most: the fleet graph's keys (relloc.smoother.marginals.fleet_layout)
SIGMA_FLOOR = 1e-6  # below this a sigma is no noise model the filter or the graph can use
# above this a sigma or a factor is a typo (a log's values are within 1e6, io.log.LIMITS), and its
# square, or the bank's, overflows (a fuzz's find: sigma_rho 1e155 ended in an OverflowError)
CEILING = 1e6
SIGMAS = ("sigma_rho", "sigma_v", "sigma_omega", "p0_sigma_xy", "p0_sigma_dpsi")
# slip above 0: it keeps the odometry factors' covariances full rank (a fuzz's find: 0 failed every solve)
POSITIVE = ("c", "diverge_nis", "range_kernel_k", "speed_scale", "turn_scale", "slip")
NONNEGATIVE = ("gap_accel", "gap_turn_accel", "candidate_spacing", "ambiguity_cost", "search_step")
COUNTS = ("nn", "coverage", "diverge_window", "n_psi_auto", "top_k", "n_eta", "n_psi")  # n_eta, n_psi may be None
MAX_N_ETA, MAX_N_PSI = 100_000, 3_600  # beyond these a bank does not fit in any machine's memory over a log
# counts' upper bounds, where a larger one is no setting but a typo: a bank or a filter step no machine runs
COUNT_MAX = {"n_eta": MAX_N_ETA, "n_psi": MAX_N_PSI, "n_psi_auto": MAX_N_PSI, "coverage": 1_000, "nn": 10_000,
             "top_k": 1_000}


def _check_value(name: str, value) -> str | None:
    """What a setting's value must be, where it is not that; None where it is fine."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if name in CHOICES and value not in CHOICES[name]:  # checked as made, not when first used (a review's find)
        return f"one of {', '.join(CHOICES[name])}"
    if name == "second_order" and not isinstance(value, bool):  # "no" switched it on
        return "True or False"
    if name in SIGMAS and not (number and SIGMA_FLOOR <= value <= CEILING):
        return f"a number in [{SIGMA_FLOOR:g}, {CEILING:g}]"
    if name in POSITIVE and not (number and 0 < value <= CEILING):
        return f"a number > 0 and <= {CEILING:g}"
    if name in NONNEGATIVE and not (number and 0 <= value <= CEILING):
        return f"a number in [0, {CEILING:g}]"
    if name == "alpha" and not (number and 0.0 <= value <= 1.0):
        return "in [0, 1]"
    if name == "restart_gap" and not (number and value > 0):  # inf: never restart
        return "a number > 0 (inf: never)"
    if name == "soften" and not (isinstance(value, (tuple, list)) and all(
            isinstance(f, (int, float)) and not isinstance(f, bool) and 1 <= f <= CEILING for f in value)):
        return f"a list of numbers in [1, {CEILING:g}]"
    if name in COUNTS and not (value is None and name in ("n_eta", "n_psi")) and not (
            isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= COUNT_MAX.get(name, math.inf)):
        return f"a whole number in [1, {COUNT_MAX[name]}]" if name in COUNT_MAX else "a whole number >= 1"
    return None


@dataclass(frozen=True)
class Settings:
    sigma_rho: float = 1.0  # range noise [m]
    sigma_v: float = 0.1  # speed noise of both vehicles [m/s]
    sigma_omega: float = 0.01  # turn-rate noise of both vehicles [rad/s]
    p0_sigma_xy: float = 10.0  # each hypothesis's initial position sigma [m]
    p0_sigma_dpsi: float = math.radians(3.0)  # initial relative-heading sigma [rad]
    alpha: float = 0.7  # share of the prior heading kept by the partial update (0: plain EKF)
    c: float = 3.0  # chi-count threshold, in sigma_rho
    n_eta: int | None = None  # bearing hypotheses; None: sized by the overlap rule
    n_psi: int | None = None  # heading hypotheses; None: 1 with heading rows, else n_psi_auto
    nn: int = 10  # Euler sub-steps per range period
    coverage: int = 3  # overlap rule: guesses whose 3-sigma ellipse covers each point of the circle
    diverge_nis: float = 50.0  # a hypothesis whose recent mean NIS exceeds this is frozen as diverged
    diverge_window: int = 100  # ranges in that mean (exponentially weighted)
    second_order: bool = False  # add the range's second-order terms (not in the paper; the Cartesian state only: the polar one's range is linear)
    input_noise: str = "held"  # the filter's odometry noise: each message's draw held for its period (as the simulator and the smoother take it), or the paper's "rate" (Q = B Qu B^T per second)
    coordinates: str = "polar"  # the filter's state: [range, bearing, dpsi], or the paper's "cartesian" [px, py, dpsi]
    n_psi_auto: int = 12  # heading hypotheses when the log has no heading rows and n_psi is None
    gap_accel: float = 0.5  # growth of a stale speed's sigma per second of odometry dropout [m/s^2]
    gap_turn_accel: float = 0.1  # the same for the turn rate [rad/s^2]
    range_kernel: str = "none"  # robust kernel on the smoother's range factors: none, huber or cauchy
    range_kernel_k: float = 1.345  # the kernel's width, in sigma_rho
    late: str = "use"  # the filter's late messages: "use" when they arrive, or "drop"
    top_k: int = 3  # hypotheses the smoother optimises to choose among
    candidate_spacing: float = 2.5  # the last of them starts this many P0 sigmas from the others
    restart_gap: float = 30.0  # ranges this far apart [s]: the smoother re-places vehicle 1 on each side from the other (inf: never)
    ambiguity_cost: float = 3.0  # graph-cost margin under which two different answers are ambiguous
    slip: float = 0.1  # lateral slip noise of the odometry factors, as a share of sigma_v
    speed_scale: float = 1.0  # multiplies both vehicles' odometry speeds (a calibration of commanded or wheel odometry)
    turn_scale: float = 1.0  # multiplies both vehicles' odometry turn rates
    search_step: float = 1.0  # the grid of a fleet's search and of the restarts' moves [s]: the frame's odometry times this far apart, and every range's, or a dense fleet's at one time a step (0: the log's grid)
    soften: tuple[float, ...] = (2.0, 10.0)  # a fleet's optimum solved again from itself with the ranges' sigma each of these times wider, then as it is, the least cost kept where it falls (empty: not)

    def __post_init__(self):
        if isinstance(self.soften, list):  # frozen and hashable: a tuple
            object.__setattr__(self, "soften", tuple(self.soften))
        for name, value in self.__dict__.items():
            problem = _check_value(name, value)
            if problem:
                shown = list(value) if isinstance(value, tuple) else value  # as a settings file has it
                raise ValueError(f"{name} must be {problem}, got {shown!r}")

    def replace(self, **changes) -> "Settings":
        return replace(self, **changes)

    def derived(self, **changes) -> "Settings":
        """A copy with values the work derives from these, not held to the bounds a given value
        keeps (a review's find: sigma_rho 1e6, softened tenfold for a fleet's solve, failed)."""
        out = copy.copy(self)
        for name, value in changes.items():
            if name not in self.__dict__:
                raise TypeError(f"Settings has no field {name!r}")
            object.__setattr__(out, name, value)
        return out

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


P0_SHARE = 0.1  # each guess's position sigma as a share of the first range: the paper's 10 m at 100 m


def for_log(first_range: float, scatter: tuple[float, float] = (math.nan, math.nan)) -> Settings:
    """The settings of a log given none, from its first range and its odometry's scatter
    (relloc.io.log's first_range and odometry_scatter): the paper's, each guess's position sigma
    P0_SHARE of the first range (the overlap rule then spaces 32 guesses around its circle at any
    scale; the paper's 10 m at 100 m is 36), a Huber kernel on the ranges (real ranges have
    outliers), and each odometry sigma the larger of the paper's and the scatter's: the scatter
    shows part of the readings' error, not all of it (MR.CLAM's commanded speeds scatter
    0.006-0.012 m/s and are off by 0.05 m/s a message against Vicon: the scatter alone was worse
    there; its turn rates scatter 0.04-0.06 rad/s, where the paper's 0.01 rad/s is ten times tighter
    than Vicon's 0.1). sigma_rho the paper's (--auto-noise estimates it: relloc.smoother.noise)."""
    scale = first_range if math.isfinite(first_range) and first_range > 0 else 1.0
    paper = Settings()
    speed, turn = (x if math.isfinite(x) else 0.0 for x in scatter)
    return Settings(p0_sigma_xy=max(P0_SHARE * scale, SIGMA_FLOOR), range_kernel="huber",
                    sigma_v=max(paper.sigma_v, speed), sigma_omega=max(paper.sigma_omega, turn))
