"""The fleet smoother: every vehicle's trajectory in one graph (a Chain of all of them), its start
searched over the pairwise MHEKFs' candidates a vehicle at a time, then restarts across each
vehicle's range gaps and the joint covariances.

No one spanning tree of pairwise answers is trusted: chained along one and solved once, MR.CLAM
Dataset 6 reached a worse optimum (graph cost 3641 against 1455, the two differing by up to 6 m
and 180 degrees). The search grows the graph from the best-connected pair, placing each newcomer
(the vehicle with most ranges to those already in) by every candidate of its pairs with the
vehicles already in that it ranges to most (ANCHORS), solving the grown graph from each and
keeping the least cost.
"""

from __future__ import annotations

import itertools
import math
import multiprocessing
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from functools import partial

import gtsam
import numpy as np

from relloc.filter import polar
from relloc.geometry import relative_pose, wrap
from relloc.io.fleet import FleetLog, joined_groups
from relloc.io.log import HEADING, RANGE, turned
from relloc.progress import bar as progress_bar
from relloc.settings import Settings
from relloc.smoother.covariance import covariances, eliminated
from relloc.smoother.graph import Chain, Part, range_noise_model
from relloc.smoother.marginals import fleet_layout
from relloc.smoother.solve import (
    RESTART_TOLERANCE,
    above_limit,
    cost_limit,
    final_sigma,
    gauss_newton,
    heading_undetermined,
    levenberg_marquardt,
    optimise,
    release_free_memory,
    restarted,
    rivals,
)
from relloc.workers import default_workers, pool


@dataclass(frozen=True)
class Candidate:
    """One pairwise start: vehicle `one`'s trajectory in vehicle `two`'s frame (an MHEKF hypothesis)."""

    one: str
    two: str
    hypothesis: int
    t: np.ndarray
    x: np.ndarray  # (T, 3)


@dataclass(frozen=True)
class FleetResult:
    """Every vehicle but the frame: its pose in the frame vehicle's body frame at the frame's odometry times."""

    t: np.ndarray  # (K,)
    vehicles: tuple[str, ...]  # the frame first, then the estimated ones in x's order
    x: np.ndarray  # (m - 1, K, 3)
    P: np.ndarray | None  # (m - 1, K, 3, 3)
    cost: float
    iterations: int
    seconds: dict  # build, search, optimise, marginals
    placements: tuple = ()  # how each vehicle joined: vehicle, anchor, hypothesis, cost, of how many tried, runner-up
    restarts: tuple = ()
    softened: tuple = ()  # the optimum solved again through softer costs: factor, cost, kept (softened_again)
    values: object = None
    ambiguous: tuple = ()  # per estimated vehicle, in x's order (fleet.ambiguous; empty without covariances)
    regularised: tuple = ()  # per estimated vehicle: its pose undetermined, its covariances regularised
    searches: tuple = ()  # each search's first pair, its optimum's cost, and whether it was kept (smooth_fleet)

    @property
    def frame(self) -> str:
        return self.vehicles[0]


# ranges on the median link that a dense fleet's thinned search graph must keep (FleetProblem.coarse):
# on 120 fleet-size runs (3 to 8 vehicles for 100 s, 14-34 a link kept) the search on the thinned
# graph ended in another basin once (a triangle placed in its mirror image, which its few ranges fit),
# as often as the search on every range (on another run); ten vehicles for 600 s keep about 95, an
# hour about 575, each searched to the same optimum as on every range
SEARCH_RANGES = 50


def searched_ranges(t: np.ndarray, ends: np.ndarray, t0: float, step: float) -> np.ndarray:
    """Which ranges (times t, sorted, and their two ends) a dense fleet's search keeps: of each
    `step` seconds from t0, those at the one time whose links have waited longest in all since
    each was last kept (from t0; ties: the earliest), so that every link comes in turn, the
    busiest times first."""
    link = np.unique(np.sort(ends, axis=1), axis=0, return_inverse=True)[1].ravel()
    times, first = np.unique(t, return_index=True)
    bounds = np.append(first, len(t))
    bins = np.floor((times - t0) / step)
    starts = np.flatnonzero(np.diff(bins, prepend=-np.inf))
    last = np.full(link.max() + 1 if len(link) else 0, t0)
    kept = np.zeros(len(t), bool)
    for lo, hi in zip(starts, np.append(starts[1:], len(times))):
        waits = [np.sum(times[i] - last[link[bounds[i]:bounds[i + 1]]]) for i in range(lo, hi)]
        i = lo + int(np.argmax(waits))
        kept[bounds[i]:bounds[i + 1]] = True
        last[link[bounds[i]:bounds[i + 1]]] = times[i]
    return kept


