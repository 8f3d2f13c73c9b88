"""The expected-score decision rule (``control.decide``): its settings, and what it chooses in seeded two_link cases
(pinned foot, 0.1 degree encoders, seed 0): the zero-push entry at rest, the impulse entries for a clear impulse, the
constant entries for a clear constant push, and a step and a reversal followed."""

from __future__ import annotations

import json
from dataclasses import fields

import numpy as np
import pytest

from mjbalance.control.belief import PushHypothesis
from mjbalance.control.decide import SIZE_BRACKET_STD, DecisionConfig, FallThreshold, belief_change
from mjbalance.control.estimator import EstimatorConfig
from mjbalance.control.online import OnlineConfig, OnlineController
from mjbalance.control.table import cached_table
from mjbalance.core.models import load_model
from mjbalance.core.pushes import parse_any_push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError


def test_config_round_trips_through_json():
    c = DecisionConfig(fall_weight=500.0, switch_penalty=1.5, replan_period_s=0.1, horizon_s=1.5, hypotheses=4,
                       size_tests=1, late_entries=False, learn_s=0.0, candidates=2, replan_change=0.1)  # fmt: skip
    assert DecisionConfig.from_json(json.loads(json.dumps(c.to_json()))) == c
    assert DecisionConfig.from_json(json.loads(json.dumps(DecisionConfig().to_json()))) == DecisionConfig()
    with pytest.raises(MjBalanceError, match="unknown decision settings: hold_s"):
        DecisionConfig.from_json({**c.to_json(), "hold_s": 1.0})


def test_at_most_ten_settings():
    assert len(fields(DecisionConfig)) <= 10


@pytest.mark.parametrize(
    "bad, message",
    [({"fall_weight": -1.0}, "fall_weight"), ({"replan_period_s": 0.0}, "replan_period_s"),
     ({"size_tests": 0}, "size_tests"), ({"hypotheses": 0}, "hypotheses"), ({"learn_s": 5.0}, "learn_s"),
     ({"candidates": -1}, "candidates"), ({"replan_change": 1.5}, "replan_change")],
)  # fmt: skip
def test_bad_settings_are_refused(bad, message):
    with pytest.raises(MjBalanceError, match=message):
        DecisionConfig(**bad)
    with pytest.raises(MjBalanceError, match="online policy"):
        OnlineConfig(policy="oracle")


def _bisect(threshold: FallThreshold, falls_above: list[float]) -> None:
    """Run the bisection with candidate i falling exactly at sizes above ``falls_above[i]``."""
    while pairs := threshold.next_tests():
        sizes = np.array([threshold.size[i, j] for i, j in pairs])
        failed = np.array([s > falls_above[i] for (i, _), s in zip(pairs, sizes, strict=True)])
        threshold.record(pairs, failed, sizes)  # the "cost" is the size tested, to see which is kept


def test_fall_threshold_brackets_the_size_a_candidate_falls_from():
    from scipy.stats import norm

    h = PushHypothesis("constant", 1.0, "head", 5.0, 1.0, 1)
    tests = 5
    t = FallThreshold([h], 3, tests)
    _bisect(t, [7.3, 100.0, 0.0])  # falls from 7.3; never; always
    width = 2 * SIZE_BRACKET_STD * 1.0 / 2**tests
    assert t.lo[0, 0] <= 7.3 < t.hi[0, 0] and np.isclose(t.hi[0, 0] - t.lo[0, 0], width)
    p = t.fall_probability()[:, 0]
    truncation = norm.sf(0.0, loc=5.0, scale=1.0)  # the size is > 0
    assert norm.sf(t.hi[0, 0], 5.0, 1.0) / truncation <= p[0] <= norm.sf(t.lo[0, 0], 5.0, 1.0) / truncation
    assert abs(p[0] - norm.sf(7.3, 5.0, 1.0)) < 0.01  # the bracket is narrow where the density is small
    assert p[1] < norm.sf(5.0 + SIZE_BRACKET_STD - width, 5.0, 1.0) + 1e-12  # holds every size tested
    assert p[2] > 1 - norm.sf(5.0 - SIZE_BRACKET_STD + width, 5.0, 1.0) - 1e-12  # holds none
    cost = t.cost()[:, 0]
    assert cost[0] == 5.0 and cost[1] == 5.0 and cost[2] == 0.0  # held nearest the mean; none held


