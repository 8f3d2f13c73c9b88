"""Max push by batched bisection: held to the static bound tau_max / h, to the resolution, and to the table."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mjbalance.analysis.maxpush import max_push
from mjbalance.control.table import load_table
from mjbalance.core.recovery import balanced_sizes, bisect_max, lqr_gains_for


@pytest.mark.parametrize("site", ["head", "chest"])
def test_one_link_constant_lqr_reaches_the_static_bound(model_cache, site):
    # with the equilibrium as desired state the ankle saturates from the start: the static bound tau_max / h
    bm = model_cache("one_link", "pinned")
    bound = bm.torque_limit_nm[0] / bm.site_height_m(site)
    r = max_push(bm, "constant", site, 1, "lqr")  # 6 s to rest: a push 0.1% over the bound has fallen by then
    assert r.max == pytest.approx(bound, rel=0.02) and r.max <= bound * 1.001
    assert r.unit == "N" and r.smallest_failed > r.max


def test_bisection_brackets_to_the_resolution(model_cache):
    bm = model_cache("two_link", "pinned")
    gains_for = lqr_gains_for(bm)
    lo, hi, sims = bisect_max(bm, "impulse", "head", -1, gains_for, resolution=0.01, horizon_s=1.5)
    assert hi - lo <= 0.01 * lo
    ok = balanced_sizes(bm, "impulse", "head", -1, np.array([lo, hi]), gains_for, 1.5)
    assert ok.tolist() == [True, False]  # checked again by simulation
    assert sims >= 16


def test_upright_lqr_holds_less_than_equilibrium_lqr(model_cache):
    bm = model_cache("one_link", "pinned")
    up = max_push(bm, "constant", "head", 1, "lqr_upright", horizon_s=2.0)
    eq = max_push(bm, "constant", "head", 1, "lqr", horizon_s=2.0)
    assert up.max < 0.8 * eq.max


def test_shipped_table_one_link_pinned_constant_head_within_2_percent(model_cache):
    bm = model_cache("one_link", "pinned")
    r = max_push(bm, "constant", "head", 1, "table")
    assert r.max == pytest.approx(50.0 / 1.314, rel=0.02)
    t = load_table("one_link")
    assert r.max <= t.frontier("pinned", "constant", "head", 1)["largest_balanced"] + 1e-9


@pytest.mark.parametrize("direction", [1, -1])
def test_shipped_table_one_link_pinned_constant_chest_within_2_percent_below_the_bound(model_cache, direction):
    """A lower site: within 2% of tau_max / h at the chest, computed from the model, and not above it."""
    bm = model_cache("one_link", "pinned")
    bound = bm.torque_limit_nm[0] / bm.site_height_m("chest")
    r = max_push(bm, "constant", "chest", direction, "table")
    assert bound * 0.98 <= r.max <= bound


def test_shipped_table_not_worse_than_lqr(model_cache):
    bm = model_cache("one_link", "pinned")
    for d in (1, -1):
        assert max_push(bm, "impulse", "head", d, "table").max >= max_push(bm, "impulse", "head", d, "lqr").max


@pytest.mark.parametrize("model", ["three_link", "four_link"])
def test_shipped_tables_keep_pushes_to_the_left_that_the_papers_lqr_loses(model_cache, model):
    """The stiff-knee entries (tables README, step 13): 12 N.s and 40 N to the left at the head, pinned foot, hold
    for 6 s and come to rest with the table; the paper's LQR loses both (its -x maxima are 0.44-5.1)."""
    from mjbalance.core.recovery import table_gains_for

    bm = model_cache(model, "pinned")
    table = load_table(model)
    for kind, size in (("impulse", 12.0), ("constant", 40.0)):
        sizes = np.array([size])
        assert balanced_sizes(bm, kind, "head", -1, sizes, table_gains_for(bm, table, kind, "head", -1)).all()
        assert not balanced_sizes(bm, kind, "head", -1, sizes, lqr_gains_for(bm, kind, "head", -1)).any()


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "mjbalance", "maxpush", *args], capture_output=True, text=True,
                          timeout=120)  # fmt: skip


def test_cli_json_and_errors():
    r = _cli("--model", "one_link", "--foot", "pinned", "--kind", "impulse", "--direction", "-", "--horizon", "1.5",
             "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["unit"] == "N.s" and out["direction"] == -1 and out["max"] > 5
    r = _cli("--model", "one_link", "--kind", "impulse", "--site", "elbow")
    assert r.returncode == 2 and "unknown site" in r.stderr and r.stderr.count("\n") == 1
    r = _cli("--model", "one_link", "--kind", "sideways")
    assert r.returncode == 2 and "unknown push kind" in r.stderr


def test_max_push_reports_the_state_at_the_horizon():
    """The max-size case's distance from x_d and speed at the horizon, as an independent replay of it gives them
    (the leaning equilibrium of a constant push, so the desired state's angles are what is measured from)."""
    from mjbalance.analysis.maxpush import max_push
    from mjbalance.core.equilibrium import desired_state
    from mjbalance.core.lqr import solve_lqr
    from mjbalance.core.models import load_model
    from mjbalance.core.pushes import Push
    from mjbalance.core.sim import LinearFeedback, SimConfig, simulate

    bm = load_model("two_link", "pinned")
    r = max_push(bm, "constant", "head", 1, controller="lqr", resolution=0.05, horizon_s=1.5)
    push = Push("constant", r.max, 1, "head")
    xd = desired_state(bm, push)
    res = simulate(bm, LinearFeedback(solve_lqr(bm).gains, xd), [push],
                   config=SimConfig(horizon_s=1.5, nthread=1, record=True))  # fmt: skip
    assert res.balanced[0]
    assert r.final_deviation_rad == pytest.approx(np.abs(res.q[0, -1] - xd[:2]).max(), rel=1e-9)
    assert r.final_speed_rad_s == pytest.approx(np.abs(res.qd[0, -1]).max(), rel=1e-9)
    # x_d leans, so measuring from upright instead would give another number (the check above can tell them apart)
    assert abs(np.abs(res.q[0, -1]).max() - r.final_deviation_rad) > 1e-3


def test_shipped_three_link_keeps_the_evolution_entries_pushes_to_the_right(model_cache):
    """Above 16.05 N.s (where SLSQP and every LQR-family start had stalled) three_link's pinned head chain continues
    with entries from the differential-evolution start (tables README, step 14); 16.6 and 17.2 N.s hold for 6 s and
    come to rest with the table, and LQR loses both."""
    from mjbalance.core.recovery import table_gains_for

    bm = model_cache("three_link", "pinned")
    table = load_table("three_link")
    starts = {e["started_from"] for e in table.balanced_entries("pinned", "impulse", "head", 1) if e["size"] > 16.05}
    assert any(s.startswith("de:") for s in starts)
    sizes = np.array([16.6, 17.2])
    assert balanced_sizes(bm, "impulse", "head", 1, sizes, table_gains_for(bm, table, "impulse", "head", 1)).all()
    assert not balanced_sizes(bm, "impulse", "head", 1, sizes, lqr_gains_for(bm, "impulse", "head", 1)).any()


@pytest.mark.slow
def test_shipped_tables_impulse_max_does_not_fall_with_more_links(model_cache):
    """As Table 1 measures it: the table controller's max impulse at the head to the right (pinned
    foot, 1% grid) grows or stays equal from one_link to four_link."""
    maxima = [max_push(model_cache(m, "pinned"), "impulse", "head", 1, controller="table").max
              for m in ("one_link", "two_link", "three_link", "four_link")]  # fmt: skip
    assert maxima == sorted(maxima), maxima