class FleetProblem(Chain):
    """A fleet log's graph: the frame vehicle is member 0 (the gauge, its odometry times the output
    times), the others follow in the log's order; relative-heading priors between every two
    vehicles with heading rows (at the fleet's first range)."""

    def __init__(self, fleet: FleetLog, settings: Settings, frame: str | None = None, calibration=None,
                 grid_step: float = 0.0):
        frame = fleet.frame(frame)
        self.fleet = fleet  # as given (Chain's log has the settings' scales applied)
        codes = (fleet.vehicles.index(frame),) + tuple(i for i, v in enumerate(fleet.vehicles) if v != frame)
        names = tuple(fleet.vehicles[c] for c in codes)
        self.names = names  # read by the heading priors, built during Chain's construction
        member = np.empty(len(codes), np.int64)
        member[list(codes)] = np.arange(len(codes))
        r = fleet.kind == RANGE
        ends = np.stack([member[fleet.vehicle[r]], member[fleet.peer[r]]], axis=1)
        headed = [j for j, code in enumerate(codes) if np.any((fleet.kind == HEADING) & (fleet.vehicle == code))]
        self.headed = headed if len(headed) >= 2 else []  # the members the heading priors join (prior_rank)
        super().__init__(fleet, settings, fleet_layout(len(codes)), codes, ends, self._heading_priors, names,
                         calibration, grid_step)

    def coarse(self) -> "FleetProblem | None":
        """The graph the search grows (settings.search_step): only the frame's odometry times a step
        apart and every range's time on its grid, so every factor of the full graph is in it,
        each vehicle's odometry integrated between its steps. Where the ranges are on most
        odometry times, so that grid would not halve the full one, the search's graph keeps, of
        each step, only the ranges at one time (searched_ranges: every link in turn), where that
        leaves the median link SEARCH_RANGES of them; None where it would leave fewer or where
        even that would not halve the grid. Two vehicles are searched on their own grid: the
        search is then the pair's choice among its candidates, and gives its answer."""
        step = self.settings.search_step
        if not step or self.layout.m < 3:
            return None
        fleet = self.fleet
        if not self.thins(step):
            kept = searched_ranges(self.range_t, self.range_ends, float(self.grid[0]), step)
            per_link = np.unique(np.sort(self.range_ends[kept], axis=1), axis=0, return_counts=True)[1]
            if np.median(per_link) < SEARCH_RANGES or not self.thins(step, self.range_t[kept]):
                return None
            rows = fleet.kind != RANGE
            rows[np.flatnonzero(fleet.kind == RANGE)[kept]] = True  # the chain's ranges are the log's, in order
            fleet = fleet.select(rows)
        return FleetProblem(fleet, self.settings, self.names[0], self.calibration, step)

    def _heading_priors(self, chain) -> list:
        """Each vehicle's first heading row carried to the fleet's first range by its turn rates; a
        prior on the differences of those headings. The rows' errors are independent, each of
        variance p0_sigma_dpsi^2 / 2 (the pair's p0_sigma_dpsi is a difference's), so the differences
        to one vehicle share its error: their information is exactly that of every pair's
        difference at h times that variance (h vehicles with rows), no error counted twice, and for
        two vehicles the pair's prior."""
        rows, have = self.log.kind == HEADING, self.headed
        self.heading_priors = {}  # (a, b): the prior between members a < b
        if not have:
            return []
        t0 = float(self.range_t[0])
        k0 = int(self.range_k[0])
        psi = {}
        for j in have:
            i = int(np.argmax(rows & (self.log.vehicle == self.members[j])))
            psi[j] = float(self.log.psi[i]) + turned(self.log, self.members[j], float(self.log.t[i]), t0)
        self.heading_priors = {(a, b): self._heading_prior(self.key(a, k0), self.key(b, k0),
                                                           gtsam.Pose2(0, 0, float(wrap(psi[b] - psi[a]))), len(have))
                               for a, b in itertools.combinations(have, 2)}
        return [(k0, f) for f in self.heading_priors.values()]

    def _heading_prior(self, a: int, b: int, between, h: int):
        """The prior on keys a and b's heading difference `between`, one of h vehicles' (_heading_priors)."""
        variance = h * self.settings.p0_sigma_dpsi ** 2 / 2
        return gtsam.BetweenFactorPose2(a, b, between, gtsam.noiseModel.Diagonal.Precisions(
            np.array([0.0, 0.0, 1.0 / variance])))

    def heading_priors_among(self, members) -> dict:
        """{id(prior): the prior as the headed vehicles among `members` alone would have it} for the
        heading priors between them: g of the h headed hold g vehicles' variance (a review's find: a
        search's partial fleet and the rest without a vehicle kept the whole fleet's, under-weighted
        by g/h)."""
        members = set(members)
        have = [j for j in self.headed if j in members]
        if len(have) == len(self.headed):
            return {}
        return {id(f): self._heading_prior(*f.keys(), f.measured(), len(have))
                for (a, b), f in self.heading_priors.items() if a in have and b in have}

    def prior_rank(self, mask: int) -> int:
        """The heading priors' rank on the members of `mask`: h - 1 for h of them with heading rows
        (the priors on every pair of them hold h - 1 differences, _heading_priors; a review's find:
        each was counted as one, h(h - 1)/2 in all)."""
        return max(sum(1 for j in self.headed if mask >> j & 1) - 1, 0)

    def estimate(self, values) -> np.ndarray:
        """(m - 1, K, 3): each member's pose in the frame's at the output times."""
        poses = self.poses(values)
        return relative_pose(np.stack([poses[1:], np.broadcast_to(poses[0], poses[1:].shape)], axis=-2))

    def links(self) -> np.ndarray:
        """(m, m) number of ranges between each two members."""
        counts = np.zeros((self.layout.m,) * 2, np.int64)
        np.add.at(counts, (self.range_ends[:, 0], self.range_ends[:, 1]), 1)
        return counts + counts.T


