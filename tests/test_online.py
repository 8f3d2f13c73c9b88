"""The online controller (estimator -> table -> torque): it balances where the oracle does, never reads the push,
holds impulse controllers, follows step changes, and refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest

import mjbalance.control.table as table_mod
from mjbalance.analysis.compare import step_following
from mjbalance.cli import main
from mjbalance.control.feedback import LimitGuard
from mjbalance.control.online import OnlineConfig, OnlineController
from mjbalance.control.registry import controller_names, make_controller
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push, parse_any_push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError, TableError


def _shipped_table(model: str, kinds: tuple[str, ...] = ("impulse", "constant")):
    """The shipped pinned table of ``model``; it must hold balanced head entries of these kinds, both directions."""
    table = table_mod.cached_table(model)
    for kind in kinds:
        for direction in (1, -1):
            assert table.balanced_entries("pinned", kind, "head", direction), (
                f"the shipped {model} table has no pinned {kind} entries at the head ({direction:+d})"
            )
    return table


@pytest.fixture(scope="module")
def one_link():
    return load_model("one_link", foot="pinned")


def test_registered():
    assert "online" in controller_names()


@pytest.mark.parametrize("push", ["constant:25@head", "constant:-25@head", "impulse:8@head"])
def test_balances_where_the_oracle_does(one_link, push):
    _shipped_table("one_link")
    p = parse_any_push(push)
    oracle = simulate(one_link, make_controller("table", one_link, p), [p], config=SimConfig(horizon_s=3, nthread=1))
    online = simulate(one_link, make_controller("online", one_link, p), [p], config=SimConfig(horizon_s=3, nthread=1))
    assert oracle.balanced[0] and online.balanced[0]


def test_never_reads_the_push(one_link):
    _shipped_table("one_link")
    p = Push("constant", 20.0, 1, "head")
    told = make_controller("online", one_link, p, seed=5)
    untold = make_controller("online", one_link, None, seed=5)
    a = simulate(one_link, told, [p], config=SimConfig(horizon_s=1.0, nthread=1))
    b = simulate(one_link, untold, [p], config=SimConfig(horizon_s=1.0, nthread=1))
    assert np.array_equal(a.tau, b.tau)


def test_constant_push_follows_the_estimate(one_link):
    """Without the predicted choice the entry is the table's at the estimate; with it, one of the balanced
    entries from PREDICT_FLOOR x the estimate up, its desired state the rest target under (about) the estimate."""
    from mjbalance.control.online import PREDICT_FLOOR, RESELECT_FRACTION

    table = _shipped_table("one_link")
    p = Push("constant", 20.0, 1, "head")
    predicted = make_controller("online", one_link, p)
    simulate(one_link, predicted, [p], config=SimConfig(horizon_s=1.5, nthread=1))
    est = predicted.history[0][-1]
    gains, xd = predicted.choose(0, est)
    sizes = [e["size"] for e in table.balanced_entries("pinned", "constant", "head", 1)
             if np.array_equal(np.asarray(e["gains"]), gains)]  # fmt: skip
    assert predicted.predictions[0] > 0 and sizes and max(sizes) >= PREDICT_FLOOR * est.size
    # (the choice is kept while the estimate stays within RESELECT_FRACTION of the force it was predicted for)
    assert xd == pytest.approx(predicted.rest_target(gains, est.size, "head"), rel=RESELECT_FRACTION)

    ctl = make_controller("online", one_link, p, predict_horizon_s=0.0)
    simulate(one_link, ctl, [p], config=SimConfig(horizon_s=1.5, nthread=1))
    est = ctl.history[0][-1]
    assert est.phase == "constant" and est.size == pytest.approx(20.0, rel=0.05)
    gains, xd = ctl.choose(0, est)
    want = table.lookup(one_link, "constant", est.size, 1, site="head")
    assert np.array_equal(gains, want.gains)
    # the desired state is the rest target under the estimated force (rounded to REST_FORCE_STEP_N): for one link
    # the paper's eq. (4) lean, which the table's interpolated desired state follows too
    from mjbalance.control.noise import REST_FORCE_STEP_N
    from mjbalance.core.equilibrium import one_link_angle_rad

    force = round(est.size / REST_FORCE_STEP_N) * REST_FORCE_STEP_N
    g = -float(one_link.model.opt.gravity[2])
    lean = one_link_angle_rad(force, one_link.site_height_m("head"), one_link.body_mass_kg, one_link.com_height_m, g)
    assert xd[0] == pytest.approx(lean, rel=1e-9) and xd[0] > 0
    assert np.allclose(xd, want.desired_state, atol=1e-3)


def test_impulse_controller_is_held_then_released():
    bm = load_model("two_link", foot="pinned")
    table = _shipped_table("two_link", ("impulse",))
    # 12 N.s: a 120 N burst, above 1.5 x the constant frontier, so taken as an impulse from its onset (at 8 N.s the
    # burst is resisted as a constant push with the 55 N entry, and the robot falls: see online.py)
    p = Push("impulse", 12.0, 1, "head")
    ctl = OnlineController(bm, table, OnlineConfig(hold_s=0.5, predict_horizon_s=0.0))  # the entry at the size
    simulate(bm, ctl, [p], config=SimConfig(horizon_s=1.5, nthread=1))
    det = ctl.estimators[0].detector
    assert det.events and det.events[0]["kind"] == "impulse"
    t_end = det.events[0]["time_s"]
    size = det.events[0]["size"]
    held = [e for e in ctl.history[0] if t_end <= e.time_s <= t_end + 0.5 and e.phase == "impulse"]
    last = det.events[-1]["time_s"]  # a small rebound may be detected as a second impulse, restarting the hold
    after = [e for e in ctl.history[0] if e.time_s > last + 0.55 and e.phase in ("impulse", "none")]
    assert held and after
    assert held[0].size == pytest.approx(size)  # the detected impulse is what is held
    # a smaller rebound detected during the hold does not replace the held (largest) impulse
    largest = max(ev["size"] for ev in det.events if ev["kind"] == "impulse" and ev["time_s"] <= t_end + 0.5)
    want = table.lookup(bm, "impulse", largest, 1, site="head")
    g, xd = ctl.choose(0, held[-1])
    assert np.array_equal(g, want.gains) and not np.any(xd)
    g_after, _ = ctl.choose(0, after[-1])
    assert np.array_equal(g_after, ctl._none.gains)
    # with the predicted choice the held gains are one impulse entry of the chain, the same through the hold (13 N.s:
    # at 12 N.s the predicted entry is the entry at the detected size, and the rebound check below needs them apart)
    pred = OnlineController(bm, table, OnlineConfig(hold_s=0.5))
    simulate(bm, pred, [Push("impulse", 13.0, 1, "head")], config=SimConfig(horizon_s=1.5, nthread=1))
    held = [e for e in pred.history[0] if e.phase == "impulse"]
    chain = [np.asarray(e["gains"]) for e in table.balanced_entries("pinned", "impulse", "head", 1)]
    chosen = [pred.choose(0, e)[0] for e in held[:20]]
    assert held and pred.predictions[0] > 0
    assert any(np.array_equal(chosen[0], g) for g in chain)
    assert all(np.array_equal(c, chosen[0]) for c in chosen)
    # a smaller burst during the hold (the filter's rebound) keeps the predicted held gains, not the entry at the size
    import dataclasses

    at_size = table.lookup(bm, "impulse", pred._held[0][0], 1, site="head").gains
    rebound = dataclasses.replace(held[0], phase="burst", force_n=-5.0, force_std_n=0.5, size=0.2, direction=-1)
    assert not np.array_equal(chosen[0], at_size), "the case no longer tells the two apart"
    assert np.array_equal(pred.choose(0, rebound)[0], chosen[0])


def test_a_burst_taken_as_an_impulse_gets_a_predicted_impulse_entry(monkeypatch):
    """three_link, 10 N.s to the left: during the burst (about 100 N, above 1.5 x the constant frontier) the gains
    are an impulse entry of at least the projected impulse, chosen by prediction; with ``PREDICT_BURST_IMPULSE``
    off, the entry at the projected size, unpredicted."""
    import mjbalance.control.online as online_mod

    bm = load_model("three_link", foot="pinned")
    table = _shipped_table("three_link", ("impulse",))
    push = Push("impulse", 10.0, -1, "head")

    def burst_choices(enabled: bool):
        monkeypatch.setattr(online_mod, "PREDICT_BURST_IMPULSE", enabled)
        ctl = OnlineController(bm, table, OnlineConfig(hold_s=0.5))
        chosen = []
        original = ctl._burst_choice_for

        def spy(case, est, force, direction, projected):
            out = original(case, est, force, direction, projected)
            chosen.append((projected, out[0], ctl.predictions[case]))
            return out

        ctl._burst_choice_for = spy
        simulate(bm, ctl, [push], config=SimConfig(horizon_s=0.3, nthread=1))
        return chosen

    chain = table.balanced_entries("pinned", "impulse", "head", -1)
    on, off = burst_choices(True), burst_choices(False)
    assert on and off
    for projected, gains, _ in on:
        sizes = [e["size"] for e in chain if np.array_equal(np.asarray(e["gains"]), gains)]
        assert sizes and sizes[0] >= min(projected, chain[-1]["size"]) - 1e-9
    assert on[-1][2] > 0 and off[-1][2] == 0  # predicted with it, not without
    for projected, gains, _ in off:
        assert np.array_equal(gains, table.lookup(bm, "impulse", projected, -1, site="head").gains)


def test_late_entries_are_no_candidates_for_a_burst_above_the_constant_frontier():
    """three_link, +x at the head: a 6 N.s impulse (a burst of about 60 N, above the 56.5 N constant frontier) is
    predicted without late entries (``LATE_BURST_FRONTIER``); a 40 N constant push is predicted with them."""
    bm = load_model("three_link", foot="pinned")
    table = _shipped_table("three_link", ("constant",))
    assert table.late_entries("pinned", "head", 1)

    def late_asked(push: Push) -> list[float]:
        ctl = OnlineController(bm, table, OnlineConfig())
        asked = []
        original = ctl._late_gains

        def spy(direction, site, floor, ceiling=float("inf")):
            out = original(direction, site, floor, ceiling)
            asked.append((floor, len(out)))
            return out

        ctl._late_gains = spy
        simulate(bm, ctl, [push], config=SimConfig(horizon_s=0.25, nthread=1))
        bursts = [e for e in ctl.history[0] if e.phase == "burst"]
        return asked, bursts, ctl

    asked, bursts, ctl = late_asked(Push("impulse", 6.0, 1, "head"))
    frontier = ctl._constant_frontier("head", 1)
    assert bursts and max(abs(e.force_n) for e in bursts) > frontier
    assert all(floor <= 0.9 * frontier + 1e-9 for floor, _ in asked)  # only while the estimate was within it
    asked, bursts, _ = late_asked(Push("constant", 40.0, 1, "head"))
    assert any(n > 0 for _, n in asked)


STEPS = ("step:15>30@head,t=1", "step:30>15@head,t=1", "reverse:10@head,t=1", "step:-10>-20@head,t=1")
"""Step changes: size up, size down, direction, size up to the left (``compare.step_following``)."""


@pytest.mark.parametrize(
    "model, push",
    [(m, p) for m in ("one_link", "two_link") for p in STEPS]
    # three_link and four_link: the oracle itself falls at 30 -> 15 N and at the reversal (knee)
    + [(m, p) for m in ("three_link", "four_link") for p in (STEPS[0], STEPS[3])],
)
def test_step_changes_are_followed_within_half_a_second(model, push):
    """Measured (seed 0): one_link 0.25, 0.46, 0.50, 0.42 s; two_link 0.14-0.25 s; three_link, four_link 0.20 s."""
    bm = load_model(model, foot="pinned")
    _shipped_table(model)
    r = step_following(bm, parse_any_push(push), change_s=1.0, horizon_s=2.5)
    assert r["oracle_balanced"] and r["online_balanced"]
    assert r["follow_time_s"] is not None and r["follow_time_s"] <= 0.5


def test_bad_input(one_link):
    _shipped_table("one_link")
    with pytest.raises(TableError, match="is for one_link, not two_link"):
        OnlineController(load_model("two_link", foot="pinned"), table_mod.cached_table("one_link"))
    with pytest.raises(MjBalanceError, match="noise_deg must be a finite number >= 0"):
        make_controller("online", one_link, None, noise_deg=-0.1)
    with pytest.raises(MjBalanceError, match="hold_s"):
        OnlineConfig(hold_s=-1.0)


def test_simulate_command_runs_online(capsys):
    _shipped_table("one_link")
    rc = main(["simulate", "--model", "one_link", "--foot", "pinned", "--push", "constant:20@head",
               "--controller", "online", "--horizon", "1", "--json"])  # fmt: skip
    assert rc == 0
    assert '"controller": "online"' in capsys.readouterr().out


def test_burst_constant_cap_limits_the_constant_lookup_during_a_burst():
    """During a burst the constant entry is looked up for at most cap x the constant frontier; bad caps are refused."""
    bm = load_model("two_link", foot="pinned")
    seen = {}
    for cap in (1.0, 0.6):
        ctl = OnlineController(bm, None, OnlineConfig(burst_constant_cap=cap))
        frontier = ctl._constant_frontier("head", 1)
        looked = []
        original = ctl._lookup

        def spy(case, kind, size, direction, site, _orig=original, _looked=looked):
            _looked.append((kind, size))
            return _orig(case, kind, size, direction, site)

        ctl._lookup = spy
        simulate(bm, ctl, [Push("impulse", 8.0, 1, "head")], config=SimConfig(horizon_s=0.3, nthread=1))
        sizes = [s for k, s in looked if k == "constant"]
        assert sizes and max(sizes) <= cap * frontier + 1e-9
        seen[cap] = max(sizes)
    assert seen[0.6] < seen[1.0]  # the 80 N burst is looked up above 0.6 x the frontier without the cap
    for bad in (0.0, -1.0, 2.0, float("nan")):
        with pytest.raises(MjBalanceError, match="burst_constant_cap"):
            OnlineConfig(burst_constant_cap=bad)


@pytest.mark.parametrize(
    "flag, value, message",
    [
        ("--burst-constant-cap", "2", "burst_constant_cap must be in (0, 1.5]"),
        ("--predict-horizon", "-1", "predict_horizon_s must be in [0, 10] s"),
    ],
)
def test_compare_refuses_bad_online_settings_before_simulating(capsys, flag, value, message):
    assert main(["compare", "--models", "one_link", flag, value]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "flags, guard, horizon",
    [
        ([], True, OnlineConfig.predict_horizon_s),
        (["--no-limit-guard", "--predict-horizon", "0"], False, 0.0),
    ],
)
def test_compare_flags_reach_the_online_controller(monkeypatch, flags, guard, horizon):
    """``--no-limit-guard`` and ``--predict-horizon`` reach the OnlineConfig of every online run (the controller is
    captured, not simulated)."""
    import mjbalance.analysis.compare as compare_mod

    seen = []

    class Captured(OnlineController):
        def __init__(self, bm, table, config=None, estimator=None):
            seen.append(config)
            raise KeyboardInterrupt  # stop before simulating (the command reports the interruption)

    monkeypatch.setattr(compare_mod, "OnlineController", Captured)
    monkeypatch.setattr(compare_mod, "max_push", lambda *a, **k: type("R", (), {"max": 1.0})())
    assert main(["compare", "--models", "one_link", "--kinds", "impulse", "--directions", "+1", *flags]) != 0
    assert seen and seen[0].limit_guard == (LimitGuard() if guard else None)
    assert seen[0].predict_horizon_s == horizon


def test_rest_target_is_where_the_closed_loop_rests_inside_the_ranges():
    """three_link's upright knee is 0.01 rad from its range. The online controller replaces an upright x_d by the
    one whose closed loop rests at the least-effort posture 0.04 rad inside every range: checked against an
    independent root solve of -K_q (q - q_d) = static torques (``lqr.closed_loop_equilibrium``), and the posture has
    zero static ankle torque."""
    from mjbalance.core.equilibrium import static_torques
    from mjbalance.core.lqr import closed_loop_equilibrium

    for name in ("three_link", "four_link"):
        bm = load_model(name, "pinned")
        ctl = OnlineController(bm, None, OnlineConfig(seed=0, limit_margin_rad=0.04))
        q_rest = ctl.rest_posture
        lo, hi = bm.joint_range_rad[:, 0], bm.joint_range_rad[:, 1]
        assert np.all(q_rest >= lo + 0.04 - 1e-9) and np.all(q_rest <= hi - 0.04 + 1e-9)
        assert abs(static_torques(bm, q_rest, 0.0, "head")[0]) < 1e-6
        for gains in (ctl._none.gains, ctl.table.lookup(bm, "impulse", 8.0, 1, site="head").gains):
            xd = ctl.rest_target(gains)
            assert np.any(xd) and not np.any(xd[bm.n_joints :])
            q_eq = closed_loop_equilibrium(bm, gains, xd, Push("constant", 0.0, 1, "head"))
            np.testing.assert_allclose(q_eq, q_rest, atol=1e-7)
    # where upright is already inside the margin the table's x_d is kept
    bm = load_model("two_link", "pinned")
    ctl = OnlineController(bm, None, OnlineConfig(seed=0))
    assert not np.any(ctl.rest_target(ctl._none.gains))
    with pytest.raises(MjBalanceError, match="limit_margin_rad"):
        OnlineConfig(limit_margin_rad=-0.01)


def test_rest_target_follows_a_push_inside_the_dead_band():
    """A -3 N push at four_link's head is inside the estimator's 4 N dead band (no push detected). Under it the
    zero-push rest target lets the knee rest past its stop (-0.0102 rad against -0.01); the rest target for the
    estimated force rests it 0.04 rad inside (independent root solve, ``lqr.closed_loop_equilibrium``)."""
    from mjbalance.core.lqr import closed_loop_equilibrium

    bm = load_model("four_link", "pinned")
    ctl = OnlineController(bm, None, OnlineConfig(seed=0))
    knee = bm.joint_names.index("knee")
    lo = bm.joint_range_rad[knee, 0]
    push = Push("constant", 3.0, -1, "head")
    gains = ctl._none.gains
    q_blind = closed_loop_equilibrium(bm, gains, ctl.rest_target(gains), push)
    q_aware = closed_loop_equilibrium(bm, gains, ctl.rest_target(gains, -3.0, "head"), push)
    assert q_blind[knee] < lo
    assert q_aware[knee] == pytest.approx(lo + 0.04, abs=1e-6)


def test_multi_link_bursts_wait_for_three_sigma():
    """With two links and more the controller acts on a burst only at 3 standard deviations: at 0.5 sigma the
    prior's 60 N uncertainty turns encoder noise into leans that fell three_link at 1-2 N pushes within 0.5 s
    (seeded, the same draws). Measured without the joint-limit guard (``limit_guard=None``), the predicted choice
    and the rule that the bank's sites agree on the direction: with the guard 0.5 sigma holds all 16 as well."""
    from mjbalance.control.online import SIGNIFICANT_SIGMA, SIGNIFICANT_SIGMA_LINKS

    class Unguarded(OnlineController):
        def _sites_agree(self, case, direction):
            return True

    bm = load_model("three_link", "pinned")
    pushes = [Push("constant", 2.0, 1, "head")] * 16
    counts = {}
    for sigma in (SIGNIFICANT_SIGMA, SIGNIFICANT_SIGMA_LINKS):
        config = OnlineConfig(seed=0, limit_guard=None, predict_horizon_s=0.0)
        ctl = Unguarded(bm, None, config)
        assert ctl.significant_sigma == SIGNIFICANT_SIGMA_LINKS
        ctl.significant_sigma = sigma
        counts[sigma] = int(simulate(bm, ctl, pushes, config=SimConfig(horizon_s=1.0, nthread=1)).balanced.sum())
    assert counts[SIGNIFICANT_SIGMA_LINKS] == len(pushes) and counts[SIGNIFICANT_SIGMA] < len(pushes)
    assert OnlineController(load_model("one_link", "pinned"), None).significant_sigma == SIGNIFICANT_SIGMA


