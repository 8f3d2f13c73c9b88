"""The push estimator's belief (``PushBelief``): the joint state, its covariance and weighted push hypotheses.

Built each control period from the bank of site filters (``control.estimator``) and the burst/end detector
(``control.detector``), with no quantity the bank does not already hold. The weight of a hypothesis is a product of
three probabilities:

1. **Site** ``p_i``: the bank's multiple-model adaptive estimate (MMAE) over its site filters: ``p_i`` proportional
   to ``exp(L_i)``, ``L_i`` the filter's innovation log-likelihoods summed with the forgetting time
   ``EstimatorConfig.site_memory_s`` (plus the end test's log-likelihood gain when it fires), equal prior over sites.
2. **A push acting now** ``r_i``: filter i's posterior on the push force is N(f_i, s_i^2). The hypothesis "no force
   now" (F = 0) is nested in the filter's model, so its Bayes factor against "some force" is the Savage-Dickey
   density ratio ``B_i = N(0; f_i, s_i^2) / N(0; 0, s0^2)`` = (s0 / s_i) exp(-f_i^2 / (2 s_i^2)), ``s0`` the
   filter's prior standard deviation of the force (``initial_force_std_n``); with the prior probability of a push
   ``push_prior_probability`` = pi, r_i = pi / (pi + (1 - pi) B_i). The s0 / s_i factor is the Occam penalty of a
   free force: with s0 = 60 N and s_i = 1 N a force is believed only beyond about 2.9 s_i.
3. **The kind**, from the detector's phase (which the end test drives):
   - ``none`` or ``constant``: a force acting now is a constant push (site i, force f_i); no force now is no push.
   - ``burst`` of age a (since the detector saw it begin): a force acting now is an impulse with probability
     q = (1 - a / d) L_I / ((1 - a / d) L_I + L_C) and a constant push with 1 - q. This is Bayes' rule with even
     prior odds and two likelihoods. The estimator's duration model: an impulse ends at a time uniform within
     ``impulse_max_s`` = d (the detector calls a longer burst constant), so P(still on at a | impulse) = 1 - a / d,
     1 for a constant push. And the force (``KindPrior``, where the controller gives one; else L_I = L_C): each
     kind's force is uniform within the largest the push table holds of it at the site (an impulse's: its size
     over the paper's 0.1 s), so L_k = P(f_i's posterior | kind k), the uniform prior convolved with the filter's
     Gaussian. The paper's impulses are large forces briefly and its constant pushes smaller ones: a force that
     only an impulse could have is an impulse from the first period, a moderate one most likely a constant push.
     The impulse's size is the paper's impulse at that force, f_i x ``IMPULSE_DURATION_S``, while the burst is
     younger than that (its total is its force times its duration, whatever the detection lag); after, the
     impulse delivered so far (the detector's integral of the likeliest filter's force) plus f_i times the
     expected remaining duration (d - a) / 2. No force now during a burst: no push (the burst was noise).
   - ``impulse`` (the detector saw the last burst end within d): a force acting now is a constant push (a new one,
     not yet a burst); the "no force now" mass of all the sites is that impulse, over, with weight lambda^k, k
     control periods after its end was seen, lambda = exp(-period / site_memory_s) (the bank's forgetting factor:
     its evidence fades as the site scores' does), and no push with 1 - lambda^k. The impulse is at the burst's
     site (the likeliest filter's while it lasted), of the detector's integral.

The weights are non-negative and sum to 1 by construction (site x push-now x kind, each a probability). For one_link
the bank has one filter whose push is the moment about the ankle; its hypotheses name the assumed site
(``one_link_assumed_site``) and ``PushBelief.site_observable`` is False.

The point estimate the belief carries (``PushEstimate``, which the table lookups read) is defined here too;
``control.estimator`` re-exports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mjbalance.constants import IMPULSE_DURATION_S
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError

KINDS = ("none", "impulse", "constant")
"""The hypotheses' kinds."""


