"""validate and footsweep: the static CoP with an off-centre foot, push sets, limit classes, bisection, CLI."""

import numpy as np
import pytest

from mjbalance.cli import main
from mjbalance.contact.checks import Verdict
from mjbalance.contact.footsweep import _shortest
from mjbalance.contact.readouts import contact_trace
from mjbalance.contact.real_foot import classify_limit
from mjbalance.contact.validate import (
    PAPER_TABLE1_HEAD,
    gains_for,
    paper_grid,
    run_pushes,
    static_cop_m,
    static_envelope,
)
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate


def test_static_cop_includes_the_off_centre_foot_weight():
    """Human foot: its CoM sits (toe - heel) / 2 = 75 mm ahead of the ankle, which the CoP must carry too."""
    bm = load_model("one_link", foot="human")
    # a backward lean: reached by pushing the CoP toward the long toe, held with it 15 mm behind the ankle
    ctrl = LinearFeedback(gains=2 * solve_lqr(bm).gains, desired_state=np.array([0.02, 0.0]))
    r = simulate(bm, ctrl, [None], config=SimConfig(horizon_s=3.0, nthread=1))
    assert np.abs(r.qd[0, -1]).max() < 3e-4
    tr = contact_trace(bm, r, [None])
    tau = tr.ankle_torque_nm[0, -1]
    foot_term = static_cop_m(bm, tau) - tau / (bm.total_mass_kg * 9.81)
    assert foot_term == pytest.approx(bm.foot.mass_kg * 0.075 / bm.total_mass_kg, rel=1e-3)
    assert foot_term > 0.001  # large against the tolerance below
    assert tr.cop_x_m[0, -1] == pytest.approx(static_cop_m(bm, tau), abs=5e-4)


def test_static_envelope_of_the_default_and_human_feet():
    st = static_envelope(load_model("one_link"))
    assert st["cop_at_limit_m"] == pytest.approx(50 / (49.97 * 9.81), abs=1e-5)
    assert st["static_toe_margin_m"] == pytest.approx(0.12 - st["cop_at_limit_m"], abs=1e-5)
    assert st["static_holds"]
    human = static_envelope(load_model("one_link", foot="human"))
    assert not human["static_holds"] and human["static_heel_margin_m"] < 0
    assert human["tilt_torque_heel_nm"] == pytest.approx(49.97 * 9.81 * 0.05, rel=1e-3)


def test_paper_grid_puts_the_head_moment_at_every_site():
    bm = load_model("two_link")
    grid = paper_grid(bm).pushes
    assert {p.location for p in grid} == set(bm.site_names)
    top = [p for p in grid if p.kind == "impulse" and p.direction == 1]
    head = max(p.size for p in top if p.location == "head")
    assert head == PAPER_TABLE1_HEAD["two_link"]["impulse"]
    for p in top:
        if p.size == max(q.size for q in top if q.location == p.location):
            assert p.size * bm.site_height_m(p.location) == pytest.approx(head * bm.site_height_m("head"), rel=1e-3)


def test_run_pushes_skips_pushes_without_gains():
    bm = load_model("one_link")
    lqr = gains_for("lqr", "one_link")
    pushes = [Push("impulse", 3, 1, "head"), Push("impulse", 5, -1, "head")]
    vs = run_pushes(bm, lambda p: None if p.direction < 0 else lqr(p), pushes)
    assert vs[1] is None and vs[0] is not None and vs[0].holds


def _verdict(reasons, torque):
    return Verdict(False, tuple(reasons), torque, 0.0, 0.0, 0.0, 0.0, 0.0, 4, 0.0)


def test_classify_limit():
    bm = load_model("one_link")
    assert classify_limit(bm, _verdict(["cop_margin: x", "fell: joint_limit:ankle (at t=1 s)"], 50.0)) == "foot_tilt"
    assert classify_limit(bm, _verdict(["slip: x"], 10.0)) == "slip"
    assert classify_limit(bm, _verdict(["fell: joint_limit:ankle (at t=1 s)"], 50.0)) == "torque_limit"
    assert classify_limit(bm, _verdict(["fell: joint_limit:knee (at t=1 s)"], 20.0)) == "fall:joint_limit:knee"


def test_shortest_bisects_a_monotone_predicate():
    calls = []

    def ok(x):
        calls.append(x)
        return x >= 0.1537

    got = _shortest(ok, 0.1, 0.4)
    assert 0.1537 <= got <= 0.1537 + 0.002
    assert _shortest(lambda x: True, 0.1, 0.4) == 0.1
    assert _shortest(lambda x: False, 0.1, 0.4) is None


def test_cli_validate_rejects_bad_input(capsys):
    assert main(["validate", "--models", "five_link"]) == 2
    assert "valid: one_link" in capsys.readouterr().err
    assert main(["validate", "--controllers", "online"]) == 2