HELD_SIGMA = 1e-6  # [m] the other members' positions, held in a member's solve alone
PROXY_KEPT = 2  # placements of a newcomer solved with the whole grown graph, the best by its solve alone
# vehicles already in that a newcomer is placed through, of those with pairwise candidates the ones
# with the most ranges to it: on ten vehicles for 600 s (three seeds), through four of up to nine
# the search ends within 1e-3 of the cost, its ranking 26-41 % and all of it 13-26 % faster;
# through two (seed 0) the polishes took longer
ANCHORS = 4
# [poses] a fleet whose graph has at least this many ranks each newcomer's placements, polishes the
# best two and solves the softer costs on forked workers, a core each: on 2 cores four vehicles for
# 300 s (12,004 poses) 7.6 -> 5.9 s, MR.CLAM's five robots (59,505) 111 -> 67 s, the same answers;
# four vehicles for 100 s (4,004) 2.1 -> 2.0 s, within a run's spread
FORK_POSES = 10_000
# more searches, each from the next pair of first_pairs, where the answer costs more than the noise
# model allows (solve.cost_limit): six vehicles of fleet-size (seed 19) grown from their best-
# connected pair end in another basin at 1498 against a limit of 834; grown from any of the next
# three pairs, at the truth's optimum (690). Of 120 fleet-size runs (3 to 8 vehicles, seeds 10-29)
# no other was searched again at this limit
RESEARCHES = 2


class Alone:
    """One member's share of the graph, the members `inside` held where `values` has them: its
    odometry, and its ranges to those members as ranges to fixed points, up to its last such range
    (dead reckoning after it). A few times cheaper per iteration than the whole graph's solve, it
    ranks a newcomer's placements and a restart's moves; built once for the held members (the
    graph, their points) and solved from any placement of the member."""

    def __init__(self, problem: FleetProblem, values, member: int, inside):
        inside = set(inside) - {member}
        ends = problem.range_ends
        mine = np.flatnonzero(np.any(ends == member, axis=1) & np.isin(np.where(ends[:, 0] == member, ends[:, 1],
                                                                                  ends[:, 0]), list(inside)))
        if not len(mine):
            raise ValueError("no range to the members held")
        self.problem, self.member, self.last = problem, member, int(problem.range_k[mine[-1]])
        self.graph, self.fixed = gtsam.NonlinearFactorGraph(), gtsam.Values()
        first = member * (len(problem.grid) - 1)  # Chain.odometry_factors: each member's n - 1 in step order
        for f in problem.odometry_factors[first:first + self.last]:
            self.graph.add(f)
        noise = range_noise_model(problem.settings)
        held = gtsam.noiseModel.Isotropic.Sigma(2, HELD_SIGMA)
        at = {}  # each step's landmarks, eliminated just before its pose: no fill between steps
        for i in mine:
            other = ends[i, 1] if ends[i, 0] == member else ends[i, 0]
            k = int(problem.range_k[i])
            point = values.atPose2(problem.key(other, k)).translation()
            landmark = int(i)  # a key of character 0: no member's (fleet_layout's codes start at 1)
            self.graph.add(gtsam.RangeFactor2D(problem.key(member, k), landmark, float(problem.range_r[i]), noise))
            self.graph.add(gtsam.PriorFactorPoint2(landmark, point, held))
            self.fixed.insert(landmark, point)
            at.setdefault(k, []).append(landmark)
        self.ordering = gtsam.Ordering()
        for k in range(self.last + 1):
            for landmark in at.get(k, ()):
                self.ordering.push_back(landmark)
            self.ordering.push_back(problem.key(member, k))

    def fit(self, poses: np.ndarray, tolerance: float | None = RESTART_TOLERANCE):
        """The member's optimum from its poses (an array, a row a step from the first): (values of
        its poses to the last range and of the held points, iterations)."""
        initial = gtsam.Values(self.fixed)
        for k, pose in enumerate(poses[:self.last + 1]):
            initial.insert(self.problem.key(self.member, k), gtsam.Pose2(*pose))
        return gauss_newton(self.graph, initial, self.ordering, tolerance)

    def solve(self, start, tolerance: float | None = RESTART_TOLERANCE):
        """`start` (the held members where this was built from) with the member re-optimised:
        (values, iterations)."""
        problem, keys = self.problem, [self.problem.key(self.member, k) for k in range(self.last + 1)]
        solved, iterations = self.fit(problem.member_poses(start, [self.member])[self.member], tolerance)
        out = gtsam.Values(start)
        for key in keys:
            out.update(key, solved.atPose2(key))
        return problem.replaced(out, self.last, range(self.last + 1, len(problem.grid)), self.member), iterations


