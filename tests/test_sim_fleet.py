"""The fleet simulator (relloc.sim.fleet): seeded, its ranges the truth's distances within the radius
and the link windows, its odometry the truth's motion, its files read back, the CLI end to end."""

import math
from dataclasses import replace

import numpy as np
import pytest

from relloc.cli import main
from relloc.geometry import relative_pose
from relloc.io.fleet import pair_truth, read_fleet_log, read_world_truth, write_fleet_log, write_world_truth
from relloc.io.log import HEADING, ODOM, RANGE
from relloc.sim.fleet import FleetConfig, inside, link_windows, simulate_fleet
from relloc.sim.scenario import ScenarioError, load_scenario
from relloc.sim.simulator import SimConfig
from relloc.studies.sweep import load_sweep

EXACT = SimConfig(sigma_v=0.0, sigma_omega=0.0, sigma_rho=0.0, fine_rate=200.0)
COLUMNS = ("t", "kind", "vehicle", "peer", "v", "omega", "range", "psi", "arrival")


def same(a, b) -> bool:
    return a.vehicles == b.vehicles and all(np.array_equal(getattr(a, c), getattr(b, c), equal_nan=True)
                                            for c in COLUMNS)


def distances(sim, log=None):
    """Each range of the log with the truth's distance between its two ends at its time."""
    log = log or sim.log
    r = np.flatnonzero(log.kind == RANGE)
    true = []
    for i in r:
        a, b = (sim.truth[log.vehicles[j]] for j in (log.vehicle[i], log.peer[i]))
        k = np.searchsorted(a[:, 0], log.t[i])
        assert a[k, 0] == log.t[i]  # ranges are taken at the truth's times
        true.append(math.hypot(a[k, 1] - b[k, 1], a[k, 2] - b[k, 2]))
    return log.range[r], np.array(true)


def test_a_seed_gives_one_fleet_and_another_seed_another():
    cfg = FleetConfig(replace(EXACT, duration=30.0, sigma_rho=1.0), n_vehicles=5, radius=150.0, unseen_mean=5.0,
                      loss=0.2)
    one, two, other = simulate_fleet(cfg, 4), simulate_fleet(cfg, 4), simulate_fleet(cfg, 5)
    assert same(one.log, two.log) and one.log.vehicles == ("1", "2", "3", "4", "5")
    assert all(np.array_equal(one.truth[k], two.truth[k]) for k in one.truth)
    assert not same(one.log, other.log)


def test_noiseless_ranges_are_the_truths_distances_and_only_within_the_radius():
    cfg = FleetConfig(EXACT, n_vehicles=4, spacing=80.0, columns=2, radius=100.0, range_rate=5.0)
    sim = simulate_fleet(cfg, 2)
    measured, true = distances(sim)
    np.testing.assert_allclose(measured, true, rtol=0, atol=1e-9)
    assert true.max() <= 100.0 and len(true) > 100
    # with the links always in sight and nothing lost, every sample within the radius is ranged
    world = np.stack([sim.truth[k] for k in sim.log.vehicles], axis=1)  # (T, N, 4)
    step, expected = 2, 0  # 10 Hz odometry, 5 Hz ranges
    for i, (a, b) in enumerate(((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))):
        d = np.hypot(*(world[i % step::step, a, 1:3] - world[i % step::step, b, 1:3]).T)
        expected += int(np.sum(d <= 100.0))
    assert len(true) == expected
    assert {p[:2] for p in sim.log.ranged_pairs()} >= {("1", "2"), ("1", "3")}  # the sides, 80 m apart at first


