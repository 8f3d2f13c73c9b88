"""Contact checks: a simulated trajectory of the real foot in, a verdict (``holds`` or ``violated``) with reasons out.

The paper pins the ankle and caps its torque at +-50 N.m "to prevent the foot from tilting". On a real foot that
assumption holds for a trajectory when, at every state sample up to the end (or the failure):

- the foot stays flat: ``|pitch| <= PITCH_MAX_RAD``;
- the CoP stays inside the sole by ``COP_MARGIN_MIN_M``;
- the sole does not slide more than ``SLIP_MAX_M``;
- the floor penetration stays below ``PENETRATION_MAX_M`` (the soft contact still models a rigid floor);
- the sole never leaves the floor (at least one active contact);
- and the robot did not fall (the simulator's failure; a fall with a flat foot is still a violation of the
  scenario, reported with the simulator's reason).

Reasons are short strings ``<check>: <value> <op> <threshold> at t=<s>``, first-violation time of each check.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mjbalance.contact.readouts import ContactTrace, contact_trace
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PushLike
from mjbalance.core.sim import SimResult

PITCH_MAX_RAD = 0.01
"""A flat foot on MuJoCo's soft contact still pitches by the difference of its corners' penetrations over the sole
length: at most about 0.005 rad measured with the CoP at an edge under the pushes (0.6 mm over 0.24 m, twice that
under twice the weight). 0.01 rad (0.57 degrees) is twice that: beyond it the foot is rolling on an edge (the far
edge is 2.4 mm above its resting height on the default sole)."""

COP_MARGIN_MIN_M = 0.005
"""The CoP must keep 5 mm from the nearer sole edge. At the edge the foot starts to roll (the soft contact then reads
a margin of about 0); 5 mm is about 2.5 N.m of ankle torque reserve for a 50 kg robot (M g x 5 mm), and more than
the CoP's own read-out scatter (< 1 mm between the replayed contact list and the closed forms)."""

SLIP_MAX_M = 0.005
"""Largest tolerated slide of the sole: MuJoCo's soft friction lets a loaded sole creep by under 1 mm over a push
(measured); 5 mm is five times that, a visible slide of the foot."""

PENETRATION_MAX_M = 0.005
"""The sole rests about 0.45 mm deep under the robot's weight (soft contact); ten times that means the contact is
overloaded and no longer stands for a rigid floor."""

FRICTION_USE_WARN = 0.9
"""Friction use |F_t| / (mu F_n) reported as a warning (not a violation) above this: the contact is near sliding."""


CONTACT_REASONS: frozenset[str] = frozenset({"foot_tilt", "cop_margin", "slip", "penetration", "foot_lifted"})
"""The reasons that are the foot's; ``fell`` alone is the controller's (or the torque limit's)."""


@dataclass(frozen=True)
class Thresholds:
    """The checks' limits (defaults: the module's constants)."""

    pitch_max_rad: float = PITCH_MAX_RAD
    cop_margin_min_m: float = COP_MARGIN_MIN_M
    slip_max_m: float = SLIP_MAX_M
    penetration_max_m: float = PENETRATION_MAX_M


@dataclass(frozen=True)
class Verdict:
    """The contact verdict of one case and the extremes behind it (over its valid samples)."""

    holds: bool
    reasons: tuple[str, ...]
    max_ankle_torque_nm: float
    min_cop_margin_m: float
    max_pitch_rad: float
    max_slip_m: float
    max_penetration_m: float
    max_friction_use: float
    min_contacts: int
    first_violation_s: float | None
    warnings: tuple[str, ...] = ()
    cop_min_x_m: float = float("nan")
    cop_max_x_m: float = float("nan")

    def tilt_side(self, toe_m: float, heel_m: float) -> str | None:
        """``toe`` or ``heel``: the sole edge the CoP came nearest to where a contact check failed; None if none
        did (a fall with a flat foot, or no violation)."""
        if not any(r.split(":")[0] in CONTACT_REASONS for r in self.reasons):
            return None
        return "heel" if self.cop_min_x_m + heel_m < toe_m - self.cop_max_x_m else "toe"

    @property
    def verdict(self) -> str:
        return "holds" if self.holds else "violated"

    def as_dict(self) -> dict:
        """JSON-ready fields (rounded for reading; a non-finite value, e.g. no contact at all, is None)."""
        return {
            "verdict": self.verdict,
            "reasons": list(self.reasons),
            "max_ankle_torque": _num(self.max_ankle_torque_nm, 4),
            "min_cop_margin_m": _num(self.min_cop_margin_m, 5),
            "max_pitch_rad": _num(self.max_pitch_rad, 5),
            "max_slip_m": _num(self.max_slip_m, 5),
            "max_penetration_m": _num(self.max_penetration_m, 6),
            "max_friction_use": _num(self.max_friction_use, 4),
            "min_contacts": self.min_contacts,
            "first_violation_s": self.first_violation_s,
            "warnings": list(self.warnings),
            "cop_range_m": [_num(self.cop_min_x_m, 5), _num(self.cop_max_x_m, 5)],
        }


