"""Exact one-link bounds: the largest push any controller could recover, from the pendulum's phase curve.

``exact`` (one_link): the pinned-or-footed inverted pendulum is a one-degree-of-freedom system, so the best any
controller can do against a push is to brake as hard as the limits allow from the first instant (a comparison
argument on the phase curve: the smallest angular acceleration at every state gives the lowest speed at every
angle). The brake is the ankle torque limit, and with a real foot also the largest torque that keeps the centre of
pressure (CoP) on the sole and the ground force in the friction cone (both affine in the torque, derived below).
A push is recoverable iff the lean stops at an angle where the body can still be held statically and inside the
joint range; the impulse is bisected on that test. A constant push that starts on the upright body is recoverable
iff the upright body can be held at its start: the closed form ``tau_max / h`` (pinned), and with a foot also
``(M g d_toe - m_f g x_f) / (h + h_ankle)`` (CoP) and ``mu M g`` (friction, the steady state). The same argument
with no torque until a later start (``late_brake_recovered``) gives what a controller that brakes only once it has
seen the push can recover (``mjbalance.detection``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import mujoco
import mujoco.batch
import numpy as np
import scipy.integrate
import scipy.optimize

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel
from mjbalance.errors import MjBalanceError

KINDS: tuple[str, ...] = ("impulse", "constant")
UNITS: dict[str, str] = {"impulse": "N.s", "constant": "N"}

_BISECT_REL_TOL = 1e-5
"""Relative width at which the one-link impulse bisection stops (far below any physical uncertainty)."""


@dataclass(frozen=True)
class Bound:
    """The largest recoverable push of one kind, site and direction.

    Attributes:
        bound: push size (N.s for an impulse, N for a constant push), >= 0.
        unit: ``N.s`` or ``N``.
        method: ``exact`` (one_link closed form / integration) or ``trajopt`` (trajectory optimization).
        model, foot, kind, site, direction: what it is the bound of.
        limited_by: what stops a larger push (``ankle_torque``, ``cop_toe``, ``friction``, ``trajopt`` ...).
        details: convergence details and the pieces of the closed form (JSON-ready).
    """

    bound: float
    unit: str
    method: str
    model: str
    foot: str
    kind: str
    site: str
    direction: int
    limited_by: str
    details: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------------------------------------------
# the one-link pendulum, from the compiled model
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PendulumParams:
    """The one-link body seen from its ankle, in the frame of the push (x points the way the push goes).

    Attributes:
        mass_kg: mass above the ankle.
        inertia_ankle_kgm2: moment of inertia about the ankle axis.
        com_m: (x, z) of the body's CoM relative to the ankle, upright.
        point_m: (x, z) of the push point relative to the ankle, upright.
        torque_limit_nm: ankle torque bound.
        lean_limit_rad: joint range in the push's direction (how far it may lean with the push).
        gravity_m_s2: |g| of the model.
        foot_mass_kg, foot_com_x_m: the foot's mass and CoM x (push frame) relative to the point under the ankle.
        ankle_height_m: ankle above the sole.
        toe_m, heel_m: sole reach ahead (push side) and behind (0 / inf when pinned).
        friction: sliding friction of the sole (inf when pinned).
        pinned: no foot constraints.
    """

    mass_kg: float
    inertia_ankle_kgm2: float
    com_m: tuple[float, float]
    point_m: tuple[float, float]
    torque_limit_nm: float
    lean_limit_rad: float
    gravity_m_s2: float
    foot_mass_kg: float
    foot_com_x_m: float
    ankle_height_m: float
    toe_m: float
    heel_m: float
    friction: float
    pinned: bool


def _rot_y_inertia(inertia: np.ndarray, quat: np.ndarray) -> float:
    """The yy entry of a principal inertia rotated by quat into its parent (= world when upright)."""
    flat = np.zeros(9)
    mujoco.mju_quat2Mat(flat, quat)
    r = flat.reshape(3, 3)
    return float((r @ np.diag(inertia) @ r.T)[1, 1])


def pendulum_params(bm: BalanceModel, location: str, direction: int = 1) -> PendulumParams:
    """The one-link body's parameters from ``bm.model`` (body_mass, body_ipos, body_inertia, site positions)."""
    if bm.n_joints != 1:
        raise MjBalanceError(f"the exact bound needs one link; {bm.name} has {bm.n_joints} joints")
    m = bm.model
    body = bm.upper_body_id
    if m.body_subtreemass[body] != m.body_mass[body]:
        raise MjBalanceError("the one-link body must carry all the mass above the ankle")
    jnt = m.joint(bm.joint_names[0])
    anchor = m.jnt_pos[jnt.id]  # joint position in the body frame (the body frame is upright at the stand pose)
    mass = float(m.body_mass[body])
    com = m.body_ipos[body] - anchor
    inertia = _rot_y_inertia(m.body_inertia[body], m.body_iquat[body]) + mass * float(com[0] ** 2 + com[2] ** 2)
    pbody, point = bm.push_point(location)
    if pbody != body:
        raise MjBalanceError(f"push location {location!r} is not on the one-link body")
    point = point - anchor
    s = float(direction)
    lo, hi = bm.joint_range_rad[0]
    # negative ankle angle = lean toward +x: a +x push leans it by -angle, a -x push by +angle
    lean_limit = float(-lo if direction > 0 else hi)
    foot = bm.foot
    fid = bm.foot_body_id
    pinned = bm.foot_variant == "pinned"
    foot_com_x = float(m.body_ipos[fid][0]) * s
    toe, heel = (foot.toe_m, foot.heel_m) if direction > 0 else (foot.heel_m, foot.toe_m)
    return PendulumParams(
        mass_kg=mass,
        inertia_ankle_kgm2=inertia,
        com_m=(s * float(com[0]), float(com[2])),
        point_m=(s * float(point[0]), float(point[2])),
        torque_limit_nm=float(bm.torque_limit_nm[0]),
        lean_limit_rad=lean_limit,
        gravity_m_s2=float(-m.opt.gravity[2]),
        foot_mass_kg=float(m.body_mass[fid]),
        foot_com_x_m=foot_com_x,
        ankle_height_m=foot.ankle_height_m,
        toe_m=math.inf if pinned else toe,
        heel_m=math.inf if pinned else heel,
        friction=math.inf if pinned else float(m.geom_friction[bm.sole_geom_id][0]),
        pinned=pinned,
    )