def test_odometry_integrates_to_the_truths_motion():
    sim = simulate_fleet(FleetConfig(EXACT, n_vehicles=3), 1)
    log = sim.log
    for i, name in enumerate(log.vehicles):
        mine = (log.kind == ODOM) & (log.vehicle == i)
        t, v, w = log.t[mine], log.v[mine], log.omega[mine]
        truth = sim.truth[name]
        assert np.array_equal(t, truth[:, 0])

        def integral(rate):
            return np.concatenate([[0.0], np.cumsum(0.5 * np.diff(t) * (rate[1:] + rate[:-1]))])

        psi = truth[0, 3] + integral(w)
        np.testing.assert_allclose(psi, np.unwrap(truth[:, 3]), atol=1e-4)
        np.testing.assert_allclose(truth[0, 1] + integral(v * np.cos(psi)), truth[:, 1], atol=5e-3)  # over ~500 m
        np.testing.assert_allclose(truth[0, 2] + integral(v * np.sin(psi)), truth[:, 2], atol=5e-3)
        heading = (log.kind == HEADING) & (log.vehicle == i)
        assert np.sum(heading) == 1 and log.t[heading][0] == 0.0


def test_link_windows_spells_and_seen_share_are_the_markov_processes():
    seen, unseen, duration = 20.0, 5.0, 2000.0
    lengths = {True: [], False: []}
    covered = 0.0
    for i in range(40):
        spans = link_windows(duration, seen, unseen, np.random.default_rng([9, i]))
        assert np.all(np.diff(spans.ravel()) >= 0) and spans[0, 0] >= 0 and spans[-1, 1] <= duration
        covered += np.sum(spans[:, 1] - spans[:, 0])
        whole = (spans[:, 0] > 0) & (spans[:, 1] < duration)  # not cut by the ends
        lengths[True] += list((spans[:, 1] - spans[:, 0])[whole])
        lengths[False] += list(spans[1:, 0] - spans[:-1, 1])
    p, tau, total = seen / (seen + unseen), seen * unseen / (seen + unseen), 40 * duration
    band = 4 * math.sqrt(2 * p * (1 - p) * tau / total)  # the time average of a two-state Markov process
    assert abs(covered / total - p) < band
    for state, mean in ((True, seen), (False, unseen)):
        x = np.array(lengths[state])
        assert abs(x.mean() - mean) < 4 * mean / math.sqrt(len(x)), (state, x.mean(), len(x))
    assert np.array_equal(link_windows(50.0, seen, 0.0, np.random.default_rng(0)), [[0.0, 50.0]])  # always seen


def test_a_link_never_in_sight_has_no_ranges():
    """A fuzz's find: fleet-4 cut to 5 s crashed (IndexError) at seeds 2, 4 and 8, a link there never
    in sight; now that link has no ranges, as one out of radius."""
    cfg = load_scenario("fleet-4").fleet
    cfg = replace(cfg, motion=replace(cfg.motion, duration=5.0))
    assert not inside(np.array([0.0, 1.0]), np.empty((0, 2))).any()
    for seed in (2, 4, 8):
        sim = simulate_fleet(cfg, seed)
        unseen = [pair for pair, spans in sim.windows.items() if not len(spans)]
        assert unseen, seed
        log, r = sim.log, sim.log.kind == RANGE
        for a, b in unseen:
            ia, ib = log.vehicles.index(a), log.vehicles.index(b)
            assert not np.any(r & (np.minimum(log.vehicle, log.peer) == min(ia, ib))
                              & (np.maximum(log.vehicle, log.peer) == max(ia, ib)))


def test_a_fleets_ranges_come_in_its_windows_less_its_loss():
    cfg = FleetConfig(replace(EXACT, duration=400.0, fine_rate=50.0), n_vehicles=6, seen_mean=20.0, unseen_mean=5.0,
                      loss=0.25, range_rate=2.0)
    sim = simulate_fleet(cfg, 3)
    log, r = sim.log, sim.log.kind == RANGE
    kept_seen = lost = slots_all = 0
    for (a, b), spans in sim.windows.items():
        ia, ib = log.vehicles.index(a), log.vehicles.index(b)
        mine = r & (np.minimum(log.vehicle, log.peer) == ia) & (np.maximum(log.vehicle, log.peer) == ib)
        assert inside(log.t[mine], spans).all()  # no range out of sight
        i = list(sim.windows).index((a, b))
        slots = np.arange(i % 5, 4001, 5) / 10.0  # the link's turn in each 2 Hz period
        seen_slots, slots_all = int(inside(slots, spans).sum()), slots_all + len(slots)
        kept_seen += seen_slots
        lost += seen_slots - int(mine.sum())
        assert set(log.vehicle[mine]) == {ia, ib}  # both ends start ranges
    links, p = len(sim.windows), 0.8
    assert links == 15
    share = kept_seen / slots_all
    assert abs(share - p) < 4 * math.sqrt(2 * p * (1 - p) * 4.0 / (links * 400.0))
    assert abs(lost / kept_seen - 0.25) < 4 * math.sqrt(0.25 * 0.75 / kept_seen)


