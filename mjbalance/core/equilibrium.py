"""Desired states: upright for an impulse, the leaning equilibrium for a constant push (paper 1.2).

- Impulsive push: the desired state is upright at rest (every angle 0).
- Constant push, one link: the paper's eq. (4), tan(theta_d) = F h / (m g l_cm), leaning *into* the push (a push
  toward +x gives theta_d > 0, a backward lean under this package's sign rule) with zero ankle torque.
- Constant push, more links: with n joints there is an (n-1)-dimensional family of postures with zero ankle torque,
  so the paper's words do not pick one. **Rule used here (least static effort):** among the postures inside the joint
  limits whose static ankle torque is zero, take the one with the least sum over the other joints of
  (tau_j / tau_max_j)^2, every static torque within its bound. When the passive posture (every joint torque zero)
  lies inside the limits it is the answer; for four_link it keeps the hanging arm vertical, as the paper does.
  Static torques come from MuJoCo's own inverse dynamics at rest: tau = qfrc_bias - J_x(site)^T F (gravity and the
  push moment through the site's translational Jacobian), on the pinned body (the foot does not enter the joint
  equilibrium). When no such posture lies within the joint and torque limits, ``NoEquilibriumError`` says so.
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np
import scipy.optimize

from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError

LIMIT_MARGIN_RAD = 0.02
"""The equilibrium must keep this far inside every joint range, so the robot can settle there without the
simulator's state-constraint check firing on a small overshoot."""
TORQUE_TOLERANCE_NM = 1e-6
"""Largest static ankle torque accepted as zero."""


class NoEquilibriumError(MjBalanceError):
    """No posture with zero ankle torque lies within the joint limits (and torque bounds) for this push."""


def one_link_angle_rad(force_n: float, height_m: float, mass_kg: float, com_height_m: float, g: float) -> float:
    """The paper's eq. (4): theta_d = arctan(F h / (m g l_cm)), positive (leaning back) for a push toward +x."""
    return math.atan(force_n * height_m / (mass_kg * g * com_height_m))


@functools.lru_cache(maxsize=16)
def _pinned(name: str) -> BalanceModel:
    return load_model(name, foot="pinned")


@functools.lru_cache(maxsize=16)
def _data(name: str) -> mujoco.MjData:
    return mujoco.MjData(_pinned(name).model)


def static_torques(bm: BalanceModel, q: np.ndarray, force_n: float, location: str) -> np.ndarray:
    """Joint torques (n,) that hold posture ``q`` at rest under a horizontal force at ``location`` (pinned body)."""
    pb = _pinned(bm.name)
    m = pb.model
    d = _data(bm.name)
    d.qpos[pb.qpos_adr] = q
    mujoco.mj_forward(m, d)
    body, point = pb.push_point(location)
    world = d.xpos[body] + d.xmat[body].reshape(3, 3) @ point
    jacp = np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jacp, None, world, body)
    return d.qfrc_bias[pb.dof_adr] - jacp[0, pb.dof_adr] * force_n


def holding_posture(bm: BalanceModel, q_from: np.ndarray, force_n: float, location: str,
                    torque_reserve: float = 0.05, margin_rad: float = 0.0) -> np.ndarray | None:  # fmt: skip
    """The posture nearest ``q_from`` (Euclidean, rad) at which the pinned body holds still under a constant
    ``force_n`` at ``location``: static torques (``static_torques``) within (1 - ``torque_reserve``) of the limits,
    angles within the ranges less ``margin_rad``. ``q_from`` itself where it is such a posture (with the foot pinned
    every posture is an equilibrium under its static torques, so a recovery may rest where it ended); None where no
    such posture is found."""
    pb = _pinned(bm.name)
    q0 = np.asarray(q_from, float)
    lo = pb.joint_range_rad[:, 0] + margin_rad
    hi = pb.joint_range_rad[:, 1] - margin_rad
    cap = (1.0 - torque_reserve) * pb.torque_limit_nm

    def slack(q: np.ndarray) -> np.ndarray:
        return np.concatenate([cap - np.abs(static_torques(pb, q, force_n, location)), q - lo, hi - q])

    if np.all(slack(q0) >= 0):
        return q0.copy()
    res = scipy.optimize.minimize(lambda q: float(np.sum((q - q0) ** 2)), np.clip(q0, lo, hi), method="SLSQP",
                                  constraints=[{"type": "ineq", "fun": slack}], options={"maxiter": 200})  # fmt: skip
    return res.x if res.success and np.all(slack(res.x) >= -1e-6) else None


def desired_state(bm: BalanceModel, push: Push) -> np.ndarray:
    """The desired state x_d = (q_d, 0) of the paper's controller for this push (2n,)."""
    n = bm.n_joints
    x = np.zeros(2 * n)
    if push.kind == "impulse" or push.size == 0:
        return x
    x[:n] = equilibrium_posture(bm, push.force_n, push.location)
    return x