def test_limit_guard_is_a_one_sided_spring_damper_inside_its_band():
    """tau = k max(0, lo + band - p) - k max(0, p - hi + band), p = q + T qd: zero inside, linear in the intrusion."""

    guard = LimitGuard(stiffness_nm_per_rad=1000.0, lookahead_s=0.05, band_rad=0.005)
    ranges = np.array([[-0.52, 0.79], [-0.01, 1.87]])
    inside = guard.torques(np.array([0.0, 0.03]), np.array([0.5, 0.1]), ranges)
    np.testing.assert_array_equal(inside, [0.0, 0.0])
    # knee at -0.004 moving down at 0.2 rad/s: predicted -0.014, 0.009 past lo + band = -0.005
    tau = guard.torques(np.array([0.0, -0.004]), np.array([0.0, -0.2]), ranges)
    np.testing.assert_allclose(tau, [0.0, 1000.0 * 0.009], atol=1e-9)
    # the ankle at 0.785 rising at 0.6 rad/s: predicted 0.815, 0.03 past hi - band = 0.785, pushes back (negative)
    tau = guard.torques(np.array([0.785, 0.0]), np.array([0.6, 0.0]), ranges)
    np.testing.assert_allclose(tau, [-1000.0 * 0.03, 0.0], atol=1e-9)
    # upright is outside the default band
    np.testing.assert_array_equal(LimitGuard().torques(np.zeros(2), np.zeros(2), ranges), [0.0, 0.0])
    with pytest.raises(MjBalanceError, match="stiffness_nm_per_rad"):
        LimitGuard(stiffness_nm_per_rad=-1.0)
    with pytest.raises(MjBalanceError, match="limit_guard must be a feedback.LimitGuard or None"):
        OnlineConfig(limit_guard=1000.0)


