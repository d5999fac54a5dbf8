"""The smoother's covariances: the chain marginals at an optimum mapped to the frame vehicle's frame,
with a regularised fallback where the ranges leave a vehicle's pose undetermined."""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import replace

import gtsam
import numpy as np

from relloc.filter import polar
from relloc.smoother.graph import Problem, relative_jacobian
from relloc.smoother.marginals import ChainMarginals


def with_covariance(problem: Problem, result):
    """The result with its covariances: the joint marginals at its optimum, mapped to vehicle 2's
    frame, as the second moment of the Gaussian they give in range, bearing and heading
    (relloc.filter.polar: the posterior along a weakly observed bearing is an arc, not an ellipse)."""
    start = time.perf_counter()
    P, regularised = covariances(problem, result.values, result.x)
    P = polar.curved_covariance(result.x, P)
    seconds = {**result.seconds, "marginals": time.perf_counter() - start}
    return replace(result, P=P, regularised=regularised, seconds=seconds)


def covariances(problem, values, rel, member: int = 1, plain=None):
    """Covariances (K, 3, 3) of `member`'s poses `rel` in member 0's frame (the pair: vehicle 1's in
    vehicle 2's), from the joint marginals of the graph linearised at `values` (`plain`: those
    marginals if already computed, False if they could not be); and whether it was regularised."""
    first = int(np.argmax(np.any(problem.range_ends == member, axis=1)))  # the member's first range
    radius = max(float(problem.range_r[first]), problem.settings.sigma_rho)
    attempts = _marginals(problem, values, member, first, plain)
    if problem.layout.m > 2:  # a fleet: another vehicle left undetermined spoils this one's too; hold every one
        ranged = {m: _first_range(problem, m) for m in range(1, problem.layout.m)}
        every = _tightened(problem, values, {m: k for m, k in ranged.items() if k is not None},
                           max(float(np.max(problem.range_r)), 1.0))
        attempts = itertools.chain(attempts, ((held, True) for held in every))
    for marginals, regularised in attempts:
        P = mapped(problem, marginals, rel, member)
        if not _positive(P):  # a system too poorly conditioned to solve honestly (a fleet's 1 % of ranges kept)
            continue
        # QR answers even for a truly undetermined bearing: take its answer only if somewhere it
        # places the member better than anywhere on its first range's circle (a bearing left
        # undetermined leaves every row wider than that; a long blind spell widens only its own)
        if not regularised and not np.min(P[:, 0, 0] + P[:, 1, 1]) < radius ** 2:
            continue
        return P, regularised
    raise ValueError(f"the ranges and odometry leave vehicle {problem.names[member]}'s pose undetermined: "
                     "no covariance can be given")


def _positive(P: np.ndarray) -> bool:
    """Whether covariances (K, 3, 3) are finite and positive semi-definite (to rounding)."""
    if not np.all(np.isfinite(P)):
        return False
    scale = np.maximum(np.trace(P, axis1=-2, axis2=-1), 1e-300)
    return bool(np.all(np.linalg.eigvalsh(P)[:, 0] >= -1e-9 * scale))


def mapped(problem, marginals, rel, member: int = 1, reference: int = 0) -> np.ndarray:
    """The joint marginals at the output times mapped to the relative poses `rel` of `member` in
    member `reference`'s frame (the pair: vehicle 1 in vehicle 2's), symmetric."""
    J = relative_jacobian(rel)
    index = np.concatenate([3 * reference + np.arange(3), 3 * member + np.arange(3)])
    P = J @ marginals.blocks[problem.out_index][:, index][:, :, index] @ np.swapaxes(J, -1, -2)
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def eliminated(problem: Problem, graph, values):
    """The chain marginals of `graph` (on `problem`'s grid and layout) at `values`, or None where it
    cannot be solved."""
    try:
        return ChainMarginals(graph, values, len(problem.grid), problem.layout)
    except RuntimeError:
        return None


def _first_range(problem, member: int) -> int | None:
    """The row of the member's first range (None: it has none)."""
    rows = np.flatnonzero(np.any(problem.range_ends == member, axis=1))
    return int(rows[0]) if len(rows) else None


def _tightened(problem, values, firsts: dict, wide: float):
    """Marginals of the graph with each member of `firsts` (member: the row of a range of its) held
    against that range's other end, `wide` metres wide, then ten times tighter each, down to
    sigma_rho: those that can be solved."""
    while wide >= problem.settings.sigma_rho:
        graph = gtsam.NonlinearFactorGraph(problem.graph)
        for member, first in firsts.items():
            graph.add(_held(problem, values, member, first, wide))
        held = eliminated(problem, graph, values)
        if held is not None:
            yield held
        wide /= 10.0


def _held(problem, values, member: int, first: int, wide: float):
    """A prior holding the optimum's pose of `member` against the other end of its range `first`."""
    a, b = problem.range_ends[first]
    other = b if a == member else a
    k0 = int(problem.range_k[first])
    rel = values.atPose2(problem.key(other, k0)).between(values.atPose2(problem.key(member, k0)))
    return gtsam.BetweenFactorPose2(problem.key(other, k0), problem.key(member, k0), rel,
                                    gtsam.noiseModel.Diagonal.Sigmas(np.array([wide, wide, math.pi])))


def _marginals(problem, values, member: int, first: int, plain=None):
    """Marginals of the graph, then, where the ranges leave the member's pose undetermined (a
    singular or too poorly conditioned system), those of the graph with a prior that holds the
    optimum's pose of the member against the other end of its first range (row `first`), ever
    tighter (from one first range down to sigma_rho): the covariances then say how little is
    known, and the result is flagged. Yields (marginals, regularised) for each that can be solved."""
    plain = eliminated(problem, problem.graph, values) if plain is None else plain
    if plain is not None and plain is not False:
        yield plain, False
    for held in _tightened(problem, values, {member: first}, max(float(problem.range_r[first]), 1.0)):
        yield held, True
