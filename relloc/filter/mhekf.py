"""The multi-hypothesis EKF: a bank of filters around the first range circle, scored over time."""

from __future__ import annotations

import math
import time

import numpy as np

from relloc.filter.arrival import on_time
from relloc.filter.bank import BankResult, check_memory, run_bank
from relloc.geometry import wrap
from relloc.io.log import ODOM, RANGE, Log, check_log, first_range
from relloc.settings import MAX_N_ETA, Settings


def n_eta_for(rho0: float, sigma_xy: float, coverage: int = 3) -> int:
    """Bearing hypotheses needed so that every point of the range circle lies inside the
    3-sigma ellipse of at least `coverage` neighbouring guesses."""
    if not (rho0 > 0 and sigma_xy > 0 and math.isfinite(rho0) and math.isfinite(sigma_xy)):
        raise ValueError(f"cannot size the hypotheses from rho0 = {rho0} and sigma = {sigma_xy}")
    half_angle = 2.0 * math.asin(min(1.0, 3.0 * sigma_xy / (2.0 * rho0)))
    return max(1, math.ceil(coverage * math.pi / half_angle - 1e-9))


def sampled_psi_sigma(n_psi: int, coverage: int = 3) -> float:
    """Heading sigma at which N_psi evenly spaced headings give the same coverage."""
    return coverage * (2.0 * math.pi / n_psi) / 6.0


def initial_guesses(log: Log, settings: Settings):
    """The MHEKF's x0 (N, 3) and P0 (N, 3, 3) from the first range and the heading rows."""
    # the guesses' circle: the first range; where it is at or below zero (noise on a close pass:
    # vehicle 1 is near, its bearing unknown), a circle of one guess's sigma
    rho0 = first_range(log)
    rho0 = rho0 if rho0 > 0 else settings.p0_sigma_xy
    dpsi0 = log.initial_heading()
    if dpsi0 is not None:
        n_psi = settings.n_psi or 1
    else:
        dpsi0 = 0.0
        n_psi = settings.n_psi or settings.n_psi_auto
    n_eta = settings.n_eta or n_eta_for(rho0, settings.p0_sigma_xy, settings.coverage)
    if not settings.n_eta and n_eta > MAX_N_ETA:  # a fuzz's find: 3.8e9 sized, "use fewer (n_eta, n_psi)" said
        raise ValueError(f"p0_sigma_xy {settings.p0_sigma_xy:g} m on a first range of {rho0:g} m sizes {n_eta} "
                         f"bearing hypotheses, over the {MAX_N_ETA} a bank may hold: a larger p0_sigma_xy, or n_eta")
    sigma_psi = settings.p0_sigma_dpsi
    if n_psi > 1:
        sigma_psi = max(sigma_psi, sampled_psi_sigma(n_psi, settings.coverage))
    check_memory(int(np.count_nonzero((log.kind == ODOM) & (log.vehicle == 2))), n_eta * n_psi, 0)
    eta = 2.0 * np.pi * np.arange(n_eta) / n_eta
    psi = dpsi0 + 2.0 * np.pi * np.arange(n_psi) / n_psi
    eta_g, psi_g = np.meshgrid(eta, psi, indexing="ij")
    x0 = np.stack([rho0 * np.cos(eta_g), rho0 * np.sin(eta_g), wrap(psi_g)], axis=-1).reshape(-1, 3)
    p0 = np.diag([settings.p0_sigma_xy**2, settings.p0_sigma_xy**2, sigma_psi**2])
    return x0, np.broadcast_to(p0, (len(x0), 3, 3)).copy()


def run_mhekf(log: Log, settings: Settings = Settings(), progress: bool | None = False,
              covariances: bool = True, label: str = "filter") -> BankResult:
    """The MHEKF: guesses around the first range circle, run as one bank (progress, covariances,
    label: see run_bank)."""
    check_log(log)
    x0, P0 = initial_guesses(log, settings)
    return run_bank(log, x0, P0, settings, progress, covariances, label)


def offline_bank(log: Log, bank: BankResult, settings: Settings, progress: bool | None = False) -> BankResult:
    """The bank whose hypotheses start the smoother: `bank` (the MHEKF on the log as received), or
    where messages arrived late, the MHEKF on the log in time order (relloc.filter.arrival.on_time;
    a review's find: an arrival column alone changed the candidates and sent a fleet's vehicle to
    another basin, 163 m off, though the graph places every message at its time)."""
    if not log.has_late:
        return bank
    return run_mhekf(on_time(log), settings, progress, covariances=False, label="filter, in time order")


def compile_filter() -> float:
    """Seconds spent making the filter's compiled steps ready (numba: compiled on an install's first
    run, about 10 s, then loaded from its cache in a fraction of one), on a log of four rows: the
    commands call it before the work is timed, so that no step's time holds a compilation."""
    begin = time.perf_counter()
    nan = math.nan
    log = Log.from_rows([0.0, 0.0, 0.5, 1.0], [ODOM, ODOM, RANGE, ODOM], [1, 2, 0, 2], [1.0, 1.0, nan, 1.0],
                        [0.0, 0.0, nan, 0.0], [nan, nan, 5.0, nan], [nan] * 4)
    for coordinates in ("polar", "cartesian"):
        run_mhekf(log, Settings(coordinates=coordinates, n_eta=2, n_psi=1))
    return time.perf_counter() - begin