def test_the_registry_builder_sets_every_online_config_field(one_link):

    assert make_controller("online", one_link).online == OnlineConfig()
    assert make_controller("online", one_link).online.limit_guard == LimitGuard()
    built = make_controller("online", one_link, limit_guard=None, late_entries=False, limit_margin_rad=0.02, seed=3,
                            horizon_s=2.0)  # fmt: skip
    assert built.online == OnlineConfig(limit_guard=None, late_entries=False, limit_margin_rad=0.02, seed=3)


@pytest.mark.slow
def test_limit_guard_keeps_four_link_small_impulses_off_the_knee_stop():
    """four_link, 2 N.s at the head, 0.1 degree encoders, 8 seeded draws, 6 s: without the guard the recovery
    overshoots the knee past its stop (-0.01 rad, 0.5-0.7 s) in most draws; with it every draw is recovered.
    Measured without the predicted choice (which alone keeps 7 of the 8 off the stop; with the guard 8)."""
    from mjbalance.core.recovery import verify_config

    bm = load_model("four_link", "pinned")
    pushes = [Push("impulse", 2.0, 1, "head")] * 8
    held, reasons = {}, {}
    for guarded in (True, False):
        config = OnlineConfig(seed=0, predict_horizon_s=0.0, limit_guard=LimitGuard() if guarded else None)
        r = simulate(bm, OnlineController(bm, None, config), pushes, config=verify_config(6.0))
        held[guarded], reasons[guarded] = int(r.balanced.sum()), set(r.fail_reason) - {""}
    assert held[True] == len(pushes), reasons[True]
    assert held[False] <= len(pushes) // 2 and reasons[False] == {"joint_limit:knee"}


