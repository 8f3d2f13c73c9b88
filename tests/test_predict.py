"""The predicted choice among table controllers (``mjbalance.control.predict``): its rollouts are the closed loops they
stand for, its ranking is the documented one, and the online controller with it holds constant pushes that the
entry at the estimate loses."""

from __future__ import annotations

import numpy as np
import pytest

import mjbalance.control.table as table_mod
from mjbalance.control.online import OnlineConfig, OnlineController
from mjbalance.control.predict import Candidate, Hypothesis, Prediction, best_candidate, predict
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError


@pytest.fixture(scope="module")
def two_link():
    return load_model("two_link", foot="pinned")


def test_a_switching_prediction_is_the_two_closed_loops_one_after_the_other(two_link):
    """Candidate A until 0.3 s, then B: the same final state and cost as simulating A for 0.3 s and then B from
    the state A reached (an independent two-stage computation)."""
    bm = two_link
    n = bm.n_joints
    k_a = solve_lqr(bm).gains
    entry = table_mod.cached_table("two_link").lookup(bm, "constant", 30.0, 1, site="head")
    a = Candidate(k_a, np.zeros(2 * n))
    b = Candidate(entry.gains, entry.desired_state)
    push = Push("constant", 30.0, 1, "head")
    rest = np.concatenate([np.array([0.05, 0.1]), np.zeros(n)])
    q0, qd0 = np.array([0.01, -0.02]), np.array([0.1, -0.3])
    p = predict(bm, [a], [Hypothesis(push, rest, 0.3, b)], q0, qd0, horizon_s=1.0)

    cfg = SimConfig(horizon_s=0.3, nthread=1, record=True)
    first = simulate(bm, LinearFeedback(k_a[None], np.zeros((1, 2 * n))), [push], q0=q0, qd0=qd0,
                     cost_reference=rest, config=cfg)  # fmt: skip
    q1, qd1 = first.q[0, -1], first.qd[0, -1]
    second = simulate(bm, LinearFeedback(b.gains[None], b.desired_state[None]), [push], q0=q1, qd0=qd1,
                      cost_reference=rest, config=SimConfig(horizon_s=0.7, nthread=1))  # fmt: skip
    assert not p.failed[0, 0] and not first.failed[0] and not second.failed[0]
    # to 1e-6: the second stage restarts from the recorded joint state (measured: 1.7e-7; switching one control
    # period later changes the cost by more than that, checked below)
    assert p.cost[0, 0] == pytest.approx(first.cost[0] + second.cost[0], rel=1e-6)
    late = predict(bm, [a], [Hypothesis(push, rest, 0.31, b)], q0, qd0, horizon_s=1.0)
    assert abs(late.cost[0, 0] - p.cost[0, 0]) > 1e-5 * p.cost[0, 0]
    # without the switch the prediction is A's closed loop alone, a different cost
    alone = predict(bm, [a], [Hypothesis(push, rest)], q0, qd0, horizon_s=1.0)
    assert abs(alone.cost[0, 0] - p.cost[0, 0]) > 1e-3 * p.cost[0, 0]


def test_prediction_rows_are_candidates_and_columns_hypotheses(two_link):
    bm = two_link
    n = bm.n_joints
    k = solve_lqr(bm).gains
    weak = Candidate(0.05 * k, np.zeros(2 * n))  # too soft to hold anything: falls under either push
    strong = Candidate(k, np.zeros(2 * n))
    small = Hypothesis(Push("impulse", 2.0, 1, "head"), np.zeros(2 * n))
    none = Hypothesis(None, np.zeros(2 * n))
    p = predict(bm, [weak, strong], [small, none], np.zeros(n), np.zeros(n), horizon_s=2.0)
    assert p.failed.shape == (2, 2)
    assert p.failed[0, 0] and not p.failed[1, 0] and not p.failed[1, 1]
    assert 0 < p.fail_time_s[0, 0] < 2.0 and p.fail_time_s[1, 0] == 2.0
    assert best_candidate(p) == 1
    with pytest.raises(MjBalanceError, match="at least one candidate"):
        predict(bm, [], [small], np.zeros(n), np.zeros(n), horizon_s=1.0)


def test_best_candidate_ranking():
    """Most hypotheses kept; then the first ones kept; then the latest failures; then the least cost."""

    def pred(failed, fail_time, cost):
        return Prediction(np.array(failed), np.array(fail_time, float), np.array(cost, float))

    # both kept beats one kept, however cheap
    assert best_candidate(pred([[True, False], [False, False]], [[0.5, 2], [2, 2]], [[1, 1], [50, 50]])) == 1
    # one kept each: the one that keeps the first hypothesis (the push that stays), when asked to
    p = pred([[False, True], [True, False]], [[2, 1.5], [0.2, 2]], [[5, 5], [1, 1]])
    assert best_candidate(p, np.array([True, False])) == 0
    assert best_candidate(p, np.array([False, True])) == 1
    # otherwise the later failure
    assert best_candidate(p) == 0
    # all kept: the least cost; equal: the first
    assert best_candidate(pred([[False], [False], [False]], [[2], [2], [2]], [[3], [2], [2]])) == 1


