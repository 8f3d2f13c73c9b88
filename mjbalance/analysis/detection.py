"""How early the encoders can show a push, and what braking only then leaves of one_link's bound.

The online controller (``mjbalance.control.online``) cannot react to a push before its encoders show it, and the oracle
(the table told the true push) reacts at once. This module measures the gap that no estimator can close, with an
*ideal* detector: one that knows the push's kind, size, site, direction and onset, and only has to tell it from
encoder noise. Every real estimator, which must also find those, is slower.

- ``encoder_signal``: the joint angles the push adds at each control instant t_k = k T (k = 1, 2, ...) while the
  robot has not reacted (zero joint torque; upright at rest without a push the angles stay zero, so this is the
  whole difference between "push" and "no push").
- ``matched_filter_snr``: d'(t_k) = sqrt(sum_{i <= k} |s(t_i)|^2) / sigma, for encoders with white Gaussian
  noise of standard deviation sigma (``EstimatorConfig.noise_deg``, the noise the online controller is compared
  with). For a known signal in white Gaussian noise the matched filter is the most powerful test (Neyman-Pearson):
  deciding at t_k with false-alarm probability alpha it detects with probability Phi(d' - z_alpha), z_alpha =
  Phi^-1(1 - alpha), and no detector does better.
- ``detection_time_s``: the first control instant at which that probability reaches ``detection`` (default 0.5).
- ``false_alarm_needed``: the false-alarm probability per decision that an ideal detector must accept to detect a
  push, with probability ``detection``, by a given time: 1 - Phi(d' - Phi^-1(detection)).
- ``noise_deg_needed``: the largest encoder noise at which an ideal detector sees a push by a given time with
  probability ``detection`` at false-alarm probability alpha. The signal does not depend on the noise and d' is
  proportional to 1 / sigma, so sigma_needed = sigma d'(sigma) / (z_alpha + Phi^-1(detection)), for any sigma.

For one_link (one degree of freedom) ``limits.late_brake_recovered`` is exact: with no ankle torque before a start
time and the hardest brake after, the lean is the slowest any such controller can get (the comparison argument of
``mjbalance.analysis.bounds.exact``). From it:

- ``braking_deadline_s``: the latest brake start that still recovers a push. Small-angle closed form for a
  constant push on the pinned foot (tested): the lean obeys I theta'' = m g c theta + F h, so the free lean is
  theta = (F h / m g c)(cosh w t - 1) with w = sqrt(m g c / I), and the braked one stops iff its state at the start
  lies inside the stable manifold of the braked saddle, which gives t_deadline = ln(tau_max / (F h)) / w.
- ``detection_limited_max``: the largest push recovered when the brake starts at the ideal detection time of that
  push. A controller that brakes only on detection (the paper's Fig. 2: estimate, then look up) cannot recover a
  larger one at that false-alarm rate; one that brakes on weaker evidence pays with false alarms (full ankle torque
  on noise) at the rate ``false_alarm_needed`` gives.

Where the push's site must be found too (two links and more; ``mjbalance.control.estimator``'s bank of one filter per
site),
the encoders must also tell it from a push at another site. ``site_confusion_snr``: the ideal test between the push
and the best-matching push of any size and sign at ``other_site`` (a generalized likelihood ratio test: the other
site's push is fitted by least squares to the samples so far), whose signal-to-noise ratio is the distance of the
push's signal from the other site's, d'(t_k) = ||P_k s|| / sigma with P_k the projection off the span of the other
site's (unit) signal over the samples up to t_k. The signals are those of the unreacting robot, linear in the size
over the short times that matter (small angles). ``site_confusion_time_s``: the first control instant at which it
reaches z_alpha + Phi^-1(detection), as ``detection_time_s``.

Two links and more have no such exact bound (their joints can trade a late start against a lean of the trunk;
``mjbalance compare`` measures them), so the deadline and the detection-limited max are one_link's only.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.stats import norm

from mjbalance import constants as C
from mjbalance.analysis.bounds.exact import KINDS, UNITS, exact_one_link, late_brake_recovered, pendulum_params
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError

FALSE_ALARM = 0.01
"""Default false-alarm probability per decision of the ideal detector (one push seen at rest in 100 decisions)."""
DETECTION = 0.5
"""Default detection probability the ideal detector must reach (the median detection time)."""
SIGNAL_HORIZON_S = 1.0
"""How long the unreacting robot's encoder signal is simulated (every push of the tables is seen well before)."""
CONFUSION_HORIZON_S = 0.3
"""How long the two signals of the site-confusion test are simulated (its pushes are told apart well before, or
the robot is far past small angles and the test means little)."""
_BISECT_REL_TOL = 1e-4
"""Relative width at which the bisections of this module stop (far below the 1% of every max push)."""


