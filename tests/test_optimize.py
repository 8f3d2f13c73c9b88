"""The paper's gain optimization: its cases, one batch per evaluation, penalties, and the result's record."""

import numpy as np
import pytest

from mjbalance.core.lqr import solve_lqr
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.synthesis.optimize import (
    N_CASES,
    OptimizeConfig,
    evaluate_gains,
    fall_penalty_nm2s,
    optimize_gains,
    push_cases,
)

H = 0.6  # short horizons keep these tests at a second or two


def test_cases_impulse_and_constant(model_cache):
    bm = model_cache("two_link", "pinned")
    c = push_cases(bm, Push("impulse", 10.0, -1, "chest"))
    assert [p.size for p in c.pushes] == pytest.approx([2, 4, 6, 8, 10])
    assert all(p.direction == -1 and p.location == "chest" for p in c.pushes)
    assert np.all(c.q0 == 0) and np.all(c.desired_state == 0)
    c = push_cases(bm, Push("constant", 20.0))
    assert len(c.pushes) == N_CASES and all(p.size == 20.0 for p in c.pushes)
    qd = c.desired_state[:2]
    assert np.allclose(c.q0, [qd * k / 5 for k in range(5)])  # upright first, evenly toward x_d
    assert np.all(c.q0[0] == 0)


def test_one_batch_equals_separate_simulations(model_cache):
    bm = model_cache("two_link", "pinned")
    cases = push_cases(bm, Push("constant", 15.0))
    k = solve_lqr(bm).gains
    ks = np.stack([k, 1.3 * k, 0.7 * k])
    ev = evaluate_gains(bm, ks, cases, H)
    for i, ki in enumerate(ks):
        ctrl = LinearFeedback(gains=ki, desired_state=cases.desired_state)
        r = simulate(bm, ctrl, list(cases.pushes), q0=cases.q0, cost_reference=cases.desired_state,
                     config=SimConfig(horizon_s=H, nthread=1, record=False))  # fmt: skip
        assert not r.failed.any()
        assert ev.cost[i] == pytest.approx(r.cost.sum(), rel=1e-12)


def test_failure_costs_more_than_any_balanced_case(model_cache):
    bm = model_cache("one_link", "pinned")
    cases = push_cases(bm, Push("impulse", 8.0))
    ev = evaluate_gains(bm, np.stack([solve_lqr(bm).gains, np.zeros((1, 2))]), cases, 1.5)
    assert ev.balanced[0] and not ev.balanced[1]
    p = fall_penalty_nm2s(bm, 1.5)
    assert p == pytest.approx(0.02 * 1.5 * 50.0**2)  # every joint saturated for the horizon
    assert ev.cost[1] >= p * ev.case_failed[1].sum() > ev.cost[0]


def test_extra_penalty_hook_gets_recorded_cases(model_cache):
    bm = model_cache("one_link", "contact")
    cases = push_cases(bm, Push("impulse", 4.0))
    k = solve_lqr(bm).gains[None]
    seen = {}

    def hook(bm_, res):
        seen["q"] = res.q.shape
        seen["cop"] = res.cop is not None
        return np.full(res.n_cases, 0.5)

    base = evaluate_gains(bm, k, cases, H)
    more = evaluate_gains(bm, k, cases, H, extra_penalty=hook)
    assert seen["q"][0] == N_CASES and seen["cop"]
    assert more.cost[0] == pytest.approx(base.cost[0] + 0.5 * N_CASES)


