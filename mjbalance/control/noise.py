"""How much a gain set shakes the robot at rest under encoder noise: the stationary closed loop of plant, Kalman
filter and feedback (linear-Gaussian, LQG), in closed form.

At rest under a constant push (the posture q*, the push known), the online controller acts on the filter's
estimate, not the state. Linearized over one control period, with the filter at its steady state:

    x_{k+1} = A x_k - B K (x_k - e_k)          plant (deviations from rest), tau = -K x_hat, x_hat = x - e
    e_{k+1} = (I - L H) A_f e_k - L v_{k+1}    the filter's error (its augmented state: joints and the push)

where A_f is the filter's own transition (the joint state and the push force, a random walk), H reads the angles,
v is the encoder noise (covariance R) and L the filter's steady-state gain (``scipy.linalg.solve_discrete_are`` on
the filter's own process and measurement noise). The plant has no process noise of its own (the simulator is the
filter's model), so v alone drives the pair. The stationary covariance S of (x, e) solves the discrete Lyapunov
equation S = M S M' + N R N' (``scipy.linalg.solve_discrete_lyapunov``), and with it the paper's cost per second,
sum(E[dtheta^2] + E[dthetadot^2]) + 0.02 sum(E[dtau^2]), which the table's gains differ in by a factor of several
(four_link, 30 N to the left at the head: a joint's RMS speed of 0.03 to 0.13 rad/s; ``mjbalance.core.sim``'s rest test
allows 0.1), and which the predicted choice, simulated from a single estimated state, does not see.

Where M has an eigenvalue of modulus 1 or more the loop (with the filter) is not stable at rest: the cost rate is
infinite (``math.inf``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel
from mjbalance.errors import MjBalanceError

if TYPE_CHECKING:
    from mjbalance.control.estimator_config import EstimatorConfig


@dataclass(frozen=True)
class RestLoop:
    """The linearized plant at a rest posture and the filter watching it.

    Attributes:
        a, b: the joints' transition over one control period (2n, 2n) and torque input (2n, n).
        filter_transition: the filter's transition A_f over its augmented state (2n + k, 2n + k), joints first.
        filter_process_cov: the filter's process noise covariance Q (2n + k, 2n + k).
        measurement_cov: the encoder noise covariance R (n, n).
    """

    a: np.ndarray
    b: np.ndarray
    filter_transition: np.ndarray
    filter_process_cov: np.ndarray
    measurement_cov: np.ndarray

    def __post_init__(self) -> None:
        n2, n = np.shape(self.b)
        m = np.shape(self.filter_transition)[0]
        if np.shape(self.a) != (n2, n2) or n2 != 2 * n or m < n2 or np.shape(self.filter_process_cov) != (m, m):
            raise MjBalanceError(f"inconsistent rest loop: A {np.shape(self.a)}, B {np.shape(self.b)}, A_f ({m}, ..)")
        if np.shape(self.measurement_cov) != (n, n):
            raise MjBalanceError(f"measurement covariance must be ({n}, {n}), got {np.shape(self.measurement_cov)}")

    @property
    def n_joints(self) -> int:
        return int(np.shape(self.b)[1])

    def kalman_gain(self) -> np.ndarray | None:
        """The filter's steady-state gain L (2n + k, n) (update after predict: x_hat+ = x_pred + L (z - H x_pred));
        None where the filter has no steady state (its Riccati equation no stabilizing solution: a mode it cannot
        see grows, so its error covariance does too)."""
        h = self._h()
        try:
            p_pred = scipy.linalg.solve_discrete_are(
                self.filter_transition.T, h.T, self.filter_process_cov, self.measurement_cov
            )
        except (np.linalg.LinAlgError, ValueError):
            return None
        return p_pred @ h.T @ np.linalg.inv(h @ p_pred @ h.T + self.measurement_cov)

    def _h(self) -> np.ndarray:
        n, m = self.n_joints, np.shape(self.filter_transition)[0]
        return np.hstack([np.eye(n), np.zeros((n, m - n))])


REST_FORCE_STEP_N = 0.25
"""A small push seen while no push is detected (inside the estimator's dead band) moves the online controller's rest
target and its noise cost in steps of this force (N), so each rest posture and closed loop is solved once per step."""


def rest_force(force_n: float) -> float:
    """``force_n`` (N) rounded to the nearest ``REST_FORCE_STEP_N``: the force rest targets and noise costs are
    solved at."""
    return round(force_n / REST_FORCE_STEP_N) * REST_FORCE_STEP_N


def stationary_covariance(
    loop: RestLoop, gains: np.ndarray, kalman_gain: np.ndarray | None = None
) -> np.ndarray | None:
    """Stationary covariance (4n + k, 4n + k) of (x, e) under tau = -K x_hat (module docstring); None where the
    loop is not stable (an eigenvalue of modulus >= 1) or the filter has no steady state (``RestLoop.kalman_gain``)."""
    n = loop.n_joints
    k = np.asarray(gains, float)
    if k.shape != (n, 2 * n):
        raise MjBalanceError(f"gains must be ({n}, {2 * n}), got {k.shape}")
    gain = loop.kalman_gain() if kalman_gain is None else kalman_gain
    if gain is None:
        return None
    m_f = np.shape(loop.filter_transition)[0]
    h = loop._h()
    size = 2 * n + m_f
    m = np.zeros((size, size))
    m[: 2 * n, : 2 * n] = loop.a - loop.b @ k
    m[: 2 * n, 2 * n : 4 * n] = loop.b @ k  # the estimate's joint-state error
    m[2 * n :, 2 * n :] = (np.eye(m_f) - gain @ h) @ loop.filter_transition
    if np.max(np.abs(np.linalg.eigvals(m))) >= 1.0:
        return None
    noise_in = np.zeros((size, n))
    noise_in[2 * n :] = -gain
    return scipy.linalg.solve_discrete_lyapunov(m, noise_in @ loop.measurement_cov @ noise_in.T)


def joint_speed_rms(loop: RestLoop, gains: np.ndarray, kalman_gain: np.ndarray | None = None) -> np.ndarray:
    """Stationary RMS speed of each joint (n,), rad/s; inf where the loop is not stable."""
    n = loop.n_joints
    s = stationary_covariance(loop, gains, kalman_gain)
    if s is None:
        return np.full(n, math.inf)
    return np.sqrt(np.diag(s)[n : 2 * n])


def cost_rate(
    loop: RestLoop,
    gains: np.ndarray,
    kalman_gain: np.ndarray | None = None,
    torque_weight: float = C.TORQUE_COST_WEIGHT,
) -> float:
    """Expected paper's cost per second at rest from the noise alone: sum(E[dtheta^2 + dthetadot^2]) +
    torque_weight sum(E[dtau^2]) (per control period T the cost adds T times that, so per second it is that);
    ``math.inf`` where the loop is not stable."""
    n = loop.n_joints
    s = stationary_covariance(loop, gains, kalman_gain)
    if s is None:
        return math.inf
    k = np.asarray(gains, float)
    state = s[: 2 * n, : 2 * n]
    # tau - tau* = -K (x - e): its covariance from the joint block of (x, e)
    d = np.hstack([np.eye(2 * n), -np.eye(2 * n), np.zeros((2 * n, s.shape[0] - 4 * n))])
    tau_cov = k @ d @ s @ d.T @ k.T
    return float(np.trace(state) + torque_weight * np.trace(tau_cov))


def rest_loop(bm: BalanceModel, rest_state: np.ndarray, force_n: float, site: str, config: EstimatorConfig) -> RestLoop:
    """The pinned model linearized at ``rest_state`` (2n,) under a constant ``force_n`` (signed, N) at ``site``, and
    the estimator's filter for that site (``estimate.EstimatorConfig`` ``config``; one_link's single filter, whose
    push state is the moment F h) watching it."""
    from mjbalance.control.estimator import PushEstimator
    from mjbalance.core.lqr import linearize
    from mjbalance.core.pushes import Push

    n = bm.n_joints
    rest = np.asarray(rest_state, float)
    if rest.shape != (2 * n,):
        raise MjBalanceError(f"rest state must have {2 * n} values (angles, speeds), got shape {rest.shape}")
    push = Push("constant", abs(force_n), 1 if force_n >= 0 else -1, site) if force_n != 0 else None
    a, b = linearize(bm, state=rest, push=push)
    bank = PushEstimator(bm, config)
    sf = next((f for f in bank.filters if f.location == site), bank.filters[0])
    af = np.eye(2 * n + 1)
    af[: 2 * n, : 2 * n] = a
    af[: 2 * n, 2 * n] = b @ sf.push_dofs(rest[:n]) / sf.scale
    return RestLoop(a, b, af, sf.ekf.Q, sf.ekf.R)


class RestNoiseCost:
    """``cost_rate`` of gain sets at rest, memoized per gain set, force (``rest_force``) and site, each rest loop and
    its filter's steady-state gain solved once per force and site. One per online controller: its rules and its
    decision rule (``control.decide``) weigh the same loops, and solving each Lyapunov equation once keeps a re-plan
    cheap.

    Args:
        bm: the controlled model.
        estimator: the estimator's settings (the filter watching the loop).
        rest_state: (force_n, site) -> the state (2n,) the closed loop rests at under that push.
    """

    def __init__(
        self, bm: BalanceModel, estimator: EstimatorConfig, rest_state: Callable[[float, str], np.ndarray]
    ) -> None:
        self.bm = bm
        self.estimator = estimator
        self.rest_state = rest_state
        self._loops: dict[tuple[float, str], tuple[RestLoop, np.ndarray | None]] = {}
        self._rates: dict[tuple[bytes, float, str], float] = {}

    def rate(self, gains: np.ndarray, force_n: float, site: str) -> float:
        """``cost_rate`` of ``gains`` at the rest under ``force_n`` (signed, N; rounded by ``rest_force``) at
        ``site``; ``math.inf`` where the loop with the filter is not stable."""
        force = rest_force(force_n)
        key = (gains.tobytes(), force, site)
        if key not in self._rates:
            loop, kalman = self.loop(force, site)
            self._rates[key] = math.inf if kalman is None else cost_rate(loop, gains, kalman)
        return self._rates[key]

    def loop(self, force_n: float, site: str) -> tuple[RestLoop, np.ndarray | None]:
        """``rest_loop`` at ``rest_state(force_n, site)`` under ``force_n`` (as given) at ``site``, and its filter's
        steady-state gain (None where it has none: every rate there is ``math.inf``)."""
        key = (force_n, site)
        if key not in self._loops:
            loop = rest_loop(self.bm, self.rest_state(force_n, site), force_n, site, self.estimator)
            self._loops[key] = (loop, loop.kalman_gain())
        return self._loops[key]