def _check_probability(name: str, value: float) -> None:
    if not (math.isfinite(value) and 0.0 < value < 1.0):
        raise MjBalanceError(f"{name} must be a probability strictly between 0 and 1, got {value!r}")


def encoder_signal(
    bm: BalanceModel, push: Push, horizon_s: float = SIGNAL_HORIZON_S, to_failure: bool = True
) -> np.ndarray:
    """(k, n) joint angles (rad) at t_1 = T, t_2 = 2 T, ... under ``push`` with zero joint torque, until the horizon
    or, with ``to_failure``, the first failure (a joint leaving its range), whichever comes first (MuJoCo does not
    stop a joint at its range: without ``to_failure`` the signal runs on past it)."""
    n = bm.n_joints
    zero = LinearFeedback(gains=np.zeros((1, n, 2 * n)), desired_state=np.zeros((1, 2 * n)))
    cfg = SimConfig(horizon_s=horizon_s, nthread=1, record=True, stop_on_failure=to_failure)
    r = simulate(bm, zero, [push], config=cfg)
    assert r.q is not None  # record=True
    q = r.q[0][1:]
    if to_failure and r.failed[0]:
        q = q[: max(1, int(math.floor(r.fail_time_s[0] / C.CONTROL_PERIOD_S + 1e-9)))]
    return q


def matched_filter_snr(signal_rad: np.ndarray, noise_rad: float) -> np.ndarray:
    """d'(t_k) for every k: the matched filter's signal-to-noise ratio with the samples up to t_k (module
    docstring); ``signal_rad`` is (k, n) as ``encoder_signal`` gives it, ``noise_rad`` the encoder's standard
    deviation."""
    _check_noise_rad(noise_rad)
    s = np.asarray(signal_rad, float)
    return np.sqrt(np.cumsum(np.sum(s.reshape(len(s), -1) ** 2, axis=1))) / noise_rad


def detection_time_s(
    bm: BalanceModel,
    push: Push,
    noise_deg: float,
    false_alarm: float = FALSE_ALARM,
    detection: float = DETECTION,
    horizon_s: float = SIGNAL_HORIZON_S,
) -> float:
    """The first control instant (s after the onset) at which an ideal detector sees ``push`` with probability
    ``detection`` at ``false_alarm`` per decision; inf if not within the horizon."""
    _check_probability("false_alarm", false_alarm)
    _check_probability("detection", detection)
    return _first_instant_s(matched_filter_snr(encoder_signal(bm, push, horizon_s), math.radians(noise_deg)),
                            false_alarm, detection)  # fmt: skip


def _first_instant_s(snr: np.ndarray, false_alarm: float, detection: float) -> float:
    """The first control instant t_k = k T at which d'(t_k) reaches z_alpha + Phi^-1(detection); inf if none."""
    hit = np.flatnonzero(snr >= norm.isf(false_alarm) + norm.ppf(detection))
    return float((hit[0] + 1) * C.CONTROL_PERIOD_S) if hit.size else math.inf


def _check_noise_rad(noise_rad: float) -> None:
    if not (math.isfinite(noise_rad) and noise_rad > 0):
        raise MjBalanceError(f"encoder noise must be a finite number > 0 rad for a detection time, got {noise_rad!r}")


def false_alarm_needed(
    bm: BalanceModel, push: Push, noise_deg: float, by_s: float, detection: float = DETECTION
) -> tuple[float, float]:
    """(false-alarm probability, d') of an ideal detector that sees ``push`` with probability ``detection`` at the
    last control instant at or before ``by_s``; (1, 0) when no sample is taken by then."""
    _check_probability("detection", detection)
    k = int(math.floor(by_s / C.CONTROL_PERIOD_S + 1e-9))
    if k < 1:
        return 1.0, 0.0
    snr = matched_filter_snr(encoder_signal(bm, push, max(by_s, C.CONTROL_PERIOD_S)), math.radians(noise_deg))
    d = float(snr[min(k, len(snr)) - 1])
    return float(norm.sf(d - norm.ppf(detection))), d