def test_fall_threshold_without_spread_is_the_mean_prediction():
    none = PushHypothesis("none", 1.0, None, 0.0, 0.0, 0)
    known = PushHypothesis("constant", 1.0, "head", 5.0, 0.0, 1)
    for hyp in (none, known):
        t = FallThreshold([hyp], 2, 4)
        _bisect(t, [1.0, 10.0])
        assert t.done == 1  # nothing to bisect
        assert list(t.fall_probability()[:, 0]) == ([0.0, 0.0] if hyp is none else [1.0, 0.0])
    t = FallThreshold([PushHypothesis("constant", 1.0, "head", 5.0, 1.0, 1)], 1, 1)
    _bisect(t, [4.0])
    assert t.done == 1 and t.fall_probability()[0, 0] == 1.0  # one test: a fall at the mean counts whole


def _run(push: str | None, horizon_s: float, seed: int = 0):
    bm = load_model("two_link", foot="pinned")
    ctl = OnlineController(bm, cached_table("two_link"), OnlineConfig(seed=seed, policy="score"),
                           EstimatorConfig(noise_deg=0.1))  # fmt: skip
    p = None if push is None else parse_any_push(push)
    r = simulate(bm, ctl, [p], config=SimConfig(horizon_s=horizon_s, nthread=1, record=False))
    assert ctl.rule is not None
    return r, ctl.rule.decisions[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rest_keeps_the_zero_push_entry(seed):
    r, decisions = _run(None, 0.5, seed)
    assert not r.failed[0]
    assert decisions and all(d.entry.kind == "none" for d in decisions)


def _belief(*hyps: PushHypothesis):
    from types import SimpleNamespace

    return SimpleNamespace(hypotheses=hyps)  # belief_change reads only the hypotheses


def test_belief_change_is_the_weight_that_moved():
    none = PushHypothesis("none", 0.9)
    push = PushHypothesis("constant", 0.1, "head", 30.0, 2.0, 1)
    same = _belief(none, push)
    assert belief_change(same, _belief(none, push)) == 0.0
    # 0.2 of the weight moved from no push to the push: total variation 0.2
    moved = _belief(PushHypothesis("none", 0.7), PushHypothesis("constant", 0.3, "head", 30.0, 2.0, 1))
    assert np.isclose(belief_change(same, moved), 0.2)
    # the push's size moved by more than its standard deviation: its weight (0.1) counts; within it, nothing
    assert np.isclose(belief_change(same, _belief(none, PushHypothesis("constant", 0.1, "head", 33.0, 2.0, 1))), 0.1)
    assert belief_change(same, _belief(none, PushHypothesis("constant", 0.1, "head", 31.0, 2.0, 1))) == 0.0
    # another site is another push: all of its weight moved
    assert np.isclose(belief_change(same, _belief(none, PushHypothesis("constant", 0.1, "hip", 30.0, 2.0, 1))), 0.1)
    # an impulse that is over says what no push says of the future: no change
    over = PushHypothesis("impulse", 0.1, "head", 5.0, 1.0, 1, onset_s=0.0, ended_s=0.1)
    assert belief_change(_belief(PushHypothesis("none", 1.0)), _belief(PushHypothesis("none", 0.9), over)) == 0.0


def test_a_belief_that_has_not_moved_is_not_planned_again():
    """The default plans only where the belief moved; ``replan_change=0`` plans on every tick of the clock, and the
    closed loop of this case is the same (the decisions skipped would have been the same)."""
    bm = load_model("two_link", foot="pinned")
    runs = {}
    for change in (0.0, DecisionConfig().replan_change):
        cfg = OnlineConfig(seed=0, policy="score", decision=DecisionConfig(replan_period_s=0.05, replan_change=change))
        ctl = OnlineController(bm, cached_table("two_link"), cfg, EstimatorConfig(noise_deg=0.1))
        r = simulate(bm, ctl, [None], config=SimConfig(horizon_s=0.5, nthread=1, record=False))
        assert ctl.rule is not None
        runs[change] = (r, ctl.rule.decisions[0])
    (r0, every), (r1, moved) = runs[0.0], runs[DecisionConfig().replan_change]
    assert len(every) == 10 and len(moved) < len(every)
    assert [d.entry.kind for d in every] == ["none"] * 10
    assert np.array_equal(r0.cost, r1.cost)


def test_a_clear_impulse_gets_impulse_entries():
    """14 N.s at the head, which the zero-push entry alone does not hold (simulated here without noise): the rule
    holds it, with impulse entries toward +x from 0.05 s until the impulse is seen to end (0.1 s and a period or
    two). After that the push is over, and any entry that holds the recovery may follow. (An 8 N.s impulse the
    zero-push entry holds at a lower cost, and the rule keeps it there.)"""
    bm = load_model("two_link", foot="pinned")
    zero = cached_table("two_link").lookup(bm, "impulse", 0.0, 1, site="head").gains
    fixed = LinearFeedback(gains=zero[None], desired_state=np.zeros((1, 4)))
    cfg = SimConfig(horizon_s=1.5, nthread=1, record=False)
    alone = simulate(bm, fixed, [parse_any_push("impulse:14@head")], config=cfg)
    assert alone.failed[0]
    r, decisions = _run("impulse:14@head", 0.5)
    assert not r.failed[0]
    during = [d.entry for d in decisions if 0.05 <= d.time_s <= 0.11]
    assert during and all(e.kind == "impulse" and e.direction == 1 and e.site == "head" for e in during)


def test_a_clear_constant_push_gets_constant_entries_at_its_force():
    r, decisions = _run("constant:-30@head", 0.6)
    assert not r.failed[0]
    after = [d.entry for d in decisions if d.time_s >= 0.3]
    assert after and all(e.kind in ("constant", "late") and e.direction == -1 for e in after)
    assert all(abs(e.size - 30.0) <= 3.0 for e in after)


def _follows(entries, direction: int, force_n: float | None) -> bool:
    """Some entries, each the zero-push entry or a constant (or late) entry toward ``direction`` (within 3 N of
    ``force_n`` where given): none leans into the push that was or into another size."""
    for e in entries:
        if e.kind == "none":
            continue
        if e.kind not in ("constant", "late") or e.direction != direction:
            return False
        if force_n is not None and abs(e.size - force_n) > 3.0:
            return False
    return bool(entries)


@pytest.mark.slow
def test_a_step_is_followed():
    r, decisions = _run("step:15>30@head,t=0.6", 1.8)
    assert not r.failed[0]
    assert _follows([d.entry for d in decisions if 0.4 <= d.time_s < 0.6], 1, 15.0)
    assert _follows([d.entry for d in decisions if d.time_s >= 1.1], 1, 30.0)


@pytest.mark.slow
def test_a_reversal_is_followed():
    r, decisions = _run("reverse:10@head,t=0.6", 1.8)
    assert not r.failed[0]
    assert _follows([d.entry for d in decisions if 0.4 <= d.time_s < 0.6], 1, None)
    assert _follows([d.entry for d in decisions if d.time_s >= 1.1], -1, None)


def test_paired_prediction_is_the_diagonal_of_the_full_one():
    from mjbalance.control.predict import Candidate, Hypothesis, predict
    from mjbalance.core.pushes import Push

    bm = load_model("two_link", foot="pinned")
    table = cached_table("two_link")
    a, b = (table.lookup(bm, "constant", f, 1, site="head") for f in (10.0, 30.0))
    cands = [Candidate(e.gains, e.desired_state) for e in (a, b)]
    rest = np.zeros(4)
    hyps = [Hypothesis(Push("constant", 30.0, 1, "head"), rest), Hypothesis(Push("impulse", 12.0, -1, "head"), rest)]
    full = predict(bm, cands, hyps, np.zeros(2), np.zeros(2), 0.5)
    paired = predict(bm, cands, hyps, np.zeros(2), np.zeros(2), 0.5, pairs=True)
    assert paired.cost.shape == (2, 1)
    assert np.allclose(paired.cost[:, 0], np.diag(full.cost))
    assert np.array_equal(paired.failed[:, 0], np.diag(full.failed))
    with pytest.raises(MjBalanceError, match="as many hypotheses as candidates"):
        predict(bm, cands, hyps[:1], np.zeros(2), np.zeros(2), 0.5, pairs=True)


def test_bench_times_each_control_step_per_policy():
    from mjbalance.bench.online import bench_control_step

    doc = bench_control_step("two_link", horizon_s=0.1)
    for name in ("rules", "score"):
        x = doc["policies"][name]
        assert x["steps"] == 10
        assert 0 < x["mean_ms"] <= x["max_ms"] and x["p99_ms"] <= x["max_ms"]
    assert doc["policies"]["score"]["decision"] == DecisionConfig().to_json()
    assert "decision" not in doc["policies"]["rules"]


def test_rest_noise_cost_is_the_cost_rate_solved_once_per_key(monkeypatch):
    """``noise.RestNoiseCost``: the closed-form rate of ``noise.cost_rate`` on the rest loop at the rounded force,
    each rate solved once per (gains, rounded force, site) and each loop once per (force, site); the controller's
    rules and its decision rule read the same one."""
    from mjbalance.control import noise
    from mjbalance.core.equilibrium import equilibrium_posture

    bm = load_model("two_link", foot="pinned")
    est = EstimatorConfig(noise_deg=0.1)
    rests: list[tuple[float, str]] = []

    def rest_state(force_n: float, site: str) -> np.ndarray:
        rests.append((force_n, site))
        return np.concatenate([equilibrium_posture(bm, force_n, site), np.zeros(2)])

    rates = []
    direct_rate = noise.cost_rate

    def counted_rate(*args, **kwargs) -> float:
        rates.append(args)
        return direct_rate(*args, **kwargs)

    monkeypatch.setattr(noise, "cost_rate", counted_rate)
    table = cached_table("two_link")
    g10, g30 = (table.lookup(bm, "constant", f, 1, site="head").gains for f in (10.0, 30.0))
    loop = noise.rest_loop(bm, rest_state(20.0, "head"), 20.0, "head", est)
    direct = direct_rate(loop, g30, loop.kalman_gain())
    rests.clear()
    memo = noise.RestNoiseCost(bm, est, rest_state)
    assert memo.rate(g30, 20.1, "head") == direct  # 20.1 N rounds to the 0.25 N step at 20 N
    assert memo.rate(g30.copy(), 19.9, "head") == direct
    assert (len(rates), rests) == (1, [(20.0, "head")])
    assert memo.rate(g10, 20.0, "head") != direct  # another gain set: solved on the same loop
    assert (len(rates), len(rests)) == (2, 1)
    memo.rate(g30, -20.0, "head")  # another force: another loop
    assert (len(rates), len(rests)) == (3, 2)

    ctl = OnlineController(bm, table, OnlineConfig(policy="score"), est)
    assert ctl.rule is not None and ctl.rule.view.noise_costs is ctl.noise_costs


def test_a_young_burst_is_predicted_to_deliver_the_rest_of_the_papers_impulse():
    """A burst seen 0.03 s ago at 150 N, which the belief sizes as the paper's impulse (150 N x 0.1 s): it began a
    period before it was seen, so the prediction applies 150 N for the 0.1 s less those 0.04 s, whatever the
    detector's integral since detection says. An older burst's rest is its size less the detector's integral."""
    from types import SimpleNamespace

    from mjbalance import constants as C

    bm = load_model("two_link", foot="pinned")
    rule = OnlineController(bm, cached_table("two_link"), OnlineConfig(seed=0, policy="score")).rule
    assert rule is not None
    force, seen = 150.0, 0.03
    h = PushHypothesis("impulse", 1.0, "head", force * C.IMPULSE_DURATION_S, 1.0, 1, onset_s=0.05)
    sites = (SimpleNamespace(site="head", force_n=force),)
    young = SimpleNamespace(time_s=0.05 + seen, sites=sites,
                            detector=SimpleNamespace(burst_start_s=0.05, burst_impulse_ns=2.0))  # fmt: skip
    push = rule._push_of(h, h.size, young).push
    assert push is not None and push.force_n == pytest.approx(force)
    assert push.duration_s == pytest.approx(C.IMPULSE_DURATION_S - seen - C.CONTROL_PERIOD_S)
    old = SimpleNamespace(time_s=0.25, sites=sites, detector=SimpleNamespace(burst_start_s=0.05, burst_impulse_ns=20.0))
    push = rule._push_of(PushHypothesis("impulse", 1.0, "head", 26.0, 1.0, 1, onset_s=0.05), 26.0, old).push
    assert push is not None and push.duration_s * push.force_n == pytest.approx(26.0 - 20.0)


def test_a_decision_is_planned_again_when_its_horizon_ends():
    """At rest, once the switch the first decision counted on (under the prior's small constant-push weight) is
    past, the zero-push entry answers for the whole horizon: that decision is due again when its prediction ends,
    and the rule plans then, though the belief has not moved."""
    r, decisions = _run(None, 2.3)
    assert not r.failed[0]
    horizon = DecisionConfig().horizon_s
    whole = [d for d in decisions if d.replan_by_s == pytest.approx(d.time_s + horizon)]
    assert whole, [(d.time_s, d.replan_by_s) for d in decisions]
    assert any(d.time_s == pytest.approx(whole[0].time_s + horizon) for d in decisions)
