"""The exact-gradient gain optimizer: the chain's closed loop against MuJoCo, its AD gradient against central finite
differences, the NLP at a rollout, an optimized one_link entry verified, the trajectory fit, bad settings."""

import json
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from mjbalance.core.lqr import radius_function, solve_lqr
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis.exact import ExactConfig, ExactNlp, closed_loop_objective, optimize_exact
from mjbalance.synthesis.fit import bound_fit, fit_trajectory_gains
from mjbalance.synthesis.optimize import OptimizeConfig, evaluate_gains, push_cases


@pytest.mark.parametrize("kind,size", [("impulse", 14.0), ("constant", 40.0)])
def test_chain_closed_loop_cost_is_mujocos(model_cache, kind, size):
    """With the hard clip, the chain's closed loop costs what core.sim measures in MuJoCo (same 2 ms steps, push and
    clip; the impulse saturates the ankle, the constant push leans the body)."""
    bm = model_cache("two_link", "pinned")
    push = Push(kind, size, 1, "head")
    cases = push_cases(bm, push)
    k = solve_lqr(bm).gains
    chain_cost = float(closed_loop_objective(bm, push, 0.5, sharpness=None, cases=cases)(k))
    ev = evaluate_gains(bm, k[None], cases, 0.5)
    assert ev.balanced[0]
    assert chain_cost == pytest.approx(float(ev.raw_cost[0]), rel=1e-6)


def test_objective_gradient_matches_central_differences(model_cache):
    """The AD gradient of the smooth-saturated closed-loop cost (an impulse that saturates the torques) agrees with
    central finite differences of the same function."""
    bm = model_cache("two_link", "pinned")
    push = Push("impulse", 15.0, 1, "head")
    f = closed_loop_objective(bm, push, 0.3)
    kk = ca.MX.sym("K", 2, 4)
    grad = ca.Function("g", [kk], [ca.gradient(f(kk), kk)])
    k0 = solve_lqr(bm).gains * np.array([[1.1, 0.9, 1.0, 1.2], [0.8, 1.0, 1.3, 0.9]])
    g_ad = np.array(grad(k0))
    g_fd = np.zeros_like(k0)
    for idx in np.ndindex(k0.shape):
        h = 1e-5 * abs(k0[idx])
        kp, km = k0.copy(), k0.copy()
        kp[idx] += h
        km[idx] -= h
        g_fd[idx] = (float(f(kp)) - float(f(km))) / (2 * h)
    assert np.all(np.abs(g_ad) > 0)
    assert np.allclose(g_ad, g_fd, rtol=1e-5, atol=1e-9 * np.abs(g_ad).max())


def test_multiple_shooting_nlp_at_a_rollout(model_cache):
    """The NLP's decision vector built from a rollout satisfies its equality constraints and costs what the
    single-shooting objective gives (the two formulations are one problem)."""
    bm = model_cache("two_link", "pinned")
    push = Push("constant", 30.0, 1, "head")
    cfg = OptimizeConfig(horizon_s=0.4)
    nlp = ExactNlp(bm, push, cfg)
    k = solve_lqr(bm).gains
    structure, (lbx, ubx, lbg, ubg) = nlp.problem(True)
    w = nlp.start_vector(k, True)
    g = np.array(structure.constraints(w, nlp.params())).ravel()
    s = structure.sizes
    eq = s["dynamics"] + s["stale"] + s["eom"]
    assert np.max(np.abs(g[:eq])) < 1e-9
    i_eq = eq + s["rest"]
    assert np.max(np.abs(g[i_eq : i_eq + s["equilibrium"]])) < 1e-9  # q* where the LQR holds the push
    i_st = i_eq + s["equilibrium"]
    assert np.max(np.abs(g[i_st : i_st + s["stability"]])) < 1e-8  # the Lyapunov equation at the LQR's radius
    single = float(closed_loop_objective(bm, push, 0.4, 16, cases=nlp.cases)(k))
    assert nlp.objective(w) == pytest.approx(single, rel=1e-10)
    # the chain's radius at q* is MuJoCo's (core.lqr: mjd_transitionFD at the closed loop's equilibrium, where the
    # push is an actuator whose moment arm follows every substep; the chain, like core.sim, holds it per period)
    mujoco_radius = radius_function(bm, push, nlp.cases.desired_state)(k[None])[0]
    assert nlp.radius(k) == pytest.approx(mujoco_radius, abs=1e-4)


