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

Time-varying profiles (``PushProfile``; constructors ``ramp_profile``, ``step_profile``, ``reverse_profile``,
``move_profile``, ``knots_profile``) have their own text form, read by ``parse_profile`` (``parse_any_push`` reads
both forms). Forces in N, signed (negative: toward -x); times in s:

- ``ramp:F0>F1@WHERE[,t=START][,d=DURATION]``: F0 at START rising linearly to F1 at START+DURATION (default 0.5 s),
  then held; e.g. ``ramp:0>40@head,t=0.5,d=1``.
- ``step:F0>F1@WHERE,t=T_STEP[,s=START]``: F0 from START (default 0), F1 from T_STEP on; e.g. ``step:20>35@head,t=1``.
- ``reverse:F@WHERE,t=T_REV[,s=START]``: F, then -F from T_REV on (a step to the opposite direction).
- ``move:F@WHERE1>WHERE2,t=T_MOVE[,s=START]``: F at WHERE1, from T_MOVE on at WHERE2; e.g. ``move:30@head>hip,t=1``.
- ``knots:T=F;T=F;...@WHERE[;T=WHERE2...][,hold=0]``: piecewise linear through the knots (two knots at one time
  make a step), held after the last unless ``hold=0``; WHERE may change at the listed times. Every profile's
  ``text()`` gives this form (or the form it was made from).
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

    def mean_forces_n(self, n_steps: int, period_s: float) -> np.ndarray:
        """``mean_force_n`` over each of ``n_steps`` periods from t = 0, vectorized (the same operations, so the
        same bits)."""
        t0 = np.arange(n_steps) * period_s
        t1 = t0 + period_s
        overlap = np.maximum(0.0, np.minimum(t1, self.end_s) - np.maximum(t0, self.start_s))
        return self.force_n * overlap / (t1 - t0)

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
    label: str = ""
    """The text form it was made from (``text()`` falls back to the ``knots:`` form); no effect on the force."""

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

    def force_at_n(self, t_s: float) -> float:
        """The signed force at time t (after the step at a duplicated knot time)."""
        return float(self._force(np.asarray([t_s + 1e-12]))[0])

    def impulse_ns(self, t0_s: float, t1_s: float) -> float:
        """The impulse delivered over [t0, t1] (the exact integral of the piecewise-linear force), N.s."""
        return self.mean_force_n(t0_s, t1_s) * (t1_s - t0_s)

    def text(self) -> str:
        """A text form that ``parse_profile`` reads back into the same force and locations."""
        if self.label:
            return self.label
        knots = ";".join(f"{t:g}={f:g}" for t, f in zip(self.times_s, self.forces_n, strict=True))
        where = self.sites[0][1] + "".join(f";{t:g}={loc}" for t, loc in self.sites[1:])
        return f"knots:{knots}@{where}" + ("" if self.hold_last else ",hold=0")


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


# --- time-varying profiles: constructors and text form ------------------------------------------------------------
PROFILE_KINDS: tuple[str, ...] = ("ramp", "step", "reverse", "move", "knots")
DEFAULT_RAMP_S = 0.5
"""Duration of a ramp when the text form gives none."""


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise MjBalanceError(f"push profile {name} must be a finite number, got {value!r}")
    return value


def ramp_profile(
    from_n: float, to_n: float, duration_s: float = DEFAULT_RAMP_S, start_s: float = 0.0, location: str = "head"
) -> PushProfile:
    """Force rising (or falling) linearly from ``from_n`` at ``start_s`` to ``to_n`` after ``duration_s``, then held."""
    f0, f1 = _finite("start force", from_n), _finite("end force", to_n)
    t0 = _finite_nonneg("start time", start_s)
    d = _finite("ramp duration", duration_s)
    if d <= 0:
        raise MjBalanceError(f"ramp duration must be > 0 s, got {duration_s!r}")
    label = f"ramp:{f0:g}>{f1:g}@{location}" + (f",t={t0:g}" if t0 else "") + f",d={d:g}"
    return PushProfile((t0, t0 + d), (f0, f1), ((0.0, location),), True, label)


