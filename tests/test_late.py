"""Late entries (``mjbalance.synthesis.late``): the cases, the search's simulation against an independent one, the table
section, the chain's resume, the online controller's use of them, bad input and the shipped entries' claim."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from mjbalance.control import table as table_mod
from mjbalance.control.feedback import LimitGuard
from mjbalance.control.online import OnlineConfig, OnlineController
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.recovery import verify_config
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis import late
from mjbalance.synthesis.late import LateConfig, late_cases


@pytest.fixture(scope="module")
def two_link():
    return load_model("two_link", foot="pinned")


def _table_copy(tmp_path, model: str):
    path = tmp_path / f"{model}.json"
    shutil.copy(table_mod.default_path(model), path)
    return path


def test_cases_hold_the_zero_push_entry_until_each_delay(two_link):
    t = table_mod.cached_table("two_link")
    cfg = LateConfig(start_delays_s=(0.0, 0.05))
    c = late_cases(two_link, t, 30.0, 1, "head", cfg)
    assert c.push == Push("constant", 30.0, 1, "head")
    assert np.array_equal(c.delays_s, [0.0, 0.05])
    assert np.array_equal(c.zero_gains, t.lookup(two_link, "impulse", 0.0, 1, site="head").gains)
    assert LateConfig.from_record(cfg.describe()) == cfg  # what a table records reads back as the same settings
    with pytest.raises(MjBalanceError, match="start_delays_s"):
        LateConfig(start_delays_s=(-0.1,))
    with pytest.raises(MjBalanceError, match="force > 0"):
        late_cases(two_link, t, 0.0, 1, "head", cfg)


def test_the_search_simulates_what_a_plain_switch_does(two_link):
    """The search's cost for one gain set equals an independent run of its two cases: on time, LinearFeedback with
    the gains and their rest target; 0.1 s late, LinearFeedback with the zero-push entry for 0.1 s and then, from the
    state it reached (the constant push acting on), the gains for the rest of the horizon."""
    t = table_mod.cached_table("two_link")
    cfg = LateConfig(start_delays_s=(0.0, 0.1), horizon_s=2.0)
    cases = late_cases(two_link, t, 30.0, 1, "head", cfg)
    search = late._Search(two_link, cases, cfg)
    gains = t.lookup(two_link, "constant", 30.0, 1, site="head").gains
    cost, ok, _ = search.run(gains[None])
    xd = search.desired(gains)
    push = [Push("constant", 30.0, 1, "head")]
    on_time = simulate(two_link, LinearFeedback(gains, xd), push, cost_reference=xd, config=verify_config(2.0, 1))
    first = simulate(two_link, LinearFeedback(cases.zero_gains, np.zeros(4)), push, cost_reference=xd,
                     config=SimConfig(horizon_s=0.1, nthread=1))  # fmt: skip
    second = simulate(two_link, LinearFeedback(gains, xd), push, q0=first.q[0, -1], qd0=first.qd[0, -1],
                      cost_reference=xd, config=verify_config(1.9, 1))  # fmt: skip
    assert not (on_time.failed[0] or first.failed[0] or second.failed[0]) and ok[0]
    assert cost[0] == pytest.approx(on_time.cost[0] + first.cost[0] + second.cost[0], rel=1e-6)


def test_the_cases_carry_the_online_controllers_limit_guard():
    """three_link, 30 N to the left at the head, the zero-push entry for the first 0.1 s: without the guard the knee
    passes its stop within that 0.1 s (measured: 0.05 s), before any late entry acts; with the online controller's
    guard, as the cases have it by default, the delay is survived."""
    bm = load_model("three_link", foot="pinned")
    t = table_mod.cached_table("three_link")
    zero = t.lookup(bm, "impulse", 0.0, 1, site="head").gains
    ends = {}
    for guard in (None, LimitGuard()):
        cfg = LateConfig(start_delays_s=(0.1,), horizon_s=0.2, limit_guard=guard)
        cases = late_cases(bm, t, 30.0, -1, "head", cfg)
        ctl, _ = late._Search(bm, cases, cfg).controller(zero[None])  # the zero-push entry's gains after it too
        res = simulate(bm, ctl, [cases.push], config=SimConfig(horizon_s=0.1, nthread=1))
        ends[guard is None] = (bool(res.failed[0]), res.fail_reason[0])
    assert ends[True] == (True, "joint_limit:knee")
    assert ends[False] == (False, "")
    assert LateConfig().limit_guard == LimitGuard()
    assert LateConfig.from_record({"start_delays_s": [0.0]}).limit_guard is None  # recorded before the setting


def test_a_chain_writes_entries_and_a_rerun_reads_them_back(tmp_path, monkeypatch, two_link):
    path = _table_copy(tmp_path, "two_link")
    cfg = LateConfig(start_delays_s=(0.0,), horizon_s=1.0, generations=1, population=5)
    calls = []
    real = late.optimize_late

    def counted(*a, **k):
        calls.append(a[2])
        if len(calls) > 2:  # stop the chain after two forces, as a killed run would
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(late, "optimize_late", counted)
    with pytest.raises(KeyboardInterrupt):
        late.late_chain(two_link, path, 1, "head", [10.0, 20.0, 30.0], cfg)
    saved = table_mod.load_table("two_link", path).late_entries("pinned", "head", 1, balanced_only=False)
    # both finished entries survived (beside the shipped ones, 26 N and up), the file still loads
    assert [e["size"] for e in saved if e["size"] <= 30.0] == [10.0, 20.0]
    asked = []

    def stop_at_once(*a, **k):
        asked.append(a[2])
        raise KeyboardInterrupt

    monkeypatch.setattr(late, "optimize_late", stop_at_once)
    with pytest.raises(KeyboardInterrupt):
        late.late_chain(two_link, path, 1, "head", [10.0, 20.0, 30.0], cfg)
    assert asked == [30.0]  # 10 and 20 N read back from the file, not optimized again


def test_a_retry_searches_failed_forces_again_and_keeps_the_better(tmp_path, monkeypatch, two_link):
    path = _table_copy(tmp_path, "two_link")
    t = table_mod.load_table("two_link", path)
    t.put_late("pinned", "head", 1, {"size": 10.0, "cost": 100.0, "all_balanced": False, "gains": []}, {})
    t.save(path)
    offers = iter([{"size": 10.0, "cost": 200.0, "all_balanced": False, "gains": []},  # dearer: not kept
                   {"size": 10.0, "cost": 150.0, "all_balanced": True, "gains": []}])  # balanced: kept  # fmt: skip
    asked = []

    def offer(*a, **k):
        asked.append(a[2])
        return next(offers)

    monkeypatch.setattr(late, "optimize_late", offer)
    late.late_chain(two_link, path, 1, "head", [10.0])
    assert asked == []  # without the flag a failed entry is read back
    for cost, balanced in ((100.0, False), (150.0, True)):
        late.late_chain(two_link, path, 1, "head", [10.0], retry_failed=True)
        e = table_mod.load_table("two_link", path).late_entries("pinned", "head", 1, balanced_only=False)[0]
        assert (e["cost"], e["all_balanced"]) == (cost, balanced)
    assert asked == [10.0, 10.0]


def test_default_forces_run_from_six_tenths_of_the_frontier_to_it():
    t = table_mod.cached_table("two_link")
    frontier = t.frontier("pinned", "constant", "head", 1)["largest_balanced"]
    forces = late.default_forces(t, "pinned", "head", 1)
    assert forces[0] >= 0.6 * frontier and forces[0] - 2.0 < 0.6 * frontier
    assert forces[-1] == frontier and np.allclose(np.diff(forces[:-1]), 2.0)


def test_online_weighs_late_entries_only_when_asked(tmp_path, two_link):
    path = _table_copy(tmp_path, "two_link")
    t = table_mod.load_table("two_link", path)
    t.doc.pop("late", None)  # only the entries below
    n = two_link.n_joints
    for size in (30.0, 50.0):
        gains = np.full((n, 2 * n), size)  # recognisable gains; the candidate list does not simulate them
        t.put_late("pinned", "head", 1, {"size": size, "gains": gains.tolist(), "all_balanced": True}, {})
    t.put_late("pinned", "head", 1, {"size": 60.0, "gains": np.zeros((n, 2 * n)).tolist(), "all_balanced": False}, {})
    t.save(path)
    ctl = OnlineController(two_link, path)
    assert [g[0, 0] for g in ctl._late_gains(1, "head", 40.0)] == [50.0]  # at or above the floor, balanced only
    assert [g[0, 0] for g in ctl._late_gains(1, "head", 20.0, 40.0)] == [30.0]  # and up to the ceiling
    assert ctl._late_gains(-1, "head", 0.0) == []  # none that way
    off = OnlineController(two_link, path, OnlineConfig(late_entries=False))
    assert off._late_gains(1, "head", 0.0) == []


def test_cli_records_the_cases_guard_setting(tmp_path, capsys):
    import re

    from mjbalance.cli import main

    path = _table_copy(tmp_path, "two_link")
    assert main(["late", "--model", "two_link", "--sizes", "10", "--generations", "1", "--no-limit-guard",
                 "--no-progress", "--out", str(path)]) == 0  # fmt: skip
    # the count is of the forces asked (one), the chain's other balanced entries are listed apart
    m = re.search(
        r"(\d+) of 1 forces balanced: (.*) N \(the chain's balanced entries: (.*) N\)", capsys.readouterr().out
    )
    assert m and int(m.group(1)) <= 1 and "38" in m.group(3)
    settings = table_mod.load_table("two_link", path).late_settings("pinned", "head", 1, 10)
    assert settings["limit_guard"] is None and LateConfig.from_record(settings).limit_guard is None
    assert settings["generations"] == 1  # the new entry's own settings (its chain's were made otherwise)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--model", "five_link"], "unknown model 'five_link'; valid: one_link"),
        (["--model", "two_link", "--site", "elbow"], "valid: head, chest, hip"),
        (["--model", "two_link", "--sizes", "40,x"], "--sizes must be numbers"),
        (["--model", "two_link", "--sizes", "-5"], "--sizes must be finite numbers > 0"),
        (["--model", "two_link", "--generations", "0"], "late generations must be >= 1"),
    ],
)
def test_cli_bad_input(argv, message, capsys, tmp_path):
    from mjbalance.cli import main

    assert main(["late", *argv, "--out", str(tmp_path / "t.json")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_shipped_late_entry_holds_the_late_starts_where_the_constant_entry_does_not(two_link):
    """two_link's shipped 54 N late entry, simulated again on its cases (6 s, the max-push rule), keeps every start;
    the table's own constant entry for 54 N in its place falls when it starts 0.1 s late (measured: hip)."""
    t = table_mod.cached_table("two_link")
    e = next(e for e in t.late_entries("pinned", "head", 1) if e["size"] == 54.0)
    cfg = LateConfig.from_record(t.doc["late"]["pinned/head/+1"]["settings"])
    search = late._Search(two_link, late_cases(two_link, t, 54.0, 1, "head", cfg), cfg)
    late_gains = np.asarray(e["gains"], float)
    constant = t.lookup(two_link, "constant", 54.0, 1, site="head").gains
    _, ok, _ = search.run(np.stack([late_gains, constant]))
    assert ok[0] and not ok[1]
    assert np.allclose(e["desired_state"], search.desired(late_gains), atol=1e-8)