def noise_deg_needed(
    bm: BalanceModel,
    push: Push,
    by_s: float,
    false_alarm: float = FALSE_ALARM,
    detection: float = DETECTION,
) -> float:
    """The largest encoder noise (degrees) at which an ideal detector sees ``push`` with probability ``detection``
    at the last control instant at or before ``by_s``, with false-alarm probability ``false_alarm`` per decision
    (module docstring); 0 when no sample is taken by then, inf when those probabilities need no signal."""
    _check_probability("false_alarm", false_alarm)
    _check_probability("detection", detection)
    need = norm.isf(false_alarm) + norm.ppf(detection)
    if need <= 0:
        return math.inf
    reference_deg = 1.0  # any noise: d' scales as 1 / sigma
    _, snr = false_alarm_needed(bm, push, reference_deg, by_s, detection)
    return reference_deg * snr / need


def site_confusion_snr(
    bm: BalanceModel, push: Push, other_site: str, noise_rad: float, horizon_s: float = CONFUSION_HORIZON_S
) -> np.ndarray:
    """d'(t_k) for every k of the ideal test telling ``push`` from the best-matching push at ``other_site`` (module
    docstring), for encoders with white Gaussian noise of ``noise_rad``; zero where the two signals are parallel.
    Both signals run to the horizon (``encoder_signal`` without ``to_failure``): a joint at its range in the stand
    pose (three_link's knee) would otherwise end one of them at the first sample."""
    bm.site_height_m(other_site)  # refuses a site the model lacks
    _check_noise_rad(noise_rad)
    if other_site == push.location:
        raise MjBalanceError(f"the other site must differ from the push's ({push.location!r})")
    s = encoder_signal(bm, push, horizon_s, to_failure=False)
    other = Push(push.kind, push.size, push.direction, other_site, push.start_s, push.duration_s)
    u = encoder_signal(bm, other, horizon_s, to_failure=False)
    k = min(len(s), len(u))
    s, u = s[:k].reshape(k, -1), u[:k].reshape(k, -1)
    ss = np.cumsum(np.sum(s * s, axis=1))
    su = np.cumsum(np.sum(s * u, axis=1))
    uu = np.cumsum(np.sum(u * u, axis=1))
    residual = ss - np.divide(su**2, uu, out=np.zeros_like(su), where=uu > 0)
    return np.sqrt(np.maximum(residual, 0.0)) / noise_rad


def site_confusion_time_s(
    bm: BalanceModel,
    push: Push,
    other_site: str,
    noise_deg: float,
    false_alarm: float = FALSE_ALARM,
    detection: float = DETECTION,
    horizon_s: float = CONFUSION_HORIZON_S,
) -> float:
    """The first control instant (s after the onset) at which the ideal test tells ``push`` from any push at
    ``other_site`` with probability ``detection``, mistaking the other site's for it with probability
    ``false_alarm``; inf if not within the horizon."""
    _check_probability("false_alarm", false_alarm)
    _check_probability("detection", detection)
    snr = site_confusion_snr(bm, push, other_site, math.radians(noise_deg), horizon_s)
    return _first_instant_s(snr, false_alarm, detection)


def _bisect(ok: Callable[[float], bool], lo: float, hi: float) -> float:
    """The last x found with ok(x), for ok true at ``lo`` and false at ``hi``, to ``_BISECT_REL_TOL`` of ``hi``."""
    while hi - lo > _BISECT_REL_TOL * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def _one_link(bm: BalanceModel) -> None:
    if bm.n_joints != 1:
        raise MjBalanceError(
            f"the braking deadline and the detection-limited max are exact for one_link only; {bm.name} has "
            f"{bm.n_joints} joints (mjbalance compare measures the others)"
        )


