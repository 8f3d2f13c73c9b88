"""The four MJCF humanoids: the paper's numbers, one body plan, the foot, the pinned variant, names."""

import mujoco
import numpy as np
import pytest

from mjbalance import constants as C
from mjbalance.core.models import FOOT_PRESETS, foot_geometry, load_model
from mjbalance.errors import MjBalanceError

# The paper's masses (kg) and link lengths (m), Sections 1-4.
PAPER_MASS_KG = {"one_link": 48.97, "two_link": 19.5 + 29.5, "three_link": 5.78 + 13.7 + 29.5,
                 "four_link": 5.78 + 13.7 + 20.96 + 8.54}  # fmt: skip
PAPER_BODIES = {
    "one_link": {"body": 48.97},
    "two_link": {"leg": 19.5, "torso": 29.5},
    "three_link": {"shin": 5.78, "thigh": 13.7, "torso": 29.5},
    "four_link": {"shin": 5.78, "thigh": 13.7, "torso": 20.96, "arm": 8.54},
}
PAPER_HEAD_HEIGHT_M = {"one_link": 1.314, "two_link": 0.653 + 0.661, "three_link": 0.33 + 0.33 + 0.661,
                       "four_link": 0.33 + 0.33 + 0.661}  # fmt: skip
PAPER_LIMITS_RAD = {"ankle": (-0.52, 0.79), "hip": (-2.18, 0.52), "knee": (-0.01, 1.87)}
PAPER_TORQUE_NM = {"ankle": 50, "hip": 157, "knee": 245, "shoulder": 150}


@pytest.mark.parametrize("name", C.MODEL_NAMES)
def test_masses_lengths_and_limits_are_the_papers(name, model_cache):
    bm = model_cache(name)
    assert bm.body_mass_kg == pytest.approx(PAPER_MASS_KG[name], abs=1e-9)
    for body, mass in PAPER_BODIES[name].items():
        assert bm.model.body(body).mass[0] == pytest.approx(mass)
    assert bm.site_height_m("head") == pytest.approx(PAPER_HEAD_HEIGHT_M[name], abs=1e-9)
    for j, (lo, hi) in zip(bm.joint_names, bm.joint_range_rad, strict=True):
        if j in PAPER_LIMITS_RAD:
            assert (lo, hi) == pytest.approx(PAPER_LIMITS_RAD[j])
        assert bm.torque_limit_nm[bm.joint_names.index(j)] == PAPER_TORQUE_NM[j]
    assert bm.total_mass_kg == pytest.approx(bm.body_mass_kg + 1.0)


def _locked_com_and_inertia(bm):
    """Whole-body CoM height above the ankle and moment of inertia about the ankle (y axis), upright."""
    m, d = bm.model, mujoco.MjData(bm.model)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    ankle = bm.ankle_pos
    total, moment, inertia = 0.0, 0.0, 0.0
    for b in range(bm.upper_body_id, m.nbody):
        mass = m.body_mass[b]
        r = d.xipos[b] - ankle
        total += mass
        moment += mass * r[2]
        inertia += m.body_inertia[b][1] + mass * (r[0] ** 2 + r[2] ** 2)
    return moment / total, inertia


@pytest.mark.parametrize(
    ("larger", "smaller", "tol_m"),
    [
        # two_link -> one_link: the paper's numbers agree (same length 1.314 m; 49.0 vs 48.97 kg)
        ("two_link", "one_link", 1e-5),
        # four_link -> three_link: the arm is split out of the same torso
        ("four_link", "three_link", 1e-5),
        # three_link -> two_link: the paper's legs differ (0.66 m / 19.48 kg vs 0.653 m / 19.5 kg), so the CoM
        # may differ by the 7 mm the hip moves, no more
        ("three_link", "two_link", 0.008),
    ],
)
def test_locking_joints_gives_the_smaller_models_com(larger, smaller, tol_m, model_cache):
    com_l, inertia_l = _locked_com_and_inertia(model_cache(larger, "pinned"))
    com_s, inertia_s = _locked_com_and_inertia(model_cache(smaller, "pinned"))
    assert com_l == pytest.approx(com_s, abs=tol_m)
    # inertia about the ankle scales with mass and length^2: equal up to the same mismatch
    assert inertia_l == pytest.approx(inertia_s, rel=3 * tol_m / 0.75 + 1e-3)


def test_two_link_leg_is_the_lumped_shin_and_thigh(model_cache):
    """The anthropometric rule (mjcf/README.md): a coarser link is the lumped finer links, rescaled."""
    three = model_cache("three_link", "pinned").model
    shin, thigh = three.body("shin"), three.body("thigh")
    m = shin.mass[0] + thigh.mass[0]
    length = 0.66
    com = (shin.mass[0] * shin.ipos[2] + thigh.mass[0] * (0.33 + thigh.ipos[2])) / m
    inertia = (shin.inertia[1] + shin.mass[0] * (shin.ipos[2] - com) ** 2
               + thigh.inertia[1] + thigh.mass[0] * (0.33 + thigh.ipos[2] - com) ** 2)  # fmt: skip
    leg = model_cache("two_link", "pinned").model.body("leg")
    assert leg.ipos[2] / 0.653 == pytest.approx(com / length, rel=1e-5)
    assert leg.inertia[1] / (leg.mass[0] * 0.653**2) == pytest.approx(inertia / (m * length**2), rel=1e-5)


