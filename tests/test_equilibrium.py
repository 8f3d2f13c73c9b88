"""Desired states: the paper's eq. (4) for one link, the least-effort rule for more, and no equilibrium reported."""

import math

import numpy as np
import pytest

from mjbalance.core.equilibrium import (
    LIMIT_MARGIN_RAD,
    NoEquilibriumError,
    desired_state,
    equilibrium_posture,
    one_link_angle_rad,
    static_torques,
)
from mjbalance.core.pushes import Push


@pytest.mark.parametrize("force", [5.0, 20.0, 38.0, -30.0])
@pytest.mark.parametrize("site", ["head", "chest"])
def test_one_link_is_eq4_and_holds_with_zero_ankle_torque(model_cache, force, site):
    bm = model_cache("one_link", "pinned")
    q = equilibrium_posture(bm, force, site)
    g = 9.81  # the MJCF's gravity
    h, m, l_cm = bm.site_height_m(site), bm.body_mass_kg, bm.com_height_m
    assert q[0] == pytest.approx(math.atan(force * h / (m * g * l_cm)), abs=1e-12)
    assert q[0] == pytest.approx(one_link_angle_rad(force, h, m, l_cm, g))
    # a push toward +x: lean back (positive under the package's sign rule)
    assert np.sign(q[0]) == np.sign(force)
    # independent check: MuJoCo's inverse dynamics at rest needs no ankle torque there, and does at upright
    assert abs(static_torques(bm, q, force, site)[0]) < 1e-9
    assert static_torques(bm, np.zeros(1), force, site)[0] == pytest.approx(force * h, rel=1e-9)  # holds the push back


@pytest.mark.parametrize("name", ["two_link", "three_link", "four_link"])
@pytest.mark.parametrize("force", [20.0, -20.0])
def test_multi_link_zero_ankle_torque_within_limits(model_cache, name, force):
    bm = model_cache(name, "pinned")
    q = equilibrium_posture(bm, force, "head")
    tau = static_torques(bm, q, force, "head")
    assert abs(tau[0]) < 1e-6
    assert np.all(q >= bm.joint_range_rad[:, 0] + LIMIT_MARGIN_RAD - 1e-9)
    assert np.all(q <= bm.joint_range_rad[:, 1] - LIMIT_MARGIN_RAD + 1e-9)
    assert np.all(np.abs(tau) <= bm.torque_limit_nm)
    # leaning into the push: the whole body's CoM moves against the push (backward for +x)
    assert np.sign(q[0]) == np.sign(force)


def test_two_link_passive_equilibrium_has_zero_torque_everywhere(model_cache):
    bm = model_cache("two_link", "pinned")
    q = equilibrium_posture(bm, 30.0, "head")
    assert np.max(np.abs(static_torques(bm, q, 30.0, "head"))) < 1e-6


def test_four_link_keeps_the_arm_vertical(model_cache):
    bm = model_cache("four_link", "pinned")
    q = equilibrium_posture(bm, 40.0, "head")
    # all hinges turn about the same axis, so the arm's absolute angle is the sum of the joint angles
    assert abs(q.sum()) < 1e-6
    assert abs(q[3]) > 0.05  # the shoulder does move to keep it so


def test_no_equilibrium_within_limits_says_so(model_cache):
    bm = model_cache("one_link", "pinned")
    # tan(0.79 - margin) m g l / h is about 265 N at the head
    with pytest.raises(NoEquilibriumError, match="outside the joint limits"):
        equilibrium_posture(bm, 300.0, "head")


def test_desired_state_impulse_is_upright_and_contact_uses_joint_angles(model_cache):
    bm = model_cache("two_link", "contact")
    assert np.all(desired_state(bm, Push("impulse", 10.0)) == 0)
    xd = desired_state(bm, Push("constant", 20.0, -1, "chest"))
    assert xd.shape == (4,) and np.all(xd[2:] == 0) and xd[0] < 0


def test_unknown_site(model_cache):
    bm = model_cache("one_link", "pinned")
    with pytest.raises(Exception, match="unknown site"):
        equilibrium_posture(bm, 10.0, "elbow")
