"""Telling a short burst (an impulse) from a lasting (constant) push in a stream of force estimates.

A push starts when the estimated force leaves a dead band (``onset_force_n``, or ``onset_sigma`` standard
deviations). If it falls back into the band, or swings through zero, within ``impulse_max_s`` it was an impulse,
of the size of the estimate's integral over the burst; if it stays out longer it is a constant push. The swing the
other way right after an impulse (the filter correcting its velocities) is not a new push (``refractory_s``), nor is
the swing through zero that only a change of the bank's likeliest filter makes (another site's filter, of the other
sign).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

MIN_BURST_PERIODS = 3
"""A burst that delivers less than the dead band's force over this many control periods is noise, not a push."""

MIN_SWING_IMPULSE_NS = 1.0
"""Only an impulse of at least this size (N.s) is followed by a correction swing worth ignoring (``refractory_s``);
a smaller "impulse" is usually early noise, and ignoring the opposite onset after it would hide a real push."""


@dataclass
class PushDetector:
    """Tells a short burst (impulse) from a lasting (constant) push in a stream of force estimates.

    Phases: ``none`` -> ``burst`` when |F| leaves the dead band; ``burst`` -> ``impulse`` if it returns within
    ``impulse_max_s`` (size: the integral of the estimate over the burst), ``burst`` -> ``constant`` if it does
    not. ``impulse`` and ``constant`` go back to ``burst`` at the next onset (``impulse``) or to ``none`` when the
    constant push ends. ``burst_impulse_std_ns`` and ``last_impulse_std_ns``: the standard deviation of those
    integrals, the estimate's errors taken as fully correlated over the burst (the sum of std x period: an upper
    bound).
    """

    onset_force_n: float
    onset_sigma: float
    impulse_max_s: float
    refractory_s: float = 0.0
    phase: str = "none"
    burst_start_s: float = 0.0
    burst_impulse_ns: float = 0.0
    last_impulse_ns: float = 0.0
    last_impulse_time_s: float = -math.inf
    burst_impulse_std_ns: float = 0.0
    last_impulse_std_ns: float = 0.0
    burst_site: str | None = None
    events: list[dict] = field(default_factory=list)

    def reset(self) -> None:
        self.phase = "none"
        self.burst_site = None
        self.burst_start_s = 0.0
        self.burst_impulse_ns = 0.0
        self.last_impulse_ns = 0.0
        self.last_impulse_time_s = -math.inf
        self.burst_impulse_std_ns = 0.0
        self.last_impulse_std_ns = 0.0
        self.events = []

    def band_n(self, force_std_n: float) -> float:
        return max(self.onset_force_n, self.onset_sigma * force_std_n)

    def update(self, t_s: float, force_n: float, force_std_n: float, dt_s: float, site: str | None = None) -> str:
        """The phase after one estimate. ``site``: the site whose filter gave it (the bank's likeliest); during a
        burst, an estimate of the other sign from another site's filter than the burst's is not taken as the swing
        that ends the burst (nor added to its impulse): the likeliest filter changed, the push did not."""
        out = abs(force_n) > self.band_n(force_std_n)
        if self.phase in ("none", "impulse"):
            # the swing the other way right after an impulse is the filter's velocity correction, not a push
            swing = (
                t_s - self.last_impulse_time_s <= self.refractory_s
                and force_n * self.last_impulse_ns < 0
                and abs(self.last_impulse_ns) >= MIN_SWING_IMPULSE_NS
            )
            if out and not swing:
                self.phase = "burst"
                self.burst_start_s = t_s
                self.burst_impulse_ns = force_n * dt_s
                self.burst_impulse_std_ns = force_std_n * dt_s
                self.burst_site = site
        elif self.phase == "burst":
            lasted = t_s - self.burst_start_s >= MIN_BURST_PERIODS * dt_s - 1e-9
            if out and lasted and force_n * self.burst_impulse_ns < 0:
                if site is not None and self.burst_site is not None and site != self.burst_site:
                    return self.phase  # another site's filter, the other way: wait for the evidence to settle
                out = False  # the estimate swung through zero: the burst is over (the swing is the correction)
            else:
                self.burst_impulse_ns += force_n * dt_s
                self.burst_impulse_std_ns += force_std_n * dt_s
                if out and site is not None:
                    self.burst_site = site
            if not out:
                if abs(self.burst_impulse_ns) < self.onset_force_n * MIN_BURST_PERIODS * dt_s:
                    self.phase = "none"  # a blip of a period or two: encoder noise, not a push
                    return self.phase
                self.phase = "impulse"
                self.last_impulse_ns = self.burst_impulse_ns
                self.last_impulse_std_ns = self.burst_impulse_std_ns
                self.last_impulse_time_s = t_s
                self.events.append({"time_s": round(t_s, 6), "kind": "impulse", "size": self.burst_impulse_ns})
            elif t_s - self.burst_start_s > self.impulse_max_s:
                self.phase = "constant"
                self.events.append({"time_s": round(t_s, 6), "kind": "constant", "size": force_n})
        elif self.phase == "constant" and not out:
            self.phase = "none"
            self.events.append({"time_s": round(t_s, 6), "kind": "end", "size": 0.0})
        return self.phase