def _rotate(v: tuple[float, float], theta: float) -> tuple[float, float, float, float, float, float]:
    """Point v (x, z) of the body leaned forward by theta: position, d/dtheta and d2/dtheta2."""
    x, z = v
    c, s = math.cos(theta), math.sin(theta)
    return (x * c + z * s, -x * s + z * c, -x * s + z * c, -x * c - z * s, -x * c - z * s, x * s - z * c)


def brake_interval(p: PendulumParams, theta: float, omega: float, force_n: float) -> tuple[float, float] | None:
    """The ankle torques (backward positive) that the limits allow at this state, or None if none does.

    Torque limit always; with a foot, the CoP on the sole and the ground force in the friction cone. With the body
    at angle theta (forward lean), the ground wrench on the static foot follows from the foot's balance:
        Gx = M_b a_cx - F,   Gz = M_b (g + a_cz) + m_f g,
        x_p Gz = h_a (F - M_b a_cx) + tau_b + x_f m_f g   (moments about the floor point under the ankle),
    and the body's CoM acceleration a_c = c'(theta) thetaddot + c''(theta) omega^2 is affine in tau_b through
        I thetaddot = M_b g x_c(theta) + F z_p(theta) - tau_b.
    So each constraint (x_p <= toe, x_p >= -heel, |Gx| <= mu Gz) is affine in tau_b.
    """
    lo, hi = -p.torque_limit_nm, p.torque_limit_nm
    if p.pinned:
        return lo, hi

    def wrench(tau: float) -> tuple[float, float, float]:
        cx, cz, dcx, dcz, ddcx, ddcz = _rotate(p.com_m, theta)
        px, pz = _rotate(p.point_m, theta)[:2]
        acc = (p.mass_kg * p.gravity_m_s2 * cx + force_n * pz - tau) / p.inertia_ankle_kgm2
        ax = dcx * acc + ddcx * omega**2
        az = dcz * acc + ddcz * omega**2
        gx = p.mass_kg * ax - force_n
        gz = p.mass_kg * (p.gravity_m_s2 + az) + p.foot_mass_kg * p.gravity_m_s2
        moment = p.ankle_height_m * (force_n - p.mass_kg * ax) + tau + p.foot_com_x_m * p.foot_mass_kg * p.gravity_m_s2
        return gx, gz, moment

    g0, g1 = np.array(wrench(0.0)), np.array(wrench(1.0))
    slope = g1 - g0
    # constraints a + b tau >= 0
    rows = [
        (p.toe_m * g0[1] - g0[2], p.toe_m * slope[1] - slope[2]),  # x_p <= toe
        (p.heel_m * g0[1] + g0[2], p.heel_m * slope[1] + slope[2]),  # x_p >= -heel
        (p.friction * g0[1] - g0[0], p.friction * slope[1] - slope[0]),  # Gx <= mu Gz
        (p.friction * g0[1] + g0[0], p.friction * slope[1] + slope[0]),  # -Gx <= mu Gz
    ]
    for a, b in rows:
        if abs(b) < 1e-15:
            if a < 0:
                return None
        elif b > 0:
            lo = max(lo, -a / b)
        else:
            hi = min(hi, -a / b)
    return (lo, hi) if lo <= hi else None


