"""The settings of a log given none (relloc.settings.for_log): guesses scaled to its first range, and
odometry sigmas no tighter than the paper's nor than the log's own scatter."""

from dataclasses import replace

import numpy as np
import pytest

from relloc import Settings
from relloc.io.log import ODOM, first_range, log_settings, odometry_scatter
from relloc.settings import for_log
from relloc.sim.fleet import FleetConfig, simulate_fleet
from relloc.sim.simulator import SimConfig, simulate


@pytest.mark.parametrize("sigma_v, sigma_omega", [(0.1, 0.01), (0.01, 0.001), (0.05, 0.1)])
def test_the_scatter_is_the_simulated_noise_and_the_motions_own_change(sigma_v, sigma_omega):
    """Independent, their squares add: the noise's and the noiseless motion's (the same seed)."""
    config = SimConfig(duration=300.0, sigma_v=sigma_v, sigma_omega=sigma_omega)
    motion = np.array(odometry_scatter(simulate(replace(config, sigma_v=0.0, sigma_omega=0.0), 3).log))
    scatter = np.array(odometry_scatter(simulate(config, 3).log))
    assert scatter ** 2 == pytest.approx(np.array([sigma_v, sigma_omega]) ** 2 + motion ** 2, rel=0.1)
    assert np.all(motion < 0.5 * np.array([sigma_v, sigma_omega]))  # smooth at the message rate


def test_the_scatter_is_the_noisiest_vehicles_and_counts_a_commands_steps():
    """Commanded odometry: readings constant but for steps, which the scatter counts (sqrt of half the
    mean squared step); the largest over the vehicles; a fleet's too."""
    log = simulate(SimConfig(duration=100.0, sigma_v=0.0, sigma_omega=0.0), 1).log
    v, w = log.v.copy(), log.omega.copy()
    for vehicle, size in ((1, 0.2), (2, 0.4)):
        rows = np.flatnonzero((log.kind == ODOM) & (log.vehicle == vehicle))
        v[rows] = 0.5
        w[rows] = np.where(np.arange(len(rows)) % 20 < 10, 0.0, size)  # a step of `size` every 10 readings
    stepped = replace(log, v=v, omega=w)
    rows = np.count_nonzero((log.kind == ODOM) & (log.vehicle == 2))
    steps = np.count_nonzero(np.diff(np.arange(rows) % 20 < 10))
    assert odometry_scatter(stepped) == pytest.approx((0.0, 0.4 * np.sqrt(steps / (rows - 1) / 2)))
    fleet = simulate_fleet(FleetConfig(motion=SimConfig(duration=60.0, sigma_omega=0.02), n_vehicles=3), 0).log
    assert odometry_scatter(fleet)[1] == pytest.approx(0.02, rel=0.1)
    assert np.all(np.isnan(odometry_scatter(log.select(log.kind != ODOM))))


def test_a_logs_settings_take_the_larger_of_the_papers_and_its_scatter():
    paper = Settings()
    tight = simulate(SimConfig(duration=60.0, sigma_v=0.01, sigma_omega=0.001), 0).log  # the hardware case's
    loose = simulate(SimConfig(duration=60.0, sigma_v=0.3, sigma_omega=0.05), 0).log
    for log in (tight, loose):
        s = log_settings(log)
        speed, turn = odometry_scatter(log)
        assert s.sigma_v == max(paper.sigma_v, speed) and s.sigma_omega == max(paper.sigma_omega, turn)
        assert s.p0_sigma_xy == pytest.approx(0.1 * first_range(log)) and s.range_kernel == "huber"
    assert log_settings(tight).sigma_v == paper.sigma_v and log_settings(loose).sigma_omega > 0.045
    assert for_log(float("nan")).sigma_omega == paper.sigma_omega  # no odometry: the paper's
