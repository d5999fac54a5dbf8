"""The factor-graph smoother: relative covariance mapping, accuracy, choice, and relloc process."""

import json
import math

import gtsam
import numpy as np
import pytest
from dense import dense_joint

from relloc import Settings, SimConfig, run_mhekf, simulate
from relloc.cli import main
from relloc.evaluation.bound import cramer_rao
from relloc.evaluation.metrics import errors, rms_sigmas, rmse
from relloc.geometry import wrap
from relloc.io.log import ODOM, RANGE, first_range
from relloc.settings import PAPER_FILTER
from relloc.smoother import marginals
from relloc.smoother.covariance import with_covariance
from relloc.smoother.graph import Problem, relative_jacobian
from relloc.smoother.solve import (
    choose,
    gauss_newton,
    levenberg_marquardt,
    restarted,
    restarted_coarse,
    smooth,
    solve,
)


def contract(p2, p1):
    r = p2.between(p1)
    return np.array([r.x(), r.y(), r.theta()])


def test_relative_jacobian_against_finite_differences():
    rng = np.random.default_rng(3)
    for _ in range(5):
        p2 = gtsam.Pose2(*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi))
        p1 = gtsam.Pose2(*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi))
        J = relative_jacobian(contract(p2, p1)[None])[0]
        fd = np.zeros((3, 6))
        for i in range(6):
            d = np.zeros(6)
            d[i] = 1e-6
            plus = contract(p2.retract(d[:3]), p1.retract(d[3:]))
            minus = contract(p2.retract(-d[:3]), p1.retract(-d[3:]))
            fd[:, i] = (plus - minus) / 2e-6
        assert np.allclose(J, fd, rtol=1e-6, atol=1e-6)


