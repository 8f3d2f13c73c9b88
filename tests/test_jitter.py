"""The noise-driven shaking at rest (``mjbalance.control.noise``): its closed form against a Monte Carlo of the same
linear
loop, and against MuJoCo with the extended Kalman filter in the loop."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mjbalance.control.estimating import EstimatingController
from mjbalance.control.estimator import EstimatorConfig, pinned_model
from mjbalance.control.noise import RestLoop, cost_rate, joint_speed_rms, rest_loop, stationary_covariance
from mjbalance.control.site_filter import SiteFilter
from mjbalance.control.table import cached_table
from mjbalance.core.lqr import linearize, solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError

CONFIG = EstimatorConfig(noise_deg=0.1, sites=("head",))


@pytest.fixture(scope="module")
def upright():
    """two_link upright, its head filter, LQR and a stiff table entry (impulse, 18.3 N.s to +x)."""
    bm = load_model("two_link", foot="pinned")
    n = bm.n_joints
    a, b = linearize(bm)
    sf = SiteFilter(pinned_model(bm), "head", CONFIG)
    af = np.eye(2 * n + 1)
    af[: 2 * n, : 2 * n] = a
    af[: 2 * n, 2 * n] = b @ sf.push_dofs(np.zeros(n)) / sf.scale
    loop = RestLoop(a, b, af, sf.ekf.Q, sf.ekf.R)
    stiff = cached_table("two_link").lookup(bm, "impulse", 18.3, 1, site="head").gains
    return bm, loop, solve_lqr(bm).gains, stiff


def test_the_closed_form_is_a_monte_carlo_of_the_same_linear_loop(upright):
    """Plant, steady-state Kalman filter (predict with A_f and the applied torque, update with noisy angles) and
    tau = -K x_hat, iterated for 60,000 periods: the joints' speed variances within 5% of the Lyapunov solution."""
    _, loop, _, stiff = upright
    n = loop.n_joints
    gain = loop.kalman_gain()
    assert gain is not None
    h = np.hstack([np.eye(n), np.zeros((n, n + 1))])
    rng = np.random.default_rng(0)
    sigma = math.sqrt(loop.measurement_cov[0, 0])
    steps, burn = 60_000, 1_000
    x, xhat = np.zeros(2 * n), np.zeros(2 * n + 1)
    speeds = np.empty((steps, n))
    bu = np.zeros((2 * n + 1, n))
    bu[: 2 * n] = loop.b
    for k in range(steps):
        u = -stiff @ xhat[: 2 * n]
        x = loop.a @ x + loop.b @ u
        pred = loop.filter_transition @ xhat + bu @ u
        z = x[:n] + sigma * rng.standard_normal(n)
        xhat = pred + gain @ (z - h @ pred)
        speeds[k] = x[n:]
    measured = speeds[burn:].std(axis=0)
    np.testing.assert_allclose(measured, joint_speed_rms(loop, stiff, gain), rtol=0.05)


def test_mujoco_with_the_ekf_shakes_as_the_closed_form_says(upright):
    """The real loop (MuJoCo, the estimator's nonlinear EKF, encoder noise 0.1 degree), upright at no push: each
    gain set's RMS joint speeds over 1-4 s within 15% of the closed form (measured: 3-6% off), the stiff entry
    several times LQR's."""
    bm, loop, lqr, stiff = upright

    class Fixed(EstimatingController):
        def __init__(self, gains):
            super().__init__(bm, CONFIG, seed=3, compensate=False)
            self.gains = gains

        def policy(self, case, est):
            return -self.gains @ np.concatenate([est.q, est.qd])

    cfg = SimConfig(horizon_s=4.0, record=True)
    rms = {}
    for name, gains in (("lqr", lqr), ("stiff", stiff)):
        res = simulate(bm, Fixed(gains), [None] * 4, config=cfg)
        assert not res.failed.any()
        rms[name] = np.sqrt((res.qd[:, 100:] ** 2).mean(axis=(0, 1)))
        np.testing.assert_allclose(rms[name], joint_speed_rms(loop, gains), rtol=0.15)
    assert rms["stiff"][1] > 3 * rms["lqr"][1]


