"""The smoother's covariances: the chain marginals at an optimum mapped to vehicle 2's frame, with a
regularised fallback where the ranges leave the relative pose undetermined."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Y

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


def covariances(problem: Problem, values, rel):
    """Covariances (K, 3, 3) of the relative poses `rel` in vehicle 2's frame, from the joint
    marginals of the graph linearised at `values`; and whether it was regularised."""
    for marginals, regularised in _marginals(problem, values):
        P = mapped(problem, marginals, rel)
        # QR answers even for a truly undetermined bearing: take its answer only if somewhere it
        # places vehicle 1 better than anywhere on the first range's circle (a bearing left
        # undetermined leaves every row wider than that; a long blind spell widens only its own)
        if not regularised and not np.min(P[:, 0, 0] + P[:, 1, 1]) < max(problem.first_range, problem.settings.sigma_rho) ** 2:
            continue
        return P, regularised
    raise ValueError("the ranges and odometry leave vehicle 1's pose undetermined: no covariance can be given")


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


def _marginals(problem: Problem, values):
    """Marginals of the graph, then, where the ranges leave the relative pose undetermined (a
    singular or too poorly conditioned system), those of the graph with a prior that holds
    the optimum's relative pose at the first range, ever tighter (from one first range down to
    sigma_rho): the covariances then say how little is known, and the result is flagged.
    Yields (marginals, regularised) for each that can be solved."""
    plain = eliminated(problem, problem.graph, values)
    if plain is not None:
        yield plain, False
    k0 = problem.k0
    rel = values.atPose2(X(k0)).between(values.atPose2(Y(k0)))
    wide = max(problem.first_range, 1.0)
    while wide >= problem.settings.sigma_rho:
        graph = gtsam.NonlinearFactorGraph(problem.graph)
        graph.add(gtsam.BetweenFactorPose2(X(k0), Y(k0), rel,
                                           gtsam.noiseModel.Diagonal.Sigmas(np.array([wide, wide, math.pi]))))
        held = eliminated(problem, graph, values)
        if held is not None:
            yield held, True
        wide /= 10.0
