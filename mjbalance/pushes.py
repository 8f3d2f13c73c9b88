"""Horizontal pushes: what they are, their text form, and their force over time.

A push is a horizontal force at a point on a body. ``impulse`` pushes last ``duration_s`` (0.1 s, the paper's) with
force = size / duration; ``constant`` pushes act from ``start_s`` on. ``PushProfile`` (time-varying: ramps, steps,
reversals, moving sites) shares the same interface, which is all the simulator uses:

- ``mean_force_n(t0, t1)``: the signed x-force averaged over [t0, t1] (so a control-rate zero-order hold delivers the
  exact impulse whatever the start time);
- ``location_at(t)``: where it acts at time t (a site name or ``body+height``).

Text form (command line): ``KIND:SIZE@WHERE[,t=START][,d=DURATION]``, e.g. ``impulse:10@head``,
``constant:-20@chest,t=0.5``, ``impulse:8@torso+0.3`` (0.3 m up the torso from its joint). A negative size pushes
to -x.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mjbalance.constants import IMPULSE_DURATION_S
from mjbalance.errors import MjBalanceError

PUSH_KINDS: tuple[str, ...] = ("impulse", "constant")
PUSH_UNITS: dict[str, str] = {"impulse": "N.s", "constant": "N"}


class PushLike(Protocol):
    """What the simulator needs of a push."""

    def mean_force_n(self, t0_s: float, t1_s: float) -> float: ...

    def location_at(self, t_s: float) -> str: ...

    def locations(self) -> tuple[str, ...]: ...


def _finite_nonneg(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise MjBalanceError(f"push {name} must be a finite number >= 0, got {value!r}")
    return value


@dataclass(frozen=True)
class Push:
    """An impulsive or constant horizontal push.

    Attributes:
        kind: ``impulse`` (size in N.s) or ``constant`` (size in N).
        size: magnitude, >= 0.
        direction: +1 pushes toward +x (the way the robot faces, "to the right"), -1 toward -x.
        location: a site name (``head``, ``chest``, ``hip``, ``knee``) or ``BODY+HEIGHT`` (metres along the body's
            z axis from its joint).
        start_s: when the push begins.
        duration_s: how long an impulse lasts (ignored for ``constant``, which acts until the end).
    """

    kind: str
    size: float
    direction: int = 1
    location: str = "head"
    start_s: float = 0.0
    duration_s: float = IMPULSE_DURATION_S

    def __post_init__(self) -> None:
        if self.kind not in PUSH_KINDS:
            raise MjBalanceError(f"unknown push kind {self.kind!r}; valid: {', '.join(PUSH_KINDS)}")
        _finite_nonneg("size", self.size)
        _finite_nonneg("start time", self.start_s)
        if self.direction not in (1, -1):
            raise MjBalanceError(f"push direction must be +1 or -1, got {self.direction!r}")
        duration = float(self.duration_s)
        if not math.isfinite(duration) or duration <= 0:
            raise MjBalanceError(f"push duration must be a finite number > 0 s, got {self.duration_s!r}")
        if not self.location:
            raise MjBalanceError("push location is empty; give a site name such as head, or BODY+HEIGHT")

    @property
    def unit(self) -> str:
        return PUSH_UNITS[self.kind]

    @property
    def force_n(self) -> float:
        """Signed x-force while the push acts."""
        f = self.size / self.duration_s if self.kind == "impulse" else self.size
        return self.direction * f

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s if self.kind == "impulse" else math.inf

    def mean_force_n(self, t0_s: float, t1_s: float) -> float:
        overlap = max(0.0, min(t1_s, self.end_s) - max(t0_s, self.start_s))
        return self.force_n * overlap / (t1_s - t0_s)

    def location_at(self, t_s: float) -> str:
        return self.location

    def locations(self) -> tuple[str, ...]:
        return (self.location,)

    def scaled(self, size: float) -> Push:
        """The same push with another size."""
        return Push(self.kind, size, self.direction, self.location, self.start_s, self.duration_s)

    def text(self) -> str:
        """The compact text form, as ``parse_push`` reads it."""
        s = f"{self.kind}:{self.direction * self.size:g}@{self.location}"
        if self.start_s:
            s += f",t={self.start_s:g}"
        if self.kind == "impulse" and self.duration_s != IMPULSE_DURATION_S:
            s += f",d={self.duration_s:g}"
        return s


@dataclass(frozen=True)
class PushProfile:
    """A time-varying push: piecewise-linear force through ``(time_s, force_n)`` knots, and a location schedule.

    Before the first knot and after the last the force is zero unless ``hold_last`` keeps the last value.
    ``sites`` is a tuple of ``(from_time_s, location)``: the location in force from that time on.
    """

    times_s: tuple[float, ...]
    forces_n: tuple[float, ...]
    sites: tuple[tuple[float, str], ...] = ((0.0, "head"),)
    hold_last: bool = True

    def __post_init__(self) -> None:
        t = np.asarray(self.times_s, float)
        f = np.asarray(self.forces_n, float)
        if t.ndim != 1 or t.size == 0 or t.shape != f.shape:
            raise MjBalanceError("a push profile needs as many knot times as forces, at least one")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(f))) or np.any(np.diff(t) < 0) or t[0] < 0:
            raise MjBalanceError("push profile times must be finite, >= 0 and non-decreasing; forces finite")
        if not self.sites or any(not loc for _, loc in self.sites):
            raise MjBalanceError("a push profile needs at least one (time, location) entry")

    def _force(self, t: np.ndarray) -> np.ndarray:
        tk = np.asarray(self.times_s)
        fk = np.asarray(self.forces_n)
        out = np.interp(t, tk, fk)
        out = np.where(t < tk[0], 0.0, out)
        if not self.hold_last:
            out = np.where(t > tk[-1], 0.0, out)
        return out

    def mean_force_n(self, t0_s: float, t1_s: float) -> float:
        # piecewise linear: integrate exactly with the knots that fall inside the interval
        tk = np.asarray(self.times_s)
        pts = np.concatenate(([t0_s], tk[(tk > t0_s) & (tk < t1_s)], [t1_s]))
        eps = 1e-12
        left = self._force(pts[:-1] + eps)
        right = self._force(pts[1:] - eps)
        return float(np.sum(0.5 * (left + right) * np.diff(pts)) / (t1_s - t0_s))

    def location_at(self, t_s: float) -> str:
        current = self.sites[0][1]
        for start, loc in self.sites:
            if t_s >= start:
                current = loc
        return current

    def locations(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(loc for _, loc in self.sites))


_PUSH_RE = re.compile(r"^(?P<kind>[a-z]+):(?P<size>[^@]+)@(?P<where>[^,]+)(?P<opts>(,[^,]+)*)$")


def parse_push(text: str) -> Push:
    """Read the compact text form ``KIND:SIZE@WHERE[,t=START][,d=DURATION]``."""
    form = "KIND:SIZE@WHERE[,t=START_S][,d=DURATION_S], e.g. impulse:10@head or constant:-20@chest"
    m = _PUSH_RE.match(text.strip())
    if not m:
        raise MjBalanceError(f"malformed push {text!r}; expected {form}")
    kind = m["kind"]
    if kind not in PUSH_KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r} in {text!r}; valid: {', '.join(PUSH_KINDS)}")
    try:
        signed = float(m["size"])
    except ValueError:
        raise MjBalanceError(f"push size {m['size']!r} in {text!r} is not a number; expected {form}") from None
    if not math.isfinite(signed):
        raise MjBalanceError(f"push size must be finite, got {m['size']!r}")
    opts = {"t": 0.0, "d": IMPULSE_DURATION_S}
    for opt in filter(None, m["opts"].split(",")):
        key, _, value = opt.partition("=")
        if key not in opts or not value:
            raise MjBalanceError(f"unknown push option {opt!r} in {text!r}; valid: t=START_S, d=DURATION_S")
        try:
            opts[key] = float(value)
        except ValueError:
            raise MjBalanceError(f"push option {opt!r} in {text!r} is not a number") from None
    return Push(
        kind=kind,
        size=abs(signed),
        direction=-1 if signed < 0 else 1,
        location=m["where"].strip(),
        start_s=opts["t"],
        duration_s=opts["d"],
    )
