"""The estimator's belief (``control.belief``): its weights are probabilities, it follows a known push, no push
dominates at rest, it round-trips through JSON, and the online controller reads nothing of the estimator but it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.stats

from mjbalance.constants import IMPULSE_DURATION_S
from mjbalance.control.belief import (
    DetectorState,
    KindPrior,
    PushBelief,
    PushHypothesis,
    SiteEstimate,
    build_hypotheses,
    impulse_probability,
    push_probability,
    uniform_likelihood,
)
from mjbalance.control.estimating import EstimatingController
from mjbalance.control.estimator import EstimatorConfig
from mjbalance.control.online import OnlineConfig, OnlineController
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError

IMPULSE = Push("impulse", 8.0, 1, "head")
CONSTANT = Push("constant", 30.0, -1, "head")


@pytest.fixture(scope="module")
def two_link():
    return load_model("two_link", foot="pinned")


@pytest.fixture(scope="module")
def seeded(two_link):
    """two_link pinned, seed 0, 0.1 degree: no push, an 8 N.s impulse (+x) and a 30 N constant push (-x) at the head,
    the estimator in the loop of LQR on its estimate (no compensation), every step's belief kept."""
    ctl = EstimatingController(two_link, EstimatorConfig(), seed=0, compensate=False)
    ctl.record_beliefs = True
    res = simulate(two_link, ctl, [None, IMPULSE, CONSTANT], config=SimConfig(horizon_s=1.0, nthread=1))
    assert res.balanced.all()
    return ctl


def test_push_probability_is_the_savage_dickey_posterior():
    """P(force | N(f, s^2)) with prior N(0, s0^2) and prior probability pi: pi / (pi + (1 - pi) B), B the ratio of
    the posterior to the prior density at zero (computed here from scipy's normal densities)."""
    for f, s, s0, pi in ((0.0, 1.0, 60.0, 0.5), (3.0, 1.0, 60.0, 0.5), (-40.0, 2.0, 60.0, 0.3), (1.0, 5.0, 10.0, 0.9)):
        b = scipy.stats.norm.pdf(0.0, f, s) / scipy.stats.norm.pdf(0.0, 0.0, s0)
        assert push_probability(f, s, s0, pi) == pytest.approx(pi / (pi + (1 - pi) * b), rel=1e-12)
    # the Occam factor: with s0 = 60 s a force is believed only beyond sqrt(2 ln 60) = 2.86 standard deviations
    edge = math.sqrt(2 * math.log(60.0))
    assert push_probability(0.99 * edge, 1.0, 60.0, 0.5) < 0.5 < push_probability(1.01 * edge, 1.0, 60.0, 0.5)
    assert push_probability(1e3, 1.0, 60.0, 0.5) == 1.0 and push_probability(0.0, 1e-3, 60.0, 0.5) < 1e-4


def test_the_default_push_prior_believes_a_force_where_the_jump_test_would():
    """``push_prior_probability`` 0.03 with the 60 N prior scale: a force estimated to 1 N is as likely as not at
    the two-sided 1e-4 tail of a normal (the jump test's ``jump_probability``), 3.89 standard deviations."""
    cfg = EstimatorConfig()
    z = scipy.stats.norm.isf(cfg.jump_probability / 2)
    p = push_probability(z, 1.0, cfg.initial_force_std_n, cfg.push_prior_probability)
    assert p == pytest.approx(0.5, abs=0.02)


def test_impulse_probability_is_bayes_rule_on_the_burst_duration():
    """Even prior odds; an impulse lasts a time uniform within d, a constant push for ever: P(impulse | still on at
    a) = (1 - a/d) / (2 - a/d)."""
    d = 0.3
    assert impulse_probability(0.0, d) == pytest.approx(0.5)
    assert impulse_probability(0.15, d) == pytest.approx(0.5 / 1.5)
    assert impulse_probability(d, d) == 0.0 and impulse_probability(2 * d, d) == 0.0
    ages = np.linspace(0, d, 7)
    assert np.all(np.diff([impulse_probability(a, d) for a in ages]) < 0)