def equilibrium_posture(
    bm: BalanceModel, force_n: float, location: str, margin_rad: float = LIMIT_MARGIN_RAD
) -> np.ndarray:
    """Joint angles (n,) of the equilibrium under a constant horizontal force ``force_n`` (signed) at ``location``,
    at least ``margin_rad`` inside every joint range (with force 0: upright, or where upright is closer than that
    to a range, the least-effort posture with zero ankle torque that is not)."""
    bm.push_point(location)  # validates the location
    pb = _pinned(bm.name)
    lo = pb.joint_range_rad[:, 0] + margin_rad
    hi = pb.joint_range_rad[:, 1] - margin_rad
    tau_max = pb.torque_limit_nm
    what = f"{bm.name}: constant push {force_n:+g} N at {location}"
    if bm.n_joints == 1:
        body, point = pb.push_point(location)
        height = bm.site_height_m(location) if "+" not in location else float(point[2]) + _body_z(pb, body)
        g = -float(pb.model.opt.gravity[2])
        q = np.array([one_link_angle_rad(force_n, height, pb.body_mass_kg, pb.com_height_m, g)])
    else:
        found = _least_effort(pb, force_n, location, lo, hi, tau_max)
        if found is None:
            raise NoEquilibriumError(f"{what}: no posture with zero ankle torque lies within the joint limits")
        q = found
    tau = static_torques(pb, q, force_n, location)
    if not (np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)):
        raise NoEquilibriumError(
            f"{what}: the equilibrium {np.round(q, 4).tolist()} rad lies outside the joint limits "
            f"(less {margin_rad} rad margin)"
        )
    if abs(tau[0]) > 1e-4 * max(1.0, abs(force_n)) or np.any(np.abs(tau) > tau_max + 1e-6):
        raise NoEquilibriumError(f"{what}: no posture with zero ankle torque within the torque bounds")
    return q


@functools.lru_cache(maxsize=4096)
def cached_equilibrium_posture(model: str, force_n: float, location: str, margin_rad: float) -> np.ndarray | None:
    """``equilibrium_posture`` of the pinned ``model``, cached by its arguments (callers that solve the same
    posture many times, such as the online controller's rest targets), or None where there is none."""
    try:
        return equilibrium_posture(_pinned(model), force_n, location, margin_rad=margin_rad)
    except NoEquilibriumError:
        return None


def rest_desired_state(
    bm: BalanceModel, gains: np.ndarray, force_n: float, location: str, margin_rad: float
) -> np.ndarray | None:
    """The desired state (2n,) with which tau = -K (x - x_d) holds the robot at rest under a constant ``force_n`` at
    ``location``, at the least-effort posture q_r ``margin_rad`` inside every range (``equilibrium_posture``):
    -K_q (q_r - q_d) = the static torques at q_r, so q_d = q_r + K_q^-1 tau_static(q_r). Zeros when q_r is
    upright; None when there is no such posture."""
    n = bm.n_joints
    q_rest = cached_equilibrium_posture(bm.name, float(force_n), location, float(margin_rad))
    if q_rest is None:
        return None
    target = np.zeros(2 * n)
    if np.any(q_rest):
        k_q = np.asarray(gains, float)[:, :n]
        target[:n] = q_rest + np.linalg.solve(k_q, static_torques(bm, q_rest, float(force_n), location))
    return target


def _body_z(pb: BalanceModel, body: int) -> float:
    d = pb._stand_data
    return float(d.xpos[body][2] - pb.ankle_pos[2])


def _least_effort(
    pb: BalanceModel, force_n: float, location: str, lo: np.ndarray, hi: np.ndarray, tau_max: np.ndarray
) -> np.ndarray | None:
    """Least sum of (tau_j/tau_max_j)^2 over the non-ankle joints, ankle torque zero, inside the limits."""

    def effort(q: np.ndarray) -> float:
        t = static_torques(pb, q, force_n, location) / tau_max
        return float(np.sum(t[1:] ** 2))

    def ankle(q: np.ndarray) -> float:
        return float(static_torques(pb, q, force_n, location)[0] / tau_max[0])

    # start from the passive posture found by Newton on all torques (it is the answer when inside the limits)
    q = np.zeros(pb.n_joints)
    passive = False
    for _ in range(50):
        t = static_torques(pb, q, force_n, location)
        if np.max(np.abs(t)) < 1e-10:
            passive = True
            break
        jac = np.empty((pb.n_joints, pb.n_joints))
        for j in range(pb.n_joints):
            dq = np.zeros(pb.n_joints)
            dq[j] = 1e-6
            jac[:, j] = (static_torques(pb, q + dq, force_n, location) - t) / 1e-6
        try:
            step = np.linalg.solve(jac, -t)
        except np.linalg.LinAlgError:
            break
        q = q + np.clip(step, -0.3, 0.3)
    if passive and np.all(q >= lo) and np.all(q <= hi):
        return q  # every static torque zero inside the limits: no posture takes less effort
    starts = [np.clip(q, lo, hi), np.zeros(pb.n_joints)]
    best = None
    for q0 in starts:
        res = scipy.optimize.minimize(
            effort,
            q0,
            method="SLSQP",
            bounds=list(zip(lo, hi, strict=True)),
            constraints=[{"type": "eq", "fun": ankle}],
            options={"maxiter": 200, "ftol": 1e-12},
        )
        if abs(ankle(res.x)) * pb.torque_limit_nm[0] > TORQUE_TOLERANCE_NM * max(1.0, abs(force_n)):
            continue
        if best is None or effort(res.x) < effort(best):
            best = np.clip(res.x, lo, hi)
    return best
