"""Noise levels from the log itself (--auto-noise): variance components from the smoother's residuals.

Users of real logs rarely know sigma_rho or their odometry's noise. Each round smooths the log,
then rescales the range sigma and the odometry sigmas (sigma_v and sigma_omega together) so that
each group's whitened residuals match its redundancy (Foerstner's variance-component estimate):
scale^2 = sum of squared whitened residuals / (dimensions - what the fit absorbed), a factor's
share absorbed being its leverage tr(A Sigma A^T), Sigma the joint marginal of its poses.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from relloc.filter.mhekf import run_mhekf
from relloc.settings import Settings
from relloc.smoother.graph import Chain, Problem
from relloc.smoother.marginals import ChainMarginals
from relloc.smoother.solve import choose, optimise


@dataclass(frozen=True)
class NoiseRound:
    """One round: the sigmas after it, whether the odometry's were estimated, each group's scale
    (the factor its sigmas were off by) and redundancy (dimension less leverage)."""

    sigma_rho: float
    sigma_v: float
    sigma_omega: float
    odometry_estimated: bool
    range_scale: float
    range_redundancy: float
    odometry_scale: float
    odometry_redundancy: float


@dataclass(frozen=True)
class NoiseEstimate:
    settings: Settings  # the input settings with sigma_rho, sigma_v, sigma_omega replaced
    rounds: list  # NoiseRound, one per round

    def to_json(self) -> dict:
        s = self.settings
        return {"sigma_rho": s.sigma_rho, "sigma_v": s.sigma_v, "sigma_omega": s.sigma_omega,
                "rounds": [asdict(r) for r in self.rounds]}


def _group(factors, values, marginals) -> tuple[float, float]:
    """Sum of squared whitened residuals of some factors, and their redundancy (dimension less leverage)."""
    chi2, redundancy = 0.0, 0.0
    for f in factors:
        a, b = f.linearize(values).jacobian()
        cov = marginals.joint(tuple(f.keys()))
        chi2 += float(b @ b)
        redundancy += len(b) - float(np.trace(a @ cov @ a.T))
    return chi2, redundancy


MIN_REDUNDANCY = 30.0  # below this a group's scale is too uncertain (about 13 %) to apply


def variance_scales(problem: Chain, values) -> dict:
    """The factors by which sigma_rho and the odometry sigmas are off, with each group's redundancy."""
    marginals = ChainMarginals(problem.graph, values, len(problem.grid), problem.layout)
    (r2, r_red), (o2, o_red) = (_group(g, values, marginals) for g in (problem.range_factors, problem.odometry_factors))
    return {"range_scale": float(np.sqrt(r2 / r_red)) if r_red > 0 else 1.0, "range_redundancy": r_red,
            "odometry_scale": float(np.sqrt(o2 / o_red)) if o_red > 0 else 1.0, "odometry_redundancy": o_red}


def estimate_noise(log, settings: Settings = Settings(), rounds: int = 6, tolerance: float = 0.02,
                   progress: bool | None = False) -> NoiseEstimate:
    """Alternate smoothing and rescaling until both scales are within `tolerance` of one.

    A group whose redundancy is under MIN_REDUNDANCY keeps its sigmas: typically the odometry,
    whose errors the ranges barely check (each interval's increment is free to absorb its own
    error; on the paper case its redundancy is about 7 against about 990 for the ranges)."""
    bank = run_mhekf(log, settings, progress)
    values = choose(log, bank, settings, progress=progress).best.values
    return noise_rounds(lambda s: Problem(log, s), values, settings, rounds, tolerance)


def noise_rounds(build, values, settings: Settings, rounds: int = 6, tolerance: float = 0.02) -> NoiseEstimate:
    """estimate_noise's rounds from an optimum `values` of the graph `build(settings)` (a Chain:
    the pair's Problem or a fleet's), each solved from the last round's optimum: the graph's keys
    do not change with its noise."""
    history = []
    s = settings
    for _ in range(rounds):
        problem = build(s)
        values, _ = optimise(problem, values)
        scales = variance_scales(problem, values)
        if scales["range_redundancy"] < MIN_REDUNDANCY:
            raise ValueError(f"too few ranges to estimate sigma_rho from the log "
                             f"(redundancy {scales['range_redundancy']:.1f})")
        k_rho = scales["range_scale"]
        estimated = scales["odometry_redundancy"] >= MIN_REDUNDANCY
        k_odom = scales["odometry_scale"] if estimated else 1.0
        s = s.replace(sigma_rho=s.sigma_rho * k_rho, sigma_v=s.sigma_v * k_odom, sigma_omega=s.sigma_omega * k_odom)
        history.append(NoiseRound(s.sigma_rho, s.sigma_v, s.sigma_omega, estimated, **scales))
        if abs(k_rho - 1) < tolerance and abs(k_odom - 1) < tolerance:
            break
    return NoiseEstimate(s, history)