@dataclass(frozen=True)
class PushEstimate:
    """The estimator's point estimate after one control step (the likeliest filter and the detector's phase).

    Attributes:
        time_s: time of the measurement.
        force_n: estimated signed force at ``site`` (for one_link: moment / assumed site height).
        force_std_n: its standard deviation.
        moment_nm: estimated push moment about the ankle in the stand pose (F * h), signed.
        site: the most likely site (for one_link the assumed one).
        site_observable: False for one_link (only the moment is observable).
        site_probabilities: posterior probability of each site of the bank.
        phase: ``none`` (no push), ``burst`` (a push began, kind not yet known), ``impulse`` (the last push was a
            short burst; it is over), ``constant`` (a lasting push).
        kind: ``impulse`` or ``constant`` once known, else None.
        size: the push size for the table: |impulse| (N.s) for an impulse or burst, |force| (N) for a constant push.
        direction: +1 or -1 (0 when there is no push).
        q, qd: the estimated joint state.
    """

    time_s: float
    force_n: float
    force_std_n: float
    moment_nm: float
    site: str
    site_observable: bool
    site_probabilities: dict[str, float]
    phase: str
    kind: str | None
    size: float
    direction: int
    q: np.ndarray
    qd: np.ndarray

    def summary(self) -> dict:
        """JSON-ready fields (without the state)."""
        return {
            "time_s": round(self.time_s, 6),
            "force_n": self.force_n,
            "force_std_n": self.force_std_n,
            "moment_nm": self.moment_nm,
            "site": self.site,
            "site_probabilities": self.site_probabilities,
            "phase": self.phase,
            "kind": self.kind,
            "size": self.size,
            "direction": self.direction,
        }

    def to_json(self) -> dict:
        """JSON-ready, with the state and the unrounded time (``from_json`` gives it back)."""
        out = self.summary()
        out.update(time_s=self.time_s, site_observable=self.site_observable, q=self.q.tolist(), qd=self.qd.tolist())
        return out

    @classmethod
    def from_json(cls, doc: dict) -> PushEstimate:
        return cls(
            time_s=float(doc["time_s"]),
            force_n=float(doc["force_n"]),
            force_std_n=float(doc["force_std_n"]),
            moment_nm=float(doc["moment_nm"]),
            site=str(doc["site"]),
            site_observable=bool(doc["site_observable"]),
            site_probabilities={str(k): float(v) for k, v in doc["site_probabilities"].items()},
            phase=str(doc["phase"]),
            kind=None if doc["kind"] is None else str(doc["kind"]),
            size=float(doc["size"]),
            direction=int(doc["direction"]),
            q=np.asarray(doc["q"], float),
            qd=np.asarray(doc["qd"], float),
        )


