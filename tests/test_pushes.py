"""Pushes: text form, bad input, and the physics of applying them through xfrc_applied."""

import mujoco
import numpy as np
import pytest

from mjbalance.core.pushes import Push, PushProfile, horizontal_push_wrench, parse_push, point_force_wrench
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


def _old_wrench(f: np.ndarray, point: np.ndarray, com: np.ndarray) -> np.ndarray:
    """The formula sim, contact.readouts and tasks each wrote before sharing ``horizontal_push_wrench``."""
    out = np.zeros((len(f), 6))
    r = point - com
    out[:, 0] = f
    out[:, 4] = r[:, 2] * f
    out[:, 5] = -r[:, 1] * f
    return out


def test_push_wrench_is_bit_identical_to_the_former_formula():
    rng = np.random.default_rng(7)
    f = rng.normal(0.0, 100.0, 500)
    point, com = rng.normal(0.0, 1.0, (500, 3)), rng.normal(0.0, 1.0, (500, 3))
    new = horizontal_push_wrench(f, point, com)
    old = _old_wrench(f, point, com)
    assert new.shape == (500, 6)
    np.testing.assert_array_equal(new.view(np.uint64), old.view(np.uint64))  # every bit, signs of zeros included
    one = horizontal_push_wrench(f[3], point[3], com[3])
    np.testing.assert_array_equal(one.view(np.uint64), old[3].view(np.uint64))
    # the general form is [F, (p - c) x F]
    force = rng.normal(0.0, 10.0, (500, 3))
    np.testing.assert_allclose(point_force_wrench(force, point, com)[:, 3:], np.cross(point - com, force), rtol=0)


@pytest.mark.parametrize(
    ("name", "location"), [("one_link", "head"), ("three_link", "thigh+0.1"), ("four_link", "arm+0.2")]
)
def test_push_wrench_acts_as_mj_apply_ft_at_the_point(name, location, model_cache):
    """The wrench at the CoM gives the generalized force that ``mj_applyFT`` gives for the force at the point, both
    directly and through ``xfrc_applied`` in ``mj_forward`` (at a bent, moving state)."""
    bm = model_cache(name, "contact")
    m = bm.model
    rng = np.random.default_rng(1)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    d.qpos[bm.qpos_adr] = rng.uniform(-0.1, 0.1, bm.n_joints)
    d.qvel[bm.dof_adr] = rng.uniform(-0.5, 0.5, bm.n_joints)
    mujoco.mj_forward(m, d)
    body, local = bm.push_point(location)
    point = d.xpos[body] + d.xmat[body].reshape(3, 3) @ local
    force = np.array([37.5, 0.0, 0.0])
    wrench = horizontal_push_wrench(force[0], point, d.xipos[body])
    at_point, at_com = np.zeros(m.nv), np.zeros(m.nv)
    mujoco.mj_applyFT(m, d, force, np.zeros(3), point, body, at_point)
    mujoco.mj_applyFT(m, d, wrench[:3], wrench[3:], d.xipos[body], body, at_com)
    np.testing.assert_allclose(at_com, at_point, rtol=1e-12, atol=1e-12)
    assert np.abs(at_point).max() > 1.0

    d2 = mujoco.MjData(m)
    d2.qpos[:], d2.qvel[:] = d.qpos, d.qvel
    d.xfrc_applied[body] = wrench
    d2.qfrc_applied[:] = at_point
    mujoco.mj_forward(m, d)
    mujoco.mj_forward(m, d2)
    np.testing.assert_allclose(d.qacc, d2.qacc, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(
    "push",
    [
        Push("impulse", 12.34, 1, "head"),
        Push("impulse", 7.0, -1, "head", start_s=0.013, duration_s=0.087),
        Push("constant", 41.5, -1, "head", start_s=0.505),
        Push("constant", 3.3, 1, "head"),
    ],
)
def test_vectorized_schedule_is_the_per_period_mean_to_the_bit(push: Push) -> None:
    """``Push.mean_forces_n`` (what ``sim.push_schedule`` uses) equals ``mean_force_n`` period by period exactly."""
    n, period = 700, 0.01
    loop = np.array([push.mean_force_n(k * period, k * period + period) for k in range(n)])
    assert np.array_equal(push.mean_forces_n(n, period), loop)