def solve_alone(problem: FleetProblem, start, member: int, inside, tolerance: float | None = RESTART_TOLERANCE):
    """`start` with one member re-optimised, the members `inside` held where `start` has them (Alone)."""
    return Alone(problem, start, member, inside).solve(start, tolerance)


def _relative_start(candidate: Candidate, newcomer: str) -> tuple[np.ndarray, np.ndarray]:
    """The candidate as the newcomer's trajectory in the other vehicle's frame."""
    if candidate.one == newcomer:
        return candidate.t, candidate.x
    origin = np.zeros_like(candidate.x)
    return candidate.t, relative_pose(np.stack([origin, candidate.x], axis=-2))  # two in one's frame


class Ranking:
    """A newcomer's placements (`jobs`: anchor, candidate of its pair with the anchor), tried with
    the vehicles in where `values` has them. Ranked: each solved alone (Alone) and costed in the
    grown graph (`part`) as its factors on the newcomer, the others held, plus those of the rest,
    which no placement changes, counted once; only the newcomer's poses are written and read
    (copying every vehicle's poses for each placement took 40 % of the ranking, ten vehicles for
    1020 s). Polished: solved with the whole grown graph."""

    def __init__(self, problem: FleetProblem, values, part: Part, newcomer: int, inside, jobs: list):
        self.problem, self.values, self.part, self.newcomer, self.jobs = problem, values, part, newcomer, jobs
        self.alone = Alone(problem, values, newcomer, inside)
        self.share, rest = part.split(newcomer, self.alone.last)
        self.rest = float(rest.error(values))
        keys = np.array(self.share.keyVector(), np.uint64)
        self.held = gtsam.Values()  # the other members' poses the share's factors read
        for key in keys[problem.layout.decode(keys, len(problem.grid))[1] != newcomer]:
            self.held.insert(int(key), values.atPose2(int(key)))
        self.anchors = problem.member_poses(values, inside)

    def _relative(self, i: int) -> tuple:
        """Placement i's (anchor, t_rel, x_rel)."""
        anchor, candidate = self.jobs[i]
        return (anchor, *_relative_start(candidate, self.problem.names[self.newcomer]))

    def ranked(self, i: int) -> tuple | None:
        """Placement i solved alone: (its cost in the grown graph, iterations), or None where it
        cannot be solved."""
        anchor, t_rel, x_rel = self._relative(i)
        try:
            solved, steps = self.alone.fit(self.problem.placement(self.anchors[anchor], t_rel, x_rel))
        except ValueError:
            return None
        solved.insert(self.held)
        return self.rest + float(self.share.error(solved)), steps

    def polished(self, i: int) -> tuple | None:
        """Placement i solved with the whole grown graph from itself (from the alone optimum,
        fleet-4 seed 6 ends in another basin), to the restarts' tolerance (the whole graph is
        polished at the end): (cost, iterations, optimum, the newcomer's last position), or None
        where it cannot be solved."""
        try:
            solved, steps = optimise(self.part, self.problem.placed(self.values, self.newcomer, *self._relative(i)),
                                    RESTART_TOLERANCE, gauss_newton)
        except ValueError:
            return None
        last = solved.atPose2(self.problem.key(self.newcomer, len(self.problem.grid) - 1)).translation()
        return float(self.part.core[0].error(solved)), steps, solved, last


def fleet_workers(problem: FleetProblem, workers: int | None = None) -> int:
    """The processes for a fleet's search and softer solves: `workers`, or where None a core each
    from FORK_POSES poses, one below; one where processes cannot be forked (Windows)."""
    if "fork" not in multiprocessing.get_all_start_methods():
        return 1
    if workers is not None:
        return workers
    return default_workers() if problem.layout.m * len(problem.grid) >= FORK_POSES else 1


