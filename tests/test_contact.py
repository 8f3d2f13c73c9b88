"""Contact read-outs held to MuJoCo's own data and to the static closed forms of the foot (notes/physics.md).

Static relations (whole robot at rest, ankle torque tau, a horizontal push F_x on the body, foot CoM under the ankle):
the ground carries F_z = M g and -F_x, and the moment balance of the foot about the ankle puts the CoP at
tau / F_z + F_x h_ankle / F_z ahead of the point under the ankle. They are exact at rest, so each test holds the body
still with stiff linear feedback about a leaned posture (or against a constant push) for 3 s and reads the last
sample, where the joint velocities are below 3e-4 rad/s.
"""

import mujoco
import numpy as np
import pytest

from mjbalance import constants as C
from mjbalance.contact.readouts import (
    balance_cop_x_m,
    contact_trace,
    cop_penalty,
    friction_coefficient,
    replay_contacts,
    sensor_cop_x_m,
    sole_corner_penetration_m,
    sole_point_world,
)
from mjbalance.control.registry import make_controller
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError

G = 9.81
COP_TOL_M = 0.002  # tolerance of the closed forms (docs/contact_validity.md)
SETTLE_S = 3.0


def _held(bm, lean_rad, pushes, gain_scale=2.0):
    """Stiff feedback about a posture with every joint at lean_rad (ankle only for one link)."""
    n = bm.n_joints
    xd = np.zeros(2 * n)
    xd[0] = lean_rad
    ctrl = LinearFeedback(gains=gain_scale * solve_lqr(bm).gains, desired_state=xd)
    return simulate(bm, ctrl, pushes, config=SimConfig(horizon_s=SETTLE_S, nthread=1))


@pytest.mark.parametrize("name", ["one_link", "two_link"])
@pytest.mark.parametrize("lean", [-0.04, -0.02, 0.03])
def test_held_torque_puts_cop_at_tau_over_mg(model_cache, name, lean):
    bm = model_cache(name)
    r = _held(bm, lean, [None], gain_scale=2.0 if name == "one_link" else 1.0)
    assert not r.failed[0]
    assert np.abs(r.qd[0, -1]).max() < 3e-4, "the body must be at rest for the static relation"
    tr = contact_trace(bm, r, [None])
    tau = tr.ankle_torque_nm[0, -1]
    m_total = bm.total_mass_kg
    assert tr.normal_force_n[0, -1] == pytest.approx(m_total * G, rel=1e-3)
    assert abs(tau) > 2.0, "the lean must load the ankle"
    assert tr.cop_x_m[0, -1] == pytest.approx(tau / (m_total * G), abs=COP_TOL_M)
    # the sign rule: a torque that holds a forward lean (ankle negative) moves the CoP toward the toes
    assert np.sign(tr.cop_x_m[0, -1]) == -np.sign(lean)


@pytest.mark.parametrize("force", [150.0, -150.0, 90.0])
def test_horizontal_force_shifts_cop_by_fx_h_over_fz(model_cache, force):
    bm = model_cache("one_link")
    push = Push("constant", abs(force), int(np.sign(force)), "body+0.1")
    r = _held(bm, 0.0, [push])
    assert not r.failed[0] and np.abs(r.qd[0, -1]).max() < 1e-4
    tr = contact_trace(bm, r, [push])
    fz, fx = tr.normal_force_n[0, -1], tr.tangential_force_n[0, -1]
    assert fx == pytest.approx(-force, rel=1e-3), "the ground carries the push"
    tau = tr.ankle_torque_nm[0, -1]
    shift = force * bm.foot.ankle_height_m / fz
    assert abs(shift) > 5 * COP_TOL_M, "the shift must be large against the tolerance"
    assert tr.cop_x_m[0, -1] - tau / fz == pytest.approx(shift, abs=COP_TOL_M)


