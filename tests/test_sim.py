"""The simulator: seeded, consistent with the model, written and read back unchanged."""

import re

import numpy as np

from relloc import SimConfig, read_log, read_truth, simulate, write_log, write_truth
from relloc.filter import model
from relloc.geometry import wrap
from relloc.io.log import ODOM, RANGE
from relloc.sim.scenario import SCENARIO_DIR


def test_seeded_and_reproducible():
    a, b, c = simulate(seed=5), simulate(seed=5), simulate(seed=6)
    assert np.array_equal(a.log.range, b.log.range, equal_nan=True)
    assert not np.allclose(a.truth.x, c.truth.x)


def test_paper_case_shape():
    sim = simulate(SimConfig(), seed=0)
    assert sim.truth.t[-1] == 100.0 and len(sim.truth.t) == 1001
    assert np.isclose(np.hypot(*sim.truth.x[0, :2]), 100.0)
    assert np.all(np.abs(np.degrees(sim.world[0, :, 2])) <= 20.0)  # heading roughly north
    assert np.count_nonzero(sim.log.kind == RANGE) == 1001


def test_truth_obeys_the_relative_model():
    """Finite differences of the true relative pose equal f(x, true inputs)."""
    cfg = SimConfig(sigma_v=0.0, sigma_omega=0.0, sigma_rho=0.0, rate=100.0, duration=20.0)
    sim = simulate(cfg, seed=2)
    odom = sim.log.select(sim.log.kind == ODOM)
    u = np.column_stack([odom.v[odom.vehicle == 1], odom.v[odom.vehicle == 2],
                         odom.omega[odom.vehicle == 1], odom.omega[odom.vehicle == 2]])
    x, dt = sim.truth.x, 1.0 / cfg.rate
    dx = (x[2:] - x[:-2]) / (2 * dt)
    dx[:, 2] = wrap((x[2:, 2] - x[:-2, 2])) / (2 * dt)
    # central differences at 100 Hz are good to about 1e-6 here (measured 1.3e-6 in px, py)
    np.testing.assert_allclose(dx, model.f(x[1:-1], u[1:-1]), rtol=0, atol=1e-5)


def test_circles_case_starts_one_metre_apart():
    sim = simulate(SimConfig(kind="circles", separation=1.0, speed=0.2, rate=50.0, duration=10.0), seed=0)
    assert abs(np.hypot(*sim.truth.x[0, :2]) - 1.0) < 0.01
    assert np.ptp(np.hypot(sim.truth.x[:, 0], sim.truth.x[:, 1])) > 0.05  # the geometry changes


def test_round_trip(tmp_path):
    sim = simulate(seed=8)
    write_log(sim.log, tmp_path / "log.csv")
    write_truth(sim.truth, tmp_path / "truth.csv")
    log, truth = read_log(tmp_path / "log.csv"), read_truth(tmp_path / "truth.csv")
    for name in sim.log.__dataclass_fields__:
        assert np.array_equal(getattr(log, name), getattr(sim.log, name), equal_nan=True), name
    assert np.array_equal(truth.x, sim.truth.x) and np.array_equal(truth.t, sim.truth.t)


def test_a_case_too_large_to_simulate_is_one_line_naming_its_file(tmp_path, capsys, monkeypatch):
    """A review's find: duration 1e9 s ended in a traceback (7 TiB asked for), rate 1e6 Hz ran on
    unchecked; now each is refused before the work, naming the file and what to change. With 1 GiB
    free (as told): a pair's 100 s (about 7 MiB) and a fleet of four's run, 1e5 s or 1e5 Hz do not."""
    from relloc.cli import main
    from relloc.sim import simulator

    monkeypatch.setattr(simulator, "free_memory", lambda: 2**30)
    text = (SCENARIO_DIR / "paper-mhekf.toml").read_text()
    assert main(["simulate", "paper-mhekf", "--out", str(tmp_path / "fits")]) == 0
    assert main(["simulate", "fleet-4", "--out", str(tmp_path / "fleet")]) == 0
    capsys.readouterr()
    for key, value in (("duration", "1e5"), ("rate", "1e5")):
        case = tmp_path / f"{key}.toml"
        case.write_text(re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", text))
        assert main(["simulate", str(case), "--out", str(tmp_path / key)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"relloc: error: {case}: simulating ") and err.count("\n") == 1, err
        assert "GiB, more than the 1.0 GiB free: shorten duration or lower rate or fine_rate" in err
        assert not (tmp_path / key).exists()
