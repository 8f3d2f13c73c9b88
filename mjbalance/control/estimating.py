"""A batched controller that sees the robot only through noisy encoders and a push estimator per case.

It is the estimator's harness inside ``core.sim``: encoder noise in, torques out, the estimate of every step kept.
``control.online`` builds the paper's online controller on it (its ``policy`` is the table lookup).
"""

from __future__ import annotations

import math

import numpy as np

from mjbalance.control.belief import KindPrior
from mjbalance.control.estimator import EstimatorConfig, PushBelief, PushEstimate, PushEstimator
from mjbalance.core.models import BalanceModel
from mjbalance.errors import MjBalanceError


class EstimatingController:
    """A batched controller that sees the robot only through noisy encoders and a ``PushEstimator`` per case.

    Each control step, per case: the encoder angles (true angles plus Gaussian noise of ``config.noise_deg``,
    drawn from ``seed``) go to the case's estimator with the torques applied over the last period; ``policy`` turns
    the estimator's belief (``PushEstimator.belief``) into torques, which are clipped to the torque limits here
    (exactly as the simulator clips them), so the estimator is told the torques that were really applied. The true
    push is never read.

    The default ``policy`` is the upright LQR on the estimated state (output feedback), which is what
    ``mjbalance estimate`` runs; ``mjbalance.control.online`` overrides it with the table lookup.

    After a run, ``history[c]`` holds the ``PushEstimate`` of every step of case c and ``beliefs[c]`` the latest
    belief (after ``reset``, the prior); with ``record_beliefs`` ``belief_history[c]`` holds every step's.
    """

    def __init__(
        self,
        bm: BalanceModel,
        config: EstimatorConfig = EstimatorConfig(),
        seed: int = 0,
        compensate: bool = True,
        encoder_noise_deg: float | None = None,
        kind_prior: KindPrior | None = None,
    ) -> None:
        """``encoder_noise_deg``: the real encoders' noise (default: what the filter assumes, ``config.noise_deg``);
        ``kind_prior``: each estimator's prior over the kinds' forces (``control.belief.KindPrior``)."""
        if encoder_noise_deg is not None and (not math.isfinite(encoder_noise_deg) or encoder_noise_deg < 0):
            raise MjBalanceError(f"encoder noise must be a finite number >= 0 degrees, got {encoder_noise_deg!r}")
        self.encoder_noise_rad = config.noise_rad if encoder_noise_deg is None else math.radians(encoder_noise_deg)
        self.bm = bm
        self.compensate = compensate
        self.config = config
        self.seed = int(seed)
        self.kind_prior = kind_prior
        self._template = PushEstimator(bm, config, kind_prior)
        self._tau_max = bm.torque_limit_nm
        self.estimators: list[PushEstimator] = []
        self.history: list[list[PushEstimate]] = []
        self.record_covariance = False
        """Set True to keep the chosen filter's (x, P) of every step in ``posteriors`` (consistency checks)."""
        self.posteriors: list[list[tuple[np.ndarray, np.ndarray]]] = []
        self.beliefs: list[PushBelief] = []
        self.record_beliefs = False
        """Set True to keep every step's belief in ``belief_history``."""
        self.belief_history: list[list[PushBelief]] = []

    def reset(self, n_cases: int) -> None:
        self.n_cases = n_cases
        more = [PushEstimator(self.bm, self.config, self.kind_prior) for _ in range(n_cases - 1)]
        self.estimators = [self._template, *more]
        for e in self.estimators:
            e.reset()
        self.history = [[] for _ in range(n_cases)]
        self.posteriors = [[] for _ in range(n_cases)]
        self.beliefs = [e.belief() for e in self.estimators]
        self.belief_history = [[] for _ in range(n_cases)]
        self._rng = np.random.default_rng(self.seed)
        self._last_tau = np.zeros((n_cases, self.bm.n_joints))
        self.reset_policy(n_cases)

    def reset_policy(self, n_cases: int) -> None:
        from mjbalance.core.lqr import solve_lqr

        self._k_lqr = solve_lqr(self.bm).gains

    def policy(self, case: int, belief: PushBelief) -> np.ndarray:
        """Torques (before clipping) for one case from its belief: LQR on the estimated state, and with
        ``compensate`` the estimated push's generalized force cancelled while a push acts (burst or constant)
        (tau_ff = -sum_i p_i J_x,i^T F_i over the bank)."""
        tau = -self._k_lqr @ np.concatenate([belief.q, belief.qd])
        if self.compensate and belief.detector.phase in ("burst", "constant"):
            tau = tau - self.estimators[case].generalized_push(belief.q)
        return tau

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        n_cases, n = q.shape
        noise = self._rng.normal(0.0, self.encoder_noise_rad, size=(n_cases, n))
        z = q + noise
        out = np.zeros((n_cases, n))
        for c in range(n_cases):
            if not np.all(np.isfinite(q[c])):
                continue
            est = self.estimators[c].observe(time_s, z[c], self._last_tau[c])
            self.history[c].append(est)
            belief = self.beliefs[c] = self.estimators[c].belief()
            if self.record_beliefs:
                self.belief_history[c].append(belief)
            if self.record_covariance:
                bf = self.estimators[c].best_filter
                self.posteriors[c].append((bf.x.copy(), bf.ekf.P.copy()))
            out[c] = np.clip(self.policy(c, belief), -self._tau_max, self._tau_max)
        self._last_tau = out
        return out
