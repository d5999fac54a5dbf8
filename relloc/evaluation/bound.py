"""The Cramer-Rao bound of the smoother's batch problem: the graph linearised at the true trajectories."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Y

from relloc.geometry import interp_pose
from relloc.smoother.covariance import eliminated, mapped
from relloc.smoother.graph import Problem


def cramer_rao(problem: Problem, t_world, world) -> np.ndarray:
    """Cramer-Rao bound of the relative pose at the output times (K, 3, 3): `problem`'s graph
    linearised at the true trajectories. `world` (T, 2, 3) holds [north, east, heading] of vehicles
    1 and 2 at t_world.

    The graph's own marginals however wide (where the data leave the bearing undetermined the
    bound says so), never the covariances' regularised fallback; inf where the graph cannot be solved."""
    values = gtsam.Values()
    poses = [interp_pose(problem.grid, t_world, world[:, v]) for v in range(2)]
    origin = gtsam.Pose2(*poses[1][0]).inverse()
    for k in range(len(problem.grid)):
        values.insert(X(k), origin.compose(gtsam.Pose2(*poses[1][k])))
        values.insert(Y(k), origin.compose(gtsam.Pose2(*poses[0][k])))
    marginals = eliminated(problem, problem.graph, values)
    if marginals is None:
        return np.full((len(problem.out_index), 3, 3), np.inf)
    return mapped(problem, marginals, problem.relative_poses(values))
