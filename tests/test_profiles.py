"""Time-varying push profiles: constructors, text form, delivered impulse, and what the simulator sees."""

from __future__ import annotations

import numpy as np
import pytest

from mjbalance import constants as C
from mjbalance.core.models import load_model
from mjbalance.core.pushes import (
    Push,
    PushProfile,
    move_profile,
    parse_any_push,
    parse_profile,
    parse_push,
    ramp_profile,
    reverse_profile,
    step_profile,
)
from mjbalance.core.sim import push_schedule
from mjbalance.errors import MjBalanceError


@pytest.fixture(scope="module")
def bm():
    return load_model("two_link", foot="pinned")


def test_step_impulse_is_its_integral(bm):
    p = step_profile(20.0, 35.0, 1.0)
    assert p.impulse_ns(0.0, 2.0) == pytest.approx(20.0 * 1.0 + 35.0 * 1.0)
    # the simulator's per-period mean force delivers the same impulse, also across a step inside a period
    q = step_profile(20.0, 35.0, 1.005)
    force, _, _ = push_schedule(bm, [q], 200)
    assert force.sum() * C.CONTROL_PERIOD_S == pytest.approx(20.0 * 1.005 + 35.0 * 0.995, rel=1e-9)


def test_ramp_integral_and_values():
    p = ramp_profile(0.0, 40.0, duration_s=1.0, start_s=0.5)
    assert p.force_at_n(0.25) == 0.0
    assert p.force_at_n(1.0) == pytest.approx(20.0)
    assert p.force_at_n(3.0) == pytest.approx(40.0)
    # 0.5 s of nothing, a triangle of 20 N.s, then 40 N held for 0.5 s
    assert p.impulse_ns(0.0, 2.0) == pytest.approx(20.0 + 20.0)


def test_reverse_flips_the_sign():
    p = reverse_profile(30.0, 1.0)
    assert p.force_at_n(0.5) == 30.0 and p.force_at_n(1.5) == -30.0
    assert p.impulse_ns(0.0, 2.0) == pytest.approx(0.0)


def test_move_changes_the_point_in_the_schedule(bm):
    p = move_profile(30.0, "head", "hip", 0.5)
    assert p.location_at(0.49) == "head" and p.location_at(0.5) == "hip"
    force, body, point = push_schedule(bm, [p], 100)
    assert np.allclose(force, 30.0)
    head_body, head_point = bm.push_point("head")
    hip_body, hip_point = bm.push_point("hip")
    assert body[0, 10] == head_body and np.allclose(point[0, 10], head_point)
    assert body[0, 60] == hip_body and np.allclose(point[0, 60], hip_point)


@pytest.mark.parametrize(
    "text",
    [
        "step:20>35@head,t=1",
        "step:20>-35@chest,t=1,s=0.5",
        "reverse:30@head,t=1",
        "move:30@head>hip,t=1",
        "ramp:0>40@head,t=0.5,d=1",
        "knots:0=0;0.5=30;1=30;1=-10@head;1=hip,hold=0",
    ],
)
def test_text_round_trip(text):
    p = parse_profile(text)
    assert p.text() == text
    # the generic knots form reads back into the same force and locations
    plain = PushProfile(p.times_s, p.forces_n, p.sites, p.hold_last)
    q = parse_profile(plain.text())
    assert (q.times_s, q.forces_n, q.sites, q.hold_last) == (p.times_s, p.forces_n, p.sites, p.hold_last)


def test_parse_any_push_keeps_push_behaviour():
    assert parse_any_push("impulse:10@head") == parse_push("impulse:10@head")
    assert isinstance(parse_any_push("constant:-20@chest,t=0.5"), Push)
    assert isinstance(parse_any_push("step:1>2@head,t=1"), PushProfile)
    with pytest.raises(MjBalanceError, match="unknown push kind"):
        parse_push("step:20>35@head,t=1")  # parse_push itself is unchanged


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("step:20>35@head", "needs the change time"),
        ("step:20@head,t=1", "two forces"),
        ("wobble:20@head,t=1", "unknown push profile kind"),
        ("ramp:0>x@head", "not a number"),
        ("ramp:0>10@head,d=0", "must be > 0"),
        ("ramp:0>10@head,q=1", "unknown option"),
        ("move:30@head,t=1", "two locations"),
        ("step:20>35@head,t=0.5,s=1", "before the start"),
        ("knots:1@head", "TIME=FORCE"),
        ("knots:1=2;0=3@head", "non-decreasing"),
    ],
)
def test_bad_profiles(text, message):
    with pytest.raises(MjBalanceError, match=message):
        parse_profile(text)


def test_a_site_the_model_lacks(bm):
    with pytest.raises(MjBalanceError, match="valid: head, chest, hip"):
        push_schedule(bm, [move_profile(10.0, "head", "elbow", 0.5)], 10)
