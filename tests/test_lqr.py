"""LQR from MuJoCo's own linearization: stable, and its cost-to-go is the simulated paper cost (as dm_control's
lqr_test checks)."""

import numpy as np
import pytest

from mjbalance import constants as C
from mjbalance.core.lqr import linearize, solve_lqr
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate


@pytest.mark.parametrize("name", C.MODEL_NAMES)
def test_closed_loop_is_stable(name, model_cache):
    sol = solve_lqr(model_cache(name, "pinned"))
    n = model_cache(name, "pinned").n_joints
    assert sol.gains.shape == (n, 2 * n)
    assert sol.closed_loop_radius < 1.0
    assert np.allclose(sol.cost_to_go, sol.cost_to_go.T)
    assert np.all(np.linalg.eigvalsh(sol.cost_to_go) > 0)


def test_one_link_linearization_matches_the_pendulum(model_cache):
    """Upright pinned pendulum: A ~ exp([[0, 1], [m g c / I, 0]] T), B column ~ -T/I (torque about -y)."""
    bm = model_cache("one_link", "pinned")
    a, b = linearize(bm)
    m = bm.model
    body = bm.upper_body_id
    inertia = m.body_inertia[body][1] + m.body_mass[body] * m.body_ipos[body][2] ** 2
    omega2 = m.body_mass[body] * -m.opt.gravity[2] * m.body_ipos[body][2] / inertia
    t = C.CONTROL_PERIOD_S
    w = np.sqrt(omega2)
    exact = np.array([[np.cosh(w * t), np.sinh(w * t) / w], [w * np.sinh(w * t), np.cosh(w * t)]])
    assert a == pytest.approx(exact, rel=2e-3)
    assert b[1, 0] == pytest.approx(np.sinh(w * t) / w / inertia, rel=2e-3)


@pytest.mark.parametrize(("name", "offset"), [("one_link", [0.02]), ("two_link", [0.02, -0.03]),
                                              ("three_link", [0.01, 0.05, -0.02])])  # fmt: skip
def test_simulated_cost_matches_cost_to_go(name, offset, model_cache):
    bm = model_cache(name, "pinned")
    sol = solve_lqr(bm)
    n = bm.n_joints
    x0 = np.zeros(2 * n)
    x0[:n] = offset
    result = simulate(bm, LinearFeedback(sol.gains, np.zeros(2 * n)), [None], q0=x0[:n],
                      config=SimConfig(horizon_s=6.0, nthread=1, stop_on_failure=False))  # fmt: skip
    assert result.cost[0] == pytest.approx(x0 @ sol.cost_to_go @ x0, rel=0.03)
    assert not result.warnings
