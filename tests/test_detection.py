"""The detection limits held to closed forms: the unreacting lean (cosh), the braking deadline ln(tau / F h) / w,
the matched filter's detection and false-alarm rates by Monte Carlo, and the noise-free limit of the
detection-limited max."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
from scipy.stats import norm

from mjbalance import constants as C
from mjbalance.analysis import detection as D
from mjbalance.analysis.bounds import exact
from mjbalance.cli import main as cli_main
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError


@pytest.fixture(scope="module")
def one_pinned() -> BalanceModel:
    return load_model("one_link", "pinned")


def _pendulum(bm: BalanceModel) -> tuple[float, float, float, float]:
    """(I about the ankle, m g c, head height h, tau_max) from MuJoCo: the mass matrix and the gravity torque."""
    m, d = bm.model, mujoco.MjData(bm.model)
    mujoco.mj_resetDataKeyframe(m, d, m.key(C.STAND_KEY).id)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    d.qpos[0] = -1e-3
    mujoco.mj_forward(m, d)
    return float(full[0, 0]), float(d.qfrc_bias[0] / math.sin(1e-3)), bm.site_height_m("head"), bm.torque_limit_nm[0]


def test_unreacting_lean_is_the_cosh_closed_form(one_pinned: BalanceModel) -> None:
    inertia, mgc, h, _ = _pendulum(one_pinned)
    force = 20.0
    s = D.encoder_signal(one_pinned, Push("constant", force, 1, "head"), horizon_s=0.2)
    w = math.sqrt(mgc / inertia)
    t = C.CONTROL_PERIOD_S * np.arange(1, len(s) + 1)
    # MuJoCo's step updates the velocity before the position (semi-implicit Euler), which puts the angle half a
    # physics step ahead of the continuous lean: theta_n = b t_n (t_n + dt) / 2 for a constant acceleration b
    dt = one_pinned.model.opt.timestep
    closed = force * h / mgc * (np.cosh(w * (t + dt / 2)) - 1.0)
    assert s.shape == (20, 1)
    np.testing.assert_allclose(-s[:, 0], closed, rtol=1e-3, atol=force * h / inertia * dt**2 / 8 + 1e-9)


def test_a_failed_case_signal_stops_at_the_failure(one_pinned: BalanceModel) -> None:
    s = D.encoder_signal(one_pinned, Push("constant", 200.0, 1, "head"), horizon_s=3.0)
    assert len(s) < 300 and np.all(np.isfinite(s))
    assert abs(s[-1, 0]) <= abs(one_pinned.joint_range_rad[0, 0]) + 0.05


def test_matched_filter_rates_by_monte_carlo(one_pinned: BalanceModel) -> None:
    noise = math.radians(0.1)
    s = D.encoder_signal(one_pinned, Push("constant", 30.0, 1, "head"), horizon_s=0.06)[:, 0]
    snr = D.matched_filter_snr(s[:, None], noise)
    assert np.all(np.diff(snr) > 0)
    rng = np.random.default_rng(0)
    draws = 40000
    y0 = rng.normal(0.0, noise, (draws, len(s)))
    y1 = s + rng.normal(0.0, noise, (draws, len(s)))
    stat = lambda y: y @ s / (noise * np.linalg.norm(s))  # noqa: E731
    z = norm.isf(0.05)
    assert np.mean(stat(y0) >= z) == pytest.approx(0.05, abs=0.005)
    assert np.mean(stat(y1) >= z) == pytest.approx(norm.sf(z - snr[-1]), abs=0.008)
    with pytest.raises(MjBalanceError, match="> 0 rad"):
        D.matched_filter_snr(s[:, None], 0.0)


@pytest.mark.parametrize("force", [15.0, 30.0, 34.2, 37.0])
def test_braking_deadline_is_the_closed_form(one_pinned: BalanceModel, force: float) -> None:
    inertia, mgc, h, tau = _pendulum(one_pinned)
    closed = math.log(tau / (force * h)) / math.sqrt(mgc / inertia)
    assert D.braking_deadline_s(one_pinned, "constant", force) == pytest.approx(closed, rel=2e-3)


def test_late_brake_at_the_onset_is_the_exact_bound(one_pinned: BalanceModel) -> None:
    p = exact.pendulum_params(one_pinned, "head")
    for kind in ("constant", "impulse"):
        bound = exact.exact_one_link(one_pinned, kind, "head").bound
        assert exact.late_brake_recovered(p, kind, 0.999 * bound, 0.0)[0]
        assert not exact.late_brake_recovered(p, kind, 1.001 * bound, 0.0)[0]
    assert math.isnan(D.braking_deadline_s(one_pinned, "impulse", 1.01 * bound))
    early, late = (D.braking_deadline_s(one_pinned, "impulse", s) for s in (0.5 * bound, 0.9 * bound))
    assert early > late > 0
    with pytest.raises(MjBalanceError, match="brake start"):
        exact.late_brake_recovered(p, "constant", 10.0, -0.1)


def test_detection_limited_max_without_noise_is_one_sample_late(one_pinned: BalanceModel) -> None:
    # nearly noise-free: seen at the first sample (t = T), so braking starts at T: F h e^{w T} = tau_max
    inertia, mgc, h, tau = _pendulum(one_pinned)
    r = D.detection_limited_max(one_pinned, "constant", noise_deg=1e-6)
    assert r["detection_time_s"] == pytest.approx(C.CONTROL_PERIOD_S)
    closed = tau / h * math.exp(-math.sqrt(mgc / inertia) * C.CONTROL_PERIOD_S)
    assert r["max"] == pytest.approx(closed, rel=2e-3)
    assert r["exact_bound"] == pytest.approx(tau / h, rel=1e-9)


def test_detection_limited_max_at_the_papers_noise(one_pinned: BalanceModel) -> None:
    strict = D.detection_limited_max(one_pinned, "constant", noise_deg=0.1, false_alarm=0.01)
    loose = D.detection_limited_max(one_pinned, "constant", noise_deg=0.1, false_alarm=0.3)
    assert strict["max"] < loose["max"] < strict["exact_bound"]
    # the claim of the module docstring: at 0.1 degree, 90% of the bound is out of reach of a detector that
    # keeps its false alarms at 1% (or even 30%) per decision
    assert loose["ratio"] < 0.9
    d = strict["target"]
    alarm, snr = D.false_alarm_needed(one_pinned, Push("constant", d["size"], 1, "head"), 0.1, d["brake_by_s"])
    assert (alarm, snr) == (d["false_alarm_needed"], d["snr"])
    assert alarm == pytest.approx(norm.sf(snr), rel=1e-9) and alarm > 0.3
    # checked at its own detection time, the max is recovered and a little more is not
    p = exact.pendulum_params(one_pinned, "head")
    t = D.detection_time_s(one_pinned, Push("constant", strict["max"], 1, "head"), 0.1, 0.01)
    assert t == strict["detection_time_s"] and exact.late_brake_recovered(p, "constant", strict["max"], t)[0]
    more = 1.01 * strict["max"]
    t_more = D.detection_time_s(one_pinned, Push("constant", more, 1, "head"), 0.1, 0.01)
    assert not exact.late_brake_recovered(p, "constant", more, t_more)[0]


def test_noise_needed_is_where_the_false_alarm_meets_its_target(one_pinned: BalanceModel) -> None:
    """At the noise ``noise_deg_needed`` gives, an ideal detector must accept exactly the false alarm asked for
    (checked by ``false_alarm_needed``, which does not use the closed form), and braking at the detection time
    recovers the target push just below that noise and not just above it."""
    r = D.detection_limited_max(one_pinned, "constant", noise_deg=0.1, false_alarm=0.01)
    d = r["target"]
    push = Push("constant", d["size"], 1, "head")
    noise = d["noise_deg_needed"]
    assert noise == pytest.approx(D.noise_deg_needed(one_pinned, push, d["brake_by_s"], 0.01), rel=1e-12)
    assert 0 < noise < 0.1
    alarm, _ = D.false_alarm_needed(one_pinned, push, noise, d["brake_by_s"])
    assert alarm == pytest.approx(0.01, rel=1e-6)
    p = exact.pendulum_params(one_pinned, "head")
    for factor, recovered in ((0.98, True), (1.02, False)):
        t = D.detection_time_s(one_pinned, push, factor * noise, 0.01)
        assert exact.late_brake_recovered(p, "constant", d["size"], t)[0] is recovered


def test_mirror_direction_and_impulse(one_pinned: BalanceModel) -> None:
    plus = D.detection_limited_max(one_pinned, "impulse", direction=1)
    minus = D.detection_limited_max(one_pinned, "impulse", direction=-1)
    assert plus["max"] == pytest.approx(minus["max"], rel=1e-3)  # the pinned body is symmetric
    assert 0 < plus["ratio"] < 1 and plus["unit"] == "N.s"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"false_alarm": 0.0}, "false_alarm must be a probability"),
        ({"detection": 1.0}, "detection must be a probability"),
        ({"noise_deg": 0.0}, "encoder noise"),
        ({"kind": "ramp"}, "unknown push kind"),
    ],
)
def test_bad_input(one_pinned: BalanceModel, kwargs: dict, match: str) -> None:
    args = {"kind": "constant", **kwargs}
    with pytest.raises(MjBalanceError, match=match):
        D.detection_limited_max(one_pinned, **args)


def test_more_links_are_refused() -> None:
    with pytest.raises(MjBalanceError, match="one_link only"):
        D.braking_deadline_s(load_model("two_link", "pinned"), "constant", 30.0)


def test_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["detection", "--model", "one_link", "--kind", "constant", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kind"] == "constant" and out["max"] < out["exact_bound"]
    assert cli_main(["detection", "--model", "three_link", "--kind", "constant"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "one_link only" in err
    assert cli_main(["detection", "--model", "one_link", "--kind", "constant", "--false-alarm", "2"]) == 2
    assert "strictly between 0 and 1" in capsys.readouterr().err


def test_compare_gives_one_links_detection_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    """The comparison's one_link rows carry the detection-limited max for 90% of the oracle, two_link's do not (the
    oracle and online maxima are stubbed: only the extra columns are under test)."""
    import mjbalance.analysis.compare as compare_mod

    bm = load_model("one_link", "pinned")
    bound = exact.exact_one_link(bm, "constant", "head").bound
    monkeypatch.setattr(compare_mod, "max_push", lambda *a, **k: type("R", (), {"max": bound})())
    monkeypatch.setattr(compare_mod, "online_max_push", lambda *a, **k: {"max": 0.5 * bound, "smallest_failed": 1})
    cfg = compare_mod.CompareConfig(kinds=("constant",), directions=(1,), false_alarm=0.05)
    result = compare_mod.compare(["one_link", "two_link"], cfg)
    one, two = result["rows"]
    expect = D.detection_limited_max(bm, "constant", false_alarm=0.05, target=0.9 * bound)
    assert one["detection_limited"] == pytest.approx(expect["max"], abs=1e-6)
    assert one["detection_limited_ratio"] == pytest.approx(expect["max"] / bound, abs=1e-4)
    assert one["false_alarm_needed"] == pytest.approx(expect["target"]["false_alarm_needed"], abs=1e-4)
    assert one["noise_deg_needed"] == pytest.approx(expect["target"]["noise_deg_needed"], rel=1e-4)
    assert "detection_limited" not in two
    assert "det.lim" in compare_mod.format_table(result)
    with pytest.raises(MjBalanceError, match="false_alarm"):
        compare_mod.CompareConfig(false_alarm=1.0)


def test_site_confusion_is_the_least_squares_residual() -> None:
    """two_link: the site-confusion d' is the residual of the push's stacked samples after the best least-squares
    fit of the other site's (numpy's lstsq, not the cumulative sums of the module), over the noise; never more than
    the matched filter's d' (a projection only shortens), so the site is told no earlier than the push is seen."""
    bm = load_model("two_link", "pinned")
    push = Push("constant", 36.0, -1, "head")
    noise = math.radians(0.1)
    snr = D.site_confusion_snr(bm, push, "hip", noise)
    s = D.encoder_signal(bm, push, D.CONFUSION_HORIZON_S, to_failure=False)
    u = D.encoder_signal(bm, Push("constant", 36.0, -1, "hip"), D.CONFUSION_HORIZON_S, to_failure=False)
    for k in (2, 6, 12):
        a, b = u[:k].reshape(-1, 1), s[:k].reshape(-1)
        fit, *_ = np.linalg.lstsq(a, b, rcond=None)
        assert snr[k - 1] == pytest.approx(np.linalg.norm(b - a @ fit) / noise, rel=1e-6)
    seen = D.matched_filter_snr(s, noise)
    assert np.all(snr <= seen + 1e-9) and snr[-1] > 0
    t_seen = D.detection_time_s(bm, push, 0.1)
    t_told = D.site_confusion_time_s(bm, push, "hip", 0.1)
    assert t_seen <= t_told < 0.2


def test_one_links_sites_cannot_be_told_apart(one_pinned: BalanceModel) -> None:
    """One rigid link on a pin: a horizontal push's only effect is its moment about the ankle, so a push at the hip
    matches one at the head exactly (the issue: only F h is observable) and no test tells them apart."""
    push = Push("constant", 30.0, 1, "head")
    noise = math.radians(0.1)
    told = D.site_confusion_snr(one_pinned, push, "hip", noise)
    seen = D.matched_filter_snr(D.encoder_signal(one_pinned, push, D.CONFUSION_HORIZON_S, to_failure=False), noise)
    assert told.max() < 1e-4 * seen.max()
    assert D.site_confusion_time_s(one_pinned, push, "hip", 0.1) == math.inf


def test_cli_versus(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["detection", "--model", "two_link", "--kind", "constant", "--direction", "-", "--size", "36"]
    assert cli_main(args + ["--versus", "all", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["told_from_s"]) == {"chest", "hip"} and out["seen_s"] <= min(out["told_from_s"].values())
    for bad, match in ((["--versus", "head"], "must differ"), (["--versus", "knee"], "unknown site")):
        assert cli_main(args + bad) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and match in err
    assert cli_main(args[:-2] + ["--versus", "hip"]) == 2
    assert "--versus needs --size" in capsys.readouterr().err
