"""The single-shooting exact-gradient optimizer: its constraint rows against independent computations (the MuJoCo
rollout's range margin, the radius of ``lqr.radius_function``), their derivatives against central differences, and
an optimized entry verified in MuJoCo."""

import json

import numpy as np
import pytest

from mjbalance.core.lqr import radius_function, solve_lqr
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis.exact import optimize_exact
from mjbalance.synthesis.exact_config import ShootingConfig
from mjbalance.synthesis.optimize import OptimizeConfig
from mjbalance.synthesis.shooting import (
    RANGE_SOFTNESS_PER_RAD,
    REST_ROW_S,
    build_problem,
    solve_continued_shooting,
    solve_shooting,
)


@pytest.fixture(scope="module")
def two_link_problem(model_cache):
    """A constant push small enough that no torque comes near its limit (the smooth saturation is the identity)."""
    bm = model_cache("two_link", "pinned")
    return build_problem(bm, Push("constant", 10.0, 1, "head"), OptimizeConfig(horizon_s=0.4), ShootingConfig())


def _perturbed_lqr_z(problem) -> np.ndarray:
    k = solve_lqr(problem.bm).gains * np.array([[1.1, 0.9, 1.0, 1.2], [0.8, 1.0, 1.3, 0.9]])
    return problem.z_of(k)


def test_rows_are_the_rollouts_margin_speed_and_radius(two_link_problem):
    """Each case's range row is within the soft minimum's bound below the smallest range margin of the MuJoCo
    rollout (the chain is MuJoCo's steps; the rollout is sampled every 10 ms, the row every period), its rest row is
    the rollout's final speed, and the radius row is ``radius_function``'s radius."""
    p = two_link_problem
    z = _perturbed_lqr_z(p)
    k = p.gains_of(z)
    n, cfg = p.bm.n_joints, ShootingConfig()
    rows = p.rows(z)
    assert np.array_equal(rows, p.constraints(z)[0])
    res = simulate(p.bm, LinearFeedback(gains=k, desired_state=p.cases.desired_state), list(p.cases.pushes),
                   q0=p.cases.q0, config=SimConfig(horizon_s=0.4, nthread=1))  # fmt: skip
    assert res.q is not None and res.qd is not None and res.tau is not None
    assert np.abs(res.tau / p.bm.torque_limit_nm).max() < 0.6  # the smooth clip within 1e-5 of u
    lo = p.bm.joint_range_rad[:, 0] + cfg.range_margin_rad
    hi = p.bm.joint_range_rad[:, 1] - cfg.range_margin_rad
    periods = res.q.shape[1]
    slack = np.log(periods * 2 * n) / RANGE_SOFTNESS_PER_RAD
    for c in range(len(p.cases.pushes)):
        true_min = min((res.q[c] - lo).min(), (hi - res.q[c]).min())
        assert true_min - slack <= rows[c] <= true_min + 1e-5
        speed_row = REST_ROW_S * (np.sqrt(n) * cfg.rest_speed_rad_s - np.linalg.norm(res.qd[c, -1]))
        assert rows[len(p.cases.pushes) + c] == pytest.approx(speed_row, rel=1e-4, abs=1e-6)
    radius = radius_function(p.bm, p.push, p.cases.desired_state)(k[None])[0]
    assert p.radius_row(z)[0] == pytest.approx(cfg.nlp_radius - radius, abs=1e-9)


def test_row_derivatives_match_central_differences(two_link_problem):
    """The AD Jacobian of the range and rest rows, and the eigenvector gradient of the radius row, agree with
    central differences (the radius row's linearization moves with K under a constant push: it is held in the
    gradient, so that part is compared at a looser tolerance)."""
    p = two_link_problem
    z = _perturbed_lqr_z(p)
    _, jac = p.constraints(z)
    h = 1e-6
    for i in range(len(z)):
        e = np.zeros_like(z)
        e[i] = h
        fd = (p.rows(z + e) - p.rows(z - e)) / (2 * h)
        assert np.allclose(jac[:-1, i], fd[:-1], rtol=1e-4, atol=1e-6 * max(1.0, np.abs(jac).max()))
        assert jac[-1, i] == pytest.approx(fd[-1], rel=0.05, abs=1e-4)
    f, grad = p.objective(z)
    assert np.all(np.isfinite(grad)) and f > 0


def test_radius_gradient_is_exact_for_an_impulse(model_cache):
    """For an impulse the linearization is upright for every K, so the radius row's gradient is the derivative of
    the spectral radius itself: central differences agree tightly."""
    bm = model_cache("two_link", "pinned")
    p = build_problem(bm, Push("impulse", 10.0, 1, "head"), OptimizeConfig(horizon_s=0.2), ShootingConfig())
    z = _perturbed_lqr_z(p)
    _, drad = p.radius_row(z)
    for i in range(len(z)):
        e = np.zeros_like(z)
        e[i] = 1e-7
        fd = (p.radius_row(z + e)[0] - p.radius_row(z - e)[0]) / 2e-7
        assert drad[i] == pytest.approx(fd, rel=1e-4, abs=1e-8)


