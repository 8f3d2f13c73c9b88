"""How much foot does the paper's +-50 N.m need? The shortest sole and the shortest heel that keep the foot flat.

Two sweeps per model, each answered statically and under the pushes:

- **sole length, ankle centred** (toe = heel = L / 2);
- **heel length, default toe** (toe 0.12 m, heel d).

*Statically*: held at rest, an ankle torque tau puts the CoP at ``validate.static_cop_m`` (tau / (M g) plus the
foot's own weight term; the closed form ``tests/test_contact.py`` holds the simulation to), so +-tau_max keeps the
CoP ``checks.COP_MARGIN_MIN_M`` inside the sole iff ``toe, heel >= tau_max / (M g) + margin`` (toe side: minus the
foot term). The static answer is this bound; ``static_hold`` checks it in simulation: the one-link body held at
rest at the lean where gravity needs exactly +-tau_max (every model weighs the same 49.97 kg, so the static bound is
the same for all).

*Under the pushes*: the shortest length (to ``RESOLUTION_M``) for which no push that the controller balances on
the pinned foot makes the contact checks fail for a contact reason (tilt, CoP margin, slip, penetration, lift-off),
by bisection between the static bound and ``MAX_LENGTH_M``. A fall with the foot flat is the controller's limit,
not the foot's, and does not count.

The ``human`` preset (heel 0.05 m) is shown to tilt: statically (``static_hold`` at -tau_max) and under the pushes.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from mjbalance import constants as C
from mjbalance.contact.checks import COP_MARGIN_MIN_M, Verdict, check_case
from mjbalance.contact.readouts import contact_trace
from mjbalance.contact.validate import (
    ValidateConfig,
    gains_for,
    paper_grid,
    pinned_balanced,
    run_pushes,
    static_cop_m,
    table_pushes,
)
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import FOOT_PRESETS, BalanceModel, load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError

RESOLUTION_M = 0.002
"""Length resolution of the sweeps (2 mm, well under the 5 mm CoP margin the checks ask for)."""
MAX_LENGTH_M = 0.40
"""Longest sole (or heel) tried; beyond it the answer is reported as 'more than this'."""
STATIC_RAMP_S = 3.0
"""Time the static hold takes to lean into its posture (smoothstep: peak angular acceleration 6 theta / T^2,
under 0.1 rad/s^2, a few N.m of inertia torque)."""
STATIC_SETTLE_S = 4.0
"""From here on the hold is at rest and the checks read it."""
STATIC_HOLD_S = 1.0
"""Duration of the static hold after settling."""
STATIC_TORQUE_FRAC = 0.95
"""Fraction of the torque limit held statically. At the limit itself the hold is unstable: the loaded soft sole
pitches the foot toe-down by about 0.002-0.003 rad, which adds about 1 N.m of gravity torque, and any need above
the limit tips the robot (measured: held at 0.98 x 50 N.m the one-link body drifts into saturation and falls).
At 0.95 the CoP is 5 mm short of tau_max / (M g); the static bound is stated from the closed form at the full
limit."""
STATIC_GAIN_SCALE = 2.0
"""Stiffness of the hold relative to LQR (twice LQR settles the one-link body in well under a second)."""


@dataclass(frozen=True)
class SweepPushes:
    """The pushes of a sweep: those the controller balances on the pinned foot."""

    controller: str
    pushes: tuple[Push, ...]
    source: str


def sweep_pushes(name: str, controller: str | None = None, config: ValidateConfig | None = None) -> SweepPushes:
    """The table's pushes (``table`` controller) or, without a table, the paper grid under LQR, keeping only the
    pushes the controller balances on the pinned foot."""
    config = config or ValidateConfig()
    ps = table_pushes(name)
    if controller is None:
        controller = "table" if ps is not None else "lqr"
    if ps is None:
        ps = paper_grid(load_model(name, foot="pinned"))
    g = gains_for(controller, name)
    ok = pinned_balanced(name, g, ps.pushes, config)
    kept = tuple(p for p, b in zip(ps.pushes, ok, strict=True) if b)
    return SweepPushes(controller, kept, ps.source)


@dataclass
class _RampHold:
    """Linear feedback whose desired lean moves from upright to ``lean_rad`` along a smoothstep over ``ramp_s``."""

    gains: np.ndarray
    lean_rad: float
    ramp_s: float

    def reset(self, n_cases: int) -> None:
        pass

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        u = min(1.0, time_s / self.ramp_s)
        xd = np.array([self.lean_rad * u * u * (3 - 2 * u), 0.0])
        return -(np.concatenate([q, qd], axis=1) - xd) @ self.gains.T


def static_hold(bm: BalanceModel, torque_nm: float) -> Verdict:
    """Lean the one-link body slowly to where its weight needs ``torque_nm`` at the ankle, hold, and check at rest.

    The lean theta* solves m g l sin(-theta*) = tau (a forward lean, ankle negative, needs a positive torque); the
    feedback tau = -K (x - x_d) with x_d = theta* + tau / K_theta gives exactly tau at theta*. x_d follows a
    smoothstep over ``STATIC_RAMP_S``; the checks read the samples from ``STATIC_SETTLE_S`` on (the robot at rest;
    a fall before that is read too). A torque at the limit itself is an unstable hold (any drift needs more than
    the limit): ``static_checks`` holds ``STATIC_TORQUE_FRAC`` of it.
    """
    if bm.name != "one_link":
        raise MjBalanceError("static_hold uses the one-link body; every model has the same total mass")
    m_g_l = bm.body_mass_kg * C.GRAVITY_M_S2 * bm.com_height_m
    if abs(torque_nm) >= m_g_l:
        raise MjBalanceError(f"no lean holds {torque_nm} N.m: the body's weight gives at most {m_g_l:.1f} N.m")
    theta = -math.asin(torque_nm / m_g_l)
    k = STATIC_GAIN_SCALE * solve_lqr(bm).gains
    ctrl = _RampHold(k, theta + torque_nm / k[0, 0], STATIC_RAMP_S)
    r = simulate(bm, ctrl, [None], config=SimConfig(horizon_s=STATIC_SETTLE_S + STATIC_HOLD_S, nthread=1))
    trace = contact_trace(bm, r, [None])
    start = min(STATIC_SETTLE_S, float(np.nan_to_num(r.fail_time_s[0], nan=np.inf)))  # a fall before: read it
    trace = dataclasses.replace(trace, valid=trace.valid & (trace.time_s >= start))
    return check_case(trace, 0, r.fail_reason[0])


def _foot(name: str, toe_m: float, heel_m: float) -> BalanceModel:
    return load_model(name, foot="contact", foot_length=toe_m + heel_m, heel_length=heel_m)


def pushes_hold(name: str, toe_m: float, heel_m: float, sp: SweepPushes, config: ValidateConfig | None = None) -> dict:
    """Whether every push of ``sp`` keeps a (toe, heel) foot flat; violations counted per sole edge."""
    config = config or ValidateConfig()
    bm = _foot(name, toe_m, heel_m)
    verdicts = run_pushes(bm, gains_for(sp.controller, name), sp.pushes, config)
    side: dict[str, list[str]] = {"toe": [], "heel": []}
    for p, v in zip(sp.pushes, verdicts, strict=True):
        where = None if v is None else v.tilt_side(toe_m, heel_m)
        if where:
            side[where].append(p.text())
    margins = [v.min_cop_margin_m for v in verdicts if v is not None]
    return {
        "toe_m": round(toe_m, 4),
        "heel_m": round(heel_m, 4),
        "holds": not (side["toe"] or side["heel"]),
        "toe_violated": len(side["toe"]),
        "heel_violated": len(side["heel"]),
        "pushes": len(sp.pushes),
        "min_cop_margin_m": round(min(margins), 5) if margins else None,
        "violated_pushes": (side["toe"] + side["heel"])[:10],
    }


def _shortest(ok, lo: float, hi: float) -> float | None:
    """Smallest x in [lo, hi] (to RESOLUTION_M) with ok(x), assuming ok is monotone; None if ok(hi) fails."""
    if ok(lo):
        return lo
    if not ok(hi):
        return None
    while hi - lo > RESOLUTION_M:
        mid = round((lo + hi) / 2 / 0.001) * 0.001
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi


def _ceil(x: float) -> float:
    return math.ceil(x / 0.001 - 1e-9) * 0.001


def foot_sweep(name: str, controller: str | None = None, config: ValidateConfig | None = None) -> dict:
    """Both sweeps of one model, and the human foot, statically and under the pushes.

    The heel sweep counts only the pushes that tilt the foot at the heel; with the default toe, forward pushes
    may tilt it at the toe whatever the heel (``toe_violations_at_answer`` says how many).
    """
    config = config or ValidateConfig()
    ref = load_model(name, foot="contact")
    tau = float(ref.torque_limit_nm[0])
    toe0 = FOOT_PRESETS["default"].toe_m
    m_g = ref.total_mass_kg * C.GRAVITY_M_S2
    # static bounds (closed form): CoP of +-tau at least COP_MARGIN_MIN_M inside each edge
    half_static = _ceil(tau / m_g + COP_MARGIN_MIN_M)
    heel_static = _ceil(-static_cop_m(_foot(name, toe0, half_static), -tau) + COP_MARGIN_MIN_M)
    sp = sweep_pushes(name, controller, config)
    results: dict[str, list[dict]] = {"sole": [], "heel": []}

    def sole_ok(length: float) -> bool:
        r = pushes_hold(name, length / 2, length / 2, sp, config)
        results["sole"].append(r)
        return r["holds"]

    def heel_ok(heel: float) -> bool:  # only the heel's own violations: the default toe may tilt by itself
        r = pushes_hold(name, toe0, heel, sp, config)
        results["heel"].append(r)
        return r["heel_violated"] == 0

    sole = _shortest(sole_ok, 2 * half_static, MAX_LENGTH_M)
    heel = _shortest(heel_ok, heel_static, MAX_LENGTH_M - toe0)
    at_heel = next((r for r in results["heel"] if heel is not None and r["heel_m"] == round(heel, 4)), None)
    human = FOOT_PRESETS["human"]
    human_pushes = pushes_hold(name, human.toe_m, human.heel_m, sp, config)
    return {
        "model": name,
        "controller": sp.controller,
        "pushes": f"{len(sp.pushes)} from {sp.source} (those balanced on the pinned foot)",
        "ankle_torque_limit_nm": tau,
        "static": {
            "shortest_sole_m": round(2 * half_static, 4),
            "shortest_heel_m": round(heel_static, 4),
            "rule": "toe, heel >= tau_max / (M g) + COP_MARGIN_MIN_M (foot weight term included)",
        },
        "under_pushes": {
            "shortest_sole_m": None if sole is None else round(sole, 4),
            "shortest_heel_m": None if heel is None else round(heel, 4),
            "toe_violations_at_answer": None if at_heel is None else at_heel["toe_violated"],
            "note": None if sole is not None and heel is not None else f"some push tilts even a {MAX_LENGTH_M} m foot",
        },
        "human": {
            "toe_m": human.toe_m,
            "heel_m": human.heel_m,
            "static_tilt_torque_heel_nm": round(m_g * human.heel_m, 3),
            "under_pushes": human_pushes,
        },
        "evaluations": results,
    }


def static_checks(torque_nm: float = 50.0) -> dict:
    """The static bound checked in simulation on the one-link body, held at +-``STATIC_TORQUE_FRAC`` x the limit:
    the default foot, the shortest static sole, one 5 mm shorter (each side), and the human foot."""
    ref = load_model("one_link")
    m_g = ref.total_mass_kg * C.GRAVITY_M_S2
    half = _ceil(torque_nm / m_g + COP_MARGIN_MIN_M)
    torques_nm = (STATIC_TORQUE_FRAC * torque_nm, -STATIC_TORQUE_FRAC * torque_nm)
    toe0 = FOOT_PRESETS["default"].toe_m
    feet = {
        "default": (toe0, FOOT_PRESETS["default"].heel_m),
        "static_shortest_sole": (half, half),
        "sole_10mm_shorter": (half - 0.005, half - 0.005),
        "sole_at_cop": (_ceil(torque_nm / m_g) - 0.004, _ceil(torque_nm / m_g) - 0.004),
        "human": (FOOT_PRESETS["human"].toe_m, FOOT_PRESETS["human"].heel_m),
    }
    out: dict[str, dict] = {}
    for key, (toe, heel) in feet.items():
        bm = _foot("one_link", toe, heel)
        out[key] = {"toe_m": toe, "heel_m": heel}
        for tq in torques_nm:
            v = static_hold(bm, tq)
            out[key][f"{tq:+g}"] = {"verdict": v.verdict, "min_cop_margin_m": round(v.min_cop_margin_m, 5),
                                    "max_ankle_torque_nm": round(v.max_ankle_torque_nm, 3),
                                    "max_pitch_rad": round(v.max_pitch_rad, 5), "reasons": list(v.reasons)}  # fmt: skip
    return out


def format_sweep(sweeps: dict, static: dict) -> str:
    """Text rendering of ``foot_sweep`` per model and ``static_checks``."""
    lines = []
    for name, r in sweeps.items():
        st, up, hu = r["static"], r["under_pushes"], r["human"]["under_pushes"]
        lines.append(
            f"{name} ({r['controller']}, {r['pushes']}): statically sole >= {st['shortest_sole_m']} m, heel >= "
            f"{st['shortest_heel_m']} m; under the pushes sole >= {up['shortest_sole_m']} m, heel >= "
            f"{up['shortest_heel_m']} m (toe tilts at that heel: {up['toe_violations_at_answer']}); human foot: "
            f"{hu['heel_violated']} heel and {hu['toe_violated']} toe tilts of {hu['pushes']}"
        )
    for foot, r in static.items():
        held = ", ".join(f"{k} N.m {v['verdict']} (margin {1000 * v['min_cop_margin_m']:.1f} mm)"
                         for k, v in r.items() if isinstance(v, dict))  # fmt: skip
        lines.append(f"static hold, {foot} foot (toe {r['toe_m']} m, heel {r['heel_m']} m): {held}")
    return "\n".join(lines)