def test_optimize_improves_on_lqr_and_records_everything(model_cache):
    bm = model_cache("one_link", "pinned")
    cfg = OptimizeConfig(horizon_s=H, verify_horizon_s=3.0, maxiter=4)
    r = optimize_gains(bm, Push("impulse", 10.0), config=cfg)
    assert r.cost <= r.lqr_cost and r.cost < r.lqr_cost * 0.999  # SLSQP finds a better K than LQR
    assert r.all_balanced and r.lqr_balanced and r.started_from == "lqr"
    assert 1 <= r.iterations <= 4 and r.evaluations >= r.iterations
    # every gradient is ONE batch of (1 + 2) gain sets: batches = 1 (starts) + evaluations + 1 (check)
    assert r.batches == r.evaluations + 2
    rec = r.record()
    for key in ("gains", "desired_state", "cost", "lqr_cost", "iterations", "evaluations", "wall_time_s", "status",
                "all_balanced"):  # fmt: skip
        assert key in rec
    # the recorded cost is what the gains give (no bookkeeping slip)
    ev = evaluate_gains(bm, r.gains[None], push_cases(bm, Push("impulse", 10.0)), H)
    assert ev.cost[0] == pytest.approx(r.cost, rel=1e-9)


def test_continuation_starts_from_the_better_of_lqr_and_previous(model_cache):
    bm = model_cache("one_link", "pinned")
    cfg = OptimizeConfig(horizon_s=H, verify_horizon_s=3.0, maxiter=3)
    first = optimize_gains(bm, Push("impulse", 10.0), config=cfg)
    second = optimize_gains(bm, Push("impulse", 10.0), start_gains=first.gains, config=cfg)
    assert second.started_from == "previous"
    assert second.start_cost == pytest.approx(first.cost, rel=1e-9)
    assert second.cost <= first.cost
    long = OptimizeConfig(horizon_s=1.5, verify_horizon_s=1.5, maxiter=1)
    bad = optimize_gains(bm, Push("impulse", 10.0), start_gains=np.zeros((1, 2)), config=long)
    assert bad.started_from == "lqr"  # zero gains fall: LQR is the better start


def test_bad_config():
    with pytest.raises(ValueError, match="horizon_s"):
        OptimizeConfig(horizon_s=0)
    with pytest.raises(ValueError, match="maxiter"):
        OptimizeConfig(maxiter=0)


def test_weighted_lqr_gains_reduce_to_the_paper_weights(model_cache):
    from mjbalance.core.lqr import weighted_lqr_gains
    from mjbalance.errors import MjBalanceError

    bm = model_cache("two_link", "pinned")
    k = weighted_lqr_gains(bm, np.ones(4), 0.02 * np.ones(2))
    assert np.allclose(k, solve_lqr(bm).gains, rtol=1e-9, atol=1e-9)
    # optimal for its own weights: its cost-to-go (a Lyapunov solve, not the DARE) is below the paper's gains'
    import scipy.linalg

    sol = solve_lqr(bm)
    qw, rw = np.array([5.0, 0.3, 2.0, 0.1]), np.array([0.05, 0.004])
    heavy = weighted_lqr_gains(bm, qw, rw)
    q, r = 0.01 * np.diag(qw), 0.01 * np.diag(rw)

    def cost_to_go(gains):
        acl = sol.a - sol.b @ gains
        return scipy.linalg.solve_discrete_lyapunov(acl.T, q + gains.T @ r @ gains)

    gap = cost_to_go(k) - cost_to_go(heavy)
    assert np.linalg.eigvalsh(0.5 * (gap + gap.T)).min() > -1e-9 * np.abs(gap).max()
    assert np.abs(heavy - k).max() > 1.0
    with pytest.raises(MjBalanceError, match="weights"):
        weighted_lqr_gains(bm, np.ones(3), np.ones(2))
    with pytest.raises(MjBalanceError, match="weights"):
        weighted_lqr_gains(bm, np.ones(4), np.array([0.02, 0.0]))