def test_replay_is_bit_exact_and_matches_the_sensor(model_cache):
    bm = model_cache("two_link")
    pushes = [Push("impulse", 8, 1, "head"), Push("impulse", 8, -1, "chest"), None]
    r = simulate(bm, make_controller("lqr", bm), pushes, config=SimConfig(horizon_s=1.5, nthread=1))
    tr = contact_trace(bm, r, pushes)
    for i in range(len(pushes)):
        rp = replay_contacts(bm, r, pushes, i)
        v = tr.valid[i]
        np.testing.assert_array_equal(rp.qpos[v][:, bm.qpos_adr], r.q[i][v])
        np.testing.assert_array_equal(rp.qpos[v][:, bm.root_qpos_adr], r.foot_pose[i][v])
        # the summed contact forces are the sensor's net force
        np.testing.assert_allclose(rp.force_n[v], r.ground_force_n[i][v][:, [0, 2]], atol=1e-6)
        # flat on the floor: four corners of the box, as many as the sensor found
        np.testing.assert_array_equal(rp.n_contacts[v], r.contact_found[i][v])
    assert (tr.n_contacts == 4).all()
    # penetration from MuJoCo's contact distance is the depth of the lower sole corner (2 ms lag: a few microns)
    np.testing.assert_allclose(tr.penetration_m, sole_corner_penetration_m(bm, r.foot_pose), atol=2e-5)
    assert 2e-4 < tr.penetration_m.mean() < 1e-3
    # the sensor's force-norm-weighted point is within millimetres of the CoP
    assert np.nanmax(np.abs(sensor_cop_x_m(bm, r) - tr.cop_x_m)) < 0.005
    # an independent CoP: the foot's moment balance about the ankle from the recorded torque and ground force
    np.testing.assert_allclose(balance_cop_x_m(bm, r)[tr.valid], tr.cop_x_m[tr.valid], atol=5e-4)


def test_sole_points_match_mujoco_geometry(model_cache):
    bm = model_cache("one_link")
    m = bm.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    for _ in range(5):
        pose = rng.uniform([-0.2, -0.05, -0.4], [0.2, 0.05, 0.4])
        d.qpos[bm.root_qpos_adr] = pose
        mujoco.mj_forward(m, d)
        g = bm.sole_geom_id
        size = m.geom_size[g]
        for u, sx in ((bm.foot.toe_m, 1), (-bm.foot.heel_m, -1)):
            corner = d.geom_xpos[g] + d.geom_xmat[g].reshape(3, 3) @ np.array([sx * size[0], 0, -size[2]])
            np.testing.assert_allclose(sole_point_world(bm, pose, u), corner[[0, 2]], atol=1e-12)


def test_friction_and_errors(model_cache):
    bm = model_cache("one_link")
    assert friction_coefficient(bm) == pytest.approx(1.0)
    r = simulate(bm, make_controller("lqr", bm), [None], config=SimConfig(horizon_s=0.1, nthread=1, record=False))
    with pytest.raises(MjBalanceError, match="record=True"):
        contact_trace(bm, r, [None])
    pinned = model_cache("one_link", "pinned")
    with pytest.raises(MjBalanceError, match="contact foot"):
        contact_trace(pinned, r, [None])


def test_slip_is_zero_standing_and_the_slide_under_a_large_push(model_cache):
    bm = model_cache("one_link")
    m_total = bm.total_mass_kg
    mu = friction_coefficient(bm)
    pushes = [
        None,
        Push("constant", 0.7 * mu * m_total * G, 1, "body+0"),
        Push("constant", 1.3 * mu * m_total * G, 1, "body+0"),
    ]
    r = simulate(bm, make_controller("lqr", bm), pushes, config=SimConfig(horizon_s=0.3, nthread=1))
    tr = contact_trace(bm, r, pushes)
    slip = np.abs(np.where(tr.valid, tr.slip_m, 0)).max(axis=1)
    assert slip[0] < 1e-5
    assert slip[1] < 1e-3
    assert slip[2] > 0.02
    # friction use saturates at 1 while sliding, and stays near F_push / (mu M g) when holding
    assert tr.friction_use[1, 10] == pytest.approx(0.7, abs=0.05)
    assert tr.friction_use[2][tr.valid[2] & tr.in_contact[2]].max() == pytest.approx(1.0, abs=0.02)


def test_cop_penalty_is_zero_inside_and_positive_on_the_edge(model_cache):
    bm = model_cache("one_link")
    short = load_model("one_link", foot_length=0.1)
    push = Push("impulse", 10, -1, "head")
    quiet = simulate(bm, make_controller("lqr", bm), [None], config=SimConfig(horizon_s=1.0, nthread=1))
    assert cop_penalty(bm, quiet)[0] == 0.0
    tilted = simulate(short, make_controller("lqr", short), [push], config=SimConfig(horizon_s=1.0, nthread=1))
    assert cop_penalty(short, tilted)[0] > 0.1
    pinned = model_cache("one_link", "pinned")
    assert cop_penalty(pinned, quiet)[0] == 0.0
    assert C.CONTROL_PERIOD_S == 0.01
