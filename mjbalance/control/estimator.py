"""Online push estimation (paper section 1.3, Fig. 2): a bank of extended Kalman filters and the push's kind.

The robot does not know the push. From the joint encoders (angles, with noise) and the torques it applied, a bank
of extended Kalman filters (``control.site_filter.SiteFilter``, on the pinned model's own dynamics) estimates the
joint state and the push:

- **Location**: one filter per push site (head, chest, hip, knee where the model has it). Each filter's innovation
  log-likelihood is summed with a forgetting time ``site_memory_s``; the most likely filter gives the site, the
  push and the state (multiple-model adaptive estimation).
- **one_link**: every point of the single link moves along the same direction, so the generalized force of a push
  is -F h cos(theta) whatever the site: only the moment F h about the ankle is observable, never F and h apart. The
  one-link bank has a single filter whose push state is the moment (N.m); the size it reports is the moment divided
  by the height of an assumed site (``one_link_assumed_site``, head by default), and the site is reported as not
  observable.
- **Impulse or constant**: ``control.detector.PushDetector`` on the likeliest filter's force estimate.

Each control step ``observe`` returns the point estimate (``PushEstimate``: the likeliest filter and the
detector's phase) and ``belief`` the whole belief (``control.belief.PushBelief``: the joint state and its
covariance, the bank's filters and the weighted push hypotheses); a controller reads only those.
"""

from __future__ import annotations

import math

import numpy as np

from mjbalance import constants as C
from mjbalance.control.belief import (
    DetectorState,
    KindPrior,
    PushBelief,
    PushEstimate,
    SiteEstimate,
    build_hypotheses,
    push_probability,
)
from mjbalance.control.detector import PushDetector
from mjbalance.control.estimator_config import EstimatorConfig
from mjbalance.control.site_filter import SiteFilter
from mjbalance.core.models import BalanceModel, load_model

__all__ = ["LOST_LOG_LIKELIHOOD", "EstimatorConfig", "PushBelief", "PushEstimate", "PushEstimator", "pinned_model"]

LOST_LOG_LIKELIHOOD = -1000.0
"""Log-likelihood booked for a period in which a filter went singular and was restarted (a well-tracking filter
books about +6 per joint and period at 0.1 degree), so the bank does not pick it while it re-learns."""


def pinned_model(bm: BalanceModel) -> BalanceModel:
    """The pinned variant of ``bm`` (the filter's prediction model)."""
    return bm if bm.foot_variant == "pinned" else load_model(bm.name, foot="pinned")


