"""The controller registry: lqr aims at the paper's equilibrium once a constant push starts, lqr_upright never."""

import numpy as np
import pytest

from mjbalance.control.feedback import controller_names, make_controller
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
