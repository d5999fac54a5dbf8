"""The Cramer-Rao bound of the smoother's batch problem: the graph linearised at the true trajectories.

One path for a pair (cramer_rao) and a fleet (fleet_cramer_rao): the true poses as the graph's
values (truth_values), its joint marginals there, mapped to each member's pose in member 0's frame."""

from __future__ import annotations

import gtsam
import numpy as np

from relloc.geometry import interp_pose, relative_pose
from relloc.io.fleet import frame_truth
from relloc.smoother.covariance import eliminated, mapped
from relloc.smoother.graph import Chain, Problem


def truth_values(chain: Chain, truth: dict) -> gtsam.Values:
    """Every member's true pose at every grid step in the graph's frame (member 0's true pose at the
    grid's start at the origin); `truth`: world records id -> (T, 4) t, x, y, psi (io.fleet's form)."""
    poses = frame_truth(truth, chain.names[0], float(chain.grid[0]))
    values = gtsam.Values()
    for j, name in enumerate(chain.names):
        for k, pose in enumerate(interp_pose(chain.grid, truth[name][:, 0], poses[name])):
            values.insert(chain.key(j, k), gtsam.Pose2(*pose))
    return values


def chain_bound(chain: Chain, truth: dict, pairs=None) -> np.ndarray:
    """The bound (len(pairs), K, 3, 3) at the output times of each (member, reference)'s pose in the
    reference's frame (default: every member but 0 in member 0's, in chain order); inf where the
    graph at the truth cannot be solved, and at the rows where its marginals are not a covariance
    (a singular graph that QR still answers: not finite or not positive definite)."""
    pairs = [(j, 0) for j in range(1, chain.layout.m)] if pairs is None else list(pairs)
    values = truth_values(chain, truth)
    marginals = eliminated(chain, chain.graph, values)
    if marginals is None:
        return np.full((len(pairs), len(chain.out_index), 3, 3), np.inf)
    poses = chain.poses(values)
    out = np.stack([mapped(chain, marginals, relative_pose(np.stack([poses[j], poses[ref]], axis=-2)), j, ref)
                    for j, ref in pairs])
    finite = np.isfinite(out).all(axis=(-2, -1))
    bad = ~finite
    bad[finite] = np.linalg.eigvalsh(out[finite])[:, 0] <= 0
    out[bad] = np.inf
    return out


def cramer_rao(problem: Problem, t_world, world) -> np.ndarray:
    """Cramer-Rao bound of the relative pose at the output times (K, 3, 3): `problem`'s graph
    linearised at the true trajectories. `world` (T, 2, 3) holds [north, east, heading] of vehicles
    1 and 2 at t_world.

    The graph's own marginals however wide (where the data leave the bearing undetermined the
    bound says so), never the covariances' regularised fallback; inf where the graph cannot be solved."""
    t_world = np.asarray(t_world, dtype=float)
    records = {name: np.column_stack([t_world, world[:, v]]) for v, name in enumerate(("1", "2"))}
    return chain_bound(problem, records)[0]  # the pair's members: vehicle 2 ("2"), vehicle 1 ("1")


def fleet_cramer_rao(problem, truth: dict, pairs=None) -> np.ndarray:
    """Cramer-Rao bound (m - 1, K, 3, 3) of each vehicle's pose in the frame vehicle's frame at the
    output times, in problem.names[1:] order (a FleetResult's P's): the fleet's graph (a
    smoother.fleet.FleetProblem) linearised at the world truth `truth` (id -> t, x, y, psi).
    `pairs`: (one, two) vehicle ids instead, one's pose in two's frame for each."""
    if pairs is not None:
        pairs = [(problem.names.index(one), problem.names.index(two)) for one, two in pairs]
    return chain_bound(problem, truth, pairs)
