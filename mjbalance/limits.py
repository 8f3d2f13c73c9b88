"""Physical bounds: the largest push that any controller could recover, with the same torque and joint limits.

Two methods, both read every number from the compiled ``MjModel`` (masses, CoM, inertia, site positions, limits):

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

``trajopt`` (two_link to four_link, and one_link as its check): direct shooting over piecewise-constant joint
torques (knots every ``knot_s``) within the torque limits, simulated with ``mujoco.batch`` on the pinned model like
``mjbalance.sim`` (0.01 s control periods, 2 ms physics steps; the push is a horizontal world-x force at the moving
push point, a site actuator with a world reference site). The torque over each knot is u_ff - K x(t_knot) (K: the
LQR gain of the knot-sampled system), which spans every piecewise-constant torque history but keeps single shooting
through the unstable robot well conditioned; |torque| <= tau_max is a constraint per knot. SLSQP (finite-difference
gradients, one batch per gradient) first finds a feasible trajectory for a start push, then maximizes the push in
rounds, each allowed to raise it by at most ``_TRUST`` over the last feasible one. Constraints: (i) every joint inside
its range at every control period, (ii) at the horizon nearly at rest (|qdot| <= ``rest_speed_rad_s``) in a posture
whose static holding torques (with the push, for a constant one) are within ``1 - torque_margin`` of the limits,
(iii) with a foot, the CoP of the ground wrench (a force/torque sensor on the welded foot, at the floor under the
ankle) on the sole and the wrench in the friction cone at every control period and in the final static posture.
Several starts (the LQR alone under two push sizes, then perturbed feed-forward); the bound is the largest push over
all starts whose constraints hold within ``feasibility_tol``, replayed in ``mjbalance.sim`` as a check. A found
trajectory is a certificate that the push can be recovered (by a controller that knows the push), so this bound is
exact from below only if the optimizer found the global optimum: a controller that beats it reveals a better
trajectory the optimizer missed, not a violation of physics. Convergence check: on one_link it recovers the exact
bound within 1% (tests).

Starts. The knot-LQR starts above (``TrajoptConfig()``, 2 s) made the shipped two_link bounds; on three_link and
four_link they ended below what the LQR and the push table already recover (the knee sits 0.01 rad from its range
at upright, and a 0.1 s knot-sampled LQR does not hold it there). So every multi-link bound now also starts from the
**best verified controller** (``controller_start``: the larger of the LQR's and the push table's simulated max push,
with that controller's gains and desired state): the torque is then clip(u_ff(knot) - K (x(t) - x_d)) every control
period, exactly the simulator's controller when u_ff = 0, so the start is feasible up to the constraints' margins
and the push only grows from there (``CONTROLLER_CONFIG``, 3 s, constraint (ii) asking for rest at its end; the
max push itself now runs 6 s with a rest window, see ``maxpush``). Clipping zeroes the gradient
of a saturated torque, so this start climbs less far than an unclipped one could; the knot-LQR family keeps its
place as a certificate where it was computed. The default bound (``viability_bound`` without a config) is the
largest push any cached certificate recovers (``details["certificates"]``). The controller start on one_link climbs
from the table's 13.13 N.s to the exact 13.58 N.s (tests).

Every shipped multi-link head bound (two_link to four_link, both feet, both kinds and directions) has both
certificates cached (``mjbalance limits ... --knot-lqr`` computes the knot-LQR one). Measured on 14 Dec 2026: the
knot-LQR optimum raised three bounds, all pinned impulses to the left (two_link 15.16 -> 15.53 N.s, three_link 13.75
-> 13.80, four_link 11.94 -> 13.97); on the pinned foot to the right it stayed below the controller start (three_link
14.73 vs 16.55 N.s, four_link 13.62 vs 16.7); it found nothing for three_link's and four_link's constant pushes to
the left; and on the contact foot its optimum never replayed balanced, so there the controller start alone counts.
On 15 Dec 2026 the tables' pushes to the left on three_link and four_link moved (the stiff-knee start, see
``optimize``), and those controller-start bounds were computed again (``--refresh``): three_link pinned constant
40.55 -> 52.51 N, contact impulse 1.28 -> 11.66 N.s, contact constant 34.18 -> 35.70 N; four_link pinned impulse
13.97 -> 16.08 N.s, pinned constant 38.21 -> 55.57 N, contact impulse 8.6 -> 13.92 N.s, contact constant 36.58 ->
40.64 N.

Multi-link results are cached in ``data/limits_cache.json``, keyed by model fingerprint, MuJoCo version and the
method's configuration and version, and recomputed (on request) when any of them differ.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import mujoco.batch
import numpy as np
import scipy.integrate
import scipy.optimize

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_json
from mjbalance.models import BalanceModel, add_push_actuator, build_spec

CACHE_PATH = C.DATA_DIR / "limits_cache.json"
"""Cached trajectory-optimization bounds (recomputed when the model fingerprint or MuJoCo version differ); it ships
with the package (``data/*.json``)."""

KINDS: tuple[str, ...] = ("impulse", "constant")
UNITS: dict[str, str] = {"impulse": "N.s", "constant": "N"}

TRAJOPT_VERSION = 3
"""Bump when the trajectory optimization changes, so that cached bounds are recomputed."""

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
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, quat)
    r = r.reshape(3, 3)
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


@dataclass(frozen=True)
class TrajoptConfig:
    """Direct shooting over piecewise-constant torques, solved by SLSQP.

    Attributes:
        horizon_s: time the robot has to come to rest.
        knot_s: torque knot spacing (a multiple of the 0.01 s control period, so the simulator can replay it).
        rest_speed_rad_s: largest joint speed at the horizon that counts as at rest.
        joint_margin_rad: joints stay this far inside their ranges (the simulator's replay, whose push is applied a
            little differently, then does not touch a limit the optimum rides on).
        torque_margin: the final posture must be held with at most (1 - margin) of each torque limit, so that a
            feedback controller has room to stabilize it.
        n_starts: knot-LQR starts (the LQR's responses to two pushes, then perturbed ones); 0 for none.
        maxiter: SLSQP iterations per feasibility search.
        fd_step: forward-difference step in the scaled variables (torque / limit, push / scale).
        feasibility_tol: largest constraint violation (scaled) of an accepted trajectory.
        bisect_rel_tol: the push bisection stops when (infeasible - feasible) / feasible is below this.
        seed: random perturbation of the later starts.
        controller_start: also start from the best verified controller (``controller_start``): its feedback acts
            every control period, its torques clipped like the simulator's, with the feed-forward added.
        max_rounds: most maximization rounds per start.
        replay_accept: a push counts only if its trajectory, replayed in ``mjbalance.sim`` on the model's own foot,
            keeps balance: the candidates are each round's optimum and the start, largest first.
    """

    horizon_s: float = 2.0
    knot_s: float = 0.1
    rest_speed_rad_s: float = 0.05
    joint_margin_rad: float = 0.005
    torque_margin: float = 0.05
    n_starts: int = 2
    maxiter: int = 60
    fd_step: float = 1e-5
    feasibility_tol: float = 1e-4
    bisect_rel_tol: float = 0.005
    seed: int = 0
    controller_start: bool = False
    max_rounds: int = 14
    replay_accept: bool = False

    def key(self) -> str:
        """A short hash of the settings and the method's version (a cache entry of another method is not reused).
        Settings added after version 3 enter the hash only when they differ from their default, so the bounds
        cached before them keep their keys."""
        doc = {**dataclasses.asdict(self), "method_version": TRAJOPT_VERSION}
        for name, default in _LATER_SETTINGS.items():
            if doc[name] == default:
                doc.pop(name)
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]


_LATER_SETTINGS = {"controller_start": False, "max_rounds": 14, "replay_accept": False}
"""Settings added after the bounds in the shipped cache were computed, with the value those bounds used."""

OTHER_CERTIFICATES: tuple[TrajoptConfig, ...] = (TrajoptConfig(),)
"""Other trajectory optimizations whose cached results also certify a push (the knot-LQR starts over 2 s, which
made the two_link bounds first); they are read from the cache, never computed by default."""

CONTROLLER_CONFIG = TrajoptConfig(horizon_s=3.0, n_starts=0, maxiter=30, controller_start=True, replay_accept=True)
"""The default for every multi-link bound: the controller start only (over 3 s, at rest at the end), at most 14
maximization rounds of 30 SLSQP iterations (minutes per bound on one core)."""


_PUSH_SCALE = {"impulse": 10.0, "constant": 40.0}
"""Push sizes are optimized as multiples of these (N.s, N), the order of the paper's Table 1, for scaling."""
_PUSH_MAX = {"impulse": 60.0, "constant": 400.0}
"""Upper bounds of the optimized push (N.s, N): far above what a 50 kg robot recovers, below where the open-loop
rollouts blow up numerically."""
_START_FRACTIONS = (0.3, 0.6)
"""Starts: the LQR alone (no feed-forward) under pushes of these fractions of the scale; further starts add Gaussian
feed-forward noise (0.2 of the limit) to the last one."""
_GROW = 1.25
"""Factor by which the push grows from a feasible one until a feasibility search fails."""
_U_FF_MAX = 3.0
"""Bound of the feed-forward torque in units of the limit (the applied torque is constrained to the limit)."""
_TRUST = 1.3
"""Each maximization round may raise the push by at most this factor over the last feasible one (beyond the frontier
the robot falls, where gradients say nothing)."""
_ROUNDS = 14
"""Most maximization rounds per start (each ends when SLSQP stops; the next starts from its best feasible point)."""
_TRUST_MIN = 0.01
"""The search ends when a round may raise the push by less than this fraction (after failed rounds divide the
region's growth by 3: 30%, 10%, 3.3%, 1.1%)."""


def knot_lqr_gains(bm: BalanceModel, per_knot: int) -> np.ndarray:
    """LQR gain of the pinned model sampled once per knot (``per_knot`` control periods, torque held), with the
    paper's weights per unit time; it stabilizes the upright robot at the knot rate."""
    from mjbalance.lqr import dlqr, linearize

    a, b = linearize(bm)
    ak, bk = np.eye(len(a)), np.zeros_like(b)
    for _ in range(per_knot):
        ak, bk = a @ ak, a @ bk + b
    dt = per_knot * C.CONTROL_PERIOD_S
    q, r = dt * np.eye(len(a)), C.TORQUE_COST_WEIGHT * dt * np.eye(b.shape[1])
    return dlqr(ak, bk, q, r)[0]


@dataclass
class _Problem:
    """The shooting problem: z = (push / scale, feed-forward torques / limit at each knot and joint).

    The torque over knot k is u_ff[k] - K x(t_k), held for the knot, with K the LQR gain of the knot-sampled system,
    and |torque| <= tau_max is a constraint per knot: any piecewise-constant torque history within the limits can be
    written this way (u_ff = tau + K x), but single shooting through the unstable open loop is ill-conditioned (a
    two-link mode grows about e^12-fold in 2 s), and the feedback keeps the sensitivities tame. Clipping instead of
    constraining would zero the gradient of every saturated torque, which is where the optimum lies.
    The loop runs like ``mjbalance.sim``: 0.01 s control periods, 2 ms physics steps.
    """

    bm: BalanceModel
    model: mujoco.MjModel
    kind: str
    direction: int
    contact: bool
    cfg: TrajoptConfig
    toe_m: float
    heel_m: float
    friction: float
    weight_n: float
    feedback: np.ndarray | None = None
    target: np.ndarray | None = None

    def __post_init__(self) -> None:
        m = self.model
        self.n = self.bm.n_joints
        self.substeps = round(C.CONTROL_PERIOD_S / m.opt.timestep)
        self.nctrl = round(self.cfg.horizon_s / C.CONTROL_PERIOD_S)
        self.per_knot = round(self.cfg.knot_s / C.CONTROL_PERIOD_S)
        self.nknot = math.ceil(self.nctrl / self.per_knot)
        self.nz = 1 + self.nknot * self.n
        self.push_ctrl = round(C.IMPULSE_DURATION_S / C.CONTROL_PERIOD_S) if self.kind == "impulse" else self.nctrl
        self.work = mujoco.MjData(m)
        self.lo, self.hi = self.bm.joint_range_rad[:, 0], self.bm.joint_range_rad[:, 1]
        self.tau_max = self.bm.torque_limit_nm
        # knot-LQR feedback sampled at the knots (torque limits as constraints), or a controller's own feedback
        # every control period with its torques clipped like the simulator's (``controller_start``)
        self.every_period = self.feedback is not None
        self.gains = knot_lqr_gains(self.bm, self.per_knot) if self.feedback is None else np.asarray(self.feedback)
        self.target_x = np.zeros(2 * self.n) if self.target is None else np.asarray(self.target, float)
        self.sens = m.sensor("limits_grf").adr[0]
        self.qadr = np.array([m.joint(j).qposadr[0] for j in self.bm.joint_names])
        self.dadr = np.array([m.joint(j).dofadr[0] for j in self.bm.joint_names])
        self.act = np.array([m.actuator(j).id for j in self.bm.joint_names])
        self.push_act = m.actuator("limits_push").id
        self.push_site, self.floor_site = m.site("limits_push").id, m.site("limits_floor").id
        self.batches: dict[int, mujoco.batch.Batch] = {}
        self.cache: dict[bytes, np.ndarray] = {}
        self.best: tuple[float, np.ndarray | None] = (-math.inf, None)
        self.stop_when_feasible = False

    def push_n(self, z: np.ndarray) -> float:
        """The push size (N.s or N) of z."""
        return float(z[0]) * _PUSH_SCALE[self.kind]

    def feedforward(self, zs: np.ndarray) -> np.ndarray:
        """(b, nctrl, n) feed-forward torques per control period."""
        u = zs[:, 1:].reshape(zs.shape[0], self.nknot, self.n) * self.tau_max
        return np.repeat(u, self.per_knot, axis=1)[:, : self.nctrl]

    def run(self, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closed loop of every z: q, qd (b, nctrl + 1, n), torque (b, nctrl, n), ground wrench (b, nctrl, 6),
        alive (b,). The torque is not clipped here: the limits are constraints, so their gradients stay informative."""
        m = self.model
        b = zs.shape[0]
        batch = self.batches.get(b)
        if batch is None:
            batch = self.batches[b] = mujoco.batch.Batch(m, b, 1, persistent=True)
        batch.reset(keyframe=m.key(C.STAND_KEY).id, stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos, qvel, ctrl, sd = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl"), batch.bind("sensordata")
        site_xpos = batch.bind("site_xpos")
        batch.forward()
        uff = self.feedforward(zs)
        size = zs[:, 0] * _PUSH_SCALE[self.kind]
        force = self.direction * (size / C.IMPULSE_DURATION_S if self.kind == "impulse" else size)
        q = np.zeros((b, self.nctrl + 1, self.n))
        qd = np.zeros((b, self.nctrl + 1, self.n))
        wrench = np.zeros((b, self.nctrl, 6))
        tau = np.zeros((b, self.nctrl, self.n))
        alive = np.ones(b, dtype=bool)
        for k in range(self.nctrl + 1):
            q[:, k], qd[:, k] = qpos[:, self.qadr], qvel[:, self.dadr]
            if k == self.nctrl:
                break
            if self.every_period or k % self.per_knot == 0:  # knot LQR: sampled at the knots, held over the knot
                x = np.concatenate([q[:, k], qd[:, k]], axis=1) - self.target_x
                held = np.nan_to_num(uff[:, k] - x @ self.gains.T)
                if self.every_period:
                    held = np.clip(held, -self.tau_max, self.tau_max)
            tau[:, k] = held
            ctrl[:, self.act] = held
            ctrl[:, self.push_act] = force if k < self.push_ctrl else 0.0
            ids = np.nonzero(alive)[0]
            try:
                if len(ids) == b:
                    batch.step(nstep=self.substeps)
                else:
                    batch.step(ids=ids, nstep=self.substeps)
            except mujoco.batch.SimulationError as e:
                alive[np.asarray(e.ids, dtype=int)] = False
            f = force if k < self.push_ctrl else np.zeros(b)
            wrench[:, k] = self.ground_wrench(sd[:, self.sens : self.sens + 6], site_xpos, f)
        return q, qd, tau, wrench, alive

    def ground_wrench(self, sensed: np.ndarray, site_xpos: np.ndarray, force: np.ndarray) -> np.ndarray:
        """The ground's wrench on the foot from the foot's force/torque sensor, less the push.

        The push is an actuator force (a generalized force), which MuJoCo's body interaction forces do not see as an
        external force, so the sensor reads the push as if the ground carried it: x-force F and moment z_p F about
        the floor point (z_p: push point height above the floor). Checked against ``xfrc_applied`` in the tests.
        """
        out = np.array(sensed, dtype=float, copy=True)
        height = site_xpos[..., self.push_site, 2] - site_xpos[..., self.floor_site, 2]
        out[..., 0] -= force
        out[..., 4] -= height * force
        return out

    def constraints(self, zs: np.ndarray) -> np.ndarray:
        """Scaled constraint values (>= 0 when met) of each z in the batch."""
        q, qd, tau, wrench, alive = self.run(zs)
        b = zs.shape[0]
        pad = self.nknot * self.per_knot - self.nctrl

        def windows(a: np.ndarray, reduce) -> np.ndarray:  # per-knot extremes over the samples after t = 0
            a = a[:, 1:] if a.shape[1] == self.nctrl + 1 else a
            a = np.concatenate([a, np.repeat(a[:, -1:], pad, axis=1)], axis=1)
            return reduce(a.reshape(b, self.nknot, self.per_knot, -1), axis=2).reshape(b, -1)

        out = [
            windows(q, np.min) - np.tile(self.lo + self.cfg.joint_margin_rad, self.nknot),
            np.tile(self.hi - self.cfg.joint_margin_rad, self.nknot) - windows(q, np.max),
            1.0 - windows(tau / self.tau_max, np.max),
            1.0 + windows(tau / self.tau_max, np.min),
            self.cfg.rest_speed_rad_s - qd[:, -1],
            self.cfg.rest_speed_rad_s + qd[:, -1],
        ]
        static = np.zeros((b, 2 * self.n))
        static_foot = np.zeros((b, 3))
        for i in range(b):
            final_force = self.direction * zs[i, 0] * _PUSH_SCALE[self.kind] if self.kind == "constant" else 0.0
            tau, w = self.static_hold(q[i, -1], final_force)
            ratio = tau / self.tau_max
            static[i] = np.concatenate([1 - self.cfg.torque_margin - ratio, 1 - self.cfg.torque_margin + ratio])
            if self.contact:
                static_foot[i] = self.foot_rows(w[None])[0]
        out.append(static)
        if self.contact:
            rows = self.foot_rows(wrench.reshape(-1, 6)).reshape(b, self.nctrl, 3)
            out.append(windows(rows, np.min))
            out.append(static_foot)
        c = np.concatenate(out, axis=1)
        c[~alive] = -1e3
        return np.nan_to_num(c, nan=-1e3, posinf=-1e3, neginf=-1e3)

    def foot_rows(self, w: np.ndarray) -> np.ndarray:
        """(toe Fz + My, heel Fz - My, mu Fz - |Fx|) / weight: CoP on the sole and friction (world wrench on foot).

        The sensor site lies on the floor under the ankle, so the CoP is x_p = -My / Fz (push frame: times the
        direction).
        """
        fx, fz, my = w[:, 0] * self.direction, w[:, 2], w[:, 4] * self.direction
        rows = [self.toe_m * fz + my, self.heel_m * fz - my, self.friction * fz - np.abs(fx)]
        return np.stack(rows, 1) / self.weight_n

    def static_hold(self, q: np.ndarray, force: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint torques that hold posture q at rest under the push force, and the ground wrench then."""
        m, d = self.model, self.work
        d.qpos[:] = 0.0
        d.qpos[self.qadr] = q
        d.qvel[:] = 0.0
        d.ctrl[:] = 0.0
        d.ctrl[self.push_act] = force
        mujoco.mj_forward(m, d)
        tau = (d.qfrc_bias - d.qfrc_actuator)[self.dadr]
        d.ctrl[self.act] = tau
        mujoco.mj_forward(m, d)
        return tau, self.ground_wrench(d.sensordata[self.sens : self.sens + 6], d.site_xpos, np.asarray(force))

    def evaluate(self, z: np.ndarray) -> np.ndarray:
        """Constraint values and their forward-difference Jacobian, one batched closed loop (cached by z)."""
        key = z.tobytes()
        if key not in self.cache:
            if len(self.cache) > 8:
                self.cache.clear()
            h = self.cfg.fd_step
            step = np.full(self.nz, h)
            step[1:][z[1:] + h > _U_FF_MAX] = -h  # step back from the upper bound
            zs = np.tile(z, (self.nz + 1, 1))
            zs[1:] += np.diag(step)
            c = self.constraints(zs)
            jac = (c[1:] - c[0]) / step[:, None]
            self.cache[key] = np.concatenate([c[:1], jac], axis=0)
            if c[0].min() >= -self.cfg.feasibility_tol and z[0] > self.best[0]:
                self.best = (float(z[0]), z.copy())
        if self.stop_when_feasible and self.best[1] is not None:
            raise _Feasible
        return self.cache[key]


def _trajopt_model(bm: BalanceModel, location: str) -> mujoco.MjModel:
    """The pinned model with the foot of ``bm``, a ground-wrench sensor on the floor under the ankle, and the push
    as a world-x force actuator at the push point (a site transmission with a world reference site)."""
    spec = build_spec(bm.name, "pinned", bm.foot)
    foot = spec.body(C.FOOT_BODY)
    site = foot.add_site()
    site.name = "limits_floor"
    site.pos = [0.0, 0.0, -bm.foot.ankle_height_m]
    for name, kind in (("limits_grf", mujoco.mjtSensor.mjSENS_FORCE), ("limits_grm", mujoco.mjtSensor.mjSENS_TORQUE)):
        sensor = spec.add_sensor()
        sensor.name = name
        sensor.type = kind
        sensor.objtype = mujoco.mjtObj.mjOBJ_SITE
        sensor.objname = "limits_floor"
    add_push_actuator(spec, bm, location, "limits_push", "limits_ref")
    return spec.compile()


class _Feasible(Exception):
    """Raised inside SLSQP as soon as an evaluated point meets every constraint (a feasibility search)."""


def _feasible(prob: _Problem, z0: np.ndarray) -> np.ndarray | None:
    """A feasible z with the push of z0 held fixed, searched by SLSQP from z0 (closest to z0); None if none found."""
    bounds = [(z0[0], z0[0])] + [(-_U_FF_MAX, _U_FF_MAX)] * (prob.nz - 1)
    prob.best = (-math.inf, None)
    prob.stop_when_feasible = True
    try:
        scipy.optimize.minimize(
            lambda z: float(np.sum((z - z0) ** 2)),
            z0,
            jac=lambda z: 2 * (z - z0),
            bounds=bounds,
            constraints=[
                {"type": "ineq", "fun": lambda z: prob.evaluate(z)[0], "jac": lambda z: prob.evaluate(z)[1:].T}
            ],  # noqa: E501
            method="SLSQP",
            options={"maxiter": prob.cfg.maxiter, "ftol": 1e-6},
        )
    except _Feasible:
        pass
    finally:
        prob.stop_when_feasible = False
    return prob.best[1]


def trajopt_bound(
    bm: BalanceModel, kind: str, location: str, direction: int = 1, config: TrajoptConfig = TrajoptConfig()
) -> Bound:
    """An estimate of the bound by direct shooting (see the module docstring); no cache."""
    if kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
    contact = bm.foot_variant != "pinned"
    model = _trajopt_model(bm, location)
    foot = bm.foot
    toe, heel = (foot.toe_m, foot.heel_m) if direction > 0 else (foot.heel_m, foot.toe_m)
    weight = float(-model.opt.gravity[2] * model.body_subtreemass[model.body(C.FOOT_BODY).id])
    friction = float(model.geom_friction[model.geom(C.SOLE_GEOM).id][0])
    prob = _Problem(bm, model, kind, direction, contact, config, toe, heel, friction, weight)
    rng = np.random.default_rng(config.seed)
    starts = [np.concatenate([[f], np.zeros(prob.nz - 1)]) for f in _START_FRACTIONS]
    while len(starts) < config.n_starts:
        noise = np.clip(rng.normal(0.0, 0.2, prob.nz - 1), -_U_FF_MAX, _U_FF_MAX)
        starts.append(np.concatenate([[_START_FRACTIONS[-1]], noise]))
    jobs: list[tuple[str, _Problem, np.ndarray]] = [(f"knot_lqr:{i}", prob, z0) for i, z0 in
                                                     enumerate(starts[: config.n_starts])]  # fmt: skip
    controller = None
    if config.controller_start:
        controller = controller_start(bm, kind, location, direction)
        if controller is not None:
            cprob = _Problem(bm, model, kind, direction, contact, config, toe, heel, friction, weight,
                             feedback=controller["gains"], target=controller["desired_state"])  # fmt: skip
            z0 = np.concatenate([[controller["push"] / _PUSH_SCALE[kind]], np.zeros(cprob.nz - 1)])
            jobs.append((f"controller:{controller['controller']}", cprob, z0))
    runs = []
    best, best_z, best_prob, best_replay = 0.0, None, None, None
    for label, p, z0 in jobs:
        run_info, history = _maximize(p, z0, config)
        rep = None
        if config.replay_accept:
            z, rep, checked = _replay_accepted(bm, kind, location, direction, p, [z0, *history])
            run_info = {**run_info, "optimum_push": run_info["push"], "push": 0.0 if z is None else p.push_n(z),
                        "replays": checked}  # fmt: skip
        else:
            z = history[-1] if history else None
        runs.append({"start": label, **run_info})
        if z is not None and p.push_n(z) > best:
            best, best_z, best_prob, best_replay = p.push_n(z), z, p, rep
    pushes = [r["push"] for r in runs if r["push"] > 0] or [0.0]
    details: dict[str, Any] = {
        "config": dataclasses.asdict(config),
        "starts": runs,
        "spread_rel": (max(pushes) - min(pushes)) / max(pushes) if max(pushes) > 0 else math.nan,  # feasible starts
        "n_variables": prob.nz,
    }
    if controller is not None:
        details["controller"] = {k: v for k, v in controller.items() if k not in ("gains", "desired_state")}
    if best_z is not None and best_prob is not None:
        details["feedforward_nm"] = (
            (best_z[1:].reshape(best_prob.nknot, best_prob.n) * best_prob.tau_max).round(4).tolist()
        )
        details["verification"] = best_replay or replay(bm, kind, location, direction, best_z, best_prob)
    return Bound(best, UNITS[kind], "trajopt", bm.name, bm.foot_variant, kind, location, direction, "trajopt",
                 details)  # fmt: skip


def _maximize(prob: _Problem, z0: np.ndarray, config: TrajoptConfig) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Feasibility at z0's push, then the push maximized round after round within a trust region above the last
    feasible one; a round that finds nothing better shrinks the region, and the search ends when the region is below
    ``_TRUST_MIN`` or after ``config.max_rounds`` rounds. Returns (what happened, the feasible z of every round,
    increasing in push; empty if none)."""
    s_max = _PUSH_MAX[prob.kind] / _PUSH_SCALE[prob.kind]
    constraints = [{"type": "ineq", "fun": lambda z: prob.evaluate(z)[0], "jac": lambda z: prob.evaluate(z)[1:].T}]
    z_lo = _feasible(prob, z0)
    lo = float(z0[0])
    if z_lo is None:
        return {"push": 0.0, "start_push": prob.push_n(z0), "feasible_start": False}, []
    history = [z_lo]
    nit, trust, rounds, message = 0, _TRUST, 0, ""
    while rounds < config.max_rounds and trust - 1 >= _TRUST_MIN:
        rounds += 1
        prob.best = (-math.inf, None)
        res = scipy.optimize.minimize(
            lambda z: -z[0],
            z_lo,
            jac=lambda z: -np.eye(len(z))[0],
            bounds=[(lo, min(lo * trust, s_max))] + [(-_U_FF_MAX, _U_FF_MAX)] * (prob.nz - 1),
            constraints=constraints,
            method="SLSQP",
            options={"maxiter": config.maxiter, "ftol": 1e-8},
        )
        nit += int(res.nit)
        message = str(res.message)
        if prob.best[1] is None or prob.best[0] <= lo * (1 + 1e-4):
            trust = 1 + (trust - 1) / 3
            continue
        lo, z_lo = prob.best[0], prob.best[1]
        history.append(z_lo)
    info = {"push": prob.push_n(z_lo), "start_push": prob.push_n(z0), "feasible_start": True,
            "slsqp_iterations": nit, "rounds": rounds, "final_trust": trust, "last_message": message}  # fmt: skip
    return info, history


def _replay_accepted(
    bm: BalanceModel, kind: str, location: str, direction: int, prob: _Problem, candidates: list[np.ndarray]
) -> tuple[np.ndarray | None, dict[str, Any] | None, list[dict[str, Any]]]:
    """The largest-push candidate whose replay in ``mjbalance.sim`` on ``bm``'s own foot keeps balance (the
    optimization's model applies the push as an actuator; near a joint limit of an unstable robot that small
    difference can decide), its replay, and what each replay tried gave. The start (u_ff = 0 at the controller's
    verified max) is the simulator's own controller, so with a controller start some candidate always passes."""
    checked = []
    for z in sorted(candidates, key=lambda z: -float(z[0])):
        rep = replay(bm, kind, location, direction, z, prob)
        ok = bool(rep[bm.foot_variant]["balanced"])
        checked.append({"push": prob.push_n(z), "balanced": ok, "fail_reason": rep[bm.foot_variant]["fail_reason"]})
        if ok:
            return z, rep, checked
    return None, None, checked


def controller_start(bm: BalanceModel, kind: str, location: str, direction: int) -> dict[str, Any] | None:
    """The best verified controller for this push: the larger of the LQR's and the shipped table's max push
    (``maxpush.max_push``, simulated), with its gains and desired state there; None if neither keeps any push."""
    from mjbalance.maxpush import lqr_gains_for, max_push, table_gains_for
    from mjbalance.table import cached_table

    found = []
    for name in ("lqr", "table"):
        try:
            r = max_push(bm, kind, location, direction, controller=name)
        except MjBalanceError:  # e.g. no table entries at this site
            continue
        found.append((r.max, name))
    if not found or max(found)[0] <= 0:
        return None
    size, name = max(found)
    if name == "lqr":
        gains, xd = lqr_gains_for(bm, kind, location, direction)(size)
    else:
        gains, xd = table_gains_for(bm, cached_table(bm.name), kind, location, direction)(size)
    return {"controller": name, "push": float(size), "gains": np.asarray(gains, float),
            "desired_state": np.asarray(xd, float), "maxes": {n: float(m) for m, n in found}}  # fmt: skip


def replay(bm: BalanceModel, kind: str, location: str, direction: int, z: np.ndarray, prob: _Problem) -> dict[str, Any]:
    """Replay the optimized controller (feed-forward plus the LQR term) in ``mjbalance.sim``, with its own push
    (``xfrc_applied``) and failure checks, on the pinned model and (with a foot) on the contact model."""
    from mjbalance.pushes import Push
    from mjbalance.sim import SimConfig, simulate

    uff = prob.feedforward(z[None])[0]
    gains, per_knot, every, target = prob.gains, prob.per_knot, prob.every_period, prob.target_x

    class Replay:
        def reset(self, n_cases: int) -> None:
            self.held = np.zeros((n_cases, len(gains)))

        def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
            k = min(round(time_s / C.CONTROL_PERIOD_S), len(uff) - 1)
            if every or k % per_knot == 0:  # the feedback is sampled as in the optimization
                self.held = uff[k] - (np.concatenate([q, qd], axis=1) - target) @ gains.T
            return self.held  # the simulator clips

    push = Push(kind, prob.push_n(z), direction, location)
    out = {}
    variants = [("pinned", bm if bm.foot_variant == "pinned" else _pinned_twin(bm))]
    if bm.foot_variant != "pinned":
        variants.append((bm.foot_variant, bm))
    for name, model in variants:
        res = simulate(model, Replay(), [push], config=SimConfig(horizon_s=prob.cfg.horizon_s, nthread=1))
        out[name] = {**res.case_summary(0), "final_speed_rad_s": float(np.abs(res.qd[0, -1]).max())}
    return out


def _pinned_twin(bm: BalanceModel) -> BalanceModel:
    """The pinned model with the same foot geometry as ``bm``."""
    model = build_spec(bm.name, "pinned", bm.foot).compile()
    return BalanceModel(name=bm.name, foot_variant="pinned", foot=bm.foot, model=model, joint_names=bm.joint_names)


# ---------------------------------------------------------------------------------------------------------------
# the public entry point, with the cache
# ---------------------------------------------------------------------------------------------------------------


def _cache_key(bm: BalanceModel, kind: str, site: str, direction: int, cfg: TrajoptConfig) -> str:
    return f"{bm.name}|{bm.foot_variant}|{bm.fingerprint}|{kind}|{site}|{direction:+d}|{cfg.key()}"


def _read_cache(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if data.get("mujoco_version") != mujoco.__version__:
        return {}
    return data.get("entries", {})


def viability_bound(
    bm: BalanceModel,
    kind: str,
    site: str,
    direction: int = 1,
    *,
    method: str = "auto",
    config: TrajoptConfig | None = None,
    use_cache: bool = True,
    cache_path: Path | None = None,
    allow_compute: bool = False,
    refresh: bool = False,
) -> Bound:
    """The largest push of ``kind`` at ``site`` in ``direction`` that any controller could recover on ``bm``.

    Args:
        bm: the model; its foot variant decides whether the CoP and friction constraints apply.
        kind: ``impulse`` (0.1 s, N.s) or ``constant`` (from t = 0 on, N).
        site: a push site (``head``, ``chest``...) or ``BODY+HEIGHT``.
        direction: +1 (toward +x) or -1.
        method: ``auto`` (exact for one_link, trajopt otherwise), ``exact`` or ``trajopt``.
        config: the trajectory optimization's settings; default ``CONTROLLER_CONFIG``, and then any other
            certificate already in the cache for this push (``OTHER_CERTIFICATES``) counts too if its optimum
            replays balanced in ``mjbalance.sim`` on this foot: the bound is the largest push that any of them
            recovers (``details["certificates"]`` lists them all).
        use_cache: read and write the trajopt cache (``limits_cache.json``).
        cache_path: another cache file (tests).
        allow_compute: run the trajectory optimization (minutes per bound on one core) when the bound is not cached;
            by default (with ``method="auto"``) an uncached trajopt bound raises ``MjBalanceError``, so that a table
            of many bounds stays fast; ``method="trajopt"`` always computes what is not cached.
        refresh: compute the trajopt bound again even if cached (after the tables changed, the controller start
            may start higher); the cache keeps whichever of the two certificates recovers the larger push (both
            are trajectories that keep balance, so the older one stays valid).
    """
    if kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
    if direction not in (1, -1):
        raise MjBalanceError(f"direction must be +1 or -1, got {direction!r}")
    bm.push_point(site)  # validates the location
    if method not in ("auto", "exact", "trajopt"):
        raise MjBalanceError(f"unknown method {method!r}; valid: auto, exact, trajopt")
    if method == "exact" or (method == "auto" and bm.n_joints == 1):
        return exact_one_link(bm, kind, site, direction)
    path = cache_path or CACHE_PATH
    if config is None:
        bound = viability_bound(bm, kind, site, direction, method=method, config=CONTROLLER_CONFIG,
                                use_cache=use_cache, cache_path=cache_path, allow_compute=allow_compute,
                                refresh=refresh)  # fmt: skip
        certificates = [{"config_key": CONTROLLER_CONFIG.key(), "start": "controller", "bound": bound.bound}]
        if use_cache:
            cached = _read_cache(path)
            for other in OTHER_CERTIFICATES:
                entry = cached.get(_cache_key(bm, kind, site, direction, other))
                if entry is None:
                    continue
                # the same standard as replay_accept: its optimum must keep balance replayed on this foot
                replayed = entry["details"].get("verification", {}).get(bm.foot_variant, {}).get("balanced", False)
                certificates.append({"config_key": other.key(), "start": "knot_lqr", "bound": entry["bound"],
                                     "replay_balanced": bool(replayed)})  # fmt: skip
                if replayed and entry["bound"] > bound.bound:
                    bound = Bound(**entry)
        return dataclasses.replace(bound, details={**bound.details, "certificates": certificates})
    key = _cache_key(bm, kind, site, direction, config)
    entry = _read_cache(path).get(key) if use_cache else None
    if entry is not None and not refresh:
        return Bound(**entry)
    if not (allow_compute or refresh) and method == "auto":
        raise MjBalanceError(
            f"no cached {kind} bound for {bm.name} ({bm.foot_variant}, fingerprint {bm.fingerprint}) at {site}; "
            f"compute it with: mjbalance limits --model {bm.name} --kind {kind} --site {site}"
        )
    bound = trajopt_bound(bm, kind, site, direction, config)
    if entry is not None and entry["bound"] >= bound.bound:
        return Bound(**entry)  # refreshed, and the cached certificate still recovers more
    if use_cache:
        try:
            _store(path, key, bound)
        except OSError:
            pass  # a read-only install still computes; it just does not remember
    return bound


def _store(path: Path, key: str, bound: Bound) -> None:
    """Add one bound to the cache: under a lock, re-read the file and replace it atomically, so that processes
    computing different bounds at once lose none."""
    import fcntl

    lock = path.with_name(f".{path.name}.lock")
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            entries = _read_cache(path)
            entries[key] = bound.to_json()
            atomic_write_json(path, {"mujoco_version": mujoco.__version__, "entries": entries})
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