def test_detector_does_not_end_a_burst_when_another_site_takes_over():
    """A burst ends when its estimate swings through zero, but not when the bank's likeliest filter changes to
    another site whose estimate has the other sign (two_link, -36 N at the head: the hip's filter read +40 N for
    three periods): that period is neither an end nor part of the burst's impulse. Without sites, the old rule."""
    from mjbalance.control.detector import PushDetector

    dt = 0.01
    stream = [(-40.0, "head")] * 4 + [(40.0, "hip")] * 3 + [(-40.0, "head")] * 3
    for with_sites in (True, False):
        det = PushDetector(onset_force_n=4.0, onset_sigma=3.0, impulse_max_s=0.3)
        phases, impulses = [], []
        for k, (f, s) in enumerate(stream):
            phases.append(det.update(k * dt, f, 1.0, dt, s if with_sites else None))
            impulses.append(det.last_impulse_ns)
        if with_sites:
            assert phases == ["burst"] * len(stream)
            assert det.burst_impulse_ns == pytest.approx(-40.0 * dt * 7)
        else:  # the other sign ends the burst of four periods
            assert phases[:5] == ["burst"] * 4 + ["impulse"] and impulses[4] == pytest.approx(-40.0 * dt * 4)


def _burst_estimate(bm, time_s: float, force_n: float, std_n: float, site: str = "head"):
    from mjbalance.control.estimator import PushEstimate

    n = bm.n_joints
    return PushEstimate(time_s=time_s, force_n=force_n, force_std_n=std_n, moment_nm=force_n * 1.3, site=site,
                        site_observable=True, site_probabilities={site: 1.0}, phase="burst", kind="impulse",
                        size=abs(force_n) * 0.05, direction=1 if force_n > 0 else -1, q=np.zeros(n),
                        qd=np.zeros(n))  # fmt: skip


