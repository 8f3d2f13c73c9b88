"""Trajectory entries: the least-cost recovery at a fixed push size and its TVLQR tracker recover their own push in
MuJoCo and lose one well above the physical bound; the feed-forward of the push difference rests a smaller constant
push at the entry's posture; the stored form (knots) round-trips through the push table with its checks."""

import json
import math

import numpy as np
import pytest
import scipy.optimize

from mjbalance.analysis.bounds.cache import viability_bound
from mjbalance.analysis.trajectory_reach import trajectory_max_push
from mjbalance.cli import main as cli_main
from mjbalance.control.registry import make_controller
from mjbalance.control.table import PushTable, load_table
from mjbalance.control.trajectory import (
    HOLD_TORQUE_RESERVE,
    TRAJECTORY_VERSION,
    TrajectoryController,
    choose_knots,
    decode,
    default_path,
    pack_array,
    push_jacobian_x,
    unpack_array,
)
from mjbalance.core.equilibrium import holding_posture
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import TableError
from mjbalance.synthesis.trajectory import TrajectoryConfig, TrajectoryNlp, make_entry, recovered

CONFIG = TrajectoryConfig(horizon_s=1.5, verify_horizon_s=4.0, basin_offsets=(0.05,))


@pytest.fixture(scope="module")
def one_link():
    return load_model("one_link", foot="pinned")


@pytest.fixture(scope="module")
def entries(one_link):
    """An impulse and a constant entry on one_link at 0.9 of the exact bound (+x, head)."""
    out = {}
    for kind in ("impulse", "constant"):
        bound = viability_bound(one_link, kind, "head", 1).bound
        entry, rec = make_entry(TrajectoryNlp(one_link, kind, "head", 1, CONFIG), 0.9 * bound)
        out[kind] = (bound, entry, rec)
    return out


@pytest.mark.parametrize("kind", ["impulse", "constant"])
def test_entry_recovers_its_push_and_loses_one_above_the_bound(one_link, entries, kind):
    bound, entry, rec = entries[kind]
    assert rec.success and entry["all_balanced"], entry["fail_reason"] or entry["nlp"]
    # the paper's cost of the replay, measured by the simulator from the same reference, is the NLP's optimum
    # over the recovery's horizon (the chain's physics is MuJoCo's; the knots and the rounding move it a little)
    traj = decode(entry)
    push = Push(kind, entry["size"], 1, "head")
    res = simulate(one_link, TrajectoryController(one_link, [traj], [push]), [push],
                   cost_reference=np.asarray(entry["reference_state"]),
                   config=SimConfig(horizon_s=CONFIG.horizon_s, nthread=1, record=False))  # fmt: skip
    assert res.cost[0] == pytest.approx(entry["cost"], rel=0.02)
    ok, why = recovered(one_link, traj, [1.15 * bound, 1.3 * bound], CONFIG.verify_horizon_s)
    assert not ok.any(), why


def _one_link_hold(bm, q: float, force_n: float) -> float:
    """The ankle torque that holds one link still at angle q under a horizontal force at the head (closed form)."""
    g = -float(bm.model.opt.gravity[2])
    return -bm.body_mass_kg * g * bm.com_height_m * math.sin(q) + force_n * bm.site_height_m("head") * math.cos(q)


def test_a_smaller_constant_push_rests_under_its_own_force(one_link, entries):
    """``feedforward`` (the default): at rest where the recovery ended, held by the actual force's static torque (one
    link: the closed form), since that posture can hold it; ``scale``: at the scaled final posture, held likewise."""
    _, entry, _ = entries["constant"]
    traj = decode(entry)
    smaller = Push("constant", 0.8 * entry["size"], 1, "head")
    q_final = float(traj.final_state[0])
    cap = (1 - HOLD_TORQUE_RESERVE) * one_link.torque_limit_nm[0]
    assert abs(_one_link_hold(one_link, q_final, smaller.force_n)) <= cap
    cfg = SimConfig(horizon_s=5.0, nthread=1, rest_window_s=0.5)
    for mode, q_rest in (("feedforward", q_final), ("scale", 0.8 * q_final)):
        res = simulate(one_link, TrajectoryController(one_link, [traj], [smaller], mode=mode), [smaller], config=cfg)
        assert not res.failed[0], (mode, res.fail_reason[0])
        q_end = float(res.q[0, -1, 0])
        assert q_end == pytest.approx(q_rest, abs=2e-3), mode
        assert res.tau[0, -1, 0] == pytest.approx(_one_link_hold(one_link, q_end, smaller.force_n), abs=0.5)