def test_the_cost_rate_is_the_trace_of_the_state_and_torque_covariances(upright):
    """cost_rate = tr(S_xx) + 0.02 tr(K (S_xx - S_xe - S_ex + S_ee) K'), from the covariance it is built on."""
    _, loop, lqr, _ = upright
    n = loop.n_joints
    s = stationary_covariance(loop, lqr)
    xx, xe, ee = s[: 2 * n, : 2 * n], s[: 2 * n, 2 * n : 4 * n], s[2 * n : 4 * n, 2 * n : 4 * n]
    tau = lqr @ (xx - xe - xe.T + ee) @ lqr.T
    assert cost_rate(loop, lqr) == pytest.approx(np.trace(xx) + 0.02 * np.trace(tau), rel=1e-9)


def test_a_loop_that_is_not_stable_has_no_stationary_jitter(upright):
    """No feedback on an inverted pendulum: no stationary covariance, infinite speeds and cost."""
    _, loop, lqr, _ = upright
    zero = np.zeros_like(lqr)
    assert stationary_covariance(loop, zero) is None
    assert math.isinf(cost_rate(loop, zero))
    assert np.all(np.isinf(joint_speed_rms(loop, zero)))


def test_bad_input_is_refused(upright):
    _, loop, lqr, _ = upright
    with pytest.raises(MjBalanceError, match="gains must be"):
        cost_rate(loop, lqr[:, :2])
    with pytest.raises(MjBalanceError, match="measurement covariance"):
        RestLoop(loop.a, loop.b, loop.filter_transition, loop.filter_process_cov, np.eye(3))
    with pytest.raises(MjBalanceError, match="inconsistent rest loop"):
        RestLoop(loop.a[:2, :2], loop.b, loop.filter_transition, loop.filter_process_cov, loop.measurement_cov)


def test_the_online_controllers_rest_loop_is_the_same_loop(upright):
    """``rest_loop`` (what the online controller ranks with) builds the fixture's loop from the same parts."""
    bm, loop, _, _ = upright
    built = rest_loop(bm, np.zeros(2 * bm.n_joints), 0.0, "head", CONFIG)
    for name in ("a", "b", "filter_transition", "filter_process_cov", "measurement_cov"):
        np.testing.assert_allclose(getattr(built, name), getattr(loop, name), atol=1e-12)
    with pytest.raises(MjBalanceError, match="rest state must have 4 values"):
        rest_loop(bm, np.zeros(3), 0.0, "head", CONFIG)


def test_cli(capsys: pytest.CaptureFixture[str]) -> None:
    """``mjbalance jitter``: four_link at rest under 30 N to the left; the 34.6 N entry fails the rest test on the
    noise alone, the 39.8 N entry does not (the pair the online controller flipped between, module docstring of
    ``mjbalance.control.online``); bad input is one line and exit code 2."""
    from mjbalance.cli import main

    args = ["jitter", "--model", "four_link", "--kind", "constant", "--direction", "-", "--force", "-30", "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {r["entry"]: r for r in out["rows"]}
    assert not rows["constant 34.6324"]["passes_rest_test"]
    assert rows["constant 39.8272"]["passes_rest_test"]
    assert max(rows["constant 34.6324"]["joint_speed_rms_rad_s"]) > 3 * max(
        rows["constant 39.8272"]["joint_speed_rms_rad_s"]
    )
    assert any(r["entry"].startswith("late") for r in out["rows"])
    assert main(["jitter", "--model", "four_link", "--kind", "burst"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "valid: impulse, constant" in err
    assert main(["jitter", "--model", "two_link", "--force", "900"]) == 2
    assert "no rest posture" in capsys.readouterr().err


def test_a_filter_without_a_steady_state_gives_no_stationary_jitter(upright):
    """A filter state that grows and that no encoder sees (the push coupled to no joint, its transition 1.5): the
    Riccati equation has no stabilizing solution, so there is no steady-state gain, and the rest has no stationary
    cost (the online controller scores it as a fall) instead of an error."""
    _, loop, lqr, _ = upright
    af = loop.filter_transition.copy()
    af[:-1, -1] = 0.0
    af[-1, -1] = 1.5
    blind = RestLoop(loop.a, loop.b, af, loop.filter_process_cov, loop.measurement_cov)
    assert blind.kalman_gain() is None
    assert stationary_covariance(blind, lqr) is None
    assert math.isinf(cost_rate(blind, lqr))
    assert loop.kalman_gain() is not None  # the same loop with the push seen has one