def _with_burst(belief, start_s: float):
    """``belief`` with its detector in a burst that began at ``start_s``."""
    import dataclasses

    return dataclasses.replace(
        belief, detector=dataclasses.replace(belief.detector, phase="burst", burst_start_s=start_s)
    )


def test_a_long_burst_is_looked_up_as_the_constant_push_it_is():
    """During the first 0.16 s of a burst the constant lookup is capped (it may be an impulse); later a 0.1 s impulse
    would have been seen to end, so the burst gets the uncapped constant entry at the estimate."""
    from mjbalance.control.online import BURST_CONSTANT_CAP, BURST_NOT_IMPULSE_S

    bm = load_model("two_link", "pinned")
    ctl = OnlineController(bm, None, OnlineConfig(seed=0, predict_horizon_s=0.0))
    frontier = ctl._constant_frontier("head", -1)
    force = 0.9 * frontier
    assert force > BURST_CONSTANT_CAP * frontier
    for t, expected in ((0.1, BURST_CONSTANT_CAP * frontier), (BURST_NOT_IMPULSE_S + 0.03, force)):
        ctl.reset(1)  # the controller reads the burst's start from the case's belief
        ctl.beliefs[0] = _with_burst(ctl.beliefs[0], 0.0)
        gains, xd = ctl.choose(0, _burst_estimate(bm, t, -force, 1.0))
        want = ctl._lookup(0, "constant", expected, -1, "head")
        assert gains is want[0] and np.array_equal(xd, want[1])