def step_profile(
    from_n: float, to_n: float, step_s: float, start_s: float = 0.0, location: str = "head"
) -> PushProfile:
    """A constant ``from_n`` from ``start_s``, stepping to ``to_n`` at ``step_s`` (size or direction change)."""
    f0, f1 = _finite("force before the step", from_n), _finite("force after the step", to_n)
    t0 = _finite_nonneg("start time", start_s)
    ts = _finite_nonneg("step time", step_s)
    if ts < t0:
        raise MjBalanceError(f"the step time {ts:g} s comes before the start {t0:g} s")
    label = f"step:{f0:g}>{f1:g}@{location},t={ts:g}" + (f",s={t0:g}" if t0 else "")
    return PushProfile((t0, ts, ts), (f0, f0, f1), ((0.0, location),), True, label)


def reverse_profile(force_n: float, reverse_s: float, start_s: float = 0.0, location: str = "head") -> PushProfile:
    """A constant ``force_n`` that reverses to ``-force_n`` at ``reverse_s``."""
    p = step_profile(force_n, -float(force_n), reverse_s, start_s, location)
    label = f"reverse:{p.forces_n[0]:g}@{location},t={p.times_s[1]:g}" + (f",s={p.times_s[0]:g}" if start_s else "")
    return PushProfile(p.times_s, p.forces_n, p.sites, True, label)


def move_profile(
    force_n: float, from_location: str, to_location: str, move_s: float, start_s: float = 0.0
) -> PushProfile:
    """A constant ``force_n`` from ``start_s`` at ``from_location`` that moves to ``to_location`` at ``move_s``."""
    f = _finite("force", force_n)
    t0 = _finite_nonneg("start time", start_s)
    tm = _finite_nonneg("move time", move_s)
    if tm < t0:
        raise MjBalanceError(f"the move time {tm:g} s comes before the start {t0:g} s")
    if not from_location or not to_location:
        raise MjBalanceError("a moving push needs two locations, e.g. move:30@head>hip,t=1")
    label = f"move:{f:g}@{from_location}>{to_location},t={tm:g}" + (f",s={t0:g}" if t0 else "")
    return PushProfile((t0,), (f,), ((0.0, from_location), (tm, to_location)), True, label)


def knots_profile(
    knots: list[tuple[float, float]], sites: list[tuple[float, str]], hold_last: bool = True
) -> PushProfile:
    """A piecewise-linear profile through ``(time_s, force_n)`` knots with a ``(from_time_s, location)`` schedule."""
    return PushProfile(tuple(float(t) for t, _ in knots), tuple(float(f) for _, f in knots), tuple(sites), hold_last)


_PROFILE_RE = re.compile(r"^(?P<kind>[a-z]+):(?P<body>[^@]+)@(?P<where>[^,]+)(?P<opts>(,[^,]+)*)$")
_PROFILE_FORMS = (
    "ramp:F0>F1@WHERE[,t=START][,d=DURATION], step:F0>F1@WHERE,t=T_STEP[,s=START], "
    "reverse:F@WHERE,t=T_REV[,s=START], move:F@WHERE1>WHERE2,t=T_MOVE[,s=START], knots:T=F;T=F@WHERE[,hold=0]"
)