def test_weighted_lqr_starts_join_the_starts(model_cache):
    """With the start search on, the start is the cheapest of LQR and the search's best, all on the entry's cases;
    the search is seeded (same seed, same gains) and its best costs no more than the paper's LQR there."""
    from mjbalance.synthesis.optimize import weighted_lqr_start

    bm = model_cache("two_link", "pinned")
    cases = push_cases(bm, Push("impulse", 12.0))

    def run(ks):
        return evaluate_gains(bm, ks, cases, H)

    k1 = weighted_lqr_start(bm, 6, 3, run)
    k2 = weighted_lqr_start(bm, 6, 3, run)
    assert np.array_equal(k1, k2)
    cfg = OptimizeConfig(horizon_s=H, verify_horizon_s=3.0, maxiter=1, lqr_starts=6, start_seed=3)
    r = optimize_gains(bm, Push("impulse", 12.0), config=cfg)
    ev = run(np.stack([solve_lqr(bm).gains, k1]))
    assert r.started_from == ("lqr" if ev.cost[0] <= ev.cost[1] else "lqr_weights")
    assert r.start_cost == pytest.approx(ev.cost.min(), rel=1e-9)
    assert r.cost <= r.start_cost
    assert cfg.describe()["lqr_starts"] == 6 and "lqr_starts" not in OptimizeConfig().describe()
    with pytest.raises(ValueError, match="lqr_starts"):
        OptimizeConfig(lqr_starts=-1)


def test_lift_gains_embeds_a_smaller_model(model_cache):
    """three_link gains on four_link: same entries by joint name, the shoulder held by four_link's own LQR angle
    and velocity gains; the lifted controller stabilizes four_link (its body with the shoulder held is three_link's)."""
    from mjbalance.errors import MjBalanceError
    from mjbalance.synthesis.optimize import lift_gains

    b3, b4 = model_cache("three_link", "pinned"), model_cache("four_link", "pinned")
    k3 = solve_lqr(b3).gains
    k4 = lift_gains(k3, b3.joint_names, b4)
    assert k4.shape == (4, 8)
    assert np.array_equal(k4[:3, [0, 1, 2, 4, 5, 6]], k3)
    k_lqr = solve_lqr(b4).gains
    assert k4[3, 3] == k_lqr[3, 3] and k4[3, 7] == k_lqr[3, 7]
    assert np.count_nonzero(k4[3]) == 2 and np.all(k4[:3, [3, 7]] == 0)
    res = simulate(b4, LinearFeedback(k4, np.zeros(8)), [Push("impulse", 6.0)],
                   config=SimConfig(horizon_s=2.0, nthread=1, record=True))  # fmt: skip
    assert res.balanced[0] and np.abs(res.q[0, -1]).max() < 0.02
    with pytest.raises(MjBalanceError, match="no joint shoulder"):
        lift_gains(k4, b4.joint_names, b3)


def test_stiff_knee_lqr_keeps_a_backward_push_the_papers_lqr_loses(model_cache):
    """three_link stands with its knee 0.01 rad above the stop. A -x impulse of 4 N.s at the head bends the knee past
    it under the paper's LQR; the LQR with the knee's angle weighted ``STIFF_ANGLE_WEIGHT`` times keeps it (both
    stable at the control period, the stiff one with a larger knee angle gain)."""
    from mjbalance.core.lqr import linearize
    from mjbalance.synthesis.optimize import stiff_lqr_gains

    bm = model_cache("three_link", "pinned")
    k_paper, k_stiff = solve_lqr(bm).gains, stiff_lqr_gains(bm, ("knee",))
    kn = bm.joint_names.index("knee")
    assert k_stiff[kn, kn] > 2 * k_paper[kn, kn]
    a, b = linearize(bm)
    assert np.max(np.abs(np.linalg.eigvals(a - b @ k_stiff))) < 1.0
    ctrl = LinearFeedback(gains=np.stack([k_paper, k_stiff]), desired_state=np.zeros((2, 2 * bm.n_joints)))
    push = Push("impulse", 4.0, -1, "head")
    res = simulate(bm, ctrl, [push, push], config=SimConfig(horizon_s=3.0))
    assert not res.balanced[0] and res.fail_reason[0] == "joint_limit:knee"
    assert res.balanced[1]