def test_shooting_entry_is_verified_and_not_above_lqr(model_cache):
    """From LQR, SLSQP on the exact gradients gives a two_link entry that passes the existing check (five cases in
    MuJoCo, at rest within 6 s, radius <= 0.999) and costs less than LQR in MuJoCo; its record says which optimizer."""
    bm = model_cache("two_link", "pinned")
    cfg = OptimizeConfig(horizon_s=1.0, optimizer="shooting")
    r = optimize_exact(bm, Push("impulse", 12.0, 1, "head"), config=cfg, shooting=ShootingConfig(starts=("lqr",)))
    run = r.starts["lqr"]
    assert r.optimized and r.started_from == "lqr"
    assert r.all_balanced and r.fail_reasons == []
    assert r.cost < r.lqr_cost
    assert run["feasible"] and run["min_constraint"] > -1e-6 and run["continuation"] == [1.0]
    assert r.closed_loop_radius is not None and r.closed_loop_radius <= ShootingConfig().nlp_radius + 1e-4
    rec = json.loads(json.dumps(r.record()))
    assert rec["optimizer"] == "shooting" and rec["all_balanced"]
    assert OptimizeConfig(optimizer="shooting").describe()["shooting"] == ShootingConfig().describe()


def test_an_infeasible_start_is_repaired(model_cache):
    """Gains that hold a two_link constant push of 20 N but not 40 N (a joint leaves its range) start a 40 N entry:
    the run repairs them (phases zero and one, or continuation in size) and ends with gains that keep every row."""
    bm = model_cache("two_link", "pinned")
    cfg = OptimizeConfig(horizon_s=1.0)
    push = Push("constant", 40.0, 1, "head")
    k0 = solve_lqr(bm).gains
    p = build_problem(bm, push, cfg, ShootingConfig())
    assert p.rows(p.z_of(k0)).min() < 0
    run = solve_continued_shooting(bm, push, k0, cfg, ShootingConfig())
    assert run["start_min_constraint"] < 0 and ("phase_one" in run or len(run["continuation"]) > 1)
    assert run["feasible"] and run["reached"] == 1.0 and p.rows(p.z_of(run["gains"])).min() > -1e-4


def test_a_fallen_case_stops_and_keeps_finite_derivatives(model_cache):
    """A push far beyond what the LQR holds fells the chain; the rolled-out case stops near 0.3 rad beyond its range
    (as core.sim stops a failed case), so its rows, cost and time inside stay finite with finite gradients, and the
    time inside is shorter than the horizon."""
    bm = model_cache("two_link", "pinned")
    p = build_problem(bm, Push("impulse", 40.0, 1, "head"), OptimizeConfig(horizon_s=1.0), ShootingConfig())
    z = p.z_of(solve_lqr(bm).gains)
    rows = p.rows(z)
    n_cases = len(p.cases.pushes)
    assert rows[n_cases - 1] < -0.2 and rows[:n_cases].min() > -0.5
    f, g = p.objective(z)
    inside, g_inside, per_case = p.inside(z)
    assert np.isfinite(f) and np.all(np.isfinite(g)) and np.all(np.isfinite(g_inside))
    assert per_case[-1] < per_case[0] <= 1.0


def test_a_falling_start_is_repaired_by_its_time_inside(model_cache):
    """The LQR fells two_link's largest case of a 14 N.s impulse (its LQR max is 12.2): phase zero lengthens the
    cases' time inside their ranges to the whole horizon, then phase one and the cost end feasible."""
    bm = model_cache("two_link", "pinned")
    p = build_problem(bm, Push("impulse", 14.0, 1, "head"), OptimizeConfig(horizon_s=1.0), ShootingConfig())
    k0 = solve_lqr(bm).gains
    n_cases = len(p.cases.pushes)
    assert p.rows(p.z_of(k0))[:n_cases].min() < -0.2  # stopped beyond the range: a fall
    run = solve_shooting(p, k0, ShootingConfig())
    before, after = run["phase_zero"]["inside_s"]
    assert before < 0.97 * after and after > 0.99 * run["phase_zero"]["horizon_s"]
    assert run["feasible"] and p.rows(p.z_of(run["gains"])).min() > -1e-4


@pytest.mark.parametrize(
    "kwargs", [{"nlp_radius": 1.0}, {"sharpness": 3}, {"starts": ("nope",)}, {"max_iter": 0}, {"ftol": 0.0}]
)
def test_bad_shooting_settings_are_refused(kwargs):
    with pytest.raises(MjBalanceError):
        ShootingConfig(**kwargs)