def braking_deadline_s(bm: BalanceModel, kind: str, size: float, site: str = "head", direction: int = 1) -> float:
    """one_link: the latest brake start (s after the onset) that still recovers the push (module docstring); nan if
    not even braking at the onset does (the push is beyond the exact bound)."""
    _one_link(bm)
    p = pendulum_params(bm, site, direction)
    if not late_brake_recovered(p, kind, size, 0.0)[0]:
        return math.nan
    lo, hi = 0.0, 0.05
    while late_brake_recovered(p, kind, size, hi)[0]:
        lo, hi = hi, 2 * hi
        if hi > 60.0:
            return math.inf  # never needs a brake (held with zero torque)
    return _bisect(lambda start_s: late_brake_recovered(p, kind, size, start_s)[0], lo, hi)


def detection_limited_max(
    bm: BalanceModel,
    kind: str,
    site: str = "head",
    direction: int = 1,
    noise_deg: float = 0.1,
    false_alarm: float = FALSE_ALARM,
    detection: float = DETECTION,
    grid_points: int = 20,
    target: float | None = None,
) -> dict:
    """one_link: the largest push recovered when the hardest brake starts at the push's ideal detection time
    (``detection_time_s``), with the exact bound beside it. A grid of ``grid_points`` sizes up to the exact bound,
    then bisection below its first failure, to ``_BISECT_REL_TOL``.

    Returns a JSON-ready dict: ``max``, ``unit``, ``exact_bound``, ``ratio`` (max / bound), ``detection_time_s`` (at
    the max), the settings, and ``target``: for a push of ``target`` (default 0.9 x the bound), the braking
    deadline, the false alarm an ideal detector must accept to see that push by then (``false_alarm_needed``) and
    the largest encoder noise at which it sees it by then at ``false_alarm`` (``noise_deg_needed``)."""
    _one_link(bm)
    if kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
    if not (math.isfinite(noise_deg) and noise_deg > 0):
        raise MjBalanceError(f"encoder noise must be a finite number > 0 degrees, got {noise_deg!r}")
    _check_probability("false_alarm", false_alarm)
    _check_probability("detection", detection)
    if target is not None and not (math.isfinite(target) and target > 0):
        raise MjBalanceError(f"the target push must be a finite size > 0, got {target!r}")
    p = pendulum_params(bm, site, direction)
    bound = exact_one_link(bm, kind, site, direction).bound

    def seen_in_time(size: float) -> bool:
        t = detection_time_s(bm, Push(kind, size, direction, site), noise_deg, false_alarm, detection)
        return math.isfinite(t) and late_brake_recovered(p, kind, size, t)[0]

    grid = np.linspace(0.0, bound, grid_points + 1)[1:]
    ok = [seen_in_time(float(s)) for s in grid]
    if all(ok):
        lo = bound
    else:
        first = ok.index(False)
        lo = _bisect(seen_in_time, float(grid[first - 1]) if first else 0.0, float(grid[first]))
    target = 0.9 * bound if target is None else float(target)
    deadline = braking_deadline_s(bm, kind, target, site, direction)
    if math.isnan(deadline):  # beyond the exact bound: no detector is early enough
        alarm, snr, noise_needed = 1.0, 0.0, 0.0
    elif math.isinf(deadline):  # held without a brake: nothing to detect in time
        alarm, snr, noise_needed = 0.0, 0.0, math.inf
    else:
        target_push = Push(kind, target, direction, site)
        alarm, snr = false_alarm_needed(bm, target_push, noise_deg, deadline, detection)
        noise_needed = noise_deg_needed(bm, target_push, deadline, false_alarm, detection)
    t_max = detection_time_s(bm, Push(kind, lo, direction, site), noise_deg, false_alarm, detection) if lo else 0.0
    return {
        "model": bm.name,
        "foot": bm.foot_variant,
        "kind": kind,
        "site": site,
        "direction": direction,
        "unit": UNITS[kind],
        "noise_deg": noise_deg,
        "false_alarm": false_alarm,
        "detection": detection,
        "max": lo,
        "exact_bound": bound,
        "ratio": lo / bound if bound > 0 else None,
        "detection_time_s": t_max,
        "target": {
            "size": target,
            "brake_by_s": deadline,
            "snr": snr,
            "false_alarm_needed": alarm,
            "noise_deg_needed": noise_needed,
        },
    }
