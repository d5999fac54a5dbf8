"""The MHEKF: initial guesses, the sizing rule, scores, selection, and divergence handling."""

import itertools
import math
import warnings

import numpy as np
import pytest

from relloc import Settings, SimConfig, run_bank, run_mhekf, simulate
from relloc.filter.mhekf import initial_guesses, n_eta_for
from relloc.io.log import HEADING, RANGE
from relloc.settings import PAPER_FILTER


def test_guesses_lie_on_the_first_range_circle_with_the_heading_difference():
    sim = simulate(seed=0)
    x0, P0 = initial_guesses(sim.log, Settings(n_eta=36))
    rho0 = sim.log.range[np.argmax(sim.log.kind == 1)]
    assert x0.shape == (36, 3) and P0.shape == (36, 3, 3)
    assert np.allclose(np.hypot(x0[:, 0], x0[:, 1]), rho0)
    assert np.allclose(np.diff(np.unwrap(np.arctan2(x0[:, 1], x0[:, 0]))), 2 * np.pi / 36)
    h = sim.log.kind == HEADING
    dpsi0 = sim.log.psi[h & (sim.log.vehicle == 1)][0] - sim.log.psi[h & (sim.log.vehicle == 2)][0]
    assert np.allclose(x0[:, 2], dpsi0)  # psi1 - psi2 (the paper's erratum)
    assert np.allclose(P0[0], np.diag([100.0, 100.0, math.radians(3) ** 2]))


def test_overlap_rule():
    # every point of the circle inside the 3-sigma ellipses of >= 3 guesses: 32 at 100 m, sigma 10 m
    assert n_eta_for(100.0, 10.0) == 32
    assert n_eta_for(100.0, 10.0, coverage=1) < n_eta_for(100.0, 10.0) < n_eta_for(100.0, 5.0)
    sim = simulate(seed=0)
    rho0 = sim.log.range[np.argmax(sim.log.kind == 1)]
    assert len(initial_guesses(sim.log, Settings())[0]) == n_eta_for(rho0, 10.0)
    # sized past a bank's most, the setting that sized it is named (a fuzz's find: 3.8e9 guesses
    # from p0_sigma_xy 1e-6 m, and the advice to lower n_eta, which had not been set)
    with pytest.raises(ValueError, match=r"p0_sigma_xy 1e-06 m on a first range of .* m sizes \d+ bearing "
                                         r"hypotheses, over the 100000"):
        initial_guesses(sim.log, Settings(p0_sigma_xy=1e-6))


def test_headings_sampled_when_the_log_has_none():
    sim = simulate(SimConfig(headings=False), seed=0)
    x0, P0 = initial_guesses(sim.log, Settings(n_eta=10))
    assert len(x0) == 10 * Settings().n_psi_auto
    assert len(np.unique(np.round(x0[:, 2], 9))) == Settings().n_psi_auto
    assert math.sqrt(P0[0, 2, 2]) >= math.radians(15) - 1e-9


def test_scores_are_recorded_over_time_and_the_winner_is_near_the_truth():
    sim = simulate(seed=1)
    res = run_mhekf(sim.log, Settings(n_eta=36))
    assert res.chi.shape == res.loglik.shape == (len(res.t), 36)
    assert np.all(np.diff(res.chi, axis=0) >= 0) and np.all(np.diff(res.loglik, axis=0) <= 0)
    assert res.n_ranges[-1] == 1001
    for rule in ("chi", "likelihood"):
        k = res.winner(rule)
        assert np.hypot(*(res.x[-1, k, :2] - sim.truth.x[-1, :2])) < 1.5  # measured 0.43 m by both rules
    assert res.chi[-1, res.winner("chi")] >= 0.95 * res.n_ranges[-1]
    assert res.chi[-1].min() < 0.8 * res.n_ranges[-1]  # far hypotheses fail the count
    assert res.ranking("nis") == res.ranking("likelihood") != res.ranking("chi")  # the rule's old name still works
    with pytest.raises(ValueError, match="unknown selection rule 'best'"):
        res.winner("best")