def _holdable(p: PendulumParams, theta: float, force_n: float) -> bool:
    """Can the body be held at rest at this lean (pushed by force_n) within every limit?"""
    cx = _rotate(p.com_m, theta)[0]
    pz = _rotate(p.point_m, theta)[1]
    need = p.mass_kg * p.gravity_m_s2 * cx + force_n * pz
    interval = brake_interval(p, theta, 0.0, force_n)
    return bool(interval is not None and interval[0] <= need <= interval[1])


def impulse_recovered(
    p: PendulumParams, impulse_ns: float, duration_s: float = C.IMPULSE_DURATION_S, max_time_s: float = 20.0
) -> tuple[bool, dict[str, float]]:
    """Does the hardest allowed brake stop the lean under this impulse at an angle where the body can be held?"""
    return late_brake_recovered(p, "impulse", impulse_ns, 0.0, duration_s, max_time_s)


def late_brake_recovered(
    p: PendulumParams,
    kind: str,
    size: float,
    brake_start_s: float = 0.0,
    duration_s: float = C.IMPULSE_DURATION_S,
    max_time_s: float = 20.0,
) -> tuple[bool, dict[str, float]]:
    """Zero ankle torque until ``brake_start_s``, the hardest brake the limits allow from then on: does the lean
    stop at an angle where the body can be held (under the push while it still acts, and without it once an
    impulse is over)?

    ``size`` is N.s for an impulse (its force acts for ``duration_s``), N for a constant push (it acts throughout).
    With one degree of freedom this is the best that any controller which does not brake before ``brake_start_s``
    can do (the comparison argument of the module docstring: the hardest brake gives the lowest speed at every
    angle). ``brake_start_s = 0`` is the exact bound's test. Returns (recovered, {t_stop_s, theta_stop_rad}).
    """
    if kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
    if not (math.isfinite(brake_start_s) and brake_start_s >= 0):
        raise MjBalanceError(f"the brake start must be a finite time >= 0 s, got {brake_start_s!r}")
    force = size / duration_s if kind == "impulse" else size
    push_end_s = duration_s if kind == "impulse" else math.inf

    def rhs(t: float, y: np.ndarray, f: float, braking: bool) -> list[float]:
        theta, omega = y
        tau = 0.0
        if braking:
            interval = brake_interval(p, theta, omega, f)
            tau = interval[1] if interval is not None else 0.0  # infeasible states end the run (event below)
        cx = _rotate(p.com_m, theta)[0]
        pz = _rotate(p.point_m, theta)[1]
        return [omega, (p.mass_kg * p.gravity_m_s2 * cx + f * pz - tau) / p.inertia_ankle_kgm2]

    def stopped(t: float, y: np.ndarray, f: float, braking: bool) -> float:
        return y[1] if braking else 1.0

    stopped.terminal, stopped.direction = True, -1  # type: ignore[attr-defined]

    def too_far(t: float, y: np.ndarray, f: float, braking: bool) -> float:
        return p.lean_limit_rad - y[0]

    too_far.terminal = True  # type: ignore[attr-defined]

    def infeasible(t: float, y: np.ndarray, f: float, braking: bool) -> float:
        interval = brake_interval(p, y[0], y[1], f)
        return 1.0 if interval is not None and (braking or interval[0] <= 0.0 <= interval[1]) else -1.0

    infeasible.terminal = True  # type: ignore[attr-defined]
    opts = {"rtol": 1e-10, "atol": 1e-12, "max_step": 0.01}
    events = [stopped, too_far] + ([] if p.pinned else [infeasible])
    info = {"t_stop_s": math.nan, "theta_stop_rad": math.nan}

    def rests(theta: float, f: float) -> bool:  # held here, and still held once an impulse is over
        return _holdable(p, theta, f) and (kind == "constant" or _holdable(p, theta, 0.0))

    cuts = sorted({t for t in (brake_start_s, push_end_s) if 0.0 < t < max_time_s} | {max_time_s})
    t0, y = 0.0, np.zeros(2)
    for t1 in cuts:
        braking = t0 >= brake_start_s - 1e-12
        f = force if t0 < push_end_s - 1e-12 else 0.0
        if braking and y[1] <= 0.0 and rests(y[0], f):  # at rest where it can be held (upright, a small push)
            info.update(t_stop_s=t0, theta_stop_rad=float(y[0]))
            return True, info
        sol = scipy.integrate.solve_ivp(rhs, (t0, t1), y, args=(f, braking), events=events, **opts)
        if sol.status == 1:  # an event ended the run
            if sol.t_events[0].size:  # stopped: held there if the limits allow it
                info.update(t_stop_s=float(sol.t[-1]), theta_stop_rad=float(sol.y[0, -1]))
                return rests(float(sol.y[0, -1]), f), info
            return False, info
        t0, y = t1, sol.y[:, -1]
    return False, info