class PushEstimator:
    """The estimator of one case: a bank of site filters, the site choice and the impulse/constant detector.

    Call ``observe(time_s, q_measured, tau_applied_before)`` once per control period with the encoder angles at
    ``time_s`` and the torques applied over the period that ended then (ignored at the first call).
    """

    def __init__(
        self, bm: BalanceModel, config: EstimatorConfig = EstimatorConfig(), kind_prior: KindPrior | None = None
    ) -> None:
        """``kind_prior``: the force of each kind the controller is made for (``control.belief.KindPrior``), which
        the belief's impulse-or-constant weights read; None: the detector's duration model alone."""
        self.config = config
        self.kind_prior = kind_prior
        self.model_name = bm.name
        pm = pinned_model(bm)
        self.pm = pm
        self.site_observable = pm.n_joints > 1
        if not self.site_observable:
            site = config.one_link_assumed_site
            pm.site_id(site)  # raises for a site the model lacks
            h = pm.site_height_m(site)
            self.filters = [SiteFilter(pm, site, config, scale=h)]
        else:
            sites = config.sites if config.sites is not None else pm.site_names
            for s in sites:
                pm.site_id(s)  # raises with the valid names
            self.filters = [SiteFilter(pm, s, config) for s in sites]
        self.sites = tuple(f.location for f in self.filters)
        self.heights_m = {s: pm.site_height_m(s) for s in self.sites}
        self.detector = PushDetector(
            config.onset_force_n, config.onset_sigma, config.impulse_max_s, config.refractory_s
        )
        self._decay = math.exp(-C.CONTROL_PERIOD_S / config.site_memory_s)
        self.reset()

    def reset(self, q0: np.ndarray | None = None, qd0: np.ndarray | None = None) -> None:
        for f in self.filters:
            f.reset(q0, qd0)
        self._score = np.zeros(len(self.filters))
        self.detector.reset()
        self._started = False
        self._best = 0
        self.latest: PushEstimate | None = None
        n = self.pm.n_joints
        f = self.filters[0]
        prior = PushEstimate(
            time_s=0.0,
            force_n=f.force_n,
            force_std_n=f.force_std_n,
            moment_nm=f.force_n * self.heights_m[f.location],
            site=f.location,
            site_observable=self.site_observable,
            site_probabilities={s: float(p) for s, p in zip(self.sites, self.site_probabilities(), strict=True)},
            phase=self.detector.phase,
            kind=None,
            size=0.0,
            direction=0,
            q=f.x[:n].copy(),
            qd=f.x[n : 2 * n].copy(),
        )
        self._belief = self._make_belief(prior, self.site_probabilities(), 0)

    def belief(self) -> PushBelief:
        """The current belief: after ``observe``, that period's; after ``reset``, the prior (at time 0)."""
        return self._belief

    def _make_belief(self, est: PushEstimate, prob: np.ndarray, best: int) -> PushBelief:
        """The belief of the period ``est`` is the point estimate of (module docstring of ``control.belief``)."""
        cfg, det = self.config, self.detector
        sites = tuple(
            SiteEstimate(
                site=f.location,
                probability=float(p),
                force_n=f.force_n,
                force_std_n=f.force_std_n,
                push_probability=push_probability(
                    f.force_n, f.force_std_n, cfg.initial_force_std_n, cfg.push_prior_probability
                ),
            )
            for f, p in zip(self.filters, prob, strict=True)
        )
        state = DetectorState(
            phase=det.phase,
            burst_start_s=det.burst_start_s,
            burst_impulse_ns=det.burst_impulse_ns,
            last_impulse_ns=det.last_impulse_ns,
            last_impulse_end_s=det.last_impulse_time_s,
            burst_impulse_std_ns=det.burst_impulse_std_ns,
            last_impulse_std_ns=det.last_impulse_std_ns,
            dead_band_n=det.band_n(est.force_std_n),
            burst_site=det.burst_site,
        )
        n = self.pm.n_joints
        hyps = build_hypotheses(
            sites, state, det.burst_site or self.filters[best].location, est.time_s, cfg.impulse_max_s,
            self._decay, C.CONTROL_PERIOD_S, self.kind_prior,
        )  # fmt: skip
        return PushBelief(
            time_s=est.time_s,
            q=est.q,
            qd=est.qd,
            covariance=self.filters[best].ekf.P[: 2 * n, : 2 * n].copy(),
            hypotheses=hyps,
            sites=sites,
            detector=state,
            site_observable=self.site_observable,
            estimate=est,
        )

    def site_probabilities(self) -> np.ndarray:
        s = self._score - self._score.max()
        p = np.exp(s)
        return p / p.sum()

    def observe(self, time_s: float, q_measured: np.ndarray, tau_applied: np.ndarray | None) -> PushEstimate:
        """One control step of the bank; returns the current point estimate (``belief`` the whole belief)."""
        z = np.asarray(q_measured, float).ravel()
        if self._started:
            tau = np.zeros(self.pm.n_joints) if tau_applied is None else np.asarray(tau_applied, float).ravel()
            det = self.detector
            testing_end = det.phase == "burst" and time_s - det.burst_start_s >= self.config.end_test_after_s - 1e-9
            for i, f in enumerate(self.filters):
                try:
                    ll = f.step(tau, z)
                    if not (math.isfinite(ll) and np.all(np.isfinite(f.ekf.x)) and np.all(np.isfinite(f.ekf.P))):
                        raise ValueError("non-finite filter state")
                except (np.linalg.LinAlgError, ValueError):
                    # a filter far off (a wrong site's, after a fall) can go singular: start it again from the
                    # measured angles at rest with the prior push, and count this period as very unlikely for it
                    f.reset(z)
                    f.restarts += 1
                    ll = LOST_LOG_LIKELIHOOD
                if testing_end and ll != LOST_LOG_LIKELIHOOD:
                    ll += f.end_test()
                self._score[i] = self._decay * self._score[i] + ll
        self._started = True
        prob = self.site_probabilities()
        best = int(np.argmax(prob))
        self._best = best
        f = self.filters[best]
        force, std = f.force_n, f.force_std_n
        site = f.location if self.site_observable else None
        phase = self.detector.update(time_s, force, std, C.CONTROL_PERIOD_S, site)
        if phase in ("burst", "impulse"):
            signed = self.detector.burst_impulse_ns if phase == "burst" else self.detector.last_impulse_ns
            kind = "impulse"
        elif phase == "constant":
            signed, kind = force, "constant"
        else:
            signed, kind = 0.0, None
        x = f.x
        n = self.pm.n_joints
        est = PushEstimate(
            time_s=float(time_s),
            force_n=force,
            force_std_n=std,
            moment_nm=force * self.heights_m[f.location],
            site=f.location,
            site_observable=self.site_observable,
            site_probabilities={s: float(p) for s, p in zip(self.sites, prob, strict=True)},
            phase=phase,
            kind=kind,
            size=abs(float(signed)),
            direction=0 if signed == 0 else (1 if signed > 0 else -1),
            q=x[:n].copy(),
            qd=x[n : 2 * n].copy(),
        )
        self.latest = est
        self._belief = self._make_belief(est, prob, best)
        return est

    def generalized_push(self, q: np.ndarray) -> np.ndarray:
        """The estimated push as joint torques at posture q: sum over the bank of p_i J_x,i^T F_i (N.m)."""
        prob = self.site_probabilities()
        out = np.zeros(self.pm.n_joints)
        for p, f in zip(prob, self.filters, strict=True):
            if p > 1e-6:
                out += p * f.push_dofs(q) * f.force_n
        return out

    @property
    def best_filter(self) -> SiteFilter:
        return self.filters[self._best]