@dataclass(frozen=True)
class PushHypothesis:
    """One push the belief allows, with its probability.

    Attributes:
        kind: ``none`` (no push), ``impulse`` (a burst that ends; it may already be over) or ``constant`` (a force
            that stays).
        weight: its probability, in [0, 1]; a belief's weights sum to 1.
        site: the push site (None for ``none``; for one_link the assumed site, the site is not observable).
        size: impulse: |J| in N.s; constant: |F| in N; none: 0. Always >= 0.
        size_std: standard deviation of ``size`` (N.s or N): for a constant push the filter's force standard
            deviation; for an impulse over, that of the detector's integral; during a burst, the force's times the
            paper's impulse duration (after it: the integral's plus the force's times the expected remaining
            duration, the errors taken as fully correlated: an upper bound); 0 for ``none``.
        direction: +1 (+x) or -1 (-x); 0 for ``none``.
        onset_s: when the push began (s), as the detector saw it; None for ``none`` and for a constant push not yet
            detected (a force within the detector's dead band).
        ended_s: impulse: when the detector saw it end (s); None while it goes on, and for the other kinds.
    """

    kind: str
    weight: float
    site: str | None = None
    size: float = 0.0
    size_std: float = 0.0
    direction: int = 0
    onset_s: float | None = None
    ended_s: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise MjBalanceError(f"push hypothesis kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not (math.isfinite(self.weight) and 0.0 <= self.weight <= 1.0 + 1e-12):
            raise MjBalanceError(f"push hypothesis weight must be in [0, 1], got {self.weight!r}")
        if not (math.isfinite(self.size) and self.size >= 0 and math.isfinite(self.size_std) and self.size_std >= 0):
            raise MjBalanceError(f"push hypothesis size and size_std must be finite and >= 0, got {self.size!r}")
        if self.kind == "none" and (self.site is not None or self.size != 0 or self.direction != 0):
            raise MjBalanceError("a no-push hypothesis has no site, size or direction")
        if self.kind != "none" and (self.site is None or self.direction not in (1, -1)):
            raise MjBalanceError(f"a {self.kind} hypothesis needs a site and a direction of +1 or -1")

    def push(self) -> Push | None:
        """The hypothesis as a ``core.pushes.Push`` of the paper's kinds (None for ``none``)."""
        if self.kind == "none" or self.site is None:
            return None
        return Push(self.kind, self.size, self.direction, self.site)

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "weight": self.weight,
            "site": self.site,
            "size": self.size,
            "size_std": self.size_std,
            "direction": self.direction,
            "onset_s": self.onset_s,
            "ended_s": self.ended_s,
        }

    @classmethod
    def from_json(cls, doc: dict) -> PushHypothesis:
        return cls(
            kind=str(doc["kind"]),
            weight=float(doc["weight"]),
            site=doc["site"],
            size=float(doc["size"]),
            size_std=float(doc["size_std"]),
            direction=int(doc["direction"]),
            onset_s=None if doc["onset_s"] is None else float(doc["onset_s"]),
            ended_s=None if doc["ended_s"] is None else float(doc["ended_s"]),
        )


@dataclass(frozen=True)
class SiteEstimate:
    """One filter of the bank.

    Attributes:
        site: its push site.
        probability: its posterior probability (MMAE, module docstring), in [0, 1].
        force_n: its estimated signed push force (N; for one_link the moment divided by the assumed site's height).
        force_std_n: the estimate's standard deviation (N).
        push_probability: the probability that a force acts now under this filter (``r_i``, module docstring).
    """

    site: str
    probability: float
    force_n: float
    force_std_n: float
    push_probability: float

    def to_json(self) -> dict:
        return {
            "site": self.site,
            "probability": self.probability,
            "force_n": self.force_n,
            "force_std_n": self.force_std_n,
            "push_probability": self.push_probability,
        }

    @classmethod
    def from_json(cls, doc: dict) -> SiteEstimate:
        return cls(
            site=str(doc["site"]),
            probability=float(doc["probability"]),
            force_n=float(doc["force_n"]),
            force_std_n=float(doc["force_std_n"]),
            push_probability=float(doc["push_probability"]),
        )