def test_stiff_joints_join_the_starts_and_are_recorded(model_cache):
    """``stiff_joints``: the stiff-joint LQR is one more start (chosen here, where the others fail every case), the
    table records it only when set, and an unknown joint is refused naming the valid ones."""
    from mjbalance.errors import MjBalanceError

    bm = model_cache("three_link", "pinned")
    cfg = OptimizeConfig(horizon_s=H, verify_horizon_s=3.0, maxiter=1, stiff_joints=("knee",))
    r = optimize_gains(bm, Push("impulse", 4.0, -1, "head"), config=cfg)
    assert r.started_from == "lqr_stiff"
    assert r.start_cost < r.lqr_cost
    assert cfg.describe()["stiff_joints"] == ["knee"] and "stiff_joints" not in OptimizeConfig().describe()
    with pytest.raises(MjBalanceError, match="valid: ankle, knee, hip"):
        optimize_gains(bm, Push("impulse", 4.0, -1, "head"), config=OptimizeConfig(stiff_joints=("elbow",)))
    with pytest.raises(MjBalanceError, match="distinct"):
        OptimizeConfig(stiff_joints="knee")


@pytest.mark.parametrize(
    ("flag", "value", "says"),
    [("--stiff-joints", "knee", ["--stiff-joints", "valid: ankle, hip"]),
     ("--de-generations", "-1", ["de_generations must be >= 0"])],
)  # fmt: skip
def test_cli_bad_optimize_setting_is_one_line_exit_2_before_any_file(tmp_path, flag, value, says):
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "mjbalance", "optimize", "--model", "two_link", flag, value,
         "--out", str(tmp_path / "t.json")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and all(s in r.stderr for s in says)
    assert not (tmp_path / "t.json").exists()


def test_differential_evolution_start_crosses_the_fall_plateau(model_cache):
    """two_link, 13.5 N.s at the head (above the paper's LQR max, 12.2 N.s): LQR loses a case; the evolution start
    from it (one batch per generation) finds a set that keeps every case, costs less, and stops early once it has."""
    from mjbalance.synthesis.optimize import differential_evolution_start, gain_scale

    bm = model_cache("two_link", "pinned")
    cases = push_cases(bm, Push("impulse", 13.5))
    batch_sizes = []

    def run(ks):
        batch_sizes.append(len(ks))
        return evaluate_gains(bm, ks, cases, 1.5)

    k_lqr = solve_lqr(bm).gains
    ev_lqr = run(k_lqr[None])
    assert not ev_lqr.balanced[0]
    batch_sizes.clear()
    cfg = OptimizeConfig(de_generations=30, de_population=20)
    k, cost = differential_evolution_start(k_lqr, gain_scale(bm), cfg, run)
    assert set(batch_sizes) == {20} and len(batch_sizes) < 31  # whole generations, stopped early
    ev = run(k[None])
    assert ev.balanced[0] and ev.cost[0] == pytest.approx(cost, rel=1e-12) and cost < ev_lqr.cost[0]
    k2, _ = differential_evolution_start(k_lqr, gain_scale(bm), cfg, run)
    assert np.array_equal(k, k2)  # seeded by start_seed


def test_differential_evolution_joins_optimize_and_is_recorded(model_cache):
    bm = model_cache("two_link", "pinned")
    cfg = OptimizeConfig(horizon_s=1.5, verify_horizon_s=1.5, rest_window_s=0.0, maxiter=1, de_generations=10,
                         de_population=20)  # fmt: skip
    r = optimize_gains(bm, Push("impulse", 13.5), config=cfg)
    assert r.started_from == "de:lqr" and r.start_cost < r.lqr_cost and r.cost <= r.start_cost
    assert cfg.describe()["de_generations"] == 10 and cfg.describe()["start_seed"] == 0
    assert "de_generations" not in OptimizeConfig().describe()
    for bad in ({"de_generations": -1}, {"de_population": 2}, {"de_spread": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            OptimizeConfig(**bad)