def test_uniform_likelihood_is_the_uniform_prior_convolved_with_the_estimate():
    """The density of an estimate N(f, s^2) of a force uniform in [-F, F], against scipy's quadrature of the same
    integral; symmetric in f, and 1 / (2F) inside for a point estimate."""
    import scipy.integrate

    for f, s, lim in ((0.0, 5.0, 60.0), (40.0, 3.0, 60.0), (-58.0, 4.0, 60.0), (90.0, 10.0, 60.0), (150.0, 5.0, 180.0)):
        density = scipy.stats.norm(loc=f, scale=s).pdf  # of the estimate f, as a function of the true force
        quad, _ = scipy.integrate.quad(lambda x, d=density, w=lim: d(x) / (2 * w), -lim, lim, points=[f])
        assert uniform_likelihood(f, s, lim) == pytest.approx(quad, rel=1e-9, abs=1e-15)
        assert uniform_likelihood(-f, s, lim) == uniform_likelihood(f, s, lim)
    assert uniform_likelihood(30.0, 0.0, 60.0) == 1 / 120 and uniform_likelihood(61.0, 0.0, 60.0) == 0.0


def test_the_kind_prior_tells_an_impulse_from_a_constant_push_by_its_force():
    """Impulses up to 180 N (18 N.s over 0.1 s), constant pushes up to 60 N: a 150 N force is an impulse (a constant
    push that large is not in the prior), a 40 N one three times as likely a constant push (densities 1/360 and
    1/120), so at the burst's start P(impulse) = (1/3) / (1/3 + 1) = 1/4 instead of the duration model's 1/2."""
    prior = KindPrior(impulse_force_max_n={"head": 180.0}, constant_force_max_n={"head": 60.0})
    assert prior.likelihood_ratio("head", 40.0, 0.0) == pytest.approx(1 / 3)
    assert impulse_probability(0.0, 0.3, prior.likelihood_ratio("head", 40.0, 0.0)) == pytest.approx(0.25)
    assert prior.likelihood_ratio("head", 150.0, 5.0) > 1e20
    assert impulse_probability(0.1, 0.3, math.inf) == 1.0 and impulse_probability(0.3, 0.3, math.inf) == 0.0
    assert prior.likelihood_ratio("hip", 40.0, 1.0) == 1.0  # no prior at that site: the duration model alone
    with pytest.raises(MjBalanceError, match="kind prior"):
        KindPrior(impulse_force_max_n={"head": 0.0}, constant_force_max_n={})

    def burst(force_n: float, age_s: float) -> dict[str, PushHypothesis]:
        site = SiteEstimate("head", 1.0, force_n, 2.0, 1.0)  # a push acting, for certain
        det = DetectorState("burst", 0.0, 0.5 * force_n * age_s, 0.0, -math.inf, 0.1, 0.1, 4.0, "head")
        hyps = build_hypotheses((site,), det, "head", age_s, 0.3, 0.98, 0.002, prior)
        return {h.kind: h for h in hyps}

    big = burst(150.0, 0.03)
    assert big["impulse"].weight == pytest.approx(1.0) and "constant" not in big
    # the paper's impulse at that force (150 N x 0.1 s), not the integral so far plus a remainder
    assert big["impulse"].size == pytest.approx(15.0) and big["impulse"].size_std == pytest.approx(0.2)
    moderate = burst(40.0, 0.0)
    assert moderate["impulse"].weight == pytest.approx(0.25) and moderate["constant"].weight == pytest.approx(0.75)
    late = burst(150.0, 0.2)  # longer than the paper's impulse: delivered so far plus the expected remainder
    assert late["impulse"].size == pytest.approx(0.5 * 150.0 * 0.2 + 150.0 * 0.05)