def test_ranges_after_vehicle_2s_last_odometry_are_recorded_at_the_last_range():
    """A log whose ranges go on after vehicle 2's odometry ends (the TIERS bag: 2 of 126): the
    filter holds the odometry and records at the last range too, as the smoother's grid has it;
    it once left them out of its record, and a log whose only range came after crashed."""
    sim = simulate(SimConfig(duration=30.0), seed=1)
    log = sim.log
    late = log.select(~((log.t > 25.0) & (log.vehicle == 2)))  # vehicle 2's odometry stops at 25 s
    res = run_mhekf(late, Settings(n_eta=12))
    ranges = late.t[late.kind == 1]
    assert res.t[-1] == ranges[-1] > 25.0 and res.n_ranges[-1] == len(ranges)
    assert res.t[-2] == 25.0  # vehicle 2's last odometry, then the last range
    only = late.select((late.kind != 1) | (late.t == ranges[-1]))  # its one range after vehicle 2's last odometry
    res = run_mhekf(only, Settings(n_eta=12))
    assert res.t.tolist() == [ranges[-1]] and res.n_ranges.tolist() == [1]


@pytest.mark.parametrize("paper", [True, False], ids=["paper EKF", "polar"])
def test_the_online_leader_is_the_ranking_on_the_log_so_far(paper):
    """leaders: at each record time, what ranking gives on the scores up to then, the hypotheses marked
    diverged by then left out; the winner leads from leads_from on, and not just before it."""
    from dataclasses import replace

    sim = simulate(seed=1)
    res = run_mhekf(sim.log, Settings(n_eta=36, **(PAPER_FILTER if paper else {})))
    for rule in ("chi", "likelihood"):
        leaders = res.leaders(rule)
        for k in range(0, len(res.t), 37):
            so_far = replace(res, chi=res.chi[: k + 1], loglik=res.loglik[: k + 1],
                             diverged=res.diverged & (res.diverged_at <= res.t[k]))
            assert leaders[k] == so_far.winner(rule), (rule, k)
        assert leaders[-1] == res.winner(rule)
        start = res.leads_from(rule)
        assert np.all(leaders[res.t >= start] == res.winner(rule))
        assert start > res.t[0] and leaders[np.flatnonzero(res.t < start)[-1]] != res.winner(rule)
        t, x = res.online(rule)
        assert np.array_equal(x, res.x[np.arange(len(t)), leaders])


def _scored_bank(chi, loglik, diverged_at):
    """A BankResult of len(chi) record times 0, 1, ... and three hypotheses with these scores."""
    from relloc.filter.bank import BankResult

    chi, loglik, at = np.asarray(chi, np.int32), np.asarray(loglik, float), np.asarray(diverged_at, float)
    T, N = chi.shape
    x = np.arange(T * N * 3, dtype=float).reshape(T, N, 3)
    return BankResult(np.arange(T, dtype=float), x, np.zeros((T, N, 6)), chi, loglik, np.arange(T), np.isfinite(at),
                      at, np.zeros(N, bool), x[0], np.tile(np.eye(3), (N, 1, 1)), 0.0, 1.0)


def test_the_online_leader_where_hypotheses_diverge_or_tie():
    """The cases a simulated run does not reach: a hypothesis marked diverged after the last record
    time (out of the ranking, so not the last leader: leads_from crashed there), every one diverged,
    a chi-count tie broken by the likelihood, and a winner that leads from the first estimate."""
    nan = math.nan
    chi = [[1, 0, 0], [2, 1, 1], [3, 2, 2]]
    late = _scored_bank(chi, np.zeros((3, 3)), [2.05, nan, nan])  # hypothesis 0 marked after t = 2
    assert late.winner("chi") == 1 and late.leaders("chi").tolist() == [0, 0, 1] and late.leads_from("chi") == 2.0
    early = _scored_bank(chi, np.zeros((3, 3)), [1.0, nan, nan])  # marked at t = 1: out from then
    assert early.leaders("chi").tolist() == [0, 1, 1] and early.leads_from("chi") == 1.0
    every = _scored_bank(chi, np.zeros((3, 3)), [0.0, 0.0, 0.0])  # all diverged: all ranked, as ranking does
    assert every.leaders("chi").tolist() == [0, 0, 0] == [every.winner("chi")] * 3 and every.leads_from("chi") == 0.0
    tie = _scored_bank([[1, 1, 0], [2, 2, 0], [3, 3, 3]], [[-1, -2, 0], [-3, -2, 0], [-5, -4, -9]], [nan, nan, nan])
    assert tie.leaders("chi").tolist() == [0, 1, 1] and tie.winner("chi") == 1 and tie.leads_from("chi") == 1.0
    assert tie.leaders("likelihood").tolist() == [2, 2, 1] and tie.leads_from("likelihood") == 2.0
    t, x = tie.online("chi")
    assert np.array_equal(x, tie.x[[0, 1, 2], [0, 1, 1]])