def test_an_extra_cost_ranks_after_balance_and_an_infinite_one_after_every_finite_one():
    """``extra_cost`` (the noise's share at rest) is added to the cost; infinite (a loop not stable at rest) ranks
    after every finite one, but never before keeping balance."""

    def pred(failed, cost):
        failed = np.array(failed)
        return Prediction(failed, np.where(failed, 0.5, 2.0), np.array(cost, float))

    kept = pred([[False], [False], [False]], [[3], [2], [2]])
    assert best_candidate(kept, extra_cost=np.array([0.0, 1.5, 0.5])) == 2
    assert best_candidate(kept, extra_cost=np.array([0.5, 0.0, 0.0])) == 1
    assert best_candidate(kept, extra_cost=np.array([np.inf, np.inf, 100.0])) == 2
    assert best_candidate(kept, extra_cost=np.array([0.0, np.inf, np.inf])) == 0
    assert best_candidate(kept, extra_cost=np.full(3, np.inf)) == 1  # all unstable: the least cost again
    one_lost = pred([[True], [False], [False]], [[1], [2], [2]])
    assert best_candidate(one_lost, extra_cost=np.array([0.0, np.inf, np.inf])) == 1
    with pytest.raises(MjBalanceError, match="one value per candidate"):
        best_candidate(kept, extra_cost=np.zeros(2))


def test_the_candidate_in_use_stays_unless_another_keeps_balance_better():
    """``keep``: a lower cost alone does not replace the candidate in use; keeping more hypotheses does."""

    def pred(failed, cost):
        failed = np.array(failed)
        return Prediction(failed, np.where(failed, 0.5, 2.0), np.array(cost, float))

    all_kept = pred([[False, False], [False, False], [False, False]], [[9, 9], [1, 1], [5, 5]])
    assert best_candidate(all_kept) == 1
    assert best_candidate(all_kept, keep=2) == 2  # cheaper ones do not replace it
    one_lost = pred([[False, False], [False, False], [False, True]], [[9, 9], [1, 1], [5, 5]])
    assert best_candidate(one_lost, keep=2) == 1  # the one in use loses a hypothesis: the best replaces it


def test_online_config_refuses_a_bad_prediction_horizon():
    with pytest.raises(MjBalanceError, match="predict_horizon_s must be in"):
        OnlineConfig(predict_horizon_s=-1.0)


@pytest.mark.slow
def test_the_predicted_choice_holds_constant_pushes_the_entry_at_the_estimate_loses(two_link):
    """two_link, 40 N at the head (+x), 0.1 degree noise, two draws: the entry at the estimate falls (the hip, after
    about 1 s: started late, the table's gains run into a saturated-ankle state they do not leave); the predicted
    choice holds both, and so does the oracle."""
    bm = two_link
    push = Push("constant", 40.0, 1, "head")
    cfg = SimConfig(horizon_s=4.0, nthread=1, rest_window_s=0.5)
    oracle = simulate(bm, table_mod.table_controller(bm, push), [push], config=cfg)
    assert oracle.balanced[0]
    for horizon, expect in ((0.0, False), (OnlineConfig.predict_horizon_s, True)):
        for seed in (0, 1):
            ctl = OnlineController(bm, None, OnlineConfig(seed=seed, predict_horizon_s=horizon))
            r = simulate(bm, ctl, [push], config=cfg)
            assert bool(r.balanced[0]) is expect, (horizon, seed, r.fail_reason)
            assert (ctl.predictions[0] > 0) is (horizon > 0)


def test_a_controller_that_simulates_leaves_the_outer_run_unchanged(two_link):
    """The predicted choice simulates inside a running ``simulate`` with the same model; with as many cases as the
    outer batch it must get a batch of its own (the persistent one is stepping)."""
    bm = two_link
    n = bm.n_joints
    k = solve_lqr(bm).gains
    pushes = [Push("impulse", s, 1, "head") for s in (2.0, 4.0, 6.0)]
    cfg = SimConfig(horizon_s=0.5, nthread=1)

    class Nested(LinearFeedback):
        def torques(self, time_s, q, qd):
            simulate(bm, LinearFeedback(np.repeat(k[None], 3, 0), np.zeros((3, 2 * n))), [None] * 3, config=cfg)
            return super().torques(time_s, q, qd)

    plain = simulate(bm, LinearFeedback(np.repeat(k[None], 3, 0), np.zeros((3, 2 * n))), pushes, config=cfg)
    nested = simulate(bm, Nested(np.repeat(k[None], 3, 0), np.zeros((3, 2 * n))), pushes, config=cfg)
    assert np.array_equal(plain.q, nested.q) and np.array_equal(plain.cost, nested.cost)


def test_a_burst_is_not_acted_on_while_likely_sites_disagree_on_its_direction(two_link):
    """two_link, -33 N at the head, seed 0: 0.04-0.07 s after the onset the bank's likeliest filter (the hip's) is
    sure of +33 N while the head's filter is sure of -31 N. The controller must not lean into a +x push then (the
    detector may still call that blip a tiny impulse, whose entry is the no-push one's neighbour)."""
    looked_up = []

    class Recording(OnlineController):
        def _lookup(self, case, kind, size, direction, site):
            looked_up.append((round(self.estimators[case].latest.time_s, 2), kind, direction))
            return super()._lookup(case, kind, size, direction, site)

    ctl = Recording(two_link, None, OnlineConfig(seed=0, predict_horizon_s=0.0))
    simulate(two_link, ctl, [Push("constant", 33.0, -1, "head")], config=SimConfig(horizon_s=0.15, nthread=1))
    best = [(e.time_s, e.force_n, e.site) for e in ctl.history[0] if e.time_s <= 0.07]
    assert any(f > 0 and site == "hip" for _, f, site in best), "the case no longer shows the disagreement"
    constant = [(t, d) for t, kind, d in looked_up if kind == "constant"]
    assert constant and all(d == -1 for _, d in constant), constant
