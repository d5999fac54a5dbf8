"""The factor-graph smoother (GTSAM): the vehicles' trajectories, seeded by an MHEKF hypothesis.

Pose2 variables for vehicle 2 (X) and vehicle 1 (Y) in vehicle 2's initial frame, at every time a
vehicle-2 odometry message or a range arrives (so each range sits on its own variables); each
vehicle's odometry integrated between neighbouring times into a BetweenFactorPose2 with the
propagated covariance; a RangeFactorPose2 per range; the relative-heading prior from the heading
rows; a gauge prior on vehicle 2's first pose. The frame is (north, east, heading): the algebra
of Pose2 is the same, and X^-1 Y is exactly the contract's [px, py, dpsi]. A fleet's graph is the
same chain with every vehicle's pose at each step (Chain; smoother.fleet).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Y

from relloc import odometry
from relloc.geometry import compose, interp_pose, relative_pose
from relloc.io.log import ODOM, RANGE, Log, check_log
from relloc.settings import Settings, check_choice
from relloc.smoother.marginals import PAIR, Layout

GAUGE_SIGMA = 0.01  # vehicle 2's first pose; the relative poses do not depend on it
# [s] the grid the noise and calibration estimates solve on: the frame's odometry times this far
# apart and every range's (Chain's grid_step; each step's odometry integrated between them as on
# the full grid). On MR.CLAM's ten pairs with no settings sigma_rho came within 4 % of the full
# grid's (within 13 % a second apart), the calibration to the same decisions and within 0.2 sigma
ESTIMATE_STEP = 0.5


def relative_jacobian(rel: np.ndarray) -> np.ndarray:
    """d[px, py, dpsi] / d[local X perturbation, local Y perturbation] at relative poses (K, 3): (K, 3, 6)."""
    px, py, dpsi = rel[:, 0], rel[:, 1], rel[:, 2]
    c, s = np.cos(dpsi), np.sin(dpsi)
    J = np.zeros((len(rel), 3, 6))
    J[:, 0, 0] = J[:, 1, 1] = J[:, 2, 2] = -1.0
    J[:, 0, 2], J[:, 1, 2] = py, -px
    J[:, 0, 3], J[:, 0, 4], J[:, 1, 3], J[:, 1, 4] = c, -s, s, c
    J[:, 2, 5] = 1.0
    return J


KERNELS = {"huber": gtsam.noiseModel.mEstimator.Huber, "cauchy": gtsam.noiseModel.mEstimator.Cauchy}


def _graph_of(steps) -> gtsam.NonlinearFactorGraph:
    """Every step's factors in one graph, in step order."""
    graph = gtsam.NonlinearFactorGraph()
    for factors in steps:
        for f in factors:
            graph.add(f)
    return graph


def range_noise_model(settings: Settings):
    """sigma_rho, optionally behind a Huber or Cauchy kernel (outliers: non-line-of-sight ranges)."""
    base = gtsam.noiseModel.Isotropic.Sigma(1, settings.sigma_rho)
    if check_choice(settings, "range_kernel") == "none":
        return base
    return gtsam.noiseModel.Robust.Create(KERNELS[settings.range_kernel].Create(settings.range_kernel_k), base)


def _odometry_factors(log, vehicle, grid, settings, key, offset=0.0):
    """Between factors of one vehicle, and its dead reckoning from the origin."""
    deltas, covs = odometry.integrate(log, vehicle, grid, settings, offset)
    dt = np.diff(grid)
    period = odometry.messages(log, vehicle)[3]
    covs = covs.copy()
    # lateral slip, keeping each covariance full rank: a rate of (slip sigma_v)^2 T per second (T
    # the message period), as the held noise, so the grid's steps do not change its sum
    covs[:, 1, 1] += (settings.slip * settings.sigma_v) ** 2 * dt * (period if math.isfinite(period) else dt)
    factors = [gtsam.BetweenFactorPose2(key(k), key(k + 1), gtsam.Pose2(*deltas[k]),
                                        gtsam.noiseModel.Gaussian.Covariance(covs[k]))
               for k in range(len(deltas))]
    return factors, odometry.dead_reckoning(deltas)


def first_per_bin(t: np.ndarray, step: float) -> np.ndarray:
    """Indices of the sorted times t that are the first in each `step` seconds from t[0]."""
    return np.unique(np.floor((t - t[0]) / step), return_index=True)[1] if len(t) else np.arange(0)


