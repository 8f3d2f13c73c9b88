"""The EKF push estimator: accuracy (within 5% in half a second), site choice, consistency (NEES), bad input."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from mjbalance import constants as C
from mjbalance.analysis.estimation import run_estimate, settle_time_s
from mjbalance.control.estimating import EstimatingController
from mjbalance.control.estimator import EstimatorConfig, PushEstimator
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push, knots_profile, parse_any_push, parse_push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError

HEAD_PUSH_N = 30.0
"""A constant head push, N (measured: every model keeps balance with the compensating controller)."""


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("model", C.MODEL_NAMES)
def test_constant_push_at_head_within_5pct_in_half_a_second(model, seed):
    bm = load_model(model)  # the real (contact) foot; the filter predicts with the pinned model
    out = run_estimate(bm, Push("constant", HEAD_PUSH_N, 1, "head"), EstimatorConfig(noise_deg=0.1),
                       seed=seed, horizon_s=1.5)  # fmt: skip
    assert out["balanced"]
    assert out["time_to_5pct_s"] is not None and out["time_to_5pct_s"] <= 0.5
    est = np.array(out["estimated_force_n"])
    t = np.array(out["time_s"])
    # bias: measured 2.8% on one_link (the real foot pitches ~2 mrad under the ankle torque; the filter has no foot)
    assert abs(est[t > 0.5].mean() - HEAD_PUSH_N) < 0.04 * HEAD_PUSH_N
    if model != "one_link":
        assert out["site_chosen"] == "head" and out["site_correct"]


@pytest.mark.parametrize(
    ("model", "site"), [("two_link", "chest"), ("two_link", "hip"), ("three_link", "chest"), ("four_link", "hip")]
)
def test_the_site_is_identified(model, site):
    bm = load_model(model)
    out = run_estimate(bm, Push("constant", 30.0, 1, site), seed=0, horizon_s=1.0)
    assert out["site_chosen"] == site
    assert out["final_site_probabilities"][site] > 0.99
    late = [s for s, t in zip(out["site"], out["time_s"], strict=True) if t >= 0.5]
    assert set(late) == {site}  # the right site from 0.5 s on


def test_one_link_estimates_only_the_moment():
    """A push at the chest and one at the head with the same moment F*h give the same estimate."""
    bm = load_model("one_link", foot="pinned")
    h_head, h_chest = bm.site_height_m("head"), bm.site_height_m("chest")
    at_head = run_estimate(bm, Push("constant", 20.0, 1, "head"), seed=0, horizon_s=1.0)
    at_chest = run_estimate(bm, Push("constant", 20.0 * h_head / h_chest, 1, "chest"), seed=0, horizon_s=1.0)
    assert not at_head["site_observable"] and "moment" in at_head["note"]
    a, b = np.array(at_head["moment_nm"]), np.array(at_chest["moment_nm"])
    assert np.allclose(a, b, atol=0.05 * 20.0 * h_head)
    assert a[-50:].mean() == pytest.approx(20.0 * h_head, rel=0.03)


def test_impulse_is_told_from_a_constant_push():
    bm = load_model("two_link")
    imp = run_estimate(bm, parse_push("impulse:8@head"), seed=0, horizon_s=1.0, controller="lqr")
    kinds = [e["kind"] for e in imp["events"]]
    assert kinds[0] == "impulse" and "constant" not in kinds  # (a small rebound may follow as a second impulse)
    # the burst's integral runs until the end is seen: measured 7.75 N.s for 8 N.s with the end test (0.04 s after
    # the end), 9.81 N.s with the jump test alone (0.18 s after it; test_the_end_test_sees_an_impulse_end_sooner)
    assert 0.85 * 8.0 <= imp["events"][0]["size"] <= 1.15 * 8.0
    const = run_estimate(bm, parse_push("constant:20@head"), seed=0, horizon_s=1.0)
    assert [e["kind"] for e in const["events"]] == ["constant"]
    assert const["phase"][-1] == "constant"


def _random_walk_pushes(n_cases: int, n_steps: int, walk: float, seed: int):
    rng = np.random.default_rng(seed)
    period = C.CONTROL_PERIOD_S
    pushes = []
    for _ in range(n_cases):
        f = 15.0 + np.cumsum(rng.normal(0.0, walk * np.sqrt(period), n_steps))
        knots = [(t, f[k]) for k in range(n_steps) for t in (k * period, (k + 1) * period)]
        pushes.append(knots_profile(knots, [(0.0, "head")]))
    return pushes


def _anees(encoder_noise_deg: float | None, n_steps: int = 300) -> tuple[np.ndarray, float, float]:
    """Average NEES over Monte-Carlo runs, per step, for a truth that follows the filter's own model:
    the pinned body, a random-walk push at the filter's site, encoder noise as assumed (or not)."""
    bm = load_model("two_link", foot="pinned")
    cfg = EstimatorConfig(angle_process_std_rad=1e-7, velocity_process_std_rad_s=1e-5, jump_probability=1e-12,
                          sites=("head",), initial_force_std_n=10.0)  # fmt: skip
    n_cases, dim = 8, 5
    pushes = _random_walk_pushes(n_cases, n_steps, cfg.force_walk_n_per_sqrt_s, seed=1)
    ctl = EstimatingController(bm, cfg, seed=3, encoder_noise_deg=encoder_noise_deg)
    ctl.record_covariance = True
    res = simulate(bm, ctl, pushes, config=SimConfig(horizon_s=n_steps * C.CONTROL_PERIOD_S, nthread=1))
    assert not res.failed.any()
    nees = np.zeros((n_cases, n_steps - 1))
    for c in range(n_cases):
        for k in range(1, n_steps):
            x, p = ctl.posteriors[c][k]
            truth = np.concatenate([res.q[c, k], res.qd[c, k], [res.push_force_n[c, k - 1]]])
            e = x - truth
            nees[c, k - 1] = e @ np.linalg.solve(p, e)
    lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], n_cases * dim) / n_cases
    return nees.mean(axis=0), lo, hi


