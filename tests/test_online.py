"""The online controller (estimator -> table -> torque): it balances where the oracle does, never reads the push,
holds impulse controllers, follows step changes, and refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest

import mjbalance.table as table_mod
from mjbalance.cli import main
from mjbalance.compare import step_following
from mjbalance.controllers import controller_names, make_controller
from mjbalance.errors import MjBalanceError, TableError
from mjbalance.models import load_model
from mjbalance.online import OnlineConfig, OnlineController
from mjbalance.pushes import Push, parse_any_push
from mjbalance.sim import SimConfig, simulate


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
    table = _shipped_table("one_link")
    p = Push("constant", 20.0, 1, "head")
    ctl = make_controller("online", one_link, p)
    simulate(one_link, ctl, [p], config=SimConfig(horizon_s=1.5, nthread=1))
    est = ctl.history[0][-1]
    assert est.phase == "constant" and est.size == pytest.approx(20.0, rel=0.05)
    gains, xd = ctl.choose(0, est)
    want = table.lookup(one_link, "constant", est.size, 1, site="head")
    assert np.allclose(xd, want.desired_state) and np.array_equal(gains, want.gains)
    # the paper's eq. (4) lean, which the table's desired state is held to
    assert xd[0] > 0


def test_impulse_controller_is_held_then_released():
    bm = load_model("two_link", foot="pinned")
    table = _shipped_table("two_link", ("impulse",))
    # 12 N.s: a 120 N burst, above 1.5 x the constant frontier, so taken as an impulse from its onset (at 8 N.s the
    # burst is resisted as a constant push with the 55 N entry, and the robot falls: see online.py)
    p = Push("impulse", 12.0, 1, "head")
    ctl = OnlineController(bm, table, OnlineConfig(hold_s=0.5))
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


@pytest.mark.parametrize("push", ["step:15>30@head,t=1", "step:30>15@head,t=1", "reverse:10@head,t=1"])
def test_step_changes_are_followed_within_half_a_second(push):
    bm = load_model("two_link", foot="pinned")
    _shipped_table("two_link")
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


def test_compare_refuses_a_bad_burst_cap_before_simulating(capsys):
    assert main(["compare", "--models", "one_link", "--burst-constant-cap", "2"]) == 2
    err = capsys.readouterr().err
    assert "burst_constant_cap must be in (0, 1.5]" in err and "Traceback" not in err


def test_limit_margin_keeps_the_knee_target_inside_its_range():
    """three_link's upright knee is 0.01 rad from its range; the online controller aims 0.04 rad inside it, and
    under encoder noise that keeps more small pushes balanced than the table's own x_d (seeded, the same draws)."""
    from mjbalance.estimate import EstimatorConfig

    bm = load_model("three_link", "pinned")
    knee = bm.joint_names.index("knee")
    lo = bm.joint_range_rad[knee, 0]
    pushes = [Push("constant", 3.0, 1, "head")] * 8
    counts = {}
    for margin in (0.0, 0.04):
        ctl = OnlineController(bm, None, OnlineConfig(seed=0, limit_margin_rad=margin), EstimatorConfig())
        res = simulate(bm, ctl, pushes, config=SimConfig(horizon_s=1.0, nthread=1))
        counts[margin] = int(res.balanced.sum())
        assert ctl._q_lo[knee] == pytest.approx(lo + margin)
    assert counts[0.04] > counts[0.0]
    with pytest.raises(MjBalanceError, match="limit_margin_rad"):
        OnlineConfig(limit_margin_rad=-0.01)