def test_holding_posture_is_the_nearest_one_that_holds(one_link):
    """Where the force cannot be held at the given posture, the nearest posture where it can: one link, at the
    boundary |tau(q)| = (1 - reserve) x 50 N.m on the side of q_from (closed form solved by root finding)."""
    force = 30.0
    cap = 0.95 * one_link.torque_limit_nm[0]  # holding_posture's default reserve: 5 %
    assert holding_posture(one_link, np.array([0.05]), force, "head")[0] == 0.05  # holds there: stays
    q_from = -0.3  # leaning back under a +x push: the ankle would need far more than 50 N.m
    assert abs(_one_link_hold(one_link, q_from, force)) > cap
    q = holding_posture(one_link, np.array([q_from]), force, "head")
    edge = scipy.optimize.brentq(lambda x: _one_link_hold(one_link, x, force) - cap, q_from, 0.5)
    assert q is not None and q[0] == pytest.approx(edge, abs=1e-5)
    assert holding_posture(one_link, np.array([0.0]), 1e4, "head") is None  # no posture holds 10 kN


def test_feedforward_replays_the_entry_under_a_smaller_impulse(one_link, entries):
    """The push difference fed forward as generalized forces: the motion is the entry's own (to the tracking error),
    though the push is 20 % smaller."""
    _, entry, _ = entries["impulse"]
    traj = decode(entry)
    pushes = [Push("impulse", s * entry["size"], 1, "head") for s in (1.0, 0.8)]
    ctrl = TrajectoryController(one_link, [traj, traj], pushes)
    res = simulate(one_link, ctrl, pushes, config=SimConfig(horizon_s=CONFIG.horizon_s, nthread=1))
    assert not res.failed.any()
    assert np.abs(res.q[1] - res.q[0]).max() < 0.01 * np.abs(res.q[0]).max()


def test_push_jacobian_is_the_moment_arm(one_link):
    # one link: a horizontal force F at height h along the link tilted by q exerts -F h cos(q) about the ankle
    # (a push toward +x tips the body toward +x, i.e. negative angles in this package's sign rule)
    h = one_link.site_height_m("head")
    for q in (0.0, 0.3, -0.2):
        assert push_jacobian_x(one_link, np.array([q]), "head")[0] == pytest.approx(-h * np.cos(q), rel=1e-6)


def test_knots_reproduce_every_period():
    t = np.linspace(0, 3, 301)
    values = np.stack([np.sin(5 * t) * np.exp(-t), np.cos(2 * t), t**2], axis=1)
    knots = choose_knots(values, 1e-3)
    assert knots[0] == 0 and knots[-1] == 300 and len(knots) < 150
    interp = np.stack([np.interp(np.arange(301), knots, values[knots, j]) for j in range(3)], axis=1)
    assert np.all(np.abs(interp - values) <= 1e-3 * np.ptp(values, axis=0) + 1e-12)


def test_table_round_trip_lookup_and_checks(tmp_path, one_link, entries):
    _, entry, _ = entries["impulse"]
    t = PushTable.new("one_link")
    t.add_fingerprint(one_link)
    t.put_trajectory(entry, CONFIG.settings())
    path = t.save(tmp_path / "one_link.json")
    # how long the entry took is kept out of the checksum (a rebuilt table is the same file but for timing)
    again = PushTable.new("one_link")
    again.add_fingerprint(one_link)
    again.put_trajectory(dict(entry, cpu_s=entry["cpu_s"] + 1.0, solve_s=0.0), CONFIG.settings())
    assert again.save(tmp_path / "again.json") and again.doc["checksum"] == t.doc["checksum"]
    assert "cpu_s" not in t.doc["trajectories"]["pinned/impulse/head/+1"]["entries"][0]
    loaded = load_table("one_link", path)
    stored = loaded.lookup_trajectory(one_link, Push("impulse", 0.5 * entry["size"], 1, "head"))
    a, b = decode(entry), decode(stored)
    assert np.array_equal(a.gains, b.gains) and np.array_equal(a.states, b.states)
    with pytest.raises(TableError, match="beyond the largest trajectory entry"):
        loaded.lookup_trajectory(one_link, Push("impulse", 1.01 * entry["size"], 1, "head"))
    with pytest.raises(TableError, match="no balanced trajectory entries"):
        loaded.lookup_trajectory(one_link, Push("impulse", 1.0, -1, "head"))
    # the registry's controller, from the file
    ctrl = make_controller("trajectory", one_link, Push("impulse", entry["size"], 1, "head"), table=path)
    assert isinstance(ctrl, TrajectoryController)
    # the max push of the trajectory controller is its one entry: every size below it recovered
    mp = trajectory_max_push(one_link, "impulse", "head", 1, table=path, horizon_s=CONFIG.verify_horizon_s)
    assert mp.max == pytest.approx(entry["size"]) and mp.controller == "trajectory"
    # an edited entry fails the table's checksum; another version fails the entry's decoding
    doc = json.loads(path.read_text())
    doc["trajectories"]["pinned/impulse/head/+1"]["entries"][0]["cost"] += 1.0
    path.write_text(json.dumps(doc))
    with pytest.raises(TableError, match="checksum"):
        load_table("one_link", path)
    with pytest.raises(TableError, match="version"):
        decode(dict(entry, version=TRAJECTORY_VERSION + 1))
    knots = unpack_array(entry["knots"])
    with pytest.raises(TableError, match="malformed"):
        decode(dict(entry, knots=pack_array(knots[:-1], "<i4")))
    with pytest.raises(TableError, match="malformed"):
        decode(dict(entry, gains=dict(entry["gains"], data=entry["gains"]["data"][:-8])))