_SHARED = None  # what forked workers run a method of (each): a newcomer's Ranking, the Softer solves


def _run(method: str, i: int) -> tuple | None:
    """_SHARED's method(i) in a forked worker, any gtsam.Values of its result serialised to send back."""
    got = getattr(_SHARED, method)(i)
    return None if got is None else tuple(v.serialize() if isinstance(v, gtsam.Values) else v for v in got)


def each(shared, method: str, items: list, workers: int, bar=None) -> list:
    """shared.method(i) for each item, in order: here, or on `workers` forked processes, which read
    `shared` as it was when they forked and send back only the results (_run); `bar`, a progress
    bar, moved on by one for each result."""
    global _SHARED

    def counted(results):
        out = []
        for got in results:
            out.append(got)
            if bar is not None:
                bar.update()
        return out

    if workers <= 1 or len(items) < 2:
        return counted(getattr(shared, method)(i) for i in items)
    _SHARED = shared
    try:
        with pool(min(workers, len(items)), "fork") as executor:
            return counted(executor.map(partial(_run, method), items))
    except BrokenProcessPool:
        raise ValueError("a worker of the fleet smoother died (a crash, or the kernel's out-of-memory killer)") from None
    finally:
        _SHARED = None


def _received(values) -> gtsam.Values:
    """Values as _sent sent them, or as work(i) gave them here."""
    if isinstance(values, gtsam.Values):
        return values
    out = gtsam.Values()
    out.deserialize(values)
    return out


def _placed(problem: FleetProblem, values, part: Part, newcomer: int, inside, jobs: list, workers: int) -> tuple:
    """A newcomer's placements (`jobs`) ranked alone, the best PROXY_KEPT polished with the grown
    graph: ([(cost, optimum, its last position, placement record)] of those solved, iterations)."""
    ranking = Ranking(problem, values, part, newcomer, inside, jobs)
    ranked, iterations = [], 0
    for i, got in enumerate(each(ranking, "ranked", list(range(len(jobs))), workers)):
        if got is not None:
            iterations += got[1]
            if math.isfinite(got[0]):
                ranked.append((got[0], i))
    best = [i for _, i in sorted(ranked, key=lambda r: r[0])[:PROXY_KEPT]]  # then with the whole grown graph
    done = each(ranking, "polished", best, workers)
    del ranking
    polished = []
    for i, got in zip(best, done):
        if got is None:
            continue
        cost, steps, solved, last = got
        iterations += steps
        if math.isfinite(cost):
            anchor, c = jobs[i]
            polished.append((cost, solved, last, {"vehicle": problem.names[newcomer], "anchor": problem.names[anchor],
                                                  "hypothesis": c.hypothesis, "cost": cost}))
    return polished, iterations


def first_pairs(links: np.ndarray) -> list[tuple[int, int]]:
    """The pairs of members that range to each other, most ranges first (ties: in member order):
    where the search may grow from."""
    upper = np.triu(links, 1)
    order = np.argsort(-upper, axis=None, kind="stable")
    return [(int(a), int(b)) for a, b in zip(*np.unravel_index(order, links.shape)) if upper[a, b] > 0]