def test_compare_draws_count_a_size_only_if_every_draw_recovers(monkeypatch, capsys):
    """``CompareConfig.draws``: every size runs that many encoder-noise draws in one batch, and counts as recovered
    only if all of them are (the simulator is stubbed: only the bookkeeping is under test)."""
    import mjbalance.analysis.compare as compare_mod
    from mjbalance.analysis.compare import CompareConfig, online_balanced

    seen = {}

    def fake_simulate(bm, ctl, pushes, config=None):
        seen["sizes"] = [p.size for p in pushes]
        # draw 0 recovers every size, draw 1 all but the second
        ok = np.array([True, True, True, True, False, True])
        return type("R", (), {"balanced": ok})()

    monkeypatch.setattr(compare_mod, "simulate", fake_simulate)
    bm = load_model("one_link", "pinned")
    out = online_balanced(bm, "impulse", "head", 1, [1.0, 2.0, 3.0], None, CompareConfig(draws=2))
    assert seen["sizes"] == [1.0, 2.0, 3.0, 1.0, 2.0, 3.0]
    assert out.tolist() == [True, False, True]
    for bad in (0, -1, 1.5, True):
        with pytest.raises(MjBalanceError, match="draws must be a whole number"):
            CompareConfig(draws=bad)
    assert main(["compare", "--models", "one_link", "--draws", "0"]) == 2
    err = capsys.readouterr().err
    assert "draws must be a whole number >= 1" in err and len(err.strip().splitlines()) == 1