@pytest.mark.parametrize("paper", [True, False], ids=["paper EKF", "polar"])
def test_diverging_hypotheses_are_frozen_finite_over_an_hour(paper):
    """One hour at 10 Hz: no NaN, no overflow warning, and the winner is as if it ran alone. The
    paper's EKF marks some hypotheses diverged; relloc's polar filter slides every one of them
    along the range circle into the same basin."""
    # unequal circles 100 m apart keep the vehicles within 200 m for the whole hour
    cfg = SimConfig(kind="circles", duration=3600.0, separation=100.0, radius1=60.0, radius2=40.0,
                    speed=5.0, fine_rate=100.0)
    sim = simulate(cfg, seed=11)
    settings = Settings(n_eta=36, **(PAPER_FILTER if paper else {}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = run_mhekf(sim.log, settings)
    assert np.isfinite(res.x).all() and np.isfinite(res.P).all() and np.isfinite(res.loglik).all()
    if paper:
        assert res.diverged.any(), "this log was chosen because some hypotheses diverge"
        assert np.all(np.isfinite(res.diverged_at[res.diverged]))
    else:
        end = np.hypot(*(res.x[-1, :, :2] - sim.truth.x[-1, :2]).T)
        assert not res.diverged.any() and end.max() < 5.0  # measured 4.1 m for all 36
    k = res.winner("chi")
    assert not res.diverged[k]
    alone = run_bank(sim.log, res.x0[k], res.P0[k], settings)
    np.testing.assert_allclose(alone.x[:, 0], res.x[:, k], rtol=1e-12, atol=1e-9)


def test_a_bank_without_covariances_gets_those_of_the_hypotheses_asked_for():
    """process keeps only the winners' covariances: got by running them again, they are bit for bit
    those of the full record (dropouts and late messages in the log); the others say they are missing."""
    from relloc.sim import dropouts

    sim = simulate(SimConfig(duration=40.0), seed=6)
    log = dropouts.delay(dropouts.lose_bursts(sim.log, dropouts.burst_spans(sim.log, 2, 4.0, 3)), 0.2, 0.3, 4)
    settings = Settings(n_eta=12, n_psi=2)
    full = run_mhekf(log, settings)
    lean = run_mhekf(log, settings, covariances=False)
    assert lean.P_entries.shape == (len(full.t), 0, 6)
    for name in ("x", "chi", "loglik", "n_ranges", "diverged", "frozen"):
        assert np.array_equal(getattr(lean, name), getattr(full, name)), name
    some = lean.with_covariances(log, settings, [17, lean.winner("chi"), 3])
    assert some.kept.tolist() == sorted({17, lean.winner("chi"), 3})
    for k in some.kept:
        assert np.array_equal(some.covariance(k), full.covariance(k))
    assert np.array_equal(some.estimate("chi")[2], full.estimate("chi")[2])
    missing = next(k for k in range(full.n) if k not in some.kept)
    with pytest.raises(ValueError, match="not recorded"):
        some.covariance(missing)
    with pytest.raises(ValueError, match="only the covariances"):
        some.P


def test_candidates_search_beyond_the_neighbours_of_the_best():
    """The smoother's candidates: the best k - 1 by the rule, and the best whose start lies more
    than `apart` P0 sigmas from theirs (the guesses' neighbours lie 1.7 sigma apart in bearing and
    2 in heading here); apart 0 is the plain ranking; none apart, the next one."""
    from dataclasses import replace

    sim = simulate(SimConfig(duration=20.0), seed=3)
    bank = run_mhekf(sim.log, Settings(n_eta=36, n_psi=6), covariances=False)
    chi = np.zeros_like(bank.chi)
    chi[-1] = np.arange(bank.n)[::-1]  # ranking: 0, 1, 2, ... (index = bearing * 6 + heading)
    bank = replace(bank, chi=chi, diverged=np.zeros(bank.n, bool))
    assert bank.candidates(4, apart=0.0) == [0, 1, 2, 3]
    # 0 and 1 (the next heading) taken; 2 is two heading steps (4 sigma) from 0 but one from 1,
    # 3 is three steps from 0 (6 sigma, wrapped from 5 steps the other way) and two from 1
    assert bank.candidates(3, apart=2.5) == [0, 1, 3]
    assert bank.candidates(1, apart=2.5) == [0]
    assert bank.candidates(3, apart=100.0) == [0, 1, 2]
    # the heading's difference wrapped: of the six headings at one bearing, any two the fewer steps
    # apart either way round, 2 sigmas a step (a review's find: unwrapped, the rankings above held)
    for a, b in itertools.combinations(range(6), 2):
        steps = min(b - a, 6 - (b - a))
        assert bank._apart2([a], [b])[0, 0] == pytest.approx((2.0 * steps) ** 2, rel=0.01), (a, b)


@pytest.mark.parametrize("filter_settings", [PAPER_FILTER, {}], ids=["paper EKF", "polar"])
def test_every_hypothesis_heading_stays_wrapped_where_the_relative_heading_crosses_pi(filter_settings):
    """The hardware case's circles turn the relative heading by 4 rad in 60 s, across +-pi (the
    random paths' stay within about 1 rad): every hypothesis's heading, at every step, stays in
    [-pi, pi], also where no range is there to wrap it (the ranges of 20 s around the crossing
    dropped: the propagation alone carried it to 3.81 rad), and the winner follows the truth's."""
    from relloc.geometry import wrap
    from relloc.sim.scenario import load_scenario

    scenario = load_scenario("paper-hardware")
    sim = simulate(scenario.sim, seed=0)
    crossings = np.count_nonzero(np.abs(np.diff(sim.truth.x[:, 2])) > math.pi)
    assert crossings == 1
    at = sim.truth.t[np.argmax(np.abs(np.diff(sim.truth.x[:, 2])) > math.pi)]
    log = sim.log
    for kept in (np.ones(len(log.t), bool), ~((log.kind == RANGE) & (np.abs(log.t - at) < 10.0))):
        res = run_mhekf(log.select(kept), scenario.settings.replace(**filter_settings), covariances=False)
        assert np.all(np.isfinite(res.x)) and np.all(np.abs(res.x[..., 2]) <= math.pi)
        k = res.winner("chi")
        late = res.t >= res.t[-1] - 10.0
        truth = np.interp(res.t[late], sim.truth.t, np.unwrap(sim.truth.x[:, 2]))
        assert np.max(np.abs(wrap(res.x[late, k, 2] - truth))) < 0.05


def test_hypotheses_as_likely_as_the_winner_elsewhere_are_counted(tmp_path, capsys, monkeypatch):
    """Two vehicles standing still 10 m apart: the ranges do not tell the bearing, and the winner's
    covariance does not hold the others (its mirror image of the truth: NEES 45,334 unflagged).
    BankResult.elsewhere names those at least as likely outside its region, the truth's side among
    them, and not those as likely inside it; on a paper-case run whose winner is right, none."""
    from dataclasses import replace

    from relloc.filter.bank import LIKELIHOOD_TIE

    still = SimConfig(duration=120.0, separation=10.0, speed=0.0, speed_variation=0.0, turn_rate=0.0,
                      turn_rate_relative=0.0, sigma_v=0.01, sigma_omega=0.001, sigma_rho=0.1, headings=False)
    sim = simulate(still, seed=1)
    res = run_mhekf(sim.log, Settings(sigma_rho=0.1, p0_sigma_xy=1.0))
    w, others = res.winner("chi"), res.elsewhere("chi")
    truth = sim.truth.x[-1]
    assert np.hypot(*(res.x[-1, w, :2] - truth[:2])) > 15.0  # the mirror image
    assert len(others) >= 1 and w not in others
    assert np.all(res.loglik[-1, others] >= res.loglik[-1, w] - LIKELIHOOD_TIE) and not res.diverged[others].any()
    assert np.min(np.hypot(*(res.x[-1, others, :2] - truth[:2]).T)) < 2.0  # the truth's side is among them
    tied = np.flatnonzero(res.loglik[-1] >= res.loglik[-1, w] - LIKELIHOOD_TIE)

    paper = simulate(seed=1)
    right = run_mhekf(paper.log, Settings(n_eta=36))
    for rule in ("chi", "likelihood"):
        k = right.winner(rule)
        assert np.hypot(*(right.x[-1, k, :2] - paper.truth.x[-1, :2])) < 1.5  # 0.43 m
        assert len(right.elsewhere(rule)) == 0
    # three others made as likely: one a sigma from the winner (not counted, its heading 2 pi on: the
    # same), one 4 sigmas (not counted: a difference's region is under twice P), one 5 sigmas (counted)
    k = right.winner("chi")
    root = np.linalg.cholesky(right.covariance(k)[-1])  # a sigma along each of its axes: root's columns
    x, loglik = right.x.copy(), right.loglik.copy()
    beside, between, away = [i for i in range(right.n) if i != k and not right.diverged[i]][:3]
    x[-1, beside] = x[-1, k] + root @ [1.0, 0.0, 0.0] + [0.0, 0.0, 2 * np.pi]  # 0.5 under twice P
    x[-1, between] = x[-1, k] + root @ [0.0, 0.0, 4.0]  # 8 under twice P, 16 under P: a review's mutant
    x[-1, away] = x[-1, k] + root @ [0.0, 5.0, 0.0]  # 12.5, above chi-square(3)'s 99 %: 11.345
    loglik[-1, [beside, between, away]] = loglik[-1, k] - 0.5
    made = replace(right, x=x, loglik=loglik)
    assert made.winner("chi") == k and list(made.elsewhere("chi")) == [away]
    # every hypothesis diverged, the winner's covariance not finite: each as likely counts, no error
    entries = res.P_entries.copy()
    entries[-1, w] = np.nan
    broken = replace(res, diverged=np.ones(res.n, bool), P_entries=entries)
    assert set(broken.elsewhere("chi")) == set(tied) - {w}

    from relloc.cli import main
    from relloc.io.log import write_log
    from relloc.pipeline import process

    write_log(sim.log, tmp_path / "still.csv")
    capsys.readouterr()
    assert main(["filter", str(tmp_path / "still.csv"), "--out", str(tmp_path / "f"), "--no-progress"]) == 0
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("filter: AMBIGUOUS")]
    assert len(line) == 1 and " at least as likely end outside its 99 % region, up to 20 m from it: " in line[0], line
    processed = process(sim.log, Settings(sigma_rho=0.1, p0_sigma_xy=1.0), sim.truth)  # with truth: every key
    summary = processed.summary.to_json()["filter"]
    assert summary["ambiguous"] and summary["as_likely_elsewhere"] == len(others)
    from relloc.evaluation import plots
    from relloc.pipeline import write_outputs

    notes, plot = [], plots.filter_vs_smoother
    monkeypatch.setattr(plots, "filter_vs_smoother", lambda *a, **k: (notes.append(k.get("note")), plot(*a, **k)))
    write_outputs(processed, tmp_path / "out")
    assert notes == [f"filter AMBIGUOUS: {len(others)} at least as likely elsewhere"
                     + ("; smoother AMBIGUOUS" if processed.summary.smoother.ambiguous else "")]  # errors.png's title
    keys = list(summary)
    assert keys.index("leads_from") + 1 == keys.index("as_likely_elsewhere") == keys.index("ambiguous") - 1
    assert keys[-2:] == ["accuracy", "online_accuracy"], keys  # docs/formats.md's order (a review's: it was vacuous)


def test_a_chi_count_winner_the_likelihood_puts_elsewhere_is_flagged():
    """Under the chi-count rule a winner whose rivals are far likelier is flagged too, and the line
    says by how much (paper case seed 2: 81 nats; the likelihood rule's own winner is not flagged)."""
    from relloc.cli import _elsewhere
    from relloc.sim.scenario import load_scenario

    scenario = load_scenario("paper-mhekf")
    res = run_mhekf(simulate(scenario.sim, seed=2).log, scenario.settings)
    others = res.elsewhere("chi")
    assert res.winner("likelihood") in others and len(res.elsewhere("likelihood")) == 0
    above = res.loglik[-1, res.winner("likelihood")] - res.loglik[-1, res.winner("chi")]
    assert above > 50.0  # measured 81.1
    assert f", the likeliest {above:.3g} nats above it: " in _elsewhere(res, "chi")
    assert _elsewhere(res, "likelihood") == ""


def test_no_filter_answer_in_the_right_basin_is_flagged_as_having_another_as_likely():
    """The flag's false alarms (BankResult.elsewhere, by either rule): none among the runs whose
    final position is within the right basin's 5 m, over 30 paper-case seeds and 10 of the hardware
    case; of the paper case's chi-count winners 5 are flagged, at 12.9-54.6 m (the median 5.4 m)."""
    from relloc.evaluation.basin import BASIN_M
    from relloc.sim.scenario import load_scenario

    flagged = []
    for name, seeds in (("paper-mhekf", 30), ("paper-hardware", 10)):
        scenario = load_scenario(name)
        for seed in range(seeds):
            sim = simulate(scenario.sim, seed=seed)
            res = run_mhekf(sim.log, scenario.settings)
            for rule in ("chi", "likelihood"):
                w = res.winner(rule)
                error = np.hypot(*(res.x[-1, w, :2] - sim.truth.x[-1, :2]))
                if len(res.elsewhere(rule)):
                    assert error > BASIN_M, (name, seed, rule, error)
                    flagged.append((name, rule, error))
    chi = sorted(e for name, rule, e in flagged if name == "paper-mhekf" and rule == "chi")
    assert len(chi) == 5 and chi[0] > 12.0, chi