def search(problem: FleetProblem, candidates: list[Candidate], progress: bool | None = False,
           workers: int | None = None, anchors: int = ANCHORS, pair: tuple[int, int] | None = None):
    """The start of the whole graph: (values, placements, iterations). Grows from the pair with the
    most ranges (or the members `pair`, of first_pairs), one of it (the frame, if in it) dead-reckoned
    from the origin; each newcomer is the vehicle with the most ranges to those already in, tried
    at every candidate of its pairs with the `anchors` of them it has most ranges to (the next
    `anchors` where none of those placements could be solved), kept at the least cost of the
    grown graph; at the end moved rigidly to the gauge (the frame's first pose at the origin).
    Grown from the frame instead, fleet-4 seed 8 ended in another basin (a chain 1-2-3-4 placed
    from its end); grown this way the frame may join late, placed by inverted candidates, which a
    review found to end a 20 s three-vehicle fleet in another basin. `workers`: processes ranking
    and polishing a newcomer's placements (fleet_workers)."""
    if anchors < 1:
        raise ValueError(f"a newcomer must be placed through at least one vehicle, got anchors = {anchors}")
    links = problem.links()
    m = problem.layout.m
    member = {name: j for j, name in enumerate(problem.names)}
    by_pair = {}
    for c in candidates:
        by_pair.setdefault(frozenset((member[c.one], member[c.two])), []).append(c)
    a, b = pair or first_pairs(links)[0]
    root = 0 if 0 in (a, b) else a
    inside = [root]
    values = problem.dead_reckoned(root)
    placements = [{"vehicle": problem.names[root], "anchor": None, "hypothesis": None, "cost": None, "tried": 0,
                   "runner_up_cost": None, "runner_up_distance": None}]
    iterations = 0
    workers = fleet_workers(problem, workers)
    bar = progress_bar(m - 1, "vehicle", "fleet search", progress)
    while len(inside) < m:
        out = [j for j in range(m) if j not in inside]
        reach = links[np.ix_(out, inside)].sum(axis=1)
        if reach.max() == 0:
            lost = [problem.names[j] for j in out]
            raise ValueError(f"vehicle(s) {', '.join(lost)} never range to the others: no estimate can place them")
        newcomer = out[int(np.argmax(reach))] if len(inside) > 1 else a + b - root
        part = Part(problem, inside + [newcomer], root, swap=problem.heading_priors_among(inside + [newcomer]))
        part.core  # built before the workers fork, so that they inherit it
        paired = [j for j in inside if by_pair.get(frozenset((newcomer, j)))]
        order = sorted(paired, key=lambda j: -links[newcomer, j])  # ties: the first in
        polished, tried = [], 0
        for first in range(0, len(order), anchors):  # the next ones only where none of these could be solved
            through = set(order[first:first + anchors])
            jobs = [(anchor, c) for anchor in inside if anchor in through
                    for c in by_pair[frozenset((newcomer, anchor))]]
            polished, steps = _placed(problem, values, part, newcomer, inside, jobs, workers)
            iterations, tried = iterations + steps, tried + len(jobs)
            if polished:
                break
        if not polished:
            raise ValueError(f"vehicle {problem.names[newcomer]}: no pairwise candidate with the vehicles already "
                             f"placed could be solved ({tried} tried)")
        polished.sort(key=lambda r: r[0])
        values = _received(polished[0][1])  # only the one kept (0.9 s for ten vehicles' hour)
        runner_up = {"runner_up_cost": None, "runner_up_distance": None}  # the other placement polished
        if len(polished) > 1:
            runner_up = {"runner_up_cost": polished[1][0],
                         "runner_up_distance": float(np.hypot(*(polished[0][2] - polished[1][2])))}
        placements.append({**polished[0][3], "tried": tried, **runner_up})
        inside.append(newcomer)
        bar.update()
    bar.close()
    if root != 0:  # the gauge: the frame's first pose at the origin
        shift = values.atPose2(problem.key(0, 0)).inverse()
        moved = gtsam.Values()
        for j in range(problem.layout.m):
            for k in range(len(problem.grid)):
                moved.insert(problem.key(j, k), shift.compose(values.atPose2(problem.key(j, k))))
        values = moved
    return values, placements, iterations


def smooth_fleet(problem: FleetProblem, candidates: list[Candidate], progress: bool | None = False,
                 covariance: bool = True, workers: int | None = None) -> FleetResult:
    """The fleet's optimum from the searched start, re-optimised across every vehicle's long range
    gaps (smoother.solve.restarted), solved again through softer costs (softened_again), with the
    joint covariances of each vehicle's pose in the frame. Where that optimum costs more than the
    noise model allows (smoother.solve.cost_limit), searched again from the next pairs of
    first_pairs, up to RESEARCHES more, the least cost kept. `workers`: for the search and the
    softer solves (fleet_workers)."""
    coarse = problem.coarse()
    pairs = first_pairs((coarse or problem).links())  # the searched graph's: a thinned one's differ
    results, searches = [], []  # results: (its index in searches, the result)
    for first in range(min(1 + RESEARCHES, len(pairs))):
        if results and not above_limit(min(r.cost for _, r in results), problem.dof):
            break
        pair = [problem.names[j] for j in pairs[first]]
        try:
            got = _grown(problem, coarse, candidates, progress, workers, pairs[first])
        except ValueError as err:  # the first search's error is the run's; a later one's leaves what was found
            if not results:
                raise
            searches.append({"pair": pair, "cost": None, "failed": str(err)})
            continue
        results.append((len(searches), got))
        searches.append({"pair": pair, "cost": got.cost})
    kept, best = min(results, key=lambda r: r[1].cost)
    result = replace(best, iterations=sum(r.iterations for _, r in results),
                     seconds={**best.seconds, **{key: sum(r.seconds[key] for _, r in results)
                                                 for key in ("search", "optimise")}},
                     searches=tuple({**x, "kept": i == kept} for i, x in enumerate(searches)))
    if not covariance:
        return result
    result = with_fleet_covariance(problem, result)
    return replace(result, ambiguous=ambiguous(result, problem.settings))


