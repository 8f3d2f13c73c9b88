"""The controller registry and the switching feedback: lqr aims at the paper's equilibrium once a constant push
starts, lqr_upright never; each case switches gains and desired state at its own time."""

import numpy as np
import pytest

from mjbalance.control.feedback import SwitchingFeedback
from mjbalance.control.registry import controller_names, make_controller
from mjbalance.core.equilibrium import desired_state
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.pushes import parse_push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError


def test_lqr_switches_to_the_equilibrium_when_the_push_starts(model_cache):
    bm = model_cache("one_link", "pinned")
    push = parse_push("constant:30@head,t=0.5")
    ctrl = make_controller("lqr", bm, push)
    ctrl.reset(1)
    k = solve_lqr(bm).gains
    q, qd = np.array([[0.01]]), np.array([[0.0]])
    before = ctrl.torques(0.49, q, qd)
    after = ctrl.torques(0.5, q, qd)
    assert before == pytest.approx(-(k @ [0.01, 0.0])[None])
    xd = desired_state(bm, push)
    assert xd[0] > 0  # leans into a +x push (against it): backward, a positive ankle angle
    assert after == pytest.approx(-(k @ (np.array([0.01, 0.0]) - xd))[None])


def test_equilibrium_target_holds_what_upright_cannot(model_cache):
    """37 N at the head is below tau_max / h = 38.05 N: holdable, but only by leaning into it."""
    bm = model_cache("one_link", "pinned")
    push = parse_push("constant:37@head")
    config = SimConfig(horizon_s=3.0, nthread=1)
    lean = simulate(bm, make_controller("lqr", bm, push), [push], config=config)
    upright = simulate(bm, make_controller("lqr_upright", bm, push), [push], config=config)
    assert not lean.failed[0]
    assert upright.failed[0] and upright.fail_reason[0] == "joint_limit:ankle"


def test_unknown_controller_lists_the_valid_ones(model_cache):
    assert {"lqr", "lqr_upright", "table", "online"} <= set(controller_names())
    with pytest.raises(MjBalanceError, match="unknown controller 'pid'; valid: lqr, lqr_upright"):
        make_controller("pid", model_cache("one_link"))


def test_switching_feedback_switches_each_case_at_its_own_time():
    """Two cases, one joint: tau = -K (x - x_d) with the first gains and state before each case's switch time, the
    second ones from it on (within 1e-9 s); None keeps the gains; the cost is measured from the state after."""
    k0, k1 = np.array([[10.0, 1.0]]), np.array([[20.0, 3.0]])
    x0, x1 = np.zeros(2), np.array([0.1, 0.0])
    ctl = SwitchingFeedback(k0, x0, [0.2, 0.5], [k1, k1], x1)
    ctl.reset(2)
    q, qd = np.array([[0.3], [0.3]]), np.array([[-1.0], [-1.0]])
    before, mid, after = (ctl.torques(t, q, qd) for t in (0.1, 0.2 - 1e-10, 0.5))
    assert np.array_equal(before[:, 0], [-(10 * 0.3 - 1.0)] * 2)
    assert mid[:, 0] == pytest.approx([-(20 * 0.2 - 3.0), -(10 * 0.3 - 1.0)], rel=1e-15)
    assert after[:, 0] == pytest.approx([-(20 * 0.2 - 3.0)] * 2, rel=1e-15)
    assert np.array_equal(ctl.cost_reference, [x1, x1])
    same_gains = SwitchingFeedback(k0, x0, 0.2, desired_after=x1)
    same_gains.reset(1)
    assert same_gains.torques(0.3, q[:1], qd[:1])[0, 0] == pytest.approx(-(10 * 0.2 - 1.0), rel=1e-15)
    never = SwitchingFeedback(k0, x0, np.inf, k1, x1)
    never.reset(1)
    assert np.array_equal(never.torques(1e9, q[:1], qd[:1]), before[:1])
