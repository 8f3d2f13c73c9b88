"""Recovery rates (``mjbalance.analysis.rates``) and the judged sizes they are measured at (``judged_sizes``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from mjbalance.analysis import judged_sizes as J
from mjbalance.analysis import rates as R
from mjbalance.cli import main
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError

ONE = R.RateRow("one_link", "impulse", 1)


# -- Wilson interval, seeds ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("k,n", [(0, 4), (3, 4), (4, 4), (197, 256), (16, 32), (1, 32)])
def test_wilson_bounds_solve_the_score_equation(k, n):
    """Each bound p solves |k/n - p| = z sqrt(p (1 - p) / n) (the score test's boundary), found here by root
    finding; where k is 0 or n the lower / upper bound is 0 / 1 exactly."""
    lo, hi = R.wilson_interval(k, n)
    z, phat = R.WILSON_Z, k / n

    def f(p):
        return (phat - p) ** 2 - z * z * p * (1 - p) / n

    want_lo = 0.0 if k == 0 else brentq(f, 1e-12, phat - 1e-12)
    want_hi = 1.0 if k == n else brentq(f, phat + 1e-12, 1 - 1e-12)
    assert lo == pytest.approx(want_lo, abs=1e-9) and hi == pytest.approx(want_hi, abs=1e-9)
    assert lo <= phat <= hi


def test_wilson_closed_forms_at_the_ends():
    z2 = R.WILSON_Z**2
    assert R.wilson_interval(0, 32)[1] == pytest.approx(z2 / (32 + z2))
    assert R.wilson_interval(32, 32)[0] == pytest.approx(32 / (32 + z2))
    with pytest.raises(MjBalanceError):
        R.wilson_interval(5, 4)


def test_seed_sets():
    assert R.seed_set(0, 100) == "development"
    assert R.seed_set(1000, 32) == "held_out"
    for base, n in [(90, 20), (500, 2), (99, 2)]:
        with pytest.raises(MjBalanceError, match="neither all development"):
            R.RateConfig(draws=n, seed_base=base)


def test_noise_seed_depends_on_seed_and_row_only():
    other = R.RateRow("one_link", "impulse", -1)
    assert R.noise_seed(1000, ONE) == R.noise_seed(1000, R.RateRow("one_link", "impulse", 1))
    assert len({R.noise_seed(1000, ONE), R.noise_seed(1001, ONE), R.noise_seed(1000, other)}) == 3


# -- a tiny measurement -------------------------------------------------------------------------------------------


class _Falls:
    """Full ankle torque toward +x at every step: the pushed robot falls (a controller that always falls)."""

    def __init__(self, bm):
        self.tau = bm.torque_limit_nm

    def reset(self, n_cases):
        self.n = n_cases

    def torques(self, time_s, q, qd):
        return np.broadcast_to(-np.asarray(self.tau, float), q.shape).copy()


def test_tiny_online_measurement_recovers_and_an_always_falling_controller_does_not(monkeypatch):
    """One row, 3 held-out draws of a 6 N.s head impulse on one_link (half the oracle's 13.1 N.s): today's online
    controller holds all three; the same measurement with a controller that always falls holds none."""
    out = R.measure_rates([ONE], R.RateConfig(draws=3), sizes={ONE.key: 6.0}, judged_path=None)
    (row,) = out["rows"]
    assert (row["draws"], row["recovered"], row["rate"]) == (3, 3, 1.0)
    assert (row["ci_low"], row["ci_high"]) == pytest.approx(R.wilson_interval(3, 3), abs=1e-4)
    assert row["seeds"] == [1000, 1001, 1002] and row["size"] == 6.0 and row["unit"] == "N.s"
    assert out["settings"]["seed_set"] == "held_out" and out["settings"]["noise_degs"] == [0.1]

    monkeypatch.setattr(R, "build_controller", lambda name, bm, push, noise_deg, seed: _Falls(bm))
    out = R.measure_rates([ONE], R.RateConfig(draws=3), sizes={ONE.key: 6.0}, judged_path=None)
    assert out["rows"][0]["recovered"] == 0 and out["rows"][0]["failed_seeds"] == [1000, 1001, 1002]


@pytest.mark.slow
def test_tiny_measurement_with_the_score_rule():
    """The same tiny measurement with the expected-score rule (``online-score``): it holds the three draws of the
    6 N.s impulse too, and its settings are recorded."""
    out = R.measure_rates([ONE], R.RateConfig(draws=3, controller="online-score"), sizes={ONE.key: 6.0},
                          judged_path=None)  # fmt: skip
    (row,) = out["rows"]
    assert (row["draws"], row["recovered"]) == (3, 3)
    assert out["settings"]["decision"]["replan_period_s"] > 0


def test_a_draw_is_reproducible_alone():
    """The second draw of a measurement, run by itself, gives the same outcome and the same closed loop."""
    out = R.measure_rates([ONE], R.RateConfig(draws=2), sizes={ONE.key: 12.0}, judged_path=None)
    alone = R.run_draw(ONE, 12.0, 1001, 0.1)
    assert alone["recovered"] == out["records"][1]["recovered"]
    assert alone["fail_reason"] == out["records"][1]["fail_reason"]


def test_resume_runs_only_the_missing_draws(tmp_path, monkeypatch):
    """A run given a file with 2 draws of 3 runs 1; a file measured at another size is refused."""
    path = tmp_path / "r.json"
    cfg = dict(controller="table", horizon_s=1.0)
    R.measure_rates([ONE], R.RateConfig(draws=2, **cfg), sizes={ONE.key: 5.0}, output=path, judged_path=None)
    assert len(json.loads(path.read_text())["records"]) == 2
    ran = []
    real = R._draw_task
    monkeypatch.setattr(R, "_draw_task", lambda *a: ran.append(a[2]) or real(*a))
    out = R.measure_rates([ONE], R.RateConfig(draws=3, **cfg), sizes={ONE.key: 5.0}, output=path, judged_path=None)
    assert ran == [1002] and out["rows"][0]["draws"] == 3 and out["rows"][0]["recovered"] == 3
    with pytest.raises(MjBalanceError, match="at size 5.0, not 6.0"):
        R.measure_rates([ONE], R.RateConfig(draws=3, **cfg), sizes={ONE.key: 6.0}, output=path, judged_path=None)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_parallel_backends_match_one_process(backend):
    if backend == "ray":
        pytest.importorskip("ray")
    rows = [ONE, R.RateRow("one_link", "constant", -1)]
    cfg = R.RateConfig(draws=2, controller="table", horizon_s=1.0)
    sizes = {ONE.key: 12.0, rows[1].key: 30.0}
    one = R.measure_rates(rows, cfg, sizes=sizes, judged_path=None)
    par = R.measure_rates(rows, cfg, sizes=sizes, workers=2, backend=backend, judged_path=None)
    strip = [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in one["records"]]
    assert strip == [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in par["records"]]


def test_cli_rates(capsys):
    code = main(["compare", "--rates", "--models", "one_link", "--kinds", "impulse", "--directions", "+1",
                 "--controller", "table", "--rate-draws", "2", "--rate-size", "5", "--workers", "1", "--horizon", "1",
                 "--no-progress", "--json"])  # fmt: skip
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rows"][0]["recovered"] == 2 and out["rows"][0]["size_chosen"] == "given"
    assert main(["compare", "--rates", "--seed-base", "90", "--rate-draws", "20", "--models", "one_link"]) == 2
    assert "neither all development" in capsys.readouterr().err


# -- judged sizes -------------------------------------------------------------------------------------------------


def test_shipped_judged_sizes_follow_their_rule():
    """Every row and noise level of the shipped file: size = min(0.9 oracle, detection-limited), the limit named
    is the smaller, and the file matches this MuJoCo and these tables (else ``load_judged_sizes`` refuses it)."""
    doc = J.load_judged_sizes()
    assert len(doc["rows"]) == 16
    for row in doc["rows"].values():
        assert set(row["by_noise"]) == {"0.1", "0.015"}
        for e in row["by_noise"].values():
            cap, det = e["oracle_cap"], e["detection_limited"]["max"]
            assert cap == pytest.approx(J.TARGET_RATIO * row["oracle_max"], abs=1e-5)
            assert e["size"] == pytest.approx(min(cap, det), abs=1e-4)
            assert e["limit"] == ("oracle" if cap <= det + 1e-5 else "detection")  # 6-digit rounding
            assert e["detection_limited"]["method"] == ("exact_brake" if row["model"] == "one_link"
                                                        else "late_reaction_site_confusion")  # fmt: skip
        # quieter encoders see a push sooner: the detection limit does not fall
        assert row["by_noise"]["0.015"]["detection_limited"]["max"] >= row["by_noise"]["0.1"]["detection_limited"][
            "max"] - 0.011 * row["oracle_max"]  # fmt: skip


def test_judged_sizes_refused_for_another_table(tmp_path):
    doc = json.loads(J.JUDGED_SIZES_PATH.read_text())
    doc["table_checksums"]["one_link"] = "0" * 64
    (tmp_path / "j.json").write_text(json.dumps(doc))
    with pytest.raises(MjBalanceError, match="other push tables of one_link"):
        J.load_judged_sizes(tmp_path / "j.json")
    doc["mujoco_version"] = "0.0.1"
    (tmp_path / "j.json").write_text(json.dumps(doc))
    with pytest.raises(MjBalanceError, match="MuJoCo 0.0.1"):
        J.load_judged_sizes(tmp_path / "j.json")


def test_multi_link_detection_time_is_the_latest_of_its_tests():
    """two_link, 12 N.s at the head: the time at which the plain test and the test against every other site have
    all seen the push is the latest of their own first instants (``detection.site_confusion_time_s`` and the plain
    matched filter over the same horizon, computed here one by one)."""
    from scipy.stats import norm

    from mjbalance.analysis.detection import encoder_signal, matched_filter_snr, site_confusion_time_s

    bm = load_model("two_link", foot="pinned")
    push = Push("impulse", 12.0, 1, "head")
    t = J.multi_link_detection_time_s(bm, push, 0.1)
    snr = matched_filter_snr(encoder_signal(bm, push, 0.3, to_failure=False), math.radians(0.1))
    need = norm.isf(J.FALSE_ALARM) + norm.ppf(J.DETECTION)
    plain = (np.flatnonzero(snr >= need)[0] + 1) * 0.01
    others = [site_confusion_time_s(bm, push, s, 0.1, J.FALSE_ALARM, J.DETECTION) for s in ("chest", "hip")]
    assert t == pytest.approx(max(plain, *others)) and math.isfinite(t)
    assert J.multi_link_detection_time_s(bm, push, 0.015) <= t


class _UnitGuard:
    def torques(self, q, qd, joint_range_rad):
        return np.ones_like(q)


def test_late_reaction_switches_once():
    """Before the switch the zero-push gains and the guard act, from it on the entry's, with the guard only where
    asked (case 0 switches at 0.05 s and keeps the guard, case 1 at 0.05 s without it, case 2 never)."""
    n = 2
    k0, k1 = np.ones((3, n, 2 * n)), 2 * np.ones((3, n, 2 * n))
    x0 = np.zeros((3, 2 * n))
    x1 = np.tile([0.25, 0.25, 0.0, 0.0], (3, 1))
    c = J.LateReaction(k0, x0, k1, x1, np.array([0.05, 0.05, math.inf]), _UnitGuard(), np.array([True, False, False]),
                       np.zeros((n, 2)))  # fmt: skip
    c.reset(3)
    q, qd = np.ones((3, n)), np.zeros((3, n))
    assert np.allclose(c.torques(0.04, q, qd), -2.0 + 1.0)  # -(1 + 1), plus the guard
    # after the switch: -2 (0.75 + 0.75) = -3, the guard where kept; never switched: -2 + 1
    assert np.allclose(c.torques(0.05, q, qd), [[-2.0, -2.0], [-3.0, -3.0], [-1.0, -1.0]])


def test_late_reaction_with_no_delay_holds_what_the_oracle_holds():
    """Switching at the onset to the table's entry for the push is the oracle (plus choices): three_link's 12 N.s
    to -x at the head, within the oracle's 13.2 N.s, is recovered; 19.8 N.s, 1.5 x the oracle's max and 1.44 x the
    best trajectory the optimizer found (13.75 N.s, ``limits_cache.json``), is not."""
    from mjbalance.control.table import cached_table

    bm = load_model("three_link", foot="pinned")
    ok = J.late_reaction_recovered(bm, cached_table("three_link"), "impulse", "head", -1, np.array([12.0, 19.8]),
                                   np.array([0.0, 0.0]))  # fmt: skip
    assert ok.tolist() == [True, False]


@pytest.mark.slow
def test_a_shipped_judged_row_is_reproduced(tmp_path):
    """one_link's +x head impulse at 0.1 degree, computed again and merged into a copy of the shipped file, leaves
    the file's rows as they were (the oracle's max and the exact-brake detection limit, to the digit)."""
    path = tmp_path / "j.json"
    path.write_text(J.JUDGED_SIZES_PATH.read_text())
    row = J.compute_judged_row("one_link", "impulse", 1, [0.1])
    J.write_judged_sizes([row], path, merge=True)
    assert J.load_judged_sizes(path)["rows"] == J.load_judged_sizes()["rows"]


def test_report_rates_measures_every_pinned_head_row(monkeypatch):
    """The report's section: both kinds and directions of every model asked, held-out draws at one noise."""
    seen = {}

    def fake(rows, config, **kw):
        seen.update(rows=rows, config=config, **kw)
        return {}

    monkeypatch.setattr(R, "measure_rates", fake)
    R.report_rates(["one_link", "four_link"], draws=2, noise_deg=0.015, workers=1)
    assert [r.key for r in seen["rows"]] == [
        f"{m}|pinned|head|{k}|{d}"
        for m in ("one_link", "four_link")
        for k in ("impulse", "constant")
        for d in ("+1", "-1")
    ]
    assert (seen["config"].draws, seen["config"].noise_degs, seen["config"].seed_base) == (2, (0.015,), 1000)
    assert seen["workers"] == 1 and seen["backend"] == "local"