def test_arrays_round_trip_as_float32():
    a = np.random.default_rng(0).normal(size=(7, 2, 4))
    b = unpack_array(json.loads(json.dumps(pack_array(a))))
    assert b.shape == a.shape and np.array_equal(b, a.astype(np.float32).astype(float))
    with pytest.raises(TableError, match="dtype"):
        unpack_array(dict(pack_array(a), dtype=">f8"))


@pytest.mark.parametrize(
    "model, foot, fraction",
    [("one_link", "pinned", 0.95), ("two_link", "pinned", 0.95), ("three_link", "pinned", 0.95),
     ("four_link", "pinned", 0.95), ("two_link", "contact", 0.93), ("three_link", "contact", 0.93)],
)  # fmt: skip
def test_shipped_trajectory_entries_reach_the_bound_and_replay(model, foot, fraction):
    """The shipped file loads with its checks; every head row of the foot has a balanced entry at >= ``fraction`` of
    its shipped bound (the contact foot's own bound there), and the largest one recovers its own push in MuJoCo as
    stored."""
    bm = load_model(model, foot=foot)
    t = load_table(model, default_path(model))
    for kind in ("impulse", "constant"):
        for d in (1, -1):
            es = t.trajectory_entries(foot, kind, "head", d)
            bound = viability_bound(bm, kind, "head", d).bound
            assert es and es[-1]["size"] >= fraction * bound, (kind, d)
            ok, why = recovered(bm, decode(es[-1]), [es[-1]["size"]])
            assert ok[0], (kind, d, why)


def test_cli(tmp_path, capsys):
    """``simulate --controller trajectory`` with the shipped one_link entries; bad input: one line, exit 2."""
    assert cli_main(["simulate", "--model", "one_link", "--foot", "pinned", "--push", "impulse:10@head",
                     "--controller", "trajectory", "--horizon", "3"]) == 0  # fmt: skip
    assert "balanced" in capsys.readouterr().out
    out = str(tmp_path / "t.json")
    for bad in (["--kind", "sideways", "--sizes", "1"], ["--kind", "impulse", "--sizes", "-1"],
                ["--kind", "impulse", "--report"]):  # fmt: skip
        assert cli_main(["trajectory", "--model", "one_link", "--out", out, *bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error" in err, err


def test_rebasin_measures_every_stored_entry_again(tmp_path, capsys):
    """``mjbalance trajectory --rebasin``: a basin stored wrong is measured again (one_link, the shipped impulse
    entries, whose controller is unchanged, so the measurement gives back the shipped basins); the file keeps its
    checks. No table: one line, exit 2."""
    shipped = load_table("one_link", default_path("one_link"))
    out = tmp_path / "t.json"
    t = load_table("one_link", default_path("one_link"))
    chain = t.trajectory_entries("pinned", "impulse", "head", 1, balanced_only=False)
    want = [e["basin"] for e in chain]
    for e in chain:
        e["basin"] = {"below": 0.77, "above": 0.77}
    t.save(out)
    args = ["trajectory", "--model", "one_link", "--foot", "pinned", "--kind", "impulse", "--rebasin", "--out"]
    assert cli_main([*args, str(out)]) == 0  # with its progress lines
    back = load_table("one_link", out).trajectory_entries("pinned", "impulse", "head", 1, balanced_only=False)
    assert [e["basin"] for e in back] == want
    assert [e["all_balanced"] for e in back] == [
        e["all_balanced"] for e in shipped.trajectory_entries("pinned", "impulse", "head", 1, balanced_only=False)
    ]
    capsys.readouterr()
    assert cli_main([*args, str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no trajectory table" in err, err