_EXACT: dict[tuple[str, str, str, str, int], Bound] = {}


def exact_one_link(bm: BalanceModel, kind: str, location: str, direction: int = 1) -> Bound:
    """The exact bound of the one-link model (pinned or on its foot); memoized by the model's fingerprint."""
    key = (bm.fingerprint, repr(bm.foot), kind, location, direction)
    if key not in _EXACT:
        _EXACT[key] = _exact_one_link(bm, kind, location, direction)
    return _EXACT[key]


def _exact_one_link(bm: BalanceModel, kind: str, location: str, direction: int = 1) -> Bound:
    p = pendulum_params(bm, location, direction)
    g = p.gravity_m_s2
    cx0, _ = p.com_m
    px0, h = p.point_m
    total_mass = p.mass_kg + p.foot_mass_kg
    common = {
        "mass_kg": p.mass_kg,
        "inertia_ankle_kgm2": p.inertia_ankle_kgm2,
        "com_height_m": p.com_m[1],
        "push_height_m": h,
        "torque_limit_nm": p.torque_limit_nm,
    }
    if kind == "constant":
        pieces = {"ankle_torque": (p.torque_limit_nm - p.mass_kg * g * cx0) / h}
        if not p.pinned:
            lever = h + p.ankle_height_m
            pieces["cop_toe"] = (p.toe_m * total_mass * g - p.foot_com_x_m * p.foot_mass_kg * g
                                 - p.mass_kg * g * cx0) / lever  # fmt: skip
            pieces["friction"] = p.friction * total_mass * g
        limited_by = min(pieces, key=lambda k: pieces[k])
        value = max(0.0, pieces[limited_by])
        # the equilibrium the robot then leans to must lie inside the joint range (paper eq. 4)
        lean = math.atan2(value * h, p.mass_kg * g * p.com_m[1])
        details = {**common, "pieces_n": pieces, "equilibrium_lean_rad": lean,
                   "formula": "min(tau_max/h, (M g d_toe - m_f g x_f)/(h + h_ankle), mu M g)"}  # fmt: skip
        if lean > p.lean_limit_rad:
            raise MjBalanceError("the constant-push equilibrium lies outside the joint range; no closed form")
        return Bound(value, UNITS[kind], "exact", bm.name, bm.foot_variant, kind, location, direction, limited_by,
                     details)  # fmt: skip
    if kind != "impulse":
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
    lo, hi = 0.0, 1.0
    while impulse_recovered(p, hi)[0]:
        lo, hi = hi, 2 * hi
        if hi > 1e6:
            raise MjBalanceError("impulse bound did not close below 1e6 N.s")
    steps = 0
    while hi - lo > _BISECT_REL_TOL * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if impulse_recovered(p, mid)[0] else (lo, mid)
        steps += 1
    ok, info = impulse_recovered(p, lo)
    # what binds at the bound: the torque limit, unless the foot constraints cut the brake somewhere
    limited_by = "ankle_torque"
    if not p.pinned:
        interval = brake_interval(p, 0.0, 0.0, lo / C.IMPULSE_DURATION_S)
        if interval is None or interval[1] < p.torque_limit_nm - 1e-9:
            limited_by = "foot"
    theta_star = math.asin(min(1.0, p.torque_limit_nm / (p.mass_kg * g * math.hypot(*p.com_m))))
    details = {**common, "bisection_steps": steps, "bisection_rel_tol": _BISECT_REL_TOL,
               "theta_stop_rad": info["theta_stop_rad"], "t_stop_s": info["t_stop_s"],
               "theta_star_rad": theta_star, "duration_s": C.IMPULSE_DURATION_S}  # fmt: skip
    return Bound(lo, UNITS[kind], "exact", bm.name, bm.foot_variant, kind, location, direction, limited_by, details)


# ---------------------------------------------------------------------------------------------------------------
# trajectory optimization (direct shooting) for every model
# ---------------------------------------------------------------------------------------------------------------