def test_nees_is_consistent_on_a_long_run():
    anees, lo, hi = _anees(None)
    assert lo <= anees.mean() <= hi
    inside = (anees >= lo) & (anees <= hi)
    # measured 0.80 inside, none above: slightly conservative (velocity process noise the truth does not have)
    assert inside.mean() >= 0.7
    assert (anees > hi).mean() <= 0.05


def test_nees_catches_a_filter_that_trusts_its_encoders_too_much():
    anees, lo, hi = _anees(encoder_noise_deg=0.3, n_steps=100)  # the filter assumes 0.1 degree
    assert anees.mean() > 3 * hi


def _one_link_step(lags: tuple[int, ...] | None = None) -> EstimatingController:
    """one_link under a 15 -> 30 N step at the head at 1 s, the compensating controller, seed 0."""
    bm = load_model("one_link", foot="pinned")
    config = EstimatorConfig() if lags is None else EstimatorConfig(jump_replay_lags=lags)
    ctl = EstimatingController(bm, config, seed=0)
    simulate(bm, ctl, [parse_any_push("step:15>30@head,t=1")], config=SimConfig(horizon_s=1.6, nthread=1))
    return ctl


def test_replay_finds_when_the_push_changed():
    ctl = _one_link_step()
    replays = ctl.estimators[0].filters[0].replays
    after = [(p, lag) for p, lag in replays if p * C.CONTROL_PERIOD_S > 1.0]
    assert after, "the step was not detected"
    period, lag = after[0]
    detected_s, change_s = period * C.CONTROL_PERIOD_S, (period - lag) * C.CONTROL_PERIOD_S
    # measured: seen at 1.20 s, placed at 0.99 s (lag 21); without replay the variances are raised at 1.20 s
    assert detected_s - 1.0 >= 0.1
    assert abs(change_s - 1.0) <= 0.04


def test_replay_follows_a_step_sooner_than_raising_the_variances_at_the_jump():
    def follow_s(ctl):
        est = ctl.history[0]
        t = np.array([e.time_s for e in est])
        f = np.array([e.force_n for e in est])
        after = t > 1.0
        return settle_time_s(t[after], f[after], np.full(after.sum(), 30.0)) - 1.0

    with_replay, without = follow_s(_one_link_step()), follow_s(_one_link_step(lags=()))
    # measured: 0.25 s and 0.59 s
    assert with_replay <= 0.5 < without


def test_a_replay_that_fails_falls_back_to_raising_the_variances():
    """A filter far off (a wrong site's after a fall: measured, three_link's chest filter at 1466 N and 12 rad/s)
    must not raise inside the replay; with every lag failing, the variances are raised at the jump instead."""
    bm = load_model("two_link", foot="pinned")
    f = PushEstimator(bm).filters[0]
    tau = np.zeros(bm.n_joints)
    for _ in range(40):
        f.step(tau, np.zeros(bm.n_joints))
    for r in f._hist:
        r[1] = np.full_like(r[1], np.nan)  # every stored covariance unusable
    std_before = f.force_std_n
    ll = f.step(tau, np.full(bm.n_joints, 0.05))  # a 0.05 rad jump of every encoder: the jump test fires
    assert f.jumped and f.replays == []
    assert np.isfinite(ll) and np.all(np.isfinite(f.x))
    assert std_before < 5.0 <= f.force_std_n  # raised at the jump (then updated once), as without replay
    healthy = PushEstimator(bm).filters[0]  # the same jump with a usable history is replayed
    for _ in range(40):
        healthy.step(tau, np.zeros(bm.n_joints))
    healthy.step(tau, np.full(bm.n_joints, 0.05))
    assert healthy.replays