@pytest.mark.parametrize("name", C.MODEL_NAMES)
def test_every_model_has_sites_cameras_sensors_keyframe(name, model_cache):
    bm = model_cache(name)
    assert {"head", "chest", "hip"} <= set(bm.site_names)
    assert ("knee" in bm.site_names) == ("knee" in bm.joint_names)
    assert bm.model.ncam >= 2
    assert bm.model.sensor(C.FOOT_FLOOR_SENSOR).dim[0] == 10
    assert bm.model.key(C.STAND_KEY).qpos.shape == (bm.model.nq,)
    for i in range(bm.model.nbody):
        assert bm.model.body(i).name  # every object named
    assert [bm.model.actuator(i).name for i in range(bm.model.nu)] == list(bm.joint_names)


@pytest.mark.parametrize("name", C.MODEL_NAMES)
def test_joint_ranges_are_kept_but_not_enforced(name, model_cache):
    """A joint stop must never hold the robot up: no limit constraint exists even far past a range."""
    bm = model_cache(name, "pinned")
    assert not bm.model.jnt_limited.any()
    d = mujoco.MjData(bm.model)
    d.qpos[bm.qpos_adr] = bm.joint_range_rad[:, 0] - 0.3
    mujoco.mj_forward(bm.model, d)
    limit_rows = d.efc_type == mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT
    assert not limit_rows.any()
    assert np.all(bm.joint_range_rad[:, 0] < bm.joint_range_rad[:, 1])


def test_pinned_variant_is_the_same_body_welded(model_cache):
    contact, pinned = model_cache("two_link"), model_cache("two_link", "pinned")
    assert pinned.model.nq == contact.model.nq - 3
    assert pinned.root_qpos_adr is None and contact.root_qpos_adr is not None
    assert pinned.body_mass_kg == contact.body_mass_kg
    assert pinned.fingerprint != contact.fingerprint
    assert pinned.model.body_weldid[pinned.foot_body_id] == 0  # welded to the world


def test_contact_foot_rests_on_the_floor(model_cache):
    bm = model_cache("one_link")
    d = mujoco.MjData(bm.model)
    mujoco.mj_resetDataKeyframe(bm.model, d, 0)
    mujoco.mj_forward(bm.model, d)
    sl = bm.sensor_slice(C.FOOT_FLOOR_SENSOR)
    normal = d.sensordata[sl][3]
    weight = bm.total_mass_kg * -bm.model.opt.gravity[2]
    assert normal == pytest.approx(weight, rel=1e-3)  # settled: the floor carries the whole robot
    assert d.sensordata[sl][0] == 4  # four box corners


def test_foot_geometry_parameters_and_presets():
    bm = load_model("one_link", foot_length=0.30)
    assert bm.model.geom_size[bm.sole_geom_id][0] == pytest.approx(0.15)
    assert bm.foot.toe_m == bm.foot.heel_m == pytest.approx(0.15)
    human = load_model("one_link", foot="human")
    assert human.foot == FOOT_PRESETS["human"]
    assert human.model.geom_pos[human.sole_geom_id][0] == pytest.approx((0.20 - 0.05) / 2)
    g = foot_geometry(foot_length=0.2, heel_length=0.05)
    assert (g.toe_m, g.heel_m) == pytest.approx((0.15, 0.05))
    assert load_model("one_link", foot_length=0.30).fingerprint != load_model("one_link").fingerprint


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"name": "five_link"}, "unknown model 'five_link'; valid: one_link, two_link, three_link, four_link"),
        ({"name": "one_link", "foot": "glued"}, "unknown foot 'glued'; valid: contact, pinned, human"),
        ({"name": "one_link", "foot_length": 0.1, "heel_length": 0.2}, "heel length must be shorter"),
        ({"name": "one_link", "foot_length": -0.1}, "foot_length must be a finite positive"),
        ({"name": "one_link", "heel_length": float("nan")}, "heel_length must be a finite positive"),
    ],
)
def test_bad_model_input_is_one_clear_error(kwargs, message):
    with pytest.raises(MjBalanceError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_model(**kwargs)


def test_unknown_site_lists_the_valid_ones(model_cache):
    with pytest.raises(MjBalanceError, match="unknown site for two_link 'knee'; valid: head, chest, hip"):
        model_cache("two_link").site_id("knee")


@pytest.mark.parametrize(
    "change",
    [
        lambda m: setattr(m.opt, "integrator", int(mujoco.mjtIntegrator.mjINT_RK4)),
        lambda m: setattr(m.opt, "iterations", m.opt.iterations + 1),
        lambda m: m.actuator_gear.__setitem__((0, 0), 2.0 * m.actuator_gear[0, 0]),
        lambda m: m.dof_damping.__setitem__(0, m.dof_damping[0] + 0.1),
        lambda m: m.geom_solref.__setitem__((0, 0), 2.0 * m.geom_solref[0, 0]),
    ],
)
def test_fingerprint_covers_physics_options_actuators_and_damping(change) -> None:
    """A table's gains are refused on a model stepped by another integrator or solver, or with other actuators or
    damping: each such change moves the fingerprint, an untouched copy does not."""
    import copy

    from mjbalance.core.models import model_fingerprint

    bm = load_model("two_link", foot="contact")
    same = copy.deepcopy(bm.model)
    assert model_fingerprint(same, bm.foot_variant) == bm.fingerprint
    changed = copy.deepcopy(bm.model)
    change(changed)
    assert model_fingerprint(changed, bm.foot_variant) != bm.fingerprint