def _num(x: float, digits: int) -> float | None:
    return round(float(x), digits) if np.isfinite(x) else None


def _first(t: np.ndarray, bad: np.ndarray) -> float | None:
    idx = np.nonzero(bad)[0]
    return None if len(idx) == 0 else float(t[idx[0]])


def check_case(trace: ContactTrace, case: int, fail_reason: str = "", thresholds: Thresholds = Thresholds()) -> Verdict:
    """The verdict of one case of a contact trace; ``fail_reason`` is the simulator's (empty if it balanced)."""
    v = trace.valid[case]
    t = trace.time_s[v]
    pitch = np.abs(trace.pitch_rad[case][v])
    in_contact = trace.in_contact[case][v]
    margin = np.where(in_contact, trace.cop_margin_m[case][v], -np.inf)
    slip = np.abs(trace.slip_m[case][v])
    pen = trace.penetration_m[case][v]
    use = trace.friction_use[case][v]
    th = thresholds
    reasons: list[str] = []
    times: list[float] = []
    checks = (
        ("foot_tilt", pitch, pitch > th.pitch_max_rad, f"|pitch| {{:.4f}} rad > {th.pitch_max_rad}", np.max),
        ("cop_margin", margin, margin < th.cop_margin_min_m, f"CoP margin {{:.4f}} m < {th.cop_margin_min_m}", np.min),
        ("slip", slip, slip > th.slip_max_m, f"slip {{:.4f}} m > {th.slip_max_m}", np.max),
        ("penetration", pen, pen > th.penetration_max_m, f"penetration {{:.4f}} m > {th.penetration_max_m}", np.max),
    )
    for name, values, bad, text, extreme in checks:
        when = _first(t, bad)
        if when is not None:
            worst = extreme(values[np.isfinite(values)]) if np.isfinite(values).any() else float("nan")
            reasons.append(f"{name}: {text.format(worst)} (first at t={when:.2f} s)")
            times.append(when)
    lifted = _first(t, ~in_contact)
    if lifted is not None:
        reasons.append(f"foot_lifted: no sole contact (first at t={lifted:.2f} s)")
        times.append(lifted)
    if fail_reason:
        fell_at = float(t[-1])
        reasons.append(f"fell: {fail_reason} (at t={fell_at:.2f} s)")
        times.append(fell_at)
    warn: tuple[str, ...] = ()
    if np.any(use > FRICTION_USE_WARN):
        warn = (f"friction use {np.max(use):.2f} > {FRICTION_USE_WARN}",)
    finite_margin = margin[np.isfinite(margin)]
    cop = trace.cop_x_m[case][v][in_contact]
    return Verdict(
        holds=not reasons,
        reasons=tuple(reasons),
        max_ankle_torque_nm=float(np.max(np.abs(trace.ankle_torque_nm[case][v]))),
        min_cop_margin_m=float(np.min(finite_margin)) if len(finite_margin) else float("-inf"),
        max_pitch_rad=float(np.max(pitch)),
        max_slip_m=float(np.max(slip)),
        max_penetration_m=float(np.max(pen)),
        max_friction_use=float(np.max(use)),
        min_contacts=int(np.min(trace.n_contacts[case][v])),
        first_violation_s=min(times) if times else None,
        warnings=warn,
        cop_min_x_m=float(np.min(cop)) if len(cop) else float("nan"),
        cop_max_x_m=float(np.max(cop)) if len(cop) else float("nan"),
    )


def check_trace(
    trace: ContactTrace, fail_reasons: list[str] | None = None, thresholds: Thresholds = Thresholds()
) -> list[Verdict]:
    """The verdict of every case (``fail_reasons``: the simulator's ``SimResult.fail_reason``)."""
    reasons = fail_reasons or [""] * trace.n_cases
    return [check_case(trace, i, reasons[i], thresholds) for i in range(trace.n_cases)]


def check_result(
    bm: BalanceModel,
    result: SimResult,
    pushes: Sequence[PushLike | None],
    thresholds: Thresholds = Thresholds(),
) -> list[Verdict]:
    """Contact verdicts of every case of a recorded contact-foot simulation."""
    return check_trace(contact_trace(bm, result, pushes), result.fail_reason, thresholds)