def test_a_filter_that_goes_singular_is_restarted():
    bm = load_model("two_link", foot="pinned")
    est = PushEstimator(bm)
    est.observe(0.0, np.zeros(bm.n_joints), None)
    est.filters[1].ekf.P[:] = np.nan  # one filter of the bank lost (measured: a wrong site's after a fall)
    e = est.observe(0.01, np.zeros(bm.n_joints), np.zeros(bm.n_joints))
    assert est.filters[1].restarts == 1 and np.all(np.isfinite(est.filters[1].ekf.P))
    assert e.site != est.filters[1].location and np.isfinite(e.force_n)


def test_settle_time():
    t = np.arange(5) * 0.1
    assert settle_time_s(t, np.array([0, 10, 19.5, 20, 20.5]), np.array([0, 20, 20, 20, 20.0])) == pytest.approx(0.2)
    assert settle_time_s(t, np.array([0, 20, 20, 20, 10.0]), np.full(5, 20.0)) is None


def _impulse_end(config: EstimatorConfig, seed: int) -> tuple[float, float, EstimatingController]:
    """two_link, 8 N.s at the head (0.1 s), upright LQR on the estimate: when the bank's force estimate falls below
    10% of its peak after the push, and the impulse the detector booked."""
    bm = load_model("two_link", foot="pinned")
    ctl = EstimatingController(bm, config, seed=seed, compensate=False)
    simulate(bm, ctl, [parse_push("impulse:8@head")], config=SimConfig(horizon_s=0.6, nthread=1))
    hist = ctl.history[0]
    t = np.array([e.time_s for e in hist])
    f = np.array([e.force_n for e in hist])
    peak = np.max(np.abs(f[t <= C.IMPULSE_DURATION_S]))
    ended = t[(t > C.IMPULSE_DURATION_S) & (np.abs(f) < 0.1 * peak)][0]
    size = ctl.estimators[0].detector.events[0]["size"]
    return float(ended), float(size), ctl


@pytest.mark.parametrize("seed", [0, 1])
def test_the_end_test_sees_an_impulse_end_sooner_than_the_jump_test(seed):
    """The end test (a push that stopped L periods ago, its force zero since) places the end where it was and sees
    it within a few periods; the jump test alone sees it later and the burst's integral over-counts the impulse."""
    ended, size, ctl = _impulse_end(EstimatorConfig(), seed)
    ended_jump, size_jump, _ = _impulse_end(EstimatorConfig(end_test_lags=()), seed)
    # measured (seeds 0, 1): 0.14 and 0.14 s, 7.75 and 8.16 N.s; without the end test 0.20 and 0.22 s, 9.81, 10.08
    assert ended - C.IMPULSE_DURATION_S <= 0.05 < ended_jump - C.IMPULSE_DURATION_S
    assert abs(size - 8.0) <= 0.1 * 8.0 < size_jump - 8.0
    head = ctl.estimators[0].filters[ctl.estimators[0].sites.index("head")]
    assert head.ends, "the head filter's end test never fired"
    period, lag = head.ends[0]
    assert lag in EstimatorConfig().end_test_lags
    assert abs((period - lag) * C.CONTROL_PERIOD_S - C.IMPULSE_DURATION_S) <= 2 * C.CONTROL_PERIOD_S + 1e-9


@pytest.mark.parametrize("seed", [0, 1])
def test_the_end_test_leaves_a_constant_push_on(seed):
    bm = load_model("two_link", foot="pinned")
    ctl = EstimatingController(bm, seed=seed)
    simulate(bm, ctl, [parse_push("constant:20@head")], config=SimConfig(horizon_s=1.0, nthread=1))
    est = ctl.estimators[0]
    assert not est.filters[est.sites.index("head")].ends
    assert [e["kind"] for e in est.detector.events] == ["constant"]


def test_bad_input():
    bm = load_model("two_link")
    with pytest.raises(MjBalanceError, match="noise_deg must be a finite number >= 0"):
        EstimatorConfig(noise_deg=-0.1)
    with pytest.raises(MjBalanceError, match="valid: head, chest, hip"):
        PushEstimator(bm, EstimatorConfig(sites=("head", "elbow")))
    with pytest.raises(MjBalanceError, match="valid: head, chest, hip"):
        run_estimate(bm, parse_push("constant:10@elbow"))
    with pytest.raises(MjBalanceError, match="jump_replay_lags must be whole numbers"):
        EstimatorConfig(jump_replay_lags=(6, 0))
    with pytest.raises(MjBalanceError, match="end_test_lags must be whole numbers"):
        EstimatorConfig(end_test_lags=(0, 1))
    for p in (0.0, 1.0):
        with pytest.raises(MjBalanceError, match="end_test_probability must be in"):
            EstimatorConfig(end_test_probability=p)
    with pytest.raises(MjBalanceError, match="end_force_std_n must be a finite number >= 0"):
        EstimatorConfig(end_force_std_n=-1.0)
    with pytest.raises(MjBalanceError, match="encoder noise"):
        EstimatingController(bm, encoder_noise_deg=-1.0)
    with pytest.raises(MjBalanceError, match="unknown estimate controller"):
        run_estimate(bm, parse_push("constant:10@head"), controller="magic")