@dataclass(frozen=True)
class DetectorState:
    """What the burst/end detector (``control.detector.PushDetector``) holds after the period (its state, read once).

    Attributes:
        phase: ``none``, ``burst`` (a push began, its kind not yet known), ``impulse`` (the last burst ended within
            ``impulse_max_s``) or ``constant`` (a burst lasted longer).
        burst_start_s: when the current or last burst began (s; 0 before any).
        burst_impulse_ns: the signed impulse of the current or last burst so far (N.s): the integral of the likeliest
            filter's force over it.
        last_impulse_ns: the signed size of the last impulse detected (N.s; 0 before any).
        last_impulse_end_s: when the detector saw the last impulse end (s; -inf before any).
        burst_impulse_std_ns: standard deviation of ``burst_impulse_ns`` (N.s; the filter's errors taken as fully
            correlated over the burst: an upper bound).
        last_impulse_std_ns: the same for ``last_impulse_ns``.
        dead_band_n: the dead band on |force| at this period's force standard deviation (N): within it there is no
            push.
        burst_site: the site whose filter was the likeliest when the current or last burst was last out of the dead
            band (None before any, and for one_link, whose site is not observable).
    """

    phase: str
    burst_start_s: float
    burst_impulse_ns: float
    last_impulse_ns: float
    last_impulse_end_s: float
    burst_impulse_std_ns: float
    last_impulse_std_ns: float
    dead_band_n: float
    burst_site: str | None

    def to_json(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["last_impulse_end_s"] = None if math.isinf(self.last_impulse_end_s) else self.last_impulse_end_s
        return out

    @classmethod
    def from_json(cls, doc: dict) -> DetectorState:
        end = doc["last_impulse_end_s"]
        return cls(
            phase=str(doc["phase"]),
            burst_start_s=float(doc["burst_start_s"]),
            burst_impulse_ns=float(doc["burst_impulse_ns"]),
            last_impulse_ns=float(doc["last_impulse_ns"]),
            last_impulse_end_s=-math.inf if end is None else float(end),
            burst_impulse_std_ns=float(doc["burst_impulse_std_ns"]),
            last_impulse_std_ns=float(doc["last_impulse_std_ns"]),
            dead_band_n=float(doc["dead_band_n"]),
            burst_site=None if doc["burst_site"] is None else str(doc["burst_site"]),
        )


@dataclass(frozen=True)
class PushBelief:
    """The estimator's output after one control period: the joint state, its covariance and the push hypotheses.

    Attributes:
        time_s: time of the measurement (s).
        q: estimated joint angles (n,), rad: the likeliest site filter's (MMAE's most probable model).
        qd: estimated joint velocities (n,), rad/s, the same filter's.
        covariance: (2n, 2n) covariance of (q, qd) in that filter (rad^2, rad^2/s, rad^2/s^2 blocks); the spread
            between the filters is in ``sites``.
        hypotheses: the push hypotheses with their weights (non-negative, summing to 1): one ``none``, then per
            site an ``impulse`` and a ``constant`` where their weight is not zero (module docstring).
        sites: the bank's filters, in the bank's order.
        detector: the burst/end detector's state.
        site_observable: False for one_link (only the push moment is observable; the site is the assumed one).
        estimate: the point estimate of the same period (``control.estimator.PushEstimate``: the likeliest
            filter's force and site, the detector's phase, kind and size), which the table lookups read.
    """

    time_s: float
    q: np.ndarray
    qd: np.ndarray
    covariance: np.ndarray
    hypotheses: tuple[PushHypothesis, ...]
    sites: tuple[SiteEstimate, ...]
    detector: DetectorState
    site_observable: bool
    estimate: PushEstimate

    def __post_init__(self) -> None:
        total = sum(h.weight for h in self.hypotheses)
        if not self.hypotheses or abs(total - 1.0) > 1e-9:
            raise MjBalanceError(f"a push belief's weights must sum to 1, got {total!r}")

    @property
    def weights(self) -> np.ndarray:
        """The hypotheses' weights, in order."""
        return np.array([h.weight for h in self.hypotheses])

    def most_probable(self) -> PushHypothesis:
        """The hypothesis of the largest weight (the first of equal ones)."""
        return self.hypotheses[int(np.argmax(self.weights))]

    def kind_probabilities(self) -> dict[str, float]:
        """The total weight of each kind (over the sites)."""
        out = dict.fromkeys(KINDS, 0.0)
        for h in self.hypotheses:
            out[h.kind] += h.weight
        return out

    def to_json(self) -> dict:
        """JSON-ready (``from_json`` gives it back)."""
        return {
            "time_s": self.time_s,
            "q": self.q.tolist(),
            "qd": self.qd.tolist(),
            "covariance": self.covariance.tolist(),
            "hypotheses": [h.to_json() for h in self.hypotheses],
            "sites": [s.to_json() for s in self.sites],
            "detector": self.detector.to_json(),
            "site_observable": self.site_observable,
            "estimate": self.estimate.to_json(),
        }

    @classmethod
    def from_json(cls, doc: dict) -> PushBelief:
        return cls(
            time_s=float(doc["time_s"]),
            q=np.asarray(doc["q"], float),
            qd=np.asarray(doc["qd"], float),
            covariance=np.asarray(doc["covariance"], float),
            hypotheses=tuple(PushHypothesis.from_json(h) for h in doc["hypotheses"]),
            sites=tuple(SiteEstimate.from_json(s) for s in doc["sites"]),
            detector=DetectorState.from_json(doc["detector"]),
            site_observable=bool(doc["site_observable"]),
            estimate=PushEstimate.from_json(doc["estimate"]),
        )


def push_probability(force_n: float, force_std_n: float, prior_std_n: float, prior_probability: float) -> float:
    """P(a force acts | the filter's posterior N(force_n, force_std_n^2)) by the Savage-Dickey density ratio
    against the prior N(0, prior_std_n^2), with prior probability ``prior_probability`` of a push (module
    docstring, step 2)."""
    if not 0.0 < prior_probability < 1.0:
        return float(prior_probability >= 1.0)
    if force_std_n <= 0.0 or prior_std_n <= 0.0:
        return 1.0 if (force_n != 0.0 and prior_std_n > 0.0) else 0.0
    log_bayes_none = math.log(prior_std_n / force_std_n) - 0.5 * (force_n / force_std_n) ** 2
    log_odds = math.log(prior_probability / (1.0 - prior_probability)) - log_bayes_none  # push : none
    if log_odds >= 0:
        return 1.0 / (1.0 + math.exp(-log_odds))
    e = math.exp(log_odds)
    return e / (1.0 + e)


@dataclass(frozen=True)
class KindPrior:
    """The pushes a controller is made for, as the belief's prior over each kind's force at each site (module
    docstring, step 3): uniform in [-F, F], F the largest force of that kind its push table holds there.

    Attributes:
        impulse_force_max_n: per site, the largest impulse's force (its size over ``IMPULSE_DURATION_S``), N.
        constant_force_max_n: per site, the largest constant push, N.
    A site missing from either has no force likelihood (the duration model alone decides its kind)."""

    impulse_force_max_n: dict[str, float]
    constant_force_max_n: dict[str, float]

    def __post_init__(self) -> None:
        for name in ("impulse_force_max_n", "constant_force_max_n"):
            for site, f in getattr(self, name).items():
                if not (math.isfinite(f) and f > 0):
                    raise MjBalanceError(f"kind prior {name}[{site!r}] must be a finite force > 0 N, got {f!r}")

    def likelihood_ratio(self, site: str, force_n: float, force_std_n: float) -> float:
        """L_I / L_C: how much more likely the filter's force posterior N(force_n, force_std_n^2) is under an
        impulse than under a constant push at ``site`` (1 where the site has no prior of either kind)."""
        fi, fc = self.impulse_force_max_n.get(site), self.constant_force_max_n.get(site)
        if fi is None or fc is None:
            return 1.0
        li, lc = uniform_likelihood(force_n, force_std_n, fi), uniform_likelihood(force_n, force_std_n, fc)
        if lc <= 0.0:
            return math.inf if li > 0.0 else 1.0
        return li / lc


def uniform_likelihood(force_n: float, force_std_n: float, limit_n: float) -> float:
    """The density of an estimate N(force_n, force_std_n^2) of a force uniform in [-limit_n, limit_n]: the uniform
    convolved with the Gaussian, (Phi((F - f) / s) - Phi((-F - f) / s)) / (2 F) (a point estimate: s = 0)."""
    f = abs(force_n)
    if force_std_n <= 0.0:
        return 1.0 / (2.0 * limit_n) if f <= limit_n else 0.0
    z = math.sqrt(2.0) * force_std_n
    return 0.5 * (math.erf((limit_n - f) / z) - math.erf((-limit_n - f) / z)) / (2.0 * limit_n)


def impulse_probability(age_s: float, impulse_max_s: float, likelihood_ratio: float = 1.0) -> float:
    """P(impulse | a burst still on ``age_s`` after it began), even prior odds, an impulse's duration uniform
    within ``impulse_max_s``, and the force's likelihood ratio impulse : constant (``KindPrior``; module
    docstring, step 3)."""
    if impulse_max_s <= 0:
        return 0.0
    survive = min(max(1.0 - age_s / impulse_max_s, 0.0), 1.0)
    if math.isinf(likelihood_ratio):
        return 1.0 if survive > 0 else 0.0
    odds = survive * likelihood_ratio
    return odds / (odds + 1.0)


def build_hypotheses(
    sites: tuple[SiteEstimate, ...],
    detector: DetectorState,
    impulse_site: str,
    time_s: float,
    impulse_max_s: float,
    fade_per_period: float,
    period_s: float,
    kind_prior: KindPrior | None = None,
) -> tuple[PushHypothesis, ...]:
    """The weighted hypotheses of one period from the bank's filters and the detector (module docstring).
    ``impulse_site``: where the detector's last burst was seen (the likeliest filter's site during it);
    ``kind_prior``: the force of each kind the controller is made for (None: the duration model alone)."""
    phase = detector.phase
    age = time_s - detector.burst_start_s
    onset = detector.burst_start_s if phase in ("burst", "constant") else None
    remaining = 0.5 * max(impulse_max_s - age, 0.0)
    resting = 0.0  # no force now, summed over the sites
    pushes: list[PushHypothesis] = []
    for s in sites:
        pushing = s.probability * s.push_probability
        resting += s.probability - pushing
        q_impulse = 0.0
        if phase == "burst":
            ratio = 1.0 if kind_prior is None else kind_prior.likelihood_ratio(s.site, s.force_n, s.force_std_n)
            q_impulse = impulse_probability(age, impulse_max_s, ratio)
        w_impulse = pushing * q_impulse
        if w_impulse > 0:  # a burst going on
            if age < IMPULSE_DURATION_S:  # the paper's impulse: this force for its whole duration
                j = s.force_n * IMPULSE_DURATION_S
                std = s.force_std_n * IMPULSE_DURATION_S
            else:  # longer than the paper's: the impulse delivered so far and its expected remainder
                j = detector.burst_impulse_ns + s.force_n * remaining
                std = detector.burst_impulse_std_ns + s.force_std_n * remaining
            pushes.append(PushHypothesis("impulse", w_impulse, s.site, abs(j), std, 1 if j >= 0 else -1, onset))
        if pushing - w_impulse > 0:
            direction = 1 if s.force_n >= 0 else -1
            pushes.append(
                PushHypothesis("constant", pushing - w_impulse, s.site, abs(s.force_n), s.force_std_n, direction, onset)
            )
    none = resting
    if phase == "impulse" and detector.last_impulse_ns != 0:  # the impulse seen, over; fading as the bank forgets
        periods = max(round((time_s - detector.last_impulse_end_s) / period_s), 0)
        w_past = resting * fade_per_period**periods
        if w_past > 0:
            j = detector.last_impulse_ns
            std = detector.last_impulse_std_ns
            pushes.insert(0, PushHypothesis("impulse", w_past, impulse_site, abs(j), std, 1 if j > 0 else -1,
                                            detector.burst_start_s, detector.last_impulse_end_s))  # fmt: skip
            none = resting - w_past
    hyps = [PushHypothesis("none", min(max(none, 0.0), 1.0)), *pushes]
    total = sum(h.weight for h in hyps)
    if not (math.isfinite(total) and total > 0):
        raise MjBalanceError(f"the push hypotheses' weights sum to {total!r}, not a positive number")
    return tuple(
        PushHypothesis(h.kind, h.weight / total, h.site, h.size, h.size_std, h.direction, h.onset_s, h.ended_s)
        for h in hyps
    )