def test_an_entry_made_with_other_settings_than_its_chain_carries_its_own():
    """The chain records the settings of its first entries; a later entry made otherwise (e.g. ``--start-delays``)
    keeps its own in its record, and the chain's stay."""
    t = table_mod.load_table("two_link")
    first, other = LateConfig().describe(), LateConfig(start_delays_s=(0.0, 0.03)).describe()
    t.put_late("pinned", "chest", 1, {"size": 30.0, "all_balanced": True}, first)
    t.put_late("pinned", "chest", 1, {"size": 32.0, "all_balanced": True}, other)
    t.put_late("pinned", "chest", 1, {"size": 34.0, "all_balanced": True}, first)
    chain = t.doc["late"]["pinned/chest/+1"]
    assert chain["settings"] == first
    by_size = {e["size"]: e for e in chain["entries"]}
    assert "settings" not in by_size[30.0] and "settings" not in by_size[34.0]
    assert by_size[32.0]["settings"]["start_delays_s"] == [0.0, 0.03]
    assert t.late_settings("pinned", "chest", 1, 32) == other and t.late_settings("pinned", "chest", 1, 34) == first
    with pytest.raises(table_mod.TableError, match="no late entry of 33 N"):
        t.late_settings("pinned", "chest", 1, 33)


def test_cli_refuses_bad_start_delays(capsys):
    from mjbalance.cli import main

    assert main(["late", "--model", "two_link", "--start-delays", "0,x", "--out", "unused.json"]) == 2
    assert "--start-delays must be numbers" in capsys.readouterr().err