EACH = ("speed_scale", "turn_scale", "turn_bias")  # a calibration's parameters of each member, in member order
SHARED = ("range_bias", "time_offset")  # and then the log's: [m], and the odometry's clock behind the ranges' [s]


def nominal(m: int) -> np.ndarray:
    """The calibration that changes nothing, for m members (EACH per member, then SHARED)."""
    return np.array([1.0, 1.0, 0.0] * m + [0.0, 0.0])


def calibrated(log, members, theta):
    """The log with a calibration (nominal's layout) applied: each member's speeds and turn rates
    scaled, its turn rates offset by the bias, the ranges less the range bias (the time offset is
    applied as the odometry is integrated)."""
    v, omega, rng = log.v.copy(), log.omega.copy(), log.range - theta[-2]
    for j, code in enumerate(members):
        rows = (log.kind == ODOM) & (log.vehicle == code)
        v[rows] *= theta[3 * j]
        omega[rows] = omega[rows] * theta[3 * j + 1] + theta[3 * j + 2]
    return replace(log, v=v, omega=omega, range=np.where(log.kind == RANGE, rng, log.range))


class Chain:
    """The graph of m vehicles' trajectories on one time grid, without initial values: every
    member's odometry, the ranges between members, a gauge on member 0's first pose. The grid is
    member 0's odometry times and every range's, so each range sits on its own variables; the
    graph is a chain in time (smoother.marginals). Shared by the pair's Problem and the fleet's."""

    def __init__(self, log, settings: Settings, layout: Layout, members, ends, extra=(), names=None,
                 calibration=None, grid_step: float = 0.0):
        """`log`: a Log or a FleetLog (its odometry calibrated here); `members`: the log's vehicle
        codes in layout order, member 0 (the frame) first; `ends`: (members of) each range row's two
        ends, in row order; `extra`: a function of the chain giving (step, factor) pairs to add,
        such as priors at the first range; `names`: the members' vehicle ids (default: their codes);
        `calibration`: parameters (nominal's layout) applied on top of the settings' scales;
        `grid_step` [s]: member 0's odometry times on the grid thinned to the first of each step
        (the others' odometry is integrated between the grid's times whatever they are)."""
        start = time.perf_counter()
        log = odometry.calibrated(log, settings)
        self.calibration = nominal(len(members)) if calibration is None else np.asarray(calibration, float)
        if not np.array_equal(self.calibration, nominal(len(members))):  # nominal: the log as it is
            log = calibrated(log, members, self.calibration)
        self.log, self.settings, self.layout, self.members = log, settings, layout, tuple(members)
        self.names = tuple(names) if names is not None else tuple(str(c) for c in self.members)
        rows = np.flatnonzero(log.kind == RANGE)
        self.range_t, self.range_r = log.t[rows], log.range[rows]
        self.range_ends = np.asarray(ends, np.int64).reshape(len(rows), 2)
        frame_t = np.unique(log.t[(log.kind == ODOM) & (log.vehicle == self.members[0])])
        nodes = frame_t if not grid_step else frame_t[first_per_bin(frame_t, grid_step)]
        self.grid = grid = np.union1d(nodes, log.t[rows])
        self.index = {t: k for k, t in enumerate(grid)}
        self.range_k = np.array([self.index[t] for t in self.range_t], np.int64)  # each range's step
        # factors by the grid step at which they become available (for the incremental mode)
        self.steps = [[] for _ in grid]
        self.masks = [[] for _ in grid]  # beside each step's factors, the members it joins (bit j: member j)
        self.steps[0].append(gtsam.PriorFactorPose2(self.key(0, 0), gtsam.Pose2(),
                                                    gtsam.noiseModel.Isotropic.Sigma(3, GAUGE_SIGMA)))
        self.masks[0].append(1)
        built = [_odometry_factors(log, code, grid, settings, lambda k, j=j: self.key(j, k), self.calibration[-1])
                 for j, code in enumerate(self.members)]
        self.dead_reckoning = [d for _, d in built]
        for k, step in enumerate(zip(*(f for f, _ in built)), start=1):
            self.steps[k] += step
            self.masks[k] += [1 << j for j in range(len(step))]
        self.odometry_factors = [f for factors, _ in built for f in factors]
        self.range_factors = self._range_factors(settings)
        for (a, b), k, factor in zip(self.range_ends, self.range_k, self.range_factors):
            self.steps[k].append(factor)
            self.masks[k].append((1 << int(a)) | (1 << int(b)))
        self.k1 = int(self.range_k[-1])  # the last range's step
        self.extra_ranks = []  # each extra factor's (members' mask, rank): its share of the dof
        for k, factor in extra(self) if callable(extra) else extra:
            mask = int(np.bitwise_or.reduce(1 << self.layout.decode(factor.keys(), len(grid))[1]))
            self.extra_ranks.append((mask, int(np.count_nonzero(np.isfinite(factor.noiseModel().sigmas())))))
            self.steps[k].append(factor)
            self.masks[k].append(mask)
        self.graph = _graph_of(self.steps)
        self.dof = self.dof_of(range(layout.m))
        self.out_index = np.array([self.index[t] for t in nodes])
        self._ordering = None
        self._whole = None
        self.build_seconds = time.perf_counter() - start

    def dof_of(self, members) -> int:
        """The residual degrees of freedom of the graph of these members alone (all: the optimum's):
        odometry and a gauge fix every pose but each other member's relative pose (3 each), which
        their ranges and priors then overdetermine."""
        members = sorted(set(members))
        among = np.isin(self.range_ends, members).all(axis=1)
        return int(np.count_nonzero(among)) + self.prior_rank(sum(1 << j for j in members)) - 3 * (len(members) - 1)

    def prior_rank(self, mask: int) -> int:
        """The rank of the extra factors on members of `mask` alone."""
        return sum(rank for m, rank in self.extra_ranks if not m & ~mask)

    def _range_factors(self, settings: Settings) -> list:
        """A RangeFactorPose2 per range, in row order, with the settings' range noise."""
        noise = range_noise_model(settings)
        return [gtsam.RangeFactorPose2(self.key(a, k), self.key(b, k), float(r), noise)
                for (a, b), k, r in zip(self.range_ends, self.range_k, self.range_r)]

    def key(self, member: int, k: int) -> int:
        return self.layout.key(member, k)

    @property
    def ordering(self) -> gtsam.Ordering:
        """Elimination in time order, every member's pose at step k before step k + 1: the graph is
        a chain, so each step's poses are eliminated with no fill beyond the next step's."""
        if self._ordering is None:
            self._ordering = gtsam.Ordering()
            for k in range(len(self.grid)):
                for j in range(self.layout.m):
                    self._ordering.push_back(self.key(j, k))
        return self._ordering

    @property
    def core(self) -> tuple:
        """(graph, ordering) up to the last range (Part)."""
        return self.whole.core

    def core_values(self, values) -> gtsam.Values:
        return self.whole.core_values(values)

    def completed(self, core) -> gtsam.Values:
        return self.whole.completed(core)

    @property
    def whole(self) -> "Part":
        if self._whole is None:
            self._whole = Part(self, range(self.layout.m))
        return self._whole

    def dead_reckoned(self, member: int, values=None, hold=gtsam.Pose2()) -> gtsam.Values:
        """`values` (or new ones) with the member's dead reckoning started from `hold`."""
        out = gtsam.Values() if values is None else gtsam.Values(values)
        for k, pose in enumerate(self.dead_reckoning[member]):
            out.insert(self.key(member, k), hold.compose(gtsam.Pose2(*pose)))
        return out

    def placement(self, anchor_poses: np.ndarray, t_rel, x_rel) -> np.ndarray:
        """(n, 3): a member's poses placed from a relative trajectory (t_rel, x_rel: its pose in an
        anchor's frame, interpolated, held at the ends) on the anchor's poses (n, 3) at every step."""
        return compose(anchor_poses, interp_pose(self.grid, t_rel, x_rel))

    def member_poses(self, values, members) -> dict:
        """{member: (n, 3) its pose at every grid step in `values`} for each of `members`."""
        keys = np.sort(np.fromiter(gtsam.utilities.allPose2s(values).keys(), np.uint64))
        steps, who = self.layout.decode(keys, len(self.grid))
        poses = gtsam.utilities.extractPose2(values)  # in key order
        out = {}
        for member in members:
            rows = np.flatnonzero(who == member)
            if len(rows) != len(self.grid) or np.any(steps[rows] != np.arange(len(self.grid))):
                raise ValueError("the values do not hold the member's pose at every grid step")
            out[member] = poses[rows]
        return out

    def placed(self, values, member: int, anchor: int, t_rel, x_rel) -> gtsam.Values:
        """`values` with `member` placed from a relative trajectory (placement) on the anchor's
        poses in `values`."""
        out = gtsam.Values(values)
        for k, pose in enumerate(self.placement(self.member_poses(values, [anchor])[anchor], t_rel, x_rel)):
            if out.exists(self.key(member, k)):
                out.update(self.key(member, k), gtsam.Pose2(*pose))
            else:
                out.insert(self.key(member, k), gtsam.Pose2(*pose))
        return out

    def carried(self, source: "Chain", values) -> gtsam.Values:
        """`values` of another chain of the same members, on a grid that is part of this one's or
        holds it, carried to this one's grid: each member at each step by its dead reckoning from
        its pose at the last of the other grid's steps at or before it."""
        before = np.searchsorted(source.grid, self.grid, side="right") - 1
        here = np.searchsorted(self.grid, source.grid[np.maximum(before, 0)])  # that step on this grid
        if np.any(before < 0) or np.any(self.grid[np.minimum(here, len(self.grid) - 1)] != source.grid[before]):
            raise ValueError("neither grid is part of the other")
        m = self.layout.m
        poses = gtsam.utilities.extractPose2(values).reshape(m, len(source.grid), 3)  # key order: member, step
        out = gtsam.Values()
        for j in range(m):
            dead_reckoning = self.dead_reckoning[j]
            moved = relative_pose(np.stack([dead_reckoning, dead_reckoning[here]], axis=-2))
            for k, pose in enumerate(compose(poses[j, before], moved)):
                out.insert(self.key(j, k), gtsam.Pose2(*pose))
        return out

    def softened(self, factor: float) -> "Chain":
        """The same graph with the ranges' sigma `factor` times sigma_rho (a fleet's softer solves,
        fleet.softened_again), sharing every other factor; itself where `factor` is 1."""
        if factor == 1.0:
            return self
        out = copy.copy(self)
        out.settings = self.settings.derived(sigma_rho=self.settings.sigma_rho * factor)
        out.range_factors = self._range_factors(out.settings)
        swap = {id(old): new for old, new in zip(self.range_factors, out.range_factors)}
        out.steps = [[swap.get(id(f), f) for f in factors] for factors in self.steps]
        out.graph = _graph_of(out.steps)
        out._whole = None
        return out

    def thins(self, step: float, range_t=None) -> bool:
        """Whether the grid of `step` (grid_step) would hold at most half this one's times: the
        ranges (or those at the times `range_t`) sparser than the frame's odometry, known before
        it is built."""
        frame_t = self.grid[self.out_index]
        ranges = self.range_t if range_t is None else range_t
        return 2 * len(np.union1d(frame_t[first_per_bin(frame_t, step)], ranges)) <= len(self.grid)

    def range_gaps(self, member: int | None = None) -> list[tuple[int, int]]:
        """Grid steps (last range before, first range after) of the gaps between the ranges (of
        `member`, or all) longer than settings.restart_gap, latest first."""
        mine = np.ones(len(self.range_t), bool) if member is None else np.any(self.range_ends == member, axis=1)
        t = np.unique(self.range_t[mine])
        return [(self.index[t[g]], self.index[t[g + 1]])
                for g in np.flatnonzero(np.diff(t) > self.settings.restart_gap)[::-1]]

    def replaced(self, values, anchor: int, moved, member: int = 1) -> gtsam.Values:
        """`values` with `member` (the pair's vehicle 1 by default) at the grid steps `moved` placed
        by its dead reckoning, held to its pose at step `anchor`."""
        out = gtsam.Values(values)
        dead_reckoning = self.dead_reckoning[member]
        hold = values.atPose2(self.key(member, anchor)).compose(gtsam.Pose2(*dead_reckoning[anchor]).inverse())
        for k in moved:
            out.update(self.key(member, k), hold.compose(gtsam.Pose2(*dead_reckoning[k])))
        return out

    def estimate(self, values) -> np.ndarray:
        """What a result holds of an optimum: for the pair, vehicle 1's relative poses."""
        return self.relative_poses(values)

    def poses(self, values, member: int | None = None) -> np.ndarray:
        """The member's poses (K, 3) at the output times in the graph's frame (member 0's initial
        pose), or every member's (m, K, 3)."""
        poses = gtsam.utilities.extractPose2(values)  # in key order: member by member, each by step
        n, m = len(self.grid), self.layout.m
        if poses.shape != (m * n, 3):
            raise ValueError("the values are not one pose per member and grid step")
        poses = poses.reshape(m, n, 3)[:, self.out_index]
        return poses if member is None else poses[member]

    def relative_poses(self, values, member: int = 1) -> np.ndarray:
        """The member's pose in member 0's frame at the output times (K, 3) (the pair: X^-1 Y,
        vehicle 1's pose in vehicle 2's frame)."""
        poses = self.poses(values)
        return relative_pose(np.stack([poses[member], poses[0]], axis=-2))