def test_the_written_files_read_back_and_a_pairs_truth_is_its_geometry(tmp_path):
    cfg = FleetConfig(replace(EXACT, duration=60.0, headings=True), n_vehicles=4, radius=160.0, unseen_mean=3.0)
    sim = simulate_fleet(cfg, 7)
    write_fleet_log(sim.log, tmp_path / "log.csv")
    write_world_truth(sim.truth, tmp_path / "truth.csv")
    back = read_fleet_log(tmp_path / "log.csv")
    assert same(back, sim.log)
    truth = read_world_truth(tmp_path / "truth.csv")
    assert set(truth) == set(sim.truth) and all(np.array_equal(truth[k], sim.truth[k]) for k in truth)
    pair = back.pair("2", "3")
    geometry = pair_truth(truth, "2", "3")
    world = np.stack([sim.truth["2"][:, 1:], sim.truth["3"][:, 1:]], axis=1)
    np.testing.assert_allclose(geometry.x, relative_pose(world), atol=1e-9)
    ranges = pair.kind == RANGE
    assert ranges.sum() > 50
    np.testing.assert_allclose(pair.range[ranges], np.hypot(*geometry.at(pair.t[ranges])[:, :2].T), atol=1e-9)
    odom2 = (back.kind == ODOM) & (back.vehicle == back.vehicles.index("2"))
    assert np.array_equal(pair.v[(pair.kind == ODOM) & (pair.vehicle == 1)], back.v[odom2])


def test_circles_put_odd_ids_on_radius1_and_even_on_radius2():
    sim = simulate_fleet(FleetConfig(replace(EXACT, kind="circles", speed=1.0, duration=20.0), n_vehicles=3,
                                     spacing=3.0), 0)
    for name, radius, centre in (("1", 0.6, (0.0, 0.0)), ("2", 0.5, (0.0, 3.0)), ("3", 0.6, (-3.0, 0.0))):
        r = np.hypot(sim.truth[name][:, 1] - centre[0], sim.truth[name][:, 2] - centre[1])
        np.testing.assert_allclose(r, radius, atol=1e-4)


def test_fleet_4_never_ranges_vehicles_1_and_4_directly():
    scenario = load_scenario("fleet-4")
    assert scenario.fleet.motion == scenario.sim and scenario.fleet.n_vehicles == 4
    for seed in range(6):
        pairs = {p[:2] for p in simulate_fleet(scenario.fleet, seed).log.ranged_pairs()}
        assert {("1", "2"), ("2", "3"), ("3", "4")} <= pairs and ("1", "4") not in pairs


def test_the_pair_scenarios_have_no_fleet():
    for name in ("paper-single", "paper-mhekf", "paper-hardware", "dropout-rate", "mrclam"):
        assert load_scenario(name).fleet is None


SIM = ('[simulation]\nkind = "random"\nduration = 10.0\nrate = 10.0\nsigma_v = 0.1\nsigma_omega = 0.01\n'
       'sigma_rho = 1.0\n')