def test_compare_target_draws_count_the_recovered_draws_at_90_percent(monkeypatch, capsys):
    """``CompareConfig.target_draws``: each row runs that many draws of the push at 90% of the oracle's max in one
    batch and counts the recovered ones (the simulator and the max pushes are stubbed: only the bookkeeping is under
    test)."""
    import mjbalance.analysis.compare as compare_mod
    from mjbalance.analysis.compare import CompareConfig

    batches = []

    def fake_simulate(bm, ctl, pushes, config=None):
        batches.append([(p.kind, p.size, p.direction) for p in pushes])
        return type("R", (), {"balanced": np.arange(len(pushes)) % 3 != 1})()

    monkeypatch.setattr(compare_mod, "simulate", fake_simulate)
    monkeypatch.setattr(compare_mod, "max_push", lambda *a, **k: type("R", (), {"max": 10.0})())
    monkeypatch.setattr(compare_mod, "online_max_push", lambda *a, **k: {"max": 9.5, "smallest_failed": 9.6})
    cfg = CompareConfig(kinds=("impulse",), directions=(-1,), target_draws=5)
    result = compare_mod.compare(["one_link"], cfg)
    row = result["rows"][0]
    assert batches == [[("impulse", pytest.approx(9.0), -1)] * 5]
    assert (row["target_size"], row["target_held"], row["target_draws"]) == (pytest.approx(9.0), 3, 5)
    assert "at 90%: 3/5" in compare_mod.format_table(result)
    assert "target_held" not in compare_mod.compare(["one_link"], CompareConfig(kinds=("impulse",)))["rows"][0]
    for bad in (-1, 1.5, True):
        with pytest.raises(MjBalanceError, match="target_draws must be a whole number"):
            CompareConfig(target_draws=bad)
    assert main(["compare", "--models", "one_link", "--target-draws", "-2"]) == 2
    err = capsys.readouterr().err
    assert "target_draws must be a whole number >= 0" in err and len(err.strip().splitlines()) == 1


