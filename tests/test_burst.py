"""Burst entries (``mjbalance.synthesis.burst``): the switched controller, the lean blend, the table section, the
chain's
resume, and the online controller's use of them."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from mjbalance import constants as C
from mjbalance.control import table as table_mod
from mjbalance.control.online import OnlineConfig, OnlineController
from mjbalance.core.equilibrium import equilibrium_posture
from mjbalance.core.lqr import closed_loop_equilibrium
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import simulate
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis import burst
from mjbalance.synthesis.burst import BurstConfig, BurstSwitch, burst_cases, burst_desired_state


@pytest.fixture(scope="module")
def two_link():
    return load_model("two_link", foot="pinned")


def test_the_switch_hands_over_at_its_time(two_link):
    n = two_link.n_joints
    rng = np.random.default_rng(0)
    kb, kp = rng.normal(size=(2, n, 2 * n)), rng.normal(size=(2, n, 2 * n))
    xb, xp = rng.normal(size=(2, 2 * n)), rng.normal(size=(2, 2 * n))
    ctl = BurstSwitch(kb, xb, [0.1, 0.3], kp, xp)
    q, qd = rng.normal(size=(2, n)), rng.normal(size=(2, n))
    x = np.concatenate([q, qd], axis=1)
    at_02 = ctl.torques(0.2, q, qd)
    assert np.allclose(at_02[0], -kp[0] @ (x[0] - xp[0]))  # case 0 switched at 0.1 s
    assert np.allclose(at_02[1], -kb[1] @ (x[1] - xb[1]))  # case 1 still on the burst gains
    assert np.allclose(ctl.torques(0.3, q, qd)[1], -kp[1] @ (x[1] - xp[1]))


def test_the_lean_fraction_blends_two_rest_postures(two_link):
    """a = 0 rests upright-ish (0.04 rad inside the ranges, no push), a = 1 at the leaning equilibrium under the
    push: checked by the independent closed-loop root solve."""
    table = table_mod.cached_table("two_link")
    gains = table.lookup(two_link, "constant", 20.0, 1, site="head").gains
    margin = C.REST_MARGIN_RAD
    for lean, force in ((0.0, 0.0), (1.0, 20.0)):
        xd = burst_desired_state(two_link, gains, lean, 20.0, "head", margin)
        rest = closed_loop_equilibrium(two_link, gains, xd, Push("constant", force, 1, "head"))
        assert np.allclose(rest, equilibrium_posture(two_link, force, "head", margin_rad=margin), atol=1e-6)
    half = burst_desired_state(two_link, gains, 0.5, 20.0, "head", margin)
    ends = [burst_desired_state(two_link, gains, a, 20.0, "head", margin) for a in (0.0, 1.0)]
    assert np.allclose(half, 0.5 * (ends[0] + ends[1]))


def test_cases_cover_both_outcomes_and_the_noisy_copies(two_link):
    cfg = BurstConfig(noise_draws=1)
    cases = burst_cases(two_link, table_mod.cached_table("two_link"), 20.0, 1, "head", cfg)
    per_copy = len(cfg.force_fractions) * (len(cfg.impulse_switch_s) + 1)
    assert len(cases.pushes) == 2 * per_copy
    kinds = [p.kind for p in cases.pushes[:per_copy]]
    assert kinds.count("constant") == len(cfg.force_fractions)
    imp = [p for p in cases.pushes[:per_copy] if p.kind == "impulse"]
    assert {round(p.size, 6) for p in imp} == {round(f * 20.0 * 0.1, 6) for f in cfg.force_fractions}
    assert not np.any(cases.state_noise[:per_copy]) and np.all(cases.state_noise[per_copy:].std(axis=(1,)) > 0)
    with pytest.raises(MjBalanceError, match="impulse_switch_s"):
        BurstConfig(impulse_switch_s=(0.05,))


def _table_copy(tmp_path, model: str):
    path = tmp_path / f"{model}.json"
    shutil.copy(table_mod.default_path(model), path)
    return path


def test_a_chain_writes_entries_and_a_rerun_reads_them_back(tmp_path, monkeypatch, two_link):
    path = _table_copy(tmp_path, "two_link")
    cfg = BurstConfig(maxiter=1, noise_draws=0, step_n=10.0, max_fails=1, impulse_switch_s=(0.13,))
    calls = []
    real = burst.optimize_burst

    def counted(*a, **k):
        calls.append(a[2])
        if len(calls) > 2:  # stop the chain after two sizes, as a killed run would
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(burst, "optimize_burst", counted)
    with pytest.raises(KeyboardInterrupt):
        burst.burst_chain(two_link, path, 1, "head", cfg)
    saved = table_mod.load_table("two_link", path).burst_entries("pinned", "head", 1, balanced_only=False)
    assert [e["size"] for e in saved] == [10.0, 20.0]  # both finished entries survived, the file still loads
    asked = []

    def stop_at_once(*a, **k):
        asked.append(a[2])
        raise KeyboardInterrupt

    monkeypatch.setattr(burst, "optimize_burst", stop_at_once)
    with pytest.raises(KeyboardInterrupt):
        burst.burst_chain(two_link, path, 1, "head", cfg)
    assert asked == [30.0]  # 10 and 20 N read back from the file, not optimized again


def test_online_uses_the_burst_entry_at_or_above_the_force(tmp_path, two_link):
    path = _table_copy(tmp_path, "two_link")
    t = table_mod.load_table("two_link", path)
    n = two_link.n_joints
    for size, lean in ((10.0, 0.0), (20.0, 1.0)):
        gains = np.full((n, 2 * n), size)  # recognisable gains; the lookup does not simulate them
        gains[:, :n] += np.eye(n) * 1000.0  # K_q invertible for the rest target
        t.put_burst("pinned", "head", 1, {"size": size, "gains": gains.tolist(), "lean_fraction": lean,
                                          "all_balanced": True}, {})  # fmt: skip
    t.save(path)
    ctl = OnlineController(two_link, path, OnlineConfig(burst_entries=True))
    ctl.reset(1)
    g, xd = ctl._burst_lookup(0, 12.0, 1, "head", 1.2)
    assert g[0, n] == 20.0
    assert np.allclose(xd, burst_desired_state(two_link, g, 1.0, 20.0, "head", ctl.online.limit_margin_rad))
    g_imp, _ = ctl._burst_lookup(0, 25.0, 1, "head", 2.5)  # above every burst entry: the impulse's entry
    assert np.array_equal(g_imp, t.lookup(two_link, "impulse", 2.5, 1, site="head").gains)
    assert ctl._burst_lookup(0, 12.0, -1, "head", 1.2) is None  # no entries that way: the old rule decides
    # burst_entries=False is exercised by test_online's three-sigma test (it fails if the flag is ignored)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--model", "five_link"], "unknown model 'five_link'; valid: one_link"),
        (["--model", "two_link", "--site", "elbow"], "valid: head, chest, hip"),
        (["--model", "two_link", "--maxiter", "0"], "--maxiter must be >= 1"),
    ],
)
def test_cli_bad_input(argv, message, capsys, tmp_path):
    from mjbalance.cli import main

    assert main(["burst", *argv, "--out", str(tmp_path / "t.json")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_shipped_burst_entry_holds_both_outcomes_where_the_constant_entry_does_not():
    """three_link's shipped 20 N burst entry, simulated again on its true-state cases (6 s, the max-push rule); the
    table's 20 N constant entry with its full lean in its place loses every impulse case (measured: knee)."""
    from mjbalance.core.recovery import verify_config

    bm = load_model("three_link", foot="pinned")
    t = table_mod.cached_table("three_link")
    e = next(e for e in t.burst_entries("pinned", "head", 1) if e["size"] == 20.0)
    cases = burst_cases(bm, t, 20.0, 1, "head", BurstConfig(noise_draws=0))
    c = len(cases.pushes)

    def balanced(gains, lean):
        xb = burst_desired_state(bm, gains, lean, 20.0, "head", C.REST_MARGIN_RAD)
        ctl = BurstSwitch([gains] * c, [xb] * c, cases.switch_s, cases.post_gains, cases.post_desired)
        return simulate(bm, ctl, list(cases.pushes), config=verify_config(6.0, 1)).balanced

    assert balanced(np.asarray(e["gains"]), e["lean_fraction"]).all()
    constant = t.lookup(bm, "constant", 20.0, 1, site="head").gains
    held = balanced(constant, 1.0)
    kinds = np.array([p.kind for p in cases.pushes])
    assert not held[kinds == "impulse"].all()