@pytest.mark.parametrize("text, message", [
    (SIM + "[fleet]\nn_vehicles = 3\nradius_m = 4.0\n", "[fleet] unknown key(s) radius_m"),
    (SIM + "[fleet]\nn_vehicles = 1\n", "[fleet] n_vehicles must be a whole number in [2, 255], got 1"),
    # a review's: these had other words, or none of the value, or none of the key's bound
    (SIM + "[fleet]\nn_vehicles = 0\n", "[fleet] n_vehicles must be a whole number in [2, 255], got 0"),
    (SIM + "[fleet]\nn_vehicles = 300\n", "[fleet] n_vehicles must be a whole number in [2, 255], got 300"),
    (SIM + "[fleet]\nn_vehicles = 3.0\n", "[fleet] n_vehicles must be a whole number, got 3.0"),
    (SIM + "[fleet]\nn_vehicles = 3\nradius = 0.0\n", "[fleet] radius must be > 0, got 0.0"),
    (SIM + "[fleet]\nn_vehicles = 3\nspacing = -5.0\n", "[fleet] spacing must be > 0, got -5.0"),
    (SIM + "[fleet]\nn_vehicles = 3\nrange_rate = 0.0\n", "[fleet] range_rate must be > 0, got 0.0"),
    (SIM + "[fleet]\nn_vehicles = 3\ncolumns = 0\n", "[fleet] columns must be a whole number >= 1, got 0"),
    (SIM + "[fleet]\nspacing = 10.0\n", "[fleet] missing key(s) n_vehicles"),
    (SIM + "[fleet]\nn_vehicles = 3\nloss = 1.0\n", "[fleet] loss must be in [0, 1)"),
    (SIM + "[fleet]\nn_vehicles = 3\nrange_rate = 3.0\n", "[fleet] range_rate 3 Hz must divide the odometry rate"),
    (SIM + "[fleet]\nn_vehicles = 3\nmotion = \"x\"\n", "[fleet] unknown key(s) motion"),
    (SIM + "separation = 5.0\n[fleet]\nn_vehicles = 3\n", "[simulation] separation is a pair's"),
    ("[estimator]\nsigma_rho = 1.0\n[fleet]\nn_vehicles = 3\n", "a [fleet] table needs a [simulation] table"),
    ("fleet = 3\n" + SIM, "fleet must be a table [fleet]"),
])
def test_a_bad_fleet_table_names_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value)


def test_a_sweep_of_a_fleet_scenario_is_a_fleet_sweep(tmp_path):
    """Its runs are fleet runs (tests/test_fleet_studies.py runs them), the fleet's size their parameter."""
    path = tmp_path / "s.toml"
    path.write_text(SIM + "[fleet]\nn_vehicles = 3\n[sweep]\nrange_loss = [0.0, 0.5]\n")
    sweep = load_sweep(path)
    assert sweep.case == sweep.scenario.fleet and sweep.case.n_vehicles == 3
    assert [(p.n_vehicles, p.range_loss) for p, _ in sweep.runs()[::10]] == [(3, 0.0), (3, 0.5)]


def test_relloc_simulate_writes_a_fleet_log_and_its_world_truth(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "fleet-4", "--seed", "2", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["log.csv", "truth.csv"]
    assert "4 vehicles, 3 pairs ranged" in capsys.readouterr().out
    log, truth = read_fleet_log(out / "log.csv"), read_world_truth(out / "truth.csv")
    direct = simulate_fleet(load_scenario("fleet-4").fleet, 2)
    assert same(log, direct.log) and all(np.array_equal(truth[k], direct.truth[k]) for k in truth)

    assert main(["simulate", "fleet-4", "--seed", "2", "--out", str(tmp_path / "lossy"), "--range-loss", "0.5",
                 "--late", "0.2", "--outliers", "0.1"]) == 0
    lossy = read_fleet_log(tmp_path / "lossy" / "log.csv")
    for a, b, n in log.ranged_pairs():
        kept = dict(((x, y), m) for x, y, m in lossy.ranged_pairs())[a, b]
        assert abs(kept / n - 0.5) < 4 * math.sqrt(0.25 / n), (a, b, kept, n)
    assert np.any(lossy.arrival > lossy.t)
    assert np.array_equal(lossy.v[lossy.kind == ODOM], log.v[log.kind == ODOM])  # odometry untouched


@pytest.mark.parametrize("option", [["--bursts", "2"], ["--odom1-loss", "0.2"], ["--burst-length", "3"],
                                    ["--burst-target", "both"]])
def test_a_pairs_dropouts_on_a_fleet_end_in_one_line(tmp_path, capsys, option):
    assert main(["simulate", "fleet-4", "--out", str(tmp_path / "sim"), *option]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{option[0]}: a pair's dropout;" in err[0]  # the option given, not both
    assert not (tmp_path / "sim").exists()