def test_the_online_controllers_kind_prior_is_its_tables_largest_pushes(two_link):
    """two_link's table: at the head, the largest balanced impulse over 0.1 s and the largest balanced constant push
    (either direction), read from the entries here; the online controller's estimators carry that prior."""
    from mjbalance.control.table import cached_table

    table = cached_table("two_link")
    prior = table.kind_prior(two_link)
    entries = [e for e in table.entries if e["foot"] == "pinned" and e["site"] == "head" and e.get("all_balanced")]
    largest = {k: max(e["size"] for e in entries if e["kind"] == k) for k in ("impulse", "constant")}
    assert prior.impulse_force_max_n["head"] == pytest.approx(largest["impulse"] / IMPULSE_DURATION_S)
    assert prior.constant_force_max_n["head"] == pytest.approx(largest["constant"])
    ctl = OnlineController(two_link, table, OnlineConfig(), EstimatorConfig())
    ctl.reset(2)
    assert all(e.kind_prior == prior for e in ctl.estimators)


def test_weights_are_probabilities_at_every_step(seeded):
    for c in range(3):
        assert len(seeded.belief_history[c]) == len(seeded.history[c]) > 90
        for b in seeded.belief_history[c]:
            w = b.weights
            assert np.all(w >= 0) and w.sum() == pytest.approx(1.0, abs=1e-12)
            assert sum(s.probability for s in b.sites) == pytest.approx(1.0, abs=1e-12)
            assert sum(1 for h in b.hypotheses if h.kind == "none") == 1
            # the belief's state is the point estimate's, its covariance symmetric and positive definite
            assert np.array_equal(b.q, b.estimate.q) and np.array_equal(b.qd, b.estimate.qd)
            assert np.allclose(b.covariance, b.covariance.T) and np.all(np.linalg.eigvalsh(b.covariance) > 0)


def test_no_push_dominates_at_rest(seeded):
    """No push: once the prior's 60 N force uncertainty has been measured down (0.15 s), the no-push hypothesis is
    the most probable at every step (measured: its weight 0.93-0.995)."""
    late = [b for b in seeded.belief_history[0] if b.time_s >= 0.15]
    assert late and all(b.most_probable().kind == "none" for b in late)
    assert np.mean([b.kind_probabilities()["none"] for b in late]) > 0.95


def test_a_clear_impulse_is_the_most_probable_hypothesis_once_its_end_is_seen(seeded):
    """8 N.s at the head: from the period the detector sees it end, for 0.25 s, the most probable hypothesis is an
    impulse at the head, +x, of 8 N.s within 10 % (measured: 8.45), with an onset within 0.05 s of the true one
    (0 s)."""
    beliefs = seeded.belief_history[1]
    end = next(b.time_s for b in beliefs if b.detector.phase == "impulse")
    window = [b for b in beliefs if end <= b.time_s <= end + 0.25]
    assert 0.1 <= end <= 0.2 and window
    for b in window:
        h = b.most_probable()
        assert (h.kind, h.site, h.direction) == ("impulse", "head", 1), (b.time_s, h)
        assert h.size == pytest.approx(IMPULSE.size, rel=0.10) and h.weight > 0.5
        assert h.onset_s is not None and 0.0 <= h.onset_s <= 0.05 and h.ended_s == end
        assert 0 < h.size_std < 0.5 * h.size


def test_a_clear_constant_push_is_the_most_probable_hypothesis_once_declared(seeded):
    """30 N at the head, -x: once the detector calls the burst constant (after ``impulse_max_s``), the most probable
    hypothesis is that constant push with weight about 1, its force within 3 % (measured: 29.6-30.2 N)."""
    beliefs = seeded.belief_history[2]
    declared = [b for b in beliefs if b.detector.phase == "constant"]
    assert declared and declared[0].time_s <= 0.4
    for b in declared:
        h = b.most_probable()
        assert (h.kind, h.site, h.direction) == ("constant", "head", -1), (b.time_s, h)
        assert h.size == pytest.approx(CONSTANT.size, rel=0.03) and h.weight > 0.99
    # during the burst before it, the kind is open: both kinds weighed, the impulse less as the burst lasts
    burst = [b for b in beliefs if b.detector.phase == "burst" and b.time_s >= 0.1]
    p_impulse = [b.kind_probabilities()["impulse"] for b in burst]
    assert burst and 0 < p_impulse[0] < 0.5 and np.all(np.diff(p_impulse) <= 1e-12) and p_impulse[-1] < 0.05