def _number(text: str, what: str, whole: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise MjBalanceError(f"{what} {text!r} in {whole!r} is not a number; forms: {_PROFILE_FORMS}") from None
    if not math.isfinite(value):
        raise MjBalanceError(f"{what} in {whole!r} must be finite")
    return value


def parse_profile(text: str) -> PushProfile:
    """Read the text form of a time-varying push (see the module docstring)."""
    m = _PROFILE_RE.match(text.strip())
    if not m:
        raise MjBalanceError(f"malformed push profile {text!r}; forms: {_PROFILE_FORMS}")
    kind, body, where = m["kind"], m["body"].strip(), m["where"].strip()
    if kind not in PROFILE_KINDS:
        raise MjBalanceError(f"unknown push profile kind {kind!r} in {text!r}; valid: {', '.join(PROFILE_KINDS)}")
    allowed = {"ramp": ("t", "d"), "step": ("t", "s"), "reverse": ("t", "s"), "move": ("t", "s"), "knots": ("hold",)}
    opts: dict[str, float] = {}
    for opt in filter(None, m["opts"].split(",")):
        key, _, value = opt.partition("=")
        key = key.strip()
        if key not in allowed[kind] or not value:
            valid = ", ".join(f"{k}=..." for k in allowed[kind])
            raise MjBalanceError(f"unknown option {opt!r} for a {kind} profile in {text!r}; valid: {valid}")
        opts[key] = _number(value, f"option {key}", text)
    needs_t = kind in ("step", "reverse", "move")
    if needs_t and "t" not in opts:
        raise MjBalanceError(f"a {kind} profile needs the change time t=..., e.g. {kind}:...,t=1 (got {text!r})")
    if kind in ("ramp", "step"):
        lo, sep, hi = body.partition(">")
        if not sep:
            raise MjBalanceError(f"a {kind} profile needs two forces F0>F1, got {text!r}")
        f0, f1 = _number(lo, "force", text), _number(hi, "force", text)
        if kind == "ramp":
            return ramp_profile(f0, f1, opts.get("d", DEFAULT_RAMP_S), opts.get("t", 0.0), where)
        return step_profile(f0, f1, opts["t"], opts.get("s", 0.0), where)
    if kind == "reverse":
        return reverse_profile(_number(body, "force", text), opts["t"], opts.get("s", 0.0), where)
    if kind == "move":
        a, sep, b = where.partition(">")
        if not sep:
            raise MjBalanceError(f"a move profile needs two locations WHERE1>WHERE2, got {text!r}")
        return move_profile(_number(body, "force", text), a.strip(), b.strip(), opts["t"], opts.get("s", 0.0))
    knots = []
    for item in filter(None, body.split(";")):
        t, sep, f = item.partition("=")
        if not sep:
            raise MjBalanceError(f"a knot must read TIME=FORCE, got {item!r} in {text!r}")
        knots.append((_number(t, "knot time", text), _number(f, "knot force", text)))
    parts = where.split(";")
    sites: list[tuple[float, str]] = [(0.0, parts[0].strip())]
    for item in parts[1:]:
        t, sep, loc = item.partition("=")
        if not sep or not loc.strip():
            raise MjBalanceError(f"a location change must read TIME=WHERE, got {item!r} in {text!r}")
        sites.append((_number(t, "location time", text), loc.strip()))
    return knots_profile(knots, sites, hold_last=opts.get("hold", 1.0) != 0)


def parse_any_push(text: str) -> Push | PushProfile:
    """A ``Push`` (impulse/constant) or a ``PushProfile`` (ramp/step/reverse/move/knots), by the kind in front."""
    kind = text.strip().partition(":")[0]
    if kind in PROFILE_KINDS:
        return parse_profile(text)
    return parse_push(text)


def point_force_wrench(force_n: np.ndarray, point_m: np.ndarray, com_m: np.ndarray) -> np.ndarray:
    """The ``xfrc_applied`` row that acts as a force at a point: ``[F, (p - xipos) x F]``.

    ``xfrc_applied`` applies its force at the body's centre of mass (``xipos``) in world coordinates, so a force at
    another point also needs the moment of that force about the CoM (the same wrench ``mj_applyFT`` builds from a
    force at a point).

    Args:
        force_n: (..., 3) world force, N.
        point_m: (..., 3) world point it acts at, m.
        com_m: (..., 3) the body's world CoM (``data.xipos[body]``), m.
    Returns:
        (..., 6) force then torque (N, N.m); negative zeros are written as 0.0.
    """
    force = np.asarray(force_n, dtype=float)
    r = np.asarray(point_m, dtype=float) - np.asarray(com_m, dtype=float)
    force, r = np.broadcast_arrays(force, r)
    # + 0.0 turns the -0.0 that a cross product with zero force components gives into 0.0
    return np.concatenate([force + 0.0, np.cross(r, force) + 0.0], axis=-1)


def horizontal_push_wrench(force_n: np.ndarray | float, point_m: np.ndarray, com_m: np.ndarray) -> np.ndarray:
    """``point_force_wrench`` of a force along world x (the pushes of this package): (..., 6)."""
    fx = np.asarray(force_n, dtype=float)
    force = np.zeros((*fx.shape, 3))
    force[..., 0] = fx
    return point_force_wrench(force, point_m, com_m)