class Part:
    """Some members' share of a chain's graph, up to the last range among them: what optimise()
    solves (a fleet's search grows its graph a vehicle at a time). The gauge is on member `root`'s
    first pose (the chain's own for member 0), which the values must hold at the origin.

    After the last range only odometry holds these vehicles, so their optimum there is dead
    reckoning from the last range's poses (completed): the same optimum, at no cost. Optimising
    those steps too is not only slower per iteration: a move along the bearing the few ranges
    leave loose swings the whole blind chain, a lever of kilometres; LM's full steps then fail and
    it crawls at a larger lambda (an hour at 50 Hz, 5 s of it ranged: 26 to 63 iterations and
    600 s, against 5 iterations without the tail)."""

    def __init__(self, chain: Chain, members, root: int = 0, gauge=None, swap=None):
        """`gauge`: the root's first pose the gauge holds (default the origin; the chain's own gauge
        on member 0 where root is 0); `swap`: {id(factor): the factor to use in its place}."""
        self.chain, self.members, self.root = chain, tuple(sorted(members)), root
        self.swap = swap or {}
        self.gauge = gtsam.Pose2() if gauge is None else gauge
        if root not in self.members:
            raise ValueError("the gauge's member is not in the part")
        inside = np.zeros(chain.layout.m, bool)
        inside[list(self.members)] = True
        among = inside[chain.range_ends].all(axis=1)
        if not among.any():
            raise ValueError("no range between these vehicles")
        self.k1 = int(chain.range_k[among][-1])
        self.everything = (len(self.members) == chain.layout.m and self.k1 == len(chain.grid) - 1 and root == 0
                           and not self.swap)
        self._core = None

    @property
    def core(self) -> tuple:
        """(graph, ordering) up to the last range among the members."""
        if self.everything:
            return self.chain.graph, self.chain.ordering
        if self._core is None:
            graph, ordering = self._gauged(), gtsam.Ordering()
            for _, f, _ in self._factors():
                graph.add(f)
            for k in range(self.k1 + 1):
                for j in self.members:
                    ordering.push_back(self.chain.key(j, k))
            self._core = graph, ordering
        return self._core

    def _gauged(self) -> gtsam.NonlinearFactorGraph:
        """A graph holding only the gauge on the root, where it is not the chain's (member 0's)."""
        graph = gtsam.NonlinearFactorGraph()
        if self.root != 0:
            graph.add(gtsam.PriorFactorPose2(self.chain.key(self.root, 0), self.gauge,
                                             gtsam.noiseModel.Isotropic.Sigma(3, GAUGE_SIGMA)))
        return graph

    def _factors(self):
        """The core's factors but the root's gauge, in step order: (step, factor, members' mask)."""
        chain = self.chain
        gauge = chain.steps[0][0]  # the chain's, on member 0
        outside = ~sum(1 << j for j in self.members)
        for k in range(self.k1 + 1):
            for f, mask in zip(chain.steps[k], chain.masks[k]):
                if not (mask & outside or (f is gauge and self.root != 0)):
                    yield k, self.swap.get(id(f), f), mask

    def split(self, member: int, last: int) -> tuple:
        """The core in two: (the factors on `member` up to step `last`, the rest). Where `member`
        is dead-reckoned after `last` its factors there cost nothing, so the two costs sum to the
        core's."""
        share, rest = gtsam.NonlinearFactorGraph(), self._gauged()
        for k, f, mask in self._factors():
            if not mask >> member & 1:
                rest.add(f)
            elif k <= last:
                share.add(f)
        return share, rest

    def core_values(self, values) -> gtsam.Values:
        """`values` at the core's steps and members only."""
        if self.everything:
            return values
        chain, n = self.chain, len(self.chain.grid)
        if len(self.members) == chain.layout.m and values.size() == chain.layout.m * n and n - self.k1 < self.k1:
            out = gtsam.Values(values)  # every member's every pose: copied whole, the shorter tail erased
            for k in range(self.k1 + 1, n):
                for j in self.members:
                    out.erase(chain.key(j, k))
            return out
        out = gtsam.Values()
        for k in range(self.k1 + 1):
            for j in self.members:
                out.insert(chain.key(j, k), values.atPose2(chain.key(j, k)))
        return out

    def completed(self, core) -> gtsam.Values:
        """The core's values with the members after the last range dead-reckoned from it."""
        if self.everything:
            return core
        chain = self.chain
        out = gtsam.Values(core)
        for j in self.members:
            dead_reckoning = chain.dead_reckoning[j]
            hold = core.atPose2(chain.key(j, self.k1)).compose(gtsam.Pose2(*dead_reckoning[self.k1]).inverse())
            tail = compose([hold.x(), hold.y(), hold.theta()], dead_reckoning[self.k1 + 1:])
            for k, pose in enumerate(tail, start=self.k1 + 1):
                out.insert(chain.key(j, k), gtsam.Pose2(*pose))
        return out