def test_optimized_one_link_entry_is_verified_and_not_above_lqr(model_cache):
    """From LQR, IPOPT's gains for a one_link entry pass the existing check (five cases in MuJoCo, at rest within
    6 s, radius <= 0.999) and cost no more than the LQR start in MuJoCo; over 1 s the unconstrained optimum is less
    stable than the NLP allows, so the Lyapunov constraint is used and holds."""
    bm = model_cache("one_link", "pinned")
    r = optimize_exact(bm, Push("impulse", 8.0, 1, "head"), config=OptimizeConfig(horizon_s=1.0),
                       exact=ExactConfig(starts=("lqr",)))  # fmt: skip
    run = r.starts["lqr"]
    assert r.optimized and r.started_from == "lqr" and run["status"] == "Solve_Succeeded"
    assert r.all_balanced and r.fail_reasons == []
    assert r.cost <= r.lqr_cost
    assert run["solution_cost"] == r.cost and run["start_cost"] == r.lqr_cost
    assert run["stability_constraint"] and run["phases"][0]["chain_radius"] > ExactConfig().nlp_radius
    assert run["chain_radius"] <= ExactConfig().nlp_radius + 1e-6
    assert r.closed_loop_radius == pytest.approx(run["chain_radius"], abs=1e-5)
    rec = json.loads(json.dumps(r.record()))
    assert rec["optimizer"] == "exact" and rec["started_from"] == "lqr" and rec["all_balanced"]


def test_fit_recovers_the_gains_of_a_linear_closed_loop(model_cache):
    """Torques of an unsaturated linear feedback, recorded in MuJoCo, are fitted back to that feedback."""
    bm = model_cache("two_link", "pinned")
    k = solve_lqr(bm).gains
    res = simulate(bm, LinearFeedback(gains=k, desired_state=np.zeros(4)), [Push("impulse", 4.0, 1, "head")],
                   config=SimConfig(horizon_s=1.0, nthread=1))  # fmt: skip
    assert res.tau is not None and res.q is not None and res.qd is not None
    assert np.abs(res.tau[0]).max() < 0.7 * bm.torque_limit_nm.min()
    states = np.concatenate([res.q[0], res.qd[0]], axis=1)
    fit = fit_trajectory_gains(states, res.tau[0], np.zeros(4), bm.torque_limit_nm)
    assert np.allclose(fit.linear_gains, k, rtol=1e-6)
    assert fit.linear_residual < 1e-8 and fit.residual < 1e-3


def test_bound_fit_of_the_shipped_certificate(model_cache):
    """The shipped two_link impulse certificate gives a start; one K leaves part of its torques unexplained."""
    bm = model_cache("two_link", "pinned")
    push = Push("impulse", 18.0, 1, "head")
    fit = bound_fit(bm, push, np.zeros(4))
    assert fit is not None and np.all(np.isfinite(fit.gains))
    assert 0 < fit.residual < 1 and fit.residual <= fit.linear_residual + 1e-12
    assert bound_fit(model_cache("one_link", "pinned"), Push("impulse", 8.0, 1, "head"), np.zeros(2)) is None


def test_bad_settings():
    with pytest.raises(MjBalanceError, match="sharpness"):
        ExactConfig(sharpness=3)
    with pytest.raises(MjBalanceError, match="unknown exact start"):
        ExactConfig(starts=("zero",))
    with pytest.raises(MjBalanceError, match="valid: slsqp, exact"):
        OptimizeConfig(optimizer="newton")
    with pytest.raises(MjBalanceError, match="own starts"):
        OptimizeConfig(optimizer="exact", lqr_starts=4)


def test_cli_unknown_optimizer_is_one_line_exit_2(tmp_path):
    out = tmp_path / "t.json"
    p = subprocess.run([sys.executable, "-m", "mjbalance", "optimize", "--model", "one_link", "--optimizer", "bfgs",
                        "--out", str(out)], capture_output=True, text=True)  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "bfgs" in p.stderr
    assert not out.exists()


def test_family_reach_one_link_impulse_stays_below_the_exact_bound(model_cache):
    """The family's largest impulse found by the NLP with the size as a variable (from LQR) is at least where LQR
    itself meets the constraints, and what verifies in MuJoCo never exceeds one_link's exact bound (no controller
    within the torque limits can)."""
    from mjbalance.analysis.family import ReachConfig, family_reach

    bm = model_cache("one_link", "pinned")
    doc = family_reach(bm, "impulse", "head", 1, ReachConfig(starts=("lqr",), horizon_s=1.5))
    (row,) = doc["starts"]
    assert row["converged"] and row["nlp_size"] >= row["start_feasible_size"] > 0
    assert row["verified_size"] is not None and 0 < row["verified_size"] <= doc["bound"]
    assert doc["best_of_bound"] == pytest.approx(row["verified_size"] / doc["bound"])
    assert doc["fit"] is None  # one_link's bound is exact: no certificate to fit