def _grown(problem: FleetProblem, coarse: FleetProblem | None, candidates: list[Candidate], progress, workers,
           pair: tuple[int, int]) -> FleetResult:
    """smooth_fleet's optimum from one search (grown from the members `pair`), without covariances."""
    begin = time.perf_counter()
    on = coarse or problem  # the search and the restarts; then the full graph solved from there
    start, placements, steps = search(on, candidates, progress, workers, pair=pair)
    searched = time.perf_counter() - begin
    result = solved(on, start)  # to the full tolerance, the gauge on the frame
    # each restart's move solved with that vehicle alone, the others held; the kept ones polished together
    result = restarted(on, result, lambda values, member: solve_alone(on, values, member, range(on.layout.m)))
    if coarse is not None:
        full = solved(problem, problem.carried(coarse, result.values))
        result = replace(full, iterations=full.iterations + result.iterations, restarts=result.restarts,
                         seconds={**full.seconds, "build": problem.build_seconds + coarse.build_seconds,
                                  "optimise": full.seconds["optimise"] + result.seconds["optimise"]})
    result = softened_again(problem, result, workers)
    return replace(result, iterations=result.iterations + steps, placements=tuple(placements),
                   seconds={**result.seconds, "search": searched})


class Softer:
    """The optimum solved again through each of settings.soften's softer costs (Chain.softened),
    then with the graph as it is, each from the same `values`: independent, so side by side."""

    def __init__(self, problem: FleetProblem, values):
        self.problem, self.values = problem, values

    def solved(self, i: int) -> tuple:
        """Through the i-th factor: (cost, iterations, optimum). Each solve to convergence: stopped
        at a relative decrease of 1e-3, MR.CLAM's fell back into the other optimum."""
        soft, first = optimise(self.problem.softened(self.problem.settings.soften[i]), self.values)
        stiff, second = optimise(self.problem, soft)
        return float(self.problem.graph.error(stiff)), first + second, stiff


def softened_again(problem: FleetProblem, result: FleetResult, workers: int | None = None) -> FleetResult:
    """The optimum solved again from itself through each of settings.soften, the ranges' sigma that
    many times wider, then with the graph as it is (Softer), the least cost kept where it falls.
    The softer cost lets the whole fleet move where the stiff ranges hold it in a local optimum
    (smoother.md, Fleets: which factor reaches the better optimum differs from fleet to fleet).
    Not for two vehicles: the pair's answer, as the pair smoother gives it. `workers`: fleet_workers'."""
    factors = problem.settings.soften
    if problem.layout.m < 3 or not factors:
        return result
    begin = time.perf_counter()
    done = each(Softer(problem, result.values), "solved", list(range(len(factors))), fleet_workers(problem, workers))
    costs = [cost for cost, _, _ in done]
    best = int(np.argmin(costs))
    kept = costs[best] < result.cost
    tried = tuple({"factor": factor, "cost": cost, "kept": kept and i == best}
                  for i, (factor, cost) in enumerate(zip(factors, costs)))
    out = result
    if kept:
        values = _received(done[best][2])
        out = replace(result, x=problem.estimate(values), cost=costs[best], values=values)
    return replace(out, iterations=result.iterations + sum(d[1] for d in done), softened=tried,
                   seconds={**result.seconds, "optimise": result.seconds["optimise"] + time.perf_counter() - begin})


class WithoutOne:
    """The fleet's graph less one member and every factor on it (its odometry, its ranges, its
    priors), solved from the optimum's values: where the fleet costs more than its noise model
    allows, the vehicle without which the others fit is the one to suspect (its odometry, or the
    ranges to it). Naming it by the cost of its own factors does not: a vehicle's odometry 30 %
    long and 0.02 rad/s off bends the others' too (simulated, four vehicles for 60 s: the ranges'
    cost a range 4.6 on it, 4.4 on one it ranges to; without it the others fit, without any other not)."""

    def __init__(self, problem: FleetProblem, values):
        self.problem, self.values = problem, values

    def solved(self, out: int) -> tuple:
        """Without member `out`: (its optimum's cost, the rest's degrees of freedom, whether the rest
        falls apart), the cost None where the rest's ranges do not hold it together (LM, damped,
        would solve it all the same) or its solve fails: a diagnostic, which must not undo the work
        before it."""
        p = self.problem
        kept = [j for j in range(p.layout.m) if j != out]
        dof = p.dof_of(kept)
        links = p.links() > 0
        if len(joined_groups(kept, [(j, k) for j in kept for k in kept if j < k and links[j, k]])) > 1:
            return None, dof, True
        root = kept[0]  # the frame, or where it is the one left out, the next member where it is
        gauge = self.values.atPose2(p.key(root, 0)) if root else None
        part = Part(p, kept, root, gauge, p.heading_priors_among(kept))
        graph, ordering = part.core
        try:
            optimum, _ = levenberg_marquardt(graph, part.core_values(self.values), ordering)
        except ValueError:  # an undetermined system
            return None, dof, False
        return float(graph.error(optimum)), dof, False