class Problem(Chain):
    """The pair's graph: vehicle 2 (X, the frame) and vehicle 1 (Y), the relative-heading prior from
    the heading rows, an optional seed; shared by every hypothesis smoothed."""

    def __init__(self, log: Log, settings: Settings, seed=None, calibration=None, grid_step: float = 0.0):
        """`seed`: an optional (x0, P0) of one hypothesis, added as a prior on the relative pose at the
        first range (the incremental mode needs it: one range alone does not fix vehicle 1);
        `grid_step`: as Chain's."""
        check_log(log)
        self.given, self.seed = log, seed  # for coarse()
        n_ranges = int(np.count_nonzero(log.kind == RANGE))
        super().__init__(log, settings, PAIR, (2, 1), np.tile([0, 1], (n_ranges, 1)),
                         lambda chain: self._first_range_priors(seed), calibration=calibration, grid_step=grid_step)
        self._vehicle2 = None  # vehicle 2's dead reckoning as gtsam.Values, once asked for

    def _first_range_priors(self, seed) -> list:
        """The relative-heading prior (zero precision on the translation) and the seed, at the first range."""
        self.k0 = k0 = int(self.range_k[0])
        out = []
        dpsi0 = self.log.initial_heading()
        if dpsi0 is not None:
            prior = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, self.settings.p0_sigma_dpsi**-2]))
            out.append((k0, gtsam.BetweenFactorPose2(X(k0), Y(k0), gtsam.Pose2(0, 0, dpsi0), prior)))
        if seed is not None:
            x0, p0 = np.asarray(seed[0], float), np.asarray(seed[1], float)
            rot = np.eye(3)
            rot[:2, :2] = [[math.cos(x0[2]), -math.sin(x0[2])], [math.sin(x0[2]), math.cos(x0[2])]]
            local = rot.T @ p0 @ rot  # contract coordinates to Pose2's local ones
            out.append((k0, gtsam.BetweenFactorPose2(X(k0), Y(k0), gtsam.Pose2(*x0),
                                                     gtsam.noiseModel.Gaussian.Covariance(local))))
        return out

    def coarse(self) -> "Problem | None":
        """The same graph on the search grid (settings.search_step, as a fleet's search: the frame's
        odometry times a step apart and every range's), for the restarts' moves; None where it
        would not halve the grid."""
        step = self.settings.search_step
        if not step or not self.thins(step):
            return None
        return Problem(self.given, self.settings, self.seed, self.calibration, step)

    @property
    def dead_reckoning2(self) -> np.ndarray:
        return self.dead_reckoning[0]

    @property
    def dead_reckoning1(self) -> np.ndarray:
        return self.dead_reckoning[1]

    def initial(self, t_rel, x_rel) -> gtsam.Values:
        """Vehicle 2 dead-reckoned, vehicle 1 placed from a relative trajectory."""
        if self._vehicle2 is None:  # the same for every hypothesis: built once
            self._vehicle2 = self.dead_reckoned(0)
        values = gtsam.Values(self._vehicle2)
        for k, p1 in enumerate(compose(self.dead_reckoning2, interp_pose(self.grid, t_rel, x_rel))):
            values.insert(Y(k), gtsam.Pose2(*p1))
        return values

