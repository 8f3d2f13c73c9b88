"""Contact verdicts held to the foot's closed forms: tilt above M g d_heel, slip above mu M g, a too-short foot."""

from dataclasses import dataclass

import numpy as np
import pytest

from mjbalance.contact.checks import COP_MARGIN_MIN_M, PITCH_MAX_RAD, Thresholds, check_result
from mjbalance.contact.readouts import friction_coefficient
from mjbalance.control.registry import make_controller
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate

G = 9.81
HEEL_M = 0.03  # a short heel: M g d_heel is about 14.7 N.m for the 50 kg one-link robot


@dataclass
class ConstantTorque:
    """Holds one ankle torque from the start (the body falls; the foot's reaction is what the test reads)."""

    torque_nm: float

    def reset(self, n_cases: int) -> None:
        pass

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return np.full((len(q), 1), self.torque_nm)


def _names(verdict):
    return {r.split(":")[0] for r in verdict.reasons}


@pytest.fixture(scope="module")
def short_heel():
    return load_model("one_link", heel_length=HEEL_M)


def test_torque_above_mg_dheel_tilts_the_foot_within_a_few_steps(short_heel):
    bm = short_heel
    limit = bm.total_mass_kg * G * HEEL_M
    # a negative ankle torque turns the body forward and presses the heel (CoP = tau / (M g) < 0)
    r = simulate(bm, ConstantTorque(-1.5 * limit), [None], config=SimConfig(horizon_s=0.2, nthread=1))
    v = check_result(bm, r, [None])[0]
    assert v.verdict == "violated"
    assert "foot_tilt" in _names(v)
    tilt_at = float(next(r.split("t=")[1].split(" ")[0] for r in v.reasons if r.startswith("foot_tilt")))
    assert tilt_at <= 0.03, "three control steps"
    assert v.min_cop_margin_m < 0.001, "the CoP sits on the heel edge while the foot rolls"


def test_torque_well_below_mg_dheel_keeps_it_flat(short_heel):
    bm = short_heel
    limit = bm.total_mass_kg * G * HEEL_M
    r = simulate(bm, ConstantTorque(-0.5 * limit), [None], config=SimConfig(horizon_s=0.2, nthread=1))
    v = check_result(bm, r, [None])[0]
    assert v.verdict == "holds", v.reasons
    assert v.max_pitch_rad < PITCH_MAX_RAD
    # quasi-static CoP: tau / (M g) behind the ankle, and the dynamic part only adds to it
    assert v.min_cop_margin_m < HEEL_M - 0.5 * HEEL_M + 0.002


def test_push_above_mu_mg_slips_and_below_holds():
    bm = load_model("one_link")
    mu_mg = friction_coefficient(bm) * bm.total_mass_kg * G
    # at the ankle (0 m up the body): the push's moment about the floor is small, so the foot slides before it tilts
    pushes = [Push("constant", 1.3 * mu_mg, 1, "body+0"), Push("constant", 0.7 * mu_mg, 1, "body+0")]
    r = simulate(bm, make_controller("lqr", bm), pushes, config=SimConfig(horizon_s=0.3, nthread=1))
    over, under = check_result(bm, r, pushes)
    assert over.verdict == "violated" and "slip" in _names(over)
    assert over.max_friction_use == pytest.approx(1.0, abs=0.02)
    assert under.verdict == "holds", under.reasons
    assert under.max_slip_m < 1e-3


def test_too_short_foot_under_a_large_push_is_violated_by_tilt():
    push = Push("impulse", 10, -1, "head")
    short = load_model("one_link", foot_length=0.10)  # 0.05 m each way: M g d = 24.5 N.m < 50 N.m
    r = simulate(short, make_controller("lqr", short), [push], config=SimConfig(horizon_s=2.0, nthread=1))
    v = check_result(short, r, [push])[0]
    assert v.verdict == "violated"
    assert {"foot_tilt", "cop_margin"} <= _names(v)
    assert v.max_ankle_torque_nm > short.total_mass_kg * G * 0.05


def test_same_push_on_the_default_foot_holds():
    push = Push("impulse", 10, -1, "head")
    bm = load_model("one_link")
    r = simulate(bm, make_controller("lqr", bm), [push], config=SimConfig(horizon_s=2.0, nthread=1))
    v = check_result(bm, r, [push])[0]
    assert v.verdict == "holds", v.reasons
    assert COP_MARGIN_MIN_M <= v.min_cop_margin_m < 0.03
    assert v.max_ankle_torque_nm == pytest.approx(50.0)


def test_thresholds_are_applied_and_a_fall_is_a_violation():
    bm = load_model("one_link")
    lean = LinearFeedback(gains=2 * solve_lqr(bm).gains, desired_state=np.array([-0.04, 0.0]))
    r = simulate(bm, lean, [None], config=SimConfig(horizon_s=1.0, nthread=1))
    assert check_result(bm, r, [None])[0].holds
    strict = check_result(bm, r, [None], Thresholds(pitch_max_rad=1e-5, cop_margin_min_m=0.2))[0]
    assert _names(strict) == {"foot_tilt", "cop_margin"}
    falls = simulate(
        bm, make_controller("lqr", bm), [Push("constant", 60, 1, "head")], config=SimConfig(horizon_s=2.0, nthread=1)
    )
    v = check_result(bm, falls, [Push("constant", 60, 1, "head")])[0]
    assert falls.failed[0] and v.verdict == "violated"
    assert any(r.startswith(f"fell: {falls.fail_reason[0]}") for r in v.reasons)
