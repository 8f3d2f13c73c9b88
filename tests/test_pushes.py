"""Pushes: text form, bad input, and the physics of applying them through xfrc_applied."""

import mujoco
import numpy as np
import pytest

from mjbalance.core.pushes import Push, PushProfile, parse_push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError


def test_text_form_round_trips():
    for text in ["impulse:10@head", "constant:-20@chest", "impulse:8@torso+0.3,t=0.5", "impulse:4@hip,d=0.2"]:
        assert parse_push(text).text() == text
    p = parse_push("constant:-20@chest,t=0.5")
    assert (p.kind, p.size, p.direction, p.location, p.start_s) == ("constant", 20.0, -1, "chest", 0.5)
    assert parse_push("impulse:10@head").force_n == pytest.approx(100.0)  # 10 N.s over the paper's 0.1 s


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("impulse10@head", "malformed push"),
        ("shove:10@head", "unknown push kind 'shove'"),
        ("impulse:ten@head", "is not a number"),
        ("impulse:inf@head", "must be finite"),
        ("impulse:nan@head", "must be finite"),
        ("impulse:5@head,d=-0.1", "duration must be a finite number > 0"),
        ("impulse:5@head,t=-1", "start time must be a finite number >= 0"),
        ("impulse:5@head,x=1", "unknown push option 'x=1'"),
    ],
)
def test_malformed_push_text_is_one_clear_error(text, message):
    with pytest.raises(MjBalanceError, match=message):
        parse_push(text)


def test_negative_size_is_refused():
    with pytest.raises(MjBalanceError, match="size must be a finite number >= 0"):
        Push("impulse", -3.0)


def test_mean_force_delivers_the_exact_impulse_for_any_start():
    push = Push("impulse", 7.0, -1, start_s=0.013)
    period = 0.01
    delivered = sum(push.mean_force_n(k * period, (k + 1) * period) * period for k in range(30))
    assert delivered == pytest.approx(-7.0, rel=1e-12)


def test_profile_integrates_piecewise_linear_force():
    ramp = PushProfile(times_s=(0.0, 1.0), forces_n=(0.0, 20.0), hold_last=False)
    assert ramp.mean_force_n(0.0, 1.0) == pytest.approx(10.0)
    assert ramp.mean_force_n(0.25, 0.75) == pytest.approx(10.0)
    assert ramp.mean_force_n(1.0, 2.0) == pytest.approx(0.0)


def _momentum(bm, qpos, qvel):
    d = mujoco.MjData(bm.model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(bm.model, d)
    mujoco.mj_subtreeVel(bm.model, d)
    return bm.model.body_subtreemass[0] * d.subtree_linvel[0]


@pytest.mark.parametrize(
    ("name", "location"),
    [("one_link", "head"), ("one_link", "hip"), ("two_link", "chest"), ("three_link", "knee"),
     ("four_link", "head"), ("four_link", "arm+0.2"), ("three_link", "thigh+0.1")],
)  # fmt: skip
def test_push_changes_free_body_momentum_by_the_impulse(name, location, model_cache):
    """Free-floating copy without gravity or contact: total linear momentum changes by the impulse."""
    bm = model_cache(name, "free")
    n = bm.n_joints
    impulse = 5.0
    push = Push("impulse", impulse, -1, location, start_s=0.013)
    result = simulate(bm, LinearFeedback(np.zeros((n, 2 * n)), np.zeros(2 * n)), [push],
                      config=SimConfig(horizon_s=0.13, stop_on_failure=False, nthread=1))  # fmt: skip
    p = _momentum(bm, result.final_qpos[0], result.final_qvel[0])
    assert p[0] == pytest.approx(-impulse, rel=0.01)
    assert abs(p[1]) < 1e-12


def test_push_on_pinned_one_link_gives_angular_momentum_impulse_times_height(model_cache):
    """About the ankle: dL = p h (short push, so gravity's moment during it is negligible; no ankle torque)."""
    bm = model_cache("one_link", "pinned")
    impulse, duration = 2.0, 0.01
    result = simulate(bm, LinearFeedback(np.zeros((1, 2)), np.zeros(2)),
                      [Push("impulse", impulse, 1, "head", duration_s=duration)],
                      config=SimConfig(horizon_s=duration, nthread=1))  # fmt: skip
    m = bm.model
    b = bm.upper_body_id
    inertia_about_ankle = m.body_inertia[b][1] + m.body_mass[b] * m.body_ipos[b][2] ** 2
    angular_momentum = inertia_about_ankle * result.final_qvel[0][0]
    # a +x push turns the ankle negative (the sign rule), so L about the -y hinge axis is -p h
    assert angular_momentum == pytest.approx(-impulse * bm.site_height_m("head"), rel=0.01)


def test_unknown_push_location_lists_valid_names(model_cache):
    bm = model_cache("two_link")
    with pytest.raises(MjBalanceError, match="unknown site for two_link 'knee'; valid: head, chest, hip"):
        bm.push_point("knee")
    with pytest.raises(MjBalanceError, match="unknown body for two_link 'shin'; valid: leg, torso"):
        bm.push_point("shin+0.2")
    with pytest.raises(MjBalanceError, match="is not a number of metres"):
        bm.push_point("torso+up")
