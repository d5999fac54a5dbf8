"""The right basin: which optimum, or which final position, counts as the right answer."""

from __future__ import annotations

import numpy as np

from relloc.evaluation.bound import truth_values
from relloc.io.log import Truth
from relloc.smoother.fleet import FleetProblem, FleetResult, solved
from relloc.smoother.graph import Problem
from relloc.smoother.solve import SmoothResult, solve

BASIN_M = 5.0  # a filter run "ends in the right basin" when its final position error is within this


def ends_in_basin(final_error):
    """A filter run (or runs: an array) ends in the right basin: its final position error within BASIN_M."""
    return np.asarray(final_error) <= BASIN_M


def truth_optimum(problem: Problem, truth: Truth) -> SmoothResult:
    """The optimum the smoother's graph reaches when started from the truth: the right basin's."""
    return solve(problem, truth.t, truth.x)


def same_basin(a: SmoothResult, b: SmoothResult) -> bool:
    """Two smoothed trajectories are the same optimum: never apart by more than one position sigma of b."""
    sigma = np.sqrt(b.P[:, 0, 0] + b.P[:, 1, 1])
    return bool(np.all(np.hypot(*(a.x[:, :2] - b.x[:, :2]).T) < sigma))


def fleet_truth_optimum(problem: FleetProblem, truth: dict) -> FleetResult:
    """The optimum the fleet's graph reaches when started from the truth (world records): the right basin's."""
    return solved(problem, truth_values(problem, truth), covariance=True)


def same_fleet_basin(a: FleetResult, b: FleetResult) -> bool:
    """Two fleet optima are the same: no vehicle ever apart by more than one position sigma of b."""
    sigma = np.sqrt(b.P[..., 0, 0] + b.P[..., 1, 1])
    return bool(np.all(np.hypot(*np.moveaxis(a.x[..., :2] - b.x[..., :2], -1, 0)) < sigma))