def _range_fix(start, points=((0.0, 0.0), (10.0, 0.0), (0.0, 10.0))) -> tuple:
    """One pose ranged to held points from `start`, its heading held where there are several:
    (graph, values, ordering)."""
    graph, values, ordering = gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.Ordering()
    truth = np.array([3.0, 4.0])
    for i, point in enumerate(np.array(points)):
        key = gtsam.symbol("l", i)
        graph.add(gtsam.PriorFactorPoint2(key, point, gtsam.noiseModel.Isotropic.Sigma(2, 1e-3)))
        graph.add(gtsam.RangeFactor2D(1, key, float(np.hypot(*(truth - point))), gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
        values.insert(key, point)
        ordering.push_back(key)
    if len(points) > 1:
        graph.add(gtsam.PriorFactorPose2(1, gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas([1e3, 1e3, 0.1])))
    values.insert(1, gtsam.Pose2(*start, 0.0))
    ordering.push_back(1)
    return graph, values, ordering


@pytest.mark.parametrize("start, overshoots", [((5.0, 6.0), False), ((11.44, 0.32), True)])
def test_gauss_newton_reaches_levenberg_marquardts_optimum_and_falls_back_where_a_step_overshoots(start, overshoots):
    """The fleet search's solver: Gauss-Newton's full steps while they lower the cost, LM from the
    last lower point where one does not (from (11.44, 0.32) the first full step raises the cost)."""
    graph, values, ordering = _range_fix(start)
    first = gtsam.GaussNewtonOptimizer(graph, values, gtsam.GaussNewtonParams())
    before = first.error()
    first.iterate()
    assert (first.error() > before) == overshoots
    got, iterations = gauss_newton(graph, values, ordering)
    want, _ = levenberg_marquardt(graph, values, ordering)
    assert iterations >= 1 and graph.error(got) <= graph.error(want) + 1e-9
    assert np.allclose(got.atPose2(1).translation(), [3.0, 4.0], atol=1e-6)
    assert np.allclose(got.atPose2(1).translation(), want.atPose2(1).translation(), atol=1e-6)


def test_gauss_newton_solves_what_only_damping_determines():
    """One range alone leaves the pose undetermined: Gauss-Newton's system cannot be solved, LM's
    damped one can, and the search's solver goes on with it rather than give the start up."""
    graph, values, ordering = _range_fix((1.0, 1.0), points=((0.0, 0.0),))
    with pytest.raises(RuntimeError):
        gtsam.GaussNewtonOptimizer(graph, values, gtsam.GaussNewtonParams()).iterate()
    got, _ = gauss_newton(graph, values, ordering)
    want, _ = levenberg_marquardt(graph, values, ordering)
    assert graph.error(got) < 1e-12 and np.allclose(got.atPose2(1).translation(), want.atPose2(1).translation())
    assert np.hypot(*got.atPose2(1).translation()) == pytest.approx(5.0)


def test_smoother_beats_the_filter_and_writes_one_row_per_vehicle2_odom():
    sim = simulate(seed=2)
    settings = Settings(n_eta=36)
    bank = run_mhekf(sim.log, settings)
    result = smooth(sim.log, bank, settings, hypothesis=bank.winner("likelihood"))
    v2 = np.unique(sim.log.t[(sim.log.kind == ODOM) & (sim.log.vehicle == 2)])
    assert np.array_equal(result.t, v2)
    assert np.all(np.linalg.eigvalsh(result.P) > 0) and np.all(np.abs(result.x[:, 2]) <= np.pi)
    pos_s, hdg_s = rmse(errors(result.t, result.x, sim.truth))
    pos_f, hdg_f = rmse(errors(*bank.estimate("likelihood")[:2], sim.truth))
    assert pos_s < 0.6 * pos_f and hdg_s < 0.6 * hdg_f, (pos_s, pos_f, hdg_s, hdg_f)
    assert pos_s < 4.0  # measured 3.15 m
    assert result.cost < result.initial_cost and result.iterations >= 1


def test_graph_choice_fixes_a_bad_chi_count_choice():
    """Seed 2: the paper's EKF's chi-count picks a hypothesis 30 m off at the end; the graph's choice
    is right (relloc's default polar filter picks a right one here)."""
    sim = simulate(seed=2)
    settings = Settings(n_eta=36, **PAPER_FILTER)
    bank = run_mhekf(sim.log, settings)
    k = bank.winner("chi")
    assert np.hypot(*(bank.x[-1, k, :2] - sim.truth.x[-1, :2])) > 20
    choice = choose(sim.log, bank, settings)
    assert len(choice.candidates) == settings.top_k
    assert choice.best.cost == min(c.cost for c in choice.candidates)
    assert np.hypot(*(choice.best.x[-1, :2] - sim.truth.x[-1, :2])) < 5
    assert not choice.ambiguous


def test_equal_circles_are_flagged_ambiguous():
    """Two equal circles keep the relative pose still: every bearing fits the ranges about alike.
    The candidates slide to the same point of a nearly flat cost (with a multifrontal Cholesky
    elimination they stopped apart, at higher costs: that solver's inaccuracy on this system,
    which a QR elimination does not share), 11.5 m from the truth: what must hold is that the
    answer says it does not know, flagged and with a covariance that covers its error."""
    cfg = SimConfig(kind="circles", duration=20.0, rate=10.0, separation=10.0, speed=1.0, radius1=5.0,
                    radius2=5.0, sigma_v=0.01, sigma_omega=0.001, sigma_rho=0.05)
    sim = simulate(cfg, seed=0)
    settings = Settings(n_eta=12, p0_sigma_xy=1.0, sigma_rho=0.05, sigma_v=0.01, sigma_omega=0.001)
    choice = choose(sim.log, run_mhekf(sim.log, settings), settings)
    assert choice.ambiguous and choice.best.regularised
    best = choice.best
    sigma = math.sqrt(best.P[-1, 0, 0] + best.P[-1, 1, 1])
    error = math.hypot(*(best.x[-1, :2] - sim.truth.x[-1, :2]))
    assert sigma > 5.0 and error < 3.0 * sigma  # measured: 7.2 m and 11.5 m


def test_process_splits_its_accuracy_at_the_blind_times(tmp_path, capsys):
    """A 30 s burst of lost ranges leaves 10 s further than 10 s from any range: the blind part."""
    from relloc.io.log import Truth, write_log, write_truth
    from relloc.sim.dropouts import lose_bursts

    sim = simulate(SimConfig(duration=60.0), seed=3)
    write_log(lose_bursts(sim.log, np.array([[20.0, 50.0]]), "ranges"), tmp_path / "log.csv")
    write_truth(sim.truth, tmp_path / "truth.csv")
    assert main(["process", str(tmp_path / "log.csv"), "--truth", str(tmp_path / "truth.csv"),
                 "--settings", "paper-mhekf", "--out", str(tmp_path / "out")]) == 0
    a = json.loads((tmp_path / "out" / "summary.json").read_text())["smoother"]["accuracy"]
    assert abs(a["blind_share"] - 10.0 / 60.0) < 0.01
    assert a["position_rmse_blind"] > a["position_rmse_seen"] > 0
    mix = math.sqrt(a["blind_share"] * a["position_rmse_blind"] ** 2 + (1 - a["blind_share"]) * a["position_rmse_seen"] ** 2)
    assert math.isclose(mix, a["position_rmse"], rel_tol=1e-9)
    assert f"{a['position_rmse_seen']:.2f} m within 10 s of a range" in capsys.readouterr().out
    inside = (sim.truth.t > 31.0) & (sim.truth.t < 39.0)  # a truth only in the blind part: nothing seen
    write_truth(Truth(sim.truth.t[inside], sim.truth.x[inside]), tmp_path / "blind.csv")
    assert main(["process", str(tmp_path / "log.csv"), "--truth", str(tmp_path / "blind.csv"),
                 "--settings", "paper-mhekf", "--out", str(tmp_path / "blind")]) == 0
    a = json.loads((tmp_path / "blind" / "summary.json").read_text())["smoother"]["accuracy"]
    assert a["position_rmse_seen"] is None and a["blind_share"] == 1.0 and a["position_rmse_blind"] == a["position_rmse"]
    assert "(none within 10 s of a range" in capsys.readouterr().out


def test_problem_is_built_once_for_all_candidates():
    sim = simulate(SimConfig(duration=20.0), seed=1)
    problem = Problem(sim.log, Settings())
    grid = problem.grid
    assert problem.graph.size() == 1 + 2 * (len(grid) - 1) + 201 + 1  # gauge, odometry, ranges, heading


def test_process_command_writes_everything(tmp_path):
    assert main(["simulate", "paper-mhekf", "--seed", "2", "--out", str(tmp_path / "sim")]) == 0
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--truth", str(tmp_path / "sim" / "truth.csv"),
                 "--settings", "paper-mhekf", "--out", str(tmp_path / "out")]) == 0
    for name in ("filter.csv", "smoother.csv", "summary.json", "errors.png", "paths.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["smoother"]["accuracy"]["position_rmse"] < s["filter"]["accuracy"]["position_rmse"]
    assert 0 < s["smoother"]["accuracy"]["mean_polar_nees"] < 10 and s["filter"]["accuracy"]["mean_nees"] > 0
    a = s["smoother"]["accuracy"]  # ranges every 0.1 s: never blind
    assert a["blind_share"] == 0 and a["position_rmse_blind"] is None and a["position_rmse_seen"] == a["position_rmse"]
    assert len(s["smoother"]["candidates"]) == 3 and s["smoother"]["ambiguous"] is False
    assert s["smoother"]["restarts"] == []  # ranges every 0.1 s: no gap to restart across
    assert set(s["seconds"]) >= {"filter", "smoother", "smoother_optimise", "smoother_marginals"}
    header = (tmp_path / "out" / "smoother.csv").read_text().splitlines()[0]
    assert header == "t,px,py,dpsi,cov_px_px,cov_px_py,cov_px_dpsi,cov_py_py,cov_py_dpsi,cov_dpsi_dpsi"


def test_process_shows_progress_when_asked_and_gives_the_same_answer(capsys):
    from relloc.pipeline import process

    sim = simulate(SimConfig(duration=20.0), seed=1)
    settings = Settings(n_eta=12)
    quiet = process(sim.log, settings)
    assert capsys.readouterr().err == ""  # the library is silent by default
    shown = process(sim.log, settings, progress=True)
    err = capsys.readouterr().err
    assert "filter" in err and "smoother" in err and "covariances" in err
    assert np.array_equal(shown.bank.x, quiet.bank.x) and np.array_equal(shown.choice.best.P, quiet.choice.best.P)


def test_tum_files_read_back_with_evo(tmp_path):
    """filter.tum, smoother.tum and truth.tum, read by evo's own reader, equal the CSVs."""
    from evo.tools import file_interface

    from relloc.io.log import read_truth

    assert main(["simulate", "paper-mhekf", "--seed", "2", "--out", str(tmp_path / "sim")]) == 0
    assert main(["process", str(tmp_path / "sim" / "log.csv"), "--truth", str(tmp_path / "sim" / "truth.csv"),
                 "--settings", "paper-mhekf", "--out", str(tmp_path / "out")]) == 0
    truth = read_truth(tmp_path / "sim" / "truth.csv")
    expected = {name: np.loadtxt(tmp_path / "out" / f"{name}.csv", delimiter=",", skiprows=1)[:, :4]
                for name in ("filter", "smoother")}
    expected["truth"] = np.column_stack([truth.t, truth.x])
    for name, rows in expected.items():
        traj = file_interface.read_tum_trajectory_file(str(tmp_path / "out" / f"{name}.tum"))
        assert np.array_equal(traj.timestamps, rows[:, 0]), name
        assert np.allclose(traj.positions_xyz[:, :2], rows[:, 1:3], rtol=0, atol=1e-12), name
        assert np.all(traj.positions_xyz[:, 2] == 0.0)
        w, x, y, z = traj.orientations_quat_wxyz.T
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        assert np.allclose(wrap(yaw - rows[:, 3]), 0.0, atol=1e-12), name


def test_every_kernel_setting_has_its_gtsam_kernel():
    from relloc.settings import CHOICES
    from relloc.smoother.graph import KERNELS

    assert set(KERNELS) | {"none"} == set(CHOICES["range_kernel"])


def test_the_range_kernels_weights_follow_their_constant():
    """range_kernel_k is the kernel's constant in sigmas (a mutation doubling it passed every test):
    Huber's weight 1 inside it and k/r beyond, Cauchy's 1 / (1 + (r/k)^2)."""
    from relloc.smoother.graph import range_noise_model

    huber = range_noise_model(Settings(range_kernel="huber", range_kernel_k=1.5)).robust()
    assert huber.weight(1.0) == 1.0 and huber.weight(3.0) == pytest.approx(0.5)
    cauchy = range_noise_model(Settings(range_kernel="cauchy", range_kernel_k=2.0)).robust()
    assert cauchy.weight(3.0) == pytest.approx(1.0 / (1.0 + 2.25))
    assert not hasattr(range_noise_model(Settings(range_kernel="none")), "robust")


def test_robust_kernels_resist_non_line_of_sight_outliers():
    """10 % of ranges biased by an exponential 10 m: Huber and Cauchy halve the smoother's error."""
    sim = simulate(SimConfig(outlier_share=0.1), seed=4)
    assert np.mean(sim.log.range[sim.log.kind == 1] - np.hypot(*sim.truth.x[:, :2].T) > 3) > 0.05
    rmses = {}
    for kernel in ("none", "huber", "cauchy"):
        settings = Settings(n_eta=36, range_kernel=kernel)
        best = choose(sim.log, run_mhekf(sim.log, settings), settings).best
        rmses[kernel] = rmse(errors(best.t, best.x, sim.truth))[0]
    assert rmses["huber"] < 0.6 * rmses["none"] and rmses["cauchy"] < 0.6 * rmses["none"], rmses  # 2.37, 1.17, 1.20


def test_incremental_isam2_agrees_with_the_batch():
    """ISAM2 step by step, then the batch on the same graph: within 1 cm and 1e-4 rad everywhere."""
    from relloc.smoother.incremental import incremental

    sim = simulate(SimConfig(duration=30.0), seed=1)
    settings = Settings(n_eta=36, **PAPER_FILTER)  # seeded where the paper's EKF ends; see the next test
    bank = run_mhekf(sim.log, settings)
    k = bank.winner("chi")
    problem = Problem(sim.log, settings, seed=(bank.x0[k], bank.P0[k]))
    batch = solve(problem, bank.t, bank.x[:, k], k)
    inc = incremental(problem, bank.t, bank.x[:, k])
    d = inc.final[problem.out_index] - batch.x
    assert np.abs(d[:, :2]).max() < 0.01 and np.abs(d[:, 2]).max() < 1e-4  # measured 1.2 mm, 7e-6 rad (100 s)
    assert len(inc.latency) == len(problem.grid) and np.all(np.isfinite(inc.x))
    # the causal estimate is a filter: it ends where the batch ends
    assert np.hypot(*(inc.x[-1, :2] - batch.x[-1, :2])) < 0.01


def test_fixed_lag_holds_only_its_window_and_beats_the_filter_online():
    """With a 2 s lag on 60 s at 50 Hz: the smoother ends holding 2 s of variables, and its causal
    estimate (what an online user sees) is a quarter better than the paper's EKF's over the second half.

    Seeded by the paper's EKF: relloc's polar filter's winner here migrated along the circle from a
    guess 50 m off, and its guess, the fixed-lag smoother's prior, holds it off for 40 s (online
    5.2 m against the filter's 0.35 m; docs/estimator.md, "Consistency of the filter")."""
    from relloc.smoother.incremental import incremental

    sim = simulate(SimConfig(kind="circles", duration=60.0, rate=50.0, separation=100.0, radius1=60.0,
                             radius2=40.0, speed=5.0, fine_rate=200.0), seed=1)
    settings = Settings(n_eta=36, **PAPER_FILTER)
    bank = run_mhekf(sim.log, settings)
    k = bank.winner("chi")
    problem = Problem(sim.log, settings, seed=(bank.x0[k], bank.P0[k]))
    inc = incremental(problem, bank.t, bank.x[:, k], lag=2.0)
    assert inc.held <= 2 * (2.0 * 50 + 2) and len(inc.latency) == len(problem.grid)
    assert np.all(np.isfinite(inc.x)) and np.all(np.isfinite(inc.final))
    half = problem.grid[problem.out_index] >= 30.0
    online = rmse(errors(bank.t[half], inc.x[problem.out_index][half], sim.truth))[0]
    filtered = rmse(errors(bank.t[half], bank.x[half, k], sim.truth))[0]
    assert online < 0.75 * filtered, (online, filtered)  # measured 0.51 against 1.04 m


def test_bound_at_the_truth_matches_the_smoothers_own_covariance():
    sim = simulate(seed=1)
    settings = Settings(n_eta=36)
    problem = Problem(sim.log, settings)
    best = choose(sim.log, run_mhekf(sim.log, settings), settings, problem).best
    crb = cramer_rao(problem, sim.t, sim.world)
    assert crb.shape == best.P.shape and np.all(np.linalg.eigvalsh(crb) > 0)
    assert abs(rms_sigmas(crb)[0] / rms_sigmas(best.P)[0] - 1) < 0.1  # measured 1.627 m against 1.615 m
    assert rmse(errors(best.t, best.x, sim.truth))[0] < 1.2 * rms_sigmas(crb)[0]  # measured 1.40 m


def test_the_smoothers_covariance_is_the_curved_second_moment_of_its_marginals():
    """smoother.csv's covariance: the joint marginals' Gaussian in range, bearing and heading as its
    second moment in x, y and heading (polar.curved_covariance), wider along the line of sight than
    the plain mapping, the range circle bending across the bearing's spread (a review's find:
    dropping it passed every smoother test). Paper case seed 1: up to 10 % wider."""
    from relloc.filter import polar
    from relloc.smoother.covariance import covariances

    sim = simulate(seed=1)
    settings = Settings(n_eta=36)
    problem = Problem(sim.log, settings)
    best = choose(sim.log, run_mhekf(sim.log, settings), settings, problem).best
    plain, regularised = covariances(problem, best.values, best.x)
    assert not regularised
    np.testing.assert_allclose(best.P, polar.curved_covariance(best.x, plain), rtol=1e-12, atol=0)
    u = best.x[:, :2] / np.linalg.norm(best.x[:, :2], axis=1, keepdims=True)
    wider = np.einsum("ki,kij,kj->k", u, best.P[:, :2, :2], u) / np.einsum("ki,kij,kj->k", u, plain[:, :2, :2], u)
    assert np.all(wider > 1.0) and wider.max() > 1.05  # measured 1.002-1.10


def test_another_answer_is_a_rival_where_it_costs_about_as_much_and_ends_over_three_sigmas_away():
    """solve.rivals: within ambiguity_cost of the cost, and over 1 m and 3 final sigmas away (a
    review's find: the factor 3 was pinned by no test)."""
    from relloc.smoother.solve import rivals

    s = Settings()
    near = s.ambiguity_cost / 2
    assert rivals(10.0, 10.0 + near, 3.5, 1.0, s) and not rivals(10.0, 10.0 + near, 2.5, 1.0, s)
    assert not rivals(10.0, 10.0 + near, 0.9, 0.1, s) and rivals(10.0, 10.0 + near, 1.1, 0.1, s)  # 1 m at least
    assert not rivals(10.0, 10.0 + 2 * s.ambiguity_cost, 50.0, 1.0, s)  # far, but dearer
    assert rivals(10.0, 5.0, 50.0, 1.0, s)  # a cheaper one elsewhere


def test_bound_where_the_data_leave_the_bearing_open_says_so():
    """Three 30 s bursts (the dropout-bursts sweep, seed 6): at the truth the graph leaves the
    bearing undetermined; the bound is the graph's own marginals (wider than the first range's
    circle), not the regularised fallback an estimate's covariance takes (84.6 m RMS)."""
    from relloc.studies.sweep import load_sweep

    sweep = load_sweep("dropout-bursts", seeds="6:7")
    p, seed = next((p, s) for p, s in sweep.runs() if p.burst_length == 30.0)
    sim = simulate(sweep.scenario.sim, seed)
    problem = Problem(p.dropouts.apply(sim.log, seed), sweep.scenario.settings)
    position = rms_sigmas(cramer_rao(problem, sim.t, sim.world))[0]
    assert position > first_range(problem.log)  # measured 152.4 m against 100.0 m


def test_chain_marginals_equal_gtsams_marginals_and_a_dense_inverse(monkeypatch):
    """Against the dense covariance inv(R^T R) from numpy's QR of the whole Jacobian, and against
    gtsam.Marginals. This graph's Jacobian has condition 4e5: a QR elimination is good to about
    cond eps of the largest entry (measured: 8e-11), a Cholesky one, such as GTSAM's, to about
    cond^2 eps (measured 1.5e-7)."""
    from gtsam.symbol_shorthand import X, Y

    from relloc.smoother.marginals import ChainMarginals

    sim = simulate(SimConfig(duration=30.0), seed=2)
    settings = Settings(n_eta=36)
    problem = Problem(sim.log, settings)
    bank = run_mhekf(sim.log, settings)
    # at a hypothesis's starting values: what is compared is the computations, not an optimiser
    values = problem.initial(bank.t, bank.x[:, bank.winner("likelihood")])
    dense = dense_joint(problem.graph, values)
    n = len(problem.grid)
    ours, theirs = ChainMarginals(problem.graph, values, n), gtsam.Marginals(problem.graph, values)
    for k in range(n):
        want = dense((X(k), Y(k)))
        assert np.abs(ours.blocks[k] - want).max() <= 1e-10 * np.abs(want).max()
    for k in (0, 7, 150, n - 2, n - 1):
        for keys in ((X(k), Y(k)), (Y(k), X(k)), (Y(k),), (X(k), X(k + 1)), (Y(k + 1), Y(k)), (X(k + 1), Y(k)))[
                : 3 if k == n - 1 else 6]:
            want = dense(keys)
            scale = np.abs(want).max()
            assert np.abs(ours.joint(keys) - want).max() <= 1e-10 * scale
            gtsams = theirs.jointMarginalCovariance(gtsam.KeyVector(list(keys))).fullMatrix()
            assert np.abs(ours.joint(keys) - gtsams).max() <= 1e-6 * scale
    with pytest.raises(ValueError, match="not neighbours"):
        ours.joint((X(0), Y(2)))
    monkeypatch.setattr(marginals, "CHUNK", 97)  # linearised in many pieces: the same answer
    assert np.array_equal(ChainMarginals(problem.graph, values, n).blocks, ours.blocks)
    with pytest.raises(ValueError, match="chain"):  # a loop closure: not block tridiagonal
        graph = gtsam.NonlinearFactorGraph(problem.graph)
        graph.add(gtsam.BetweenFactorPose2(X(0), X(5), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
        ChainMarginals(graph, values, n)


def test_a_system_too_poorly_conditioned_for_cholesky_still_gets_covariances():
    """Three 25 s bursts of lost ranges and vehicle-1 odometry (dropout-bursts sweep, seed 2): the
    motion priors bridging the gaps leave the graph conditioned so poorly (1e6) that a Cholesky
    elimination (GTSAM's, in a METIS ordering) calls a marginal query indeterminate; the QR
    chain gives them all, without a regularising prior."""
    from relloc.sim.scenario import load_scenario
    from relloc.smoother.graph import X, Y
    from relloc.smoother.marginals import ChainMarginals
    from relloc.studies.experiment import Params

    scenario = load_scenario("paper-mhekf")
    sim = simulate(scenario.sim, 2)
    problem = Problem(Params(burst_count=3, burst_length=25.0).dropouts.apply(sim.log, 2), scenario.settings)
    result = solve(problem, sim.truth.t, sim.truth.x, covariance=False)
    linear = problem.graph.linearize(result.values)
    tree = linear.eliminateMultifrontal(gtsam.Ordering.MetisGaussianFactorGraph(linear))
    with pytest.raises(RuntimeError, match="Indeterminate"):
        for k in problem.out_index:
            tree.joint(X(int(k)), Y(int(k)))
    full = with_covariance(problem, result)
    assert not full.regularised and np.all(np.isfinite(full.P))
    assert np.all(np.linalg.eigvalsh(full.P) > 0) and np.allclose(full.P, np.swapaxes(full.P, 1, 2))
    # on a well-posed graph the chain and GTSAM's Cholesky marginals agree
    plain = Problem(sim.log, scenario.settings)
    values = solve(plain, sim.truth.t, sim.truth.x, covariance=False).values
    chain, theirs = ChainMarginals(plain.graph, values, len(plain.grid)), gtsam.Marginals(plain.graph, values)
    for k in plain.out_index[::100]:
        keys = (X(int(k)), Y(int(k)))
        a, b = chain.joint(keys), theirs.jointMarginalCovariance(gtsam.KeyVector(list(keys))).fullMatrix()
        assert np.abs(a - b).max() <= 1e-6 * np.abs(b).max()


@pytest.fixture(scope="module")
def gap_case():
    """The paper case (seed 2) with 40 s of ranges and vehicle-1 odometry lost, smoothed from the
    truth and from the truth with vehicle 1 mirrored through vehicle 2 after the gap's middle."""
    from relloc.sim import dropouts
    from relloc.sim.scenario import load_scenario

    scenario = load_scenario("paper-mhekf")
    sim = simulate(scenario.sim, 2)
    log = dropouts.lose_bursts(sim.log, np.array([[40.0, 80.0]]), "both")
    problem = Problem(log, scenario.settings)
    x = sim.truth.x.copy()
    after = sim.truth.t > 60.0
    x[after, :2] *= -1
    x[after, 2] = wrap(x[after, 2] + math.pi)
    return problem, solve(problem, sim.truth.t, sim.truth.x), solve(problem, sim.truth.t, x, covariance=False)


def test_replaced_vehicle_1_follows_its_dead_reckoning(gap_case):
    from gtsam.symbol_shorthand import X, Y

    problem, good, _ = gap_case
    before, after = problem.range_gaps()[0]
    moved = problem.replaced(good.values, after, range(0, after))
    dr = [gtsam.Pose2(*p) for p in problem.dead_reckoning1]
    assert moved.atPose2(Y(after)).equals(good.values.atPose2(Y(after)), 1e-12)
    for k in (0, before, after - 1):
        assert moved.atPose2(Y(k)).between(moved.atPose2(Y(after))).equals(dr[k].between(dr[after]), 1e-9)
        assert moved.atPose2(X(k)).equals(good.values.atPose2(X(k)), 0.0)
    assert moved.atPose2(Y(after + 5)).equals(good.values.atPose2(Y(after + 5)), 0.0)


def test_restarts_across_a_gap_leave_a_local_optimum(gap_case):
    """Started mirrored after a 40 s gap, LM stays far off (cost 43765); re-placing vehicle 1 after
    the gap from its pose before reaches an optimum at least as good as the truth-started one
    (measured 285.16 against 288.05: the graph fits a mirrored middle a little better)."""
    problem, good, bad = gap_case
    assert len(problem.range_gaps()) == 1
    assert bad.cost > 100 * good.cost
    again = restarted(problem, bad)
    assert again.cost <= good.cost + 1e-3
    assert [r["moved"] for r in again.restarts] == ["after"]
    assert math.isclose(again.restarts[0]["gap_seconds"], 40.0, abs_tol=0.2)
    never = Problem(problem.log, problem.settings.replace(restart_gap=math.inf))
    assert never.range_gaps() == [] and restarted(never, bad).cost == bad.cost


def test_restarts_on_the_search_grid_leave_a_local_optimum():
    """The gap case with one range a second (as MR.CLAM's, sparser than the 10 Hz odometry): the
    restarts' moves on the search grid (a tenth of the steps) and the one kept solved on the full
    graph reach the truth-started optimum (measured 28.501 against 28.512); the moves on the full
    grid stop in another (36.34, up to 32 m away). From the truth-started optimum nothing moves."""
    from relloc.sim import dropouts
    from relloc.sim.scenario import load_scenario

    scenario = load_scenario("paper-mhekf")
    sim = simulate(scenario.sim, 2)
    log = dropouts.lose_bursts(sim.log, np.array([[40.0, 80.0]]), "both")
    log = log.select((log.kind != RANGE) | (np.round(log.t * 10).astype(int) % 10 == 0))
    problem = Problem(log, scenario.settings)
    assert len(problem.coarse().grid) * 5 < len(problem.grid)
    x = sim.truth.x.copy()
    after = sim.truth.t > 60.0
    x[after, :2] *= -1
    x[after, 2] = wrap(x[after, 2] + math.pi)
    good, bad = (solve(problem, sim.truth.t, start, covariance=False) for start in (sim.truth.x, x))
    assert bad.cost > 100 * good.cost
    again = restarted_coarse(problem, bad)
    assert again.cost <= good.cost + 1e-3 and math.isclose(again.cost, problem.graph.error(again.values))
    assert [r["moved"] for r in again.restarts] == ["after"]
    kept = restarted_coarse(problem, good)
    assert kept.restarts == () and kept.cost == good.cost and np.array_equal(kept.x, good.x)


def test_after_the_last_range_the_smoother_dead_reckons_from_it_at_the_optimum():
    """Issue 21: on a log ranged only in its first 5 s, LM over the whole log crawled (an hour: 26 to
    63 iterations, 600 s, against 94 s for the ranged hour) and stopped above the optimum. After the
    last range only odometry holds either vehicle, so its optimum there is dead reckoning from the
    last range's poses: the smoother optimises up to it (Problem.core) and completes the rest."""
    sim = simulate(SimConfig(duration=300.0, separation=100.0), seed=3)
    ranges = sim.log.t[sim.log.kind == RANGE]
    log = sim.log.select((sim.log.kind != RANGE) | (sim.log.t <= ranges[0] + 5.0))
    settings = Settings(n_eta=12)
    bank = run_mhekf(log, settings)
    problem = Problem(log, settings)
    core, _ = problem.core
    assert problem.k1 < len(problem.grid) // 10 and core.size() < problem.graph.size() // 10
    t, x = bank.t, bank.x[:, bank.winner("chi")]
    fast = solve(problem, t, x, covariance=False)
    # the tail adds no cost: every odometry factor after the last range is met exactly
    assert fast.cost == pytest.approx(float(core.error(problem.core_values(fast.values))), abs=1e-9)
    # LM over the whole graph from the same start reaches no lower cost
    params = gtsam.LevenbergMarquardtParams()
    params.setOrdering(problem.ordering)
    whole = gtsam.LevenbergMarquardtOptimizer(problem.graph, problem.initial(t, x), params).optimize()
    assert fast.cost <= float(problem.graph.error(whole)) + 1e-6
    # a fully ranged log keeps the whole graph
    full = Problem(sim.log, settings)
    assert full.core[0] is full.graph


def test_the_summary_says_whether_the_optimum_fits_its_noise_model_and_warns_where_not():
    """Its cost against half a chi-square of the graph's residual degrees of freedom (the ranges and
    the heading prior over the relative pose's 3): the simulated noise as set fits; ranges ten times
    tighter than they were simulated do not, and say so."""
    from relloc.pipeline import process

    sim = simulate(SimConfig(duration=20.0), seed=1)
    ranges = int(np.count_nonzero(sim.log.kind == RANGE))
    fit = process(sim.log, Settings(n_eta=12)).summary.smoother.fit
    assert fit["dof"] == ranges + (sim.log.initial_heading() is not None) - 3 and fit["expected"] == fit["dof"] / 2
    assert fit["fits"] and fit["limit"] > fit["expected"]
    with pytest.warns(UserWarning, match=r"the smoother's optimum costs .* above the .* its noise model allows"):
        tight = process(sim.log, Settings(n_eta=12, sigma_rho=SimConfig().sigma_rho / 10)).summary
    assert tight.smoother.fit["fits"] is False and tight.smoother.cost > tight.smoother.fit["limit"]


def test_levenberg_marquardt_goes_on_from_its_iteration_cap(monkeypatch):
    """A review's find: a pair's LM stopped at its 100 iterations, 34 m from the optimum 50 more
    reach. Here the cap made 2: rounds of 2 reach the optimum of an uncapped solve; one
    round (as before) stops short of it."""
    from relloc.smoother import solve as S

    sim = simulate(seed=1)
    settings = Settings()
    bank = run_mhekf(sim.log, settings)
    problem = Problem(sim.log, settings)
    k = bank.winner()
    free = S.solve(problem, bank.t, bank.x[:, k], k, covariance=False)
    assert free.iterations > 2  # seed 1 from the chi-count's winner: 4
    real = S._params

    def capped(params, ordering, tolerance):
        out = real(params, ordering, tolerance)
        out.setMaxIterations(2)
        return out

    monkeypatch.setattr(S, "_params", capped)
    rounds = S.solve(problem, bank.t, bank.x[:, k], k, covariance=False)
    assert 2 < rounds.iterations <= 2 * S.LM_ROUNDS and rounds.cost == pytest.approx(free.cost, abs=1e-3)
    monkeypatch.setattr(S, "LM_ROUNDS", 1)
    once = S.solve(problem, bank.t, bank.x[:, k], k, covariance=False)
    assert once.iterations == 2 and once.cost > free.cost + 0.02  # 492.643 against 492.608


def test_the_gauge_is_on_the_frame_vehicles_first_pose():
    """Member 0 is the frame (a pair's vehicle 2, a fleet's --frame) and the one prior of the first
    step holds its first pose at the origin; solved, it stays there. (A gauge moved to another
    vehicle was caught only by a conditioning test.)"""
    from relloc.sim.fleet import simulate_fleet
    from relloc.sim.scenario import load_scenario
    from relloc.smoother.fleet import FleetProblem

    sim = simulate(SimConfig(duration=20.0), seed=1)
    settings = Settings()
    problem = Problem(sim.log, settings)
    assert problem.members[0] == 2
    fleet = simulate_fleet(load_scenario("fleet-4").fleet, 0).log
    fleet_problem = FleetProblem(fleet, settings, frame="3")
    assert fleet_problem.names[0] == "3" and fleet_problem.members[0] == fleet.vehicles.index("3")
    for p in (problem, fleet_problem):
        gauge = p.steps[0][0]
        assert isinstance(gauge, gtsam.PriorFactorPose2) and list(gauge.keys()) == [p.key(0, 0)]
        assert gauge.prior().equals(gtsam.Pose2(), 0.0)
        assert sum(isinstance(f, gtsam.PriorFactorPose2) for f in p.steps[0]) == 1
    bank = run_mhekf(sim.log, settings)
    result = choose(sim.log, bank, settings, problem).best
    np.testing.assert_allclose(problem.poses(result.values, 0)[0], 0.0, atol=1e-6)


def _sparse_pair(seed, duration=900.0, dt=0.1, every=600, sep=20.0):
    """Two vehicles on circles (1 m/s turning 0.01 rad/s; 1.2 m/s, -0.005 rad/s), odometry at 10 Hz
    with white noise (0.005 m/s, 0.0005 rad/s), a range (sigma 0.1 m) every `every` steps: one a
    minute. The truth in vehicle 2's frame."""
    from relloc.io.log import Log, Truth

    rng = np.random.default_rng(seed)
    t = np.arange(int(round(duration / dt)) + 1) * dt

    def path(x0, psi0, v, w):
        psi = psi0 + w * t
        return x0 + v / w * (np.sin(psi) - math.sin(psi0)), -v / w * (np.cos(psi) - math.cos(psi0)), psi

    x1, y1, p1 = path(sep, 0.0, 1.0, 0.01)
    x2, y2, p2 = path(0.0, 0.3, 1.2, -0.005)
    c, s = np.cos(p2), np.sin(p2)
    dx, dy = x1 - x2, y1 - y2
    truth = Truth(t, np.column_stack([c * dx + s * dy, -s * dx + c * dy, wrap(p1 - p2)]))
    n, k = len(t), np.arange(0, len(t), every)
    nan, none = np.full(2 * n, np.nan), np.full(len(k), np.nan)
    times = np.concatenate([t, t, t[k]])
    kinds = np.concatenate([np.full(2 * n, ODOM), np.full(len(k), RANGE)])
    order = np.lexsort((kinds, times))
    v = np.concatenate([1.0 + rng.normal(0, 0.005, n), 1.2 + rng.normal(0, 0.005, n), none])
    w = np.concatenate([0.01 + rng.normal(0, 0.0005, n), -0.005 + rng.normal(0, 0.0005, n), none])
    r = np.concatenate([nan, np.hypot(dx, dy)[k] + rng.normal(0, 0.1, len(k))])
    vehicle = np.concatenate([np.full(n, 1), np.full(n, 2), np.zeros(len(k), int)])
    return Log.from_rows(times[order], kinds[order], vehicle[order], v[order], w[order], r[order],
                         np.full(len(times), np.nan)), truth


@pytest.mark.parametrize("seed", [0, pytest.param(2, marks=pytest.mark.slow)])
def test_where_the_scores_do_not_tell_basins_apart_the_smoother_tries_starts_elsewhere(seed, monkeypatch):
    """A review's find: 16 ranges a minute apart leave the filter's scores tied (22 hypotheses within
    a nat of the best), and the top three all led to an optimum costing 3.0 where the truth's costs
    0.03 (11.2 m RMSE, NEES 51, no flag). The hypotheses tied with them and started far from them
    (BankResult.unresolved) are smoothed too: the least cost is then the truth's optimum (as on
    seeds 0-5; the three alone reached it on seed 3)."""
    from relloc.evaluation.basin import truth_optimum
    from relloc.filter.bank import BankResult
    from relloc.io.log import log_settings

    log, truth = _sparse_pair(seed)
    settings = log_settings(log)
    bank = run_mhekf(log, settings, covariances=False)
    top = bank.candidates(settings.top_k, "chi", settings.candidate_spacing)
    more = bank.unresolved(top, settings.candidate_spacing)
    assert len(more) == 3 and not set(more) & set(top)
    assert bank.candidates(settings.top_k, "chi", settings.candidate_spacing, tied=True) == top + more
    ll = bank.loglik[-1]
    assert np.all(ll[more] >= ll.max() - 1.0)
    right = truth_optimum(Problem(log, settings), truth)
    got = choose(log, bank, settings)
    assert [c.hypothesis for c in got.candidates] == top + more
    assert got.best.cost == pytest.approx(right.cost, abs=1e-3) and got.best.hypothesis in more
    monkeypatch.setattr(BankResult, "unresolved", lambda self, *args, **kwargs: [])
    alone = choose(log, bank, settings)
    assert alone.best.cost > right.cost + 2.5  # the three alone: the other basin


@pytest.mark.slow
def test_a_sparse_pair_as_a_fleet_of_two_smooths_the_tied_starts_too(tmp_path):
    """The pair above (seed 0) as a fleet of two: its search is the pair's choice, among the same
    candidates, tied ones too, and it ends at the truth's optimum."""
    from relloc.evaluation.basin import truth_optimum
    from relloc.fleet_pipeline import process_fleet
    from relloc.io.fleet import read_fleet_log
    from relloc.io.log import log_settings, write_log

    log, truth = _sparse_pair(0)
    settings = log_settings(log)
    bank = run_mhekf(log, settings, covariances=False)
    offered = bank.candidates(settings.top_k, "chi", settings.candidate_spacing, tied=True)
    assert len(offered) == settings.top_k + 3
    write_log(log, tmp_path / "log.csv")
    fleet = process_fleet(read_fleet_log(tmp_path / "log.csv"), settings, workers=1)
    assert fleet.summary["pairs"][0]["candidates"] == offered
    assert fleet.result.cost == pytest.approx(truth_optimum(Problem(log, settings), truth).cost, abs=1e-3)


def _one_still(v1, w1, duration=60.0, rate=10.0, seed=0):
    """Vehicle 1 at (20, 0) moving at (v1, w1), vehicle 2 from the origin at 1 m/s turning 0.05
    rad/s; odometry at 10 Hz (0.01 m/s, 0.001 rad/s noise where moving), a range each step (0.1 m),
    no heading rows. The log and vehicle 1's true headings in vehicle 2's frame."""
    from relloc.geometry import relative_pose
    from relloc.io.log import Log

    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration + 1e-9, 1 / rate)
    world = np.zeros((len(t), 2, 3))
    world[0] = [[20.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    for k in range(1, len(t)):
        for j, (v, w) in enumerate(((v1, w1), (1.0, 0.05))):
            th = world[k - 1, j, 2]
            world[k, j] = world[k - 1, j] + [v * 0.1 * math.cos(th + w * 0.05), v * 0.1 * math.sin(th + w * 0.05), w * 0.1]
    rel = relative_pose(world)
    n = len(t)
    moving1 = float(v1 != 0 or w1 != 0)
    times = np.concatenate([t, t, t + 0.05])
    kinds = np.concatenate([np.full(2 * n, ODOM), np.full(n, RANGE)])
    vehicle = np.concatenate([np.full(n, 1), np.full(n, 2), np.zeros(n, int)])
    v = np.concatenate([v1 + moving1 * rng.normal(0, 0.01, n), 1.0 + rng.normal(0, 0.01, n), np.full(n, np.nan)])
    w = np.concatenate([w1 + moving1 * rng.normal(0, 0.001, n), 0.05 + rng.normal(0, 0.001, n), np.full(n, np.nan)])
    r = np.concatenate([np.full(2 * n, np.nan), np.hypot(rel[:, 0], rel[:, 1]) + rng.normal(0, 0.1, n)])
    order = np.lexsort((kinds, times))
    return Log.from_rows(times[order], kinds[order], vehicle[order], v[order], w[order], r[order],
                         np.full(3 * n, np.nan))


def test_a_heading_the_data_cannot_see_is_flagged_ambiguous(tmp_path, capsys):
    """A review's find: vehicle 1 standing still the whole log with no heading rows: the ranges
    place it (0.06 m) but nothing shows which way it points (heading RMSE 115 deg, sigma 2.75 rad),
    and the answer was given unflagged. A heading sigma above a uniform angle's flags it; the same
    vehicle moving is not flagged."""
    from relloc.io.log import log_settings
    from relloc.smoother.solve import UNIFORM_HEADING_SIGMA, heading_undetermined

    for (v1, w1), undetermined in (((0.0, 0.0), True), ((0.8, -0.03), False)):
        log = _one_still(v1, w1)
        settings = log_settings(log)
        got = choose(log, run_mhekf(log, settings, covariances=False), settings)
        sigma = np.sqrt(got.best.P[:, 2, 2])
        assert heading_undetermined(got.best.P) == undetermined, sigma.max()
        assert (sigma.max() > UNIFORM_HEADING_SIGMA) == undetermined
        if undetermined:
            assert got.ambiguous and not got.best.regularised
        else:
            assert not got.ambiguous and sigma.max() < 0.5
    # as relloc process says it: the reason, and summary.json's flag
    from relloc.cli import main
    from relloc.io.log import write_log

    write_log(_one_still(0.0, 0.0), tmp_path / "log.csv")
    assert main(["process", str(tmp_path / "log.csv"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    assert "(AMBIGUOUS: the data leave the heading undetermined" in capsys.readouterr().out
    smoother = json.loads((tmp_path / "out" / "summary.json").read_text())["smoother"]
    assert smoother["heading_undetermined"] is True and smoother["ambiguous"] is True