def test_predicted_candidates_spread_evenly_in_size_not_by_order():
    """four_link's +x head impulse chain is dense near its frontier (the evolution's entries, 16.7-18.4 N.s); the
    predicted choice's candidates are the entries nearest evenly spaced sizes over the chain, from its smallest to
    its largest entry, so no stretch of the chain goes without one (by order, 5 of the 8 candidates among its 23
    entries were at 16.7 N.s and above, none between 5.53 and 13.6 N.s)."""
    from mjbalance.control.online import PREDICT_CANDIDATES
    from mjbalance.control.table import load_table

    bm = load_model("four_link", foot="pinned")
    table = load_table("four_link")
    ctl = OnlineController(bm, table, OnlineConfig())
    entries = table.balanced_entries("pinned", "impulse", "head", 1)
    sizes = np.array([e["size"] for e in entries])
    chosen = [
        next(e["size"] for e in entries if np.array_equal(np.asarray(e["gains"], float), g))
        for g in ctl._candidate_gains("impulse", 1, "head")
    ]
    assert len(chosen) <= PREDICT_CANDIDATES and chosen[0] == sizes[0] and chosen[-1] == sizes[-1]
    step = (sizes[-1] - sizes[0]) / (PREDICT_CANDIDATES - 1)
    assert np.diff(chosen).max() <= step + np.diff(sizes).max()


def test_an_impulse_hypothesis_dates_the_burst_from_before_it_was_first_seen():
    """``_impulse_ending``: the push began after the last period that saw none (``BURST_ONSET_LEAD_S`` before the
    detected start), or with a blip that began at most ``BLIP_MERGE_S`` before the burst; ``policy`` records when the
    estimator last left ``none`` (checked against the estimates it saw)."""
    import types

    import mjbalance.control.online as online_mod

    bm = load_model("two_link", foot="pinned")
    ctl = OnlineController(bm, _shipped_table("two_link", ("impulse",)), OnlineConfig(hold_s=0.5))
    ctl.reset(1)
    ctl.beliefs[0] = _with_burst(ctl.beliefs[0], 0.05)
    est = types.SimpleNamespace(time_s=0.08, site="head")
    period = online_mod.BURST_ONSET_LEAD_S
    for onset, start in ((0.05, 0.05), (0.02, 0.02), (0.05 - online_mod.BLIP_MERGE_S - 0.01, 0.05), (None, 0.05)):
        ctl._onset[0] = onset
        push, remaining = ctl._impulse_ending(0, est, 150.0, 1)
        assert remaining == pytest.approx(start - period + 0.1 - 0.08)
        assert push.size == pytest.approx(150.0 * remaining) and push.duration_s == pytest.approx(remaining)

    simulate(bm, ctl, [Push("impulse", 8.0, 1, "head")], config=SimConfig(horizon_s=0.3, nthread=1))
    first_seen = next(e.time_s for e in ctl.history[0] if e.phase != "none")
    assert ctl._onset[0] == pytest.approx(first_seen)