def without_each(problem: FleetProblem, values, workers: int | None = None, progress: bool | None = False) -> tuple:
    """For each member of a fleet of three or more, the graph without it solved (WithoutOne):
    vehicle, cost, limit (solve.cost_limit of the rest's dof), fits (None where nothing is left
    overdetermined; cost, limit and fits None where the rest falls apart, `split`, or its solve
    failed); side by side on fleet_workers' processes. progress: a
    bar of the vehicles done on stderr (None: only on a terminal); ten vehicles for an hour take
    about three minutes."""
    if problem.layout.m < 3:
        return ()
    members = list(range(problem.layout.m))
    with progress_bar(len(members), "vehicle", "without each vehicle", progress) as bar:
        done = each(WithoutOne(problem, values), "solved", members, fleet_workers(problem, workers), bar)
    return tuple({"vehicle": problem.names[j], "cost": cost, "limit": None if cost is None else cost_limit(dof),
                  "fits": None if cost is None or cost_limit(dof) is None else not above_limit(cost, dof),
                  "split": split}
                 for j, (cost, dof, split) in zip(members, done))


def ambiguous(result: FleetResult, settings) -> tuple[bool, ...]:
    """Per estimated vehicle, as the pair's choice flags it (smoother.solve.choose): its pose in the
    frame rests on the placements along the search's tree between it and the frame (each vehicle
    placed against its anchor); one of them is in doubt where the other placement polished with the
    grown graph cost less than settings.ambiguity_cost more and put that vehicle elsewhere at the
    end (over 1 m and 3 of its final sigmas). A vehicle whose pose is undetermined (regularised) or
    whose heading is somewhere undetermined (solve.heading_undetermined) is flagged too."""
    placed = {p["vehicle"]: p for p in result.placements}
    sigma = {name: final_sigma(result.P[j]) for j, name in enumerate(result.vehicles[1:])}

    def flagged(name: str) -> bool:
        p = placed.get(name)
        if p is None or p.get("runner_up_cost") is None:
            return False
        spread = sigma.get(name, sigma.get(p["anchor"], 0.0))  # the frame: its anchor's sigma in the frame
        return rivals(p["cost"], p["runner_up_cost"], p["runner_up_distance"], spread, settings)

    def up(name):  # the vehicle and those it was placed through, to the one the search grew from
        out = []
        while name is not None and name not in out:
            out.append(name)
            name = placed.get(name, {}).get("anchor")
        return set(out)

    to_frame = up(result.vehicles[0])
    held = result.regularised or (False,) * (len(result.vehicles) - 1)
    return tuple(h or heading_undetermined(P) or any(flagged(v) for v in up(name) ^ to_frame)
                 for name, h, P in zip(result.vehicles[1:], held, result.P))


def solved(problem: FleetProblem, start, covariance: bool = False) -> FleetResult:
    """The fleet's optimum from `start` (gtsam.Values of every member)."""
    begin = time.perf_counter()
    values, iterations = optimise(problem, start)
    result = FleetResult(problem.grid[problem.out_index], problem.names, problem.estimate(values), None,
                         float(problem.graph.error(values)), iterations,
                         {"build": problem.build_seconds, "optimise": time.perf_counter() - begin, "marginals": 0.0},
                         values=values)
    return with_fleet_covariance(problem, result) if covariance else result


def with_fleet_covariance(problem: FleetProblem, result: FleetResult) -> FleetResult:
    """The result with each vehicle's covariance in the frame, from the joint marginals of the whole
    graph at its optimum (one pass over the chain), as the pair's: the second moment of the Gaussian
    in range, bearing and heading (relloc.filter.polar); a vehicle whose pose the ranges leave
    undetermined gets the pair's regularised covariances, and is flagged."""
    start = time.perf_counter()
    plain = eliminated(problem, problem.graph, result.values) or False  # False: it could not be solved
    P, regularised = [], []
    for j in range(1, problem.layout.m):
        Pj, held = covariances(problem, result.values, result.x[j - 1], j, plain)
        P.append(polar.curved_covariance(result.x[j - 1], Pj))
        regularised.append(held)
    del plain
    release_free_memory()
    P = np.stack(P)
    if not np.all(np.isfinite(P)):
        raise ValueError("the fleet's covariances are not finite: a numerical failure")
    return replace(result, P=P, regularised=tuple(regularised),
                   seconds={**result.seconds, "marginals": time.perf_counter() - start})