def test_one_link_names_its_assumed_site():
    bm = load_model("one_link", foot="pinned")
    ctl = EstimatingController(bm, EstimatorConfig(), seed=1, compensate=False)
    ctl.record_beliefs = True
    simulate(bm, ctl, [Push("constant", 20.0, 1, "head")], config=SimConfig(horizon_s=0.6, nthread=1))
    b = ctl.belief_history[0][-1]
    h = b.most_probable()
    assert not b.site_observable and [s.site for s in b.sites] == ["head"]
    assert (h.kind, h.site, h.direction) == ("constant", "head", 1) and h.size == pytest.approx(20.0, rel=0.05)


def test_belief_round_trips_through_json(seeded):
    for b in (seeded.belief_history[1][-1], seeded.belief_history[1][20], seeded.belief_history[2][10]):
        doc = json.loads(json.dumps(b.to_json()))
        back = PushBelief.from_json(doc)
        assert back.hypotheses == b.hypotheses and back.sites == b.sites and back.detector == b.detector
        for name in ("q", "qd", "covariance"):
            assert np.array_equal(getattr(back, name), getattr(b, name))
        assert back.time_s == b.time_s and back.site_observable == b.site_observable
        e, f = back.estimate, b.estimate
        assert np.array_equal(e.q, f.q) and e.summary() == f.summary() and e.time_s == f.time_s
    prior = EstimatingController(load_model("one_link", "pinned"))
    prior.reset(1)
    assert PushBelief.from_json(json.loads(json.dumps(prior.beliefs[0].to_json()))).detector.last_impulse_end_s == (
        -math.inf
    )


def test_bad_hypotheses_and_weights_are_refused(seeded):
    import dataclasses

    with pytest.raises(MjBalanceError):
        PushHypothesis("push", 0.5)
    with pytest.raises(MjBalanceError):
        PushHypothesis("impulse", 0.5, site="head", size=1.0, direction=0)
    with pytest.raises(MjBalanceError):
        PushHypothesis("none", -0.1)
    b = seeded.belief_history[0][-1]
    with pytest.raises(MjBalanceError, match="sum to 1"):
        dataclasses.replace(b, hypotheses=b.hypotheses + (PushHypothesis("none", 0.5),))


class _BeliefOnly:
    """An estimator seen through ``observe`` and ``belief`` alone: any other attribute is refused."""

    def __init__(self, inner):
        self._inner = inner

    def observe(self, *args):
        return self._inner.observe(*args)

    def belief(self):
        return self._inner.belief()

    def __getattr__(self, name):
        raise AssertionError(f"the online controller read the estimator's {name!r}")


def test_the_online_controller_reads_only_the_belief(two_link):
    """The controller with its estimators behind ``_BeliefOnly`` runs (burst, detected impulse, predicted choices)
    and commands the same torques as the plain one."""

    class Sealed(OnlineController):
        def reset(self, n_cases):
            super().reset(n_cases)
            self.estimators = [_BeliefOnly(e) for e in self.estimators]

    push = [Push("impulse", 12.0, 1, "head")]
    cfg = SimConfig(horizon_s=0.3, nthread=1)
    plain = OnlineController(two_link, None, OnlineConfig(seed=0))
    sealed = Sealed(two_link, None, OnlineConfig(seed=0))
    a, b = simulate(two_link, plain, push, config=cfg), simulate(two_link, sealed, push, config=cfg)
    assert {e.phase for e in plain.history[0]} >= {"burst", "impulse"} and plain.predictions[0] > 0
    assert np.array_equal(a.tau, b.tau)
