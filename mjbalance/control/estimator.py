"""Online push estimation: an extended Kalman filter on the model's own dynamics (paper section 1.3, Fig. 2).

The robot does not know the push. From the joint encoders (angles, with noise) and the torques it applied, a bank of
extended Kalman filters (filterpy's ``ExtendedKalmanFilter``) estimates the joint state and the push:

- **State** of each filter: joint angles q (n), velocities qdot (n) and the push force F (1, signed, N) at the
  filter's push site. The push is modelled as a random walk (``force_walk_n_per_sqrt_s``), which lets one filter
  follow a constant push, a step, a ramp or a reversal.
- **Prediction** uses the pinned model itself: the joint torques and the push's generalized force
  ``J_x(point)^T F`` (the x row of the point Jacobian from ``mujoco.mj_jac``) enter ``qfrc_applied`` and MuJoCo steps
  the control period (5 physics substeps, torques and push held). The state Jacobian comes from
  ``mujoco.mjd_transitionFD`` of one substep, composed over the substeps; the push's column is B J_x^T.
- **Measurement**: the encoder angles, z = q + v, v ~ N(0, (noise_deg)^2) per joint (velocities are not measured).
- **Location**: one filter per push site (head, chest, hip, knee where the model has it). Each filter's innovation
  log-likelihood is summed with a forgetting time ``site_memory_s``; the most likely filter gives the site, the
  push and the state (multiple-model adaptive estimation).
- **one_link**: every point of the single link moves along the same direction, so the generalized force of a push is
  -F h cos(theta) whatever the site: **only the moment F*h about the ankle is observable**, never F and h apart.
  The one-link bank therefore has a single filter whose push state is the moment (N.m); the size it reports is the
  moment divided by the height of an *assumed* site (``one_link_assumed_site``, head by default), and the site is
  reported as not observable.

**Sudden changes** (onset, end, step): the random walk is slow (0.5 N/sqrt(s), so the estimate averages out the
encoder noise), so each filter also tests, before every update, the sum of its last ``jump_window`` (6) force
corrections K_F y against their standard deviation (a one-degree-of-freedom test along the direction in which a
push change shows). Past the threshold (two-sided p = 1e-4) the change happened some periods ago, so the filter
goes back to the most likely change time among ``jump_replay_lags`` (6 to 36 periods, picked by the likelihood of the
measurements since), raises the force variance there and filters the stored torques and angles again
(``JUMP_REPLAY_LAGS``); with no lags it raises the force and velocity variances at the jump instead. (An omnibus NIS
test is available as ``jump_test="nis"``; measured, it false-alarmed on the real foot's model
error: three_link, 0.79 s.)

**The end of a burst** (``SiteFilter.end_test``; 15 Dec): the jump test sees a change of unknown size, about 3-4
periods after an impulse ends, and until then the filter, whose force variance is small by then, explains the missing
push by its velocities. During a burst each filter therefore also asks, every period, whether the push *stopped* 1, 2
or 3 periods ago (``END_TEST_LAGS``): the filter as it was then with its force set to zero, filtered again over the
stored measurements, taken when its measurements are likelier than the filter's own by a ratio of 1 /
``end_test_probability`` (1e4). A push that ends has a known size afterwards, so that ratio grows much faster.
Measured (two_link, 8 N.s at the head, upright LQR on the estimate, seeds 0 and 1): the force estimate is under 10%
of its peak 0.04 s after the end and the impulse is booked as 7.75 and 8.16 N.s; with the jump test alone 0.10-0.12 s
after it and 9.81 and 10.08 N.s (``test_estimate``). It is what keeps three_link's knee off its stop after a 14 N.s
impulse at the head with 0.001 degree encoders (module docstring of ``mjbalance.control.online``).

**Impulse or constant** (``PushDetector``): a push starts when the estimated force leaves a dead band
(``onset_force_n``, 4 N). If it falls back into the band, or swings through zero, within ``impulse_max_s`` (0.3 s)
it was an impulse (a short burst): its size is the integral of the estimated force over the burst. If it stays out
longer, it is a constant push that the estimate follows. During a burst, before the kind is known, the running
integral is the provisional impulse. The swing the other way right after an impulse (the filter correcting its
velocities) is not a new push (``refractory_s``). Nor is the swing through zero that only a change of the bank's
likeliest filter makes (another site's filter, of the other sign; two_link, -36 N at the head: the hip's filter read
+40 N at 0.04-0.06 s after the onset): it neither ends the burst nor adds to its integral.

Measured limits (0.1 degree noise, seed 0): before the end test, the size of an 8 N.s impulse was over-counted
(9.81 and 10.08 N.s on two_link, seeds 0 and 1: the integral ran until the jump test saw the end; 7.75 and 8.16
N.s with it); one_link's impulses are classified as constant pushes (its
single encoder sees the end of the burst too late).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
import scipy.stats
from filterpy.kalman import ExtendedKalmanFilter

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.errors import MjBalanceError

MIN_NOISE_RAD = 1e-6
"""Floor on the encoder noise the filter assumes, so a noise-free encoder (0 deg) keeps R invertible."""

MIN_BURST_PERIODS = 3
"""A burst that delivers less than the dead band's force over this many control periods is noise, not a push."""

MIN_SWING_IMPULSE_NS = 1.0
"""Only an impulse of at least this size is followed by a correction swing worth ignoring (``refractory_s``); a
smaller "impulse" is usually early noise, and ignoring the opposite onset after it would hide a real push."""

LOST_LOG_LIKELIHOOD = -1000.0
"""Log-likelihood booked for a period in which a filter went singular and was restarted (a well-tracking filter
books about +6 per joint and period at 0.1 degree), so the bank does not pick it while it re-learns."""

END_TEST_LAGS = (1, 2, 3)
"""Default ``EstimatorConfig.end_test_lags``: a burst's push may have stopped 1, 2 or 3 control periods ago. The jump
test (below) sees any change, of unknown size, and needs about 3-4 periods after an impulse's end; until then the
filter, whose force variance is small by then, explains the missing push by its velocities: three_link, 14 N.s at the
head, 0.001 degree encoders, the hip's estimate 1.6 mrad and 0.5 rad/s off 0.02 s after the end, the knee torque
driven to its limit the wrong way and the knee at its stop 0.04 s after the end (under the oracle's entry the same
impulse recovers). A push that *ends* has a known size afterwards (zero), so the likelihood ratio of that hypothesis
grows much faster."""

JUMP_REPLAY_LAGS = (6, 9, 12, 15, 18, 21, 24, 30, 36)
"""Default ``EstimatorConfig.jump_replay_lags``: when the jump test fires, the push changed some periods ago (a
15 N step on one_link is seen about 0.2 s late), so the filter goes back that many periods, raises the force
variance there and filters the stored measurements again, keeping the lag whose measurements are most likely (a
generalized likelihood ratio over the change time). Raising the variances *now* instead (what ``()`` does) makes
the velocities already wrong by the time the force is re-learnt, and the estimate swings for about 0.5 s. Measured
(``compare.step_following``, online controller, seed 0, change at 1 s; 15>30, 30>15, 10>-10, -10>-20 N at the
head): time to stay within 5% on one_link 0.78, 0.70, 0.89, 0.68 s without replay, 0.25, 0.46, 0.50, 0.42 s with
it; two_link to four_link 0.23-0.39 s without, see the module docstring with."""

FD_EPS = 1e-6
"""Finite-difference step of ``mjd_transitionFD`` (the same as the LQR linearization)."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Tuning of the push estimator (units in the names).

    Attributes:
        noise_deg: encoder angle noise (standard deviation) the filter assumes, degrees, >= 0.
        force_walk_n_per_sqrt_s: random-walk intensity of the push force: its standard deviation grows by this
            much in one second without measurements. Large enough to follow a 0.1 s impulse, small enough to
            average out the encoder noise.
        initial_force_std_n: prior standard deviation of the push force at the start (the push is unknown).
        angle_process_std_rad: model error per control period on the angles (the filter's pinned model against a
            real foot).
        velocity_process_std_rad_s: model error per control period on the velocities.
        sites: the push sites of the bank; None: every site of the model (ignored for one_link).
        site_memory_s: forgetting time of the summed innovation log-likelihood that picks the site.
        one_link_assumed_site: the site one_link's moment is divided by to report a size.
        jump_test: ``force`` (default): the force corrections K_F y of the last ``jump_window`` periods, summed and
            divided by their standard deviation, a one-degree-of-freedom test along the direction a push change
            shows in; ``nis``: the normalized innovation squared summed over the window, an omnibus chi-square test
            (measured: it false-alarms on the real foot's model error and detects the end of an impulse later).
        jump_window: control periods over which the test sums (detects a sudden change: onset, end, or a step).
        jump_probability: the tail probability (two-sided normal for ``force``, chi-square for ``nis``) below
            which the test declares a jump.
        jump_force_std_n: on a jump, the force variance is raised to at least this standard deviation, so the filter
            re-learns the push within a few periods instead of creeping at the random-walk rate.
        jump_velocity_std_rad_s: on a jump, the velocity variances are raised to at least this, since a push that
            changed some periods ago has already changed the velocities the filter believes.
        onset_force_n: dead band floor: below this estimated |force| there is no push.
        onset_sigma: dead band in standard deviations of the force estimate.
        impulse_max_s: a burst that ends within this time is an impulse; longer is a constant push.
        refractory_s: after an impulse ends, the filter corrects its velocities with a short swing of the force
            estimate the other way; onsets of the opposite sign within this time are taken as that transient.
        jump_replay_lags: on a jump, re-filter from this many periods back, the lag chosen by likelihood
            (``JUMP_REPLAY_LAGS``); empty: raise the variances at the jump instead.
        replay_velocity_std_rad_s: with replay, the velocity variances at the chosen lag are raised to at least
            this (the change may have come a few periods before the lag).
        end_test_lags: during a burst, the **end test** (``SiteFilter.end_test``) asks whether the push stopped this
            many periods ago: the filter as it was then, its force set to zero (standard deviation
            ``end_force_std_n``), filtered again over the stored measurements; empty: no end test.
        end_test_probability: the end test takes the push as ended when that replay's measurements are more likely
            than the filter's own by a likelihood ratio of at least 1 / this.
        end_test_after_s: the end test runs only once the burst has lasted this long (its first periods are the
            onset, which a push ending cannot explain).
        end_force_std_n: the force's standard deviation the end test restarts from (the push ended: near zero).
    """

    noise_deg: float = 0.1
    force_walk_n_per_sqrt_s: float = 0.5
    initial_force_std_n: float = 60.0
    angle_process_std_rad: float = 1e-5
    velocity_process_std_rad_s: float = 5e-4
    sites: tuple[str, ...] | None = None
    site_memory_s: float = 0.5
    one_link_assumed_site: str = "head"
    jump_test: str = "force"
    jump_window: int = 6
    jump_probability: float = 1e-4
    jump_force_std_n: float = 60.0
    jump_velocity_std_rad_s: float = 0.1
    onset_force_n: float = 4.0
    onset_sigma: float = 0.0
    impulse_max_s: float = 0.3
    refractory_s: float = 0.2
    jump_replay_lags: tuple[int, ...] = JUMP_REPLAY_LAGS
    replay_velocity_std_rad_s: float = 0.01
    end_test_lags: tuple[int, ...] = END_TEST_LAGS
    end_test_probability: float = 1e-4
    end_test_after_s: float = 0.03
    end_force_std_n: float = 4.0

    def __post_init__(self) -> None:
        for name in (
            "noise_deg",
            "force_walk_n_per_sqrt_s",
            "initial_force_std_n",
            "angle_process_std_rad",
            "velocity_process_std_rad_s",
            "onset_force_n",
            "onset_sigma",
            "refractory_s",
            "jump_force_std_n",
            "jump_velocity_std_rad_s",
            "replay_velocity_std_rad_s",
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise MjBalanceError(f"estimator {name} must be a finite number >= 0, got {value!r}")
        for name in ("site_memory_s", "impulse_max_s"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise MjBalanceError(f"estimator {name} must be a finite number > 0, got {value!r}")
        if self.jump_test not in ("force", "nis"):
            raise MjBalanceError(f"unknown estimator jump_test {self.jump_test!r}; valid: force, nis")
        if self.jump_window < 1 or not 0 < self.jump_probability < 1:
            raise MjBalanceError("estimator jump_window must be >= 1 and jump_probability in (0, 1)")
        if not all(isinstance(lag, int) and lag >= 1 for lag in self.jump_replay_lags):
            raise MjBalanceError(
                "estimator jump_replay_lags must be whole numbers of periods >= 1 (or empty), "
                f"got {self.jump_replay_lags!r}"
            )
        if not all(isinstance(lag, int) and lag >= 1 for lag in self.end_test_lags):
            raise MjBalanceError(
                f"estimator end_test_lags must be whole numbers of periods >= 1 (or empty), got {self.end_test_lags!r}"
            )
        if not 0 < self.end_test_probability < 1:
            raise MjBalanceError(f"estimator end_test_probability must be in (0, 1), got {self.end_test_probability!r}")
        for name in ("end_test_after_s", "end_force_std_n"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise MjBalanceError(f"estimator {name} must be a finite number >= 0, got {value!r}")
        if self.sites is not None and not self.sites:
            raise MjBalanceError("estimator sites must name at least one site (or be None for all)")

    @property
    def noise_rad(self) -> float:
        return math.radians(self.noise_deg)


def default_config() -> EstimatorConfig:
    return EstimatorConfig()


@dataclass(frozen=True)
class PushEstimate:
    """What the estimator believes after one control step.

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


class _MujocoEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear prediction done by a MuJoCo rollout (``predict_x``)."""

    def __init__(self, dim_x: int, dim_z: int, fx) -> None:
        super().__init__(dim_x, dim_z)
        self._fx = fx

    def predict_x(self, u=0) -> None:
        self.x = self._fx(self.x, u)


def pinned_model(bm: BalanceModel) -> BalanceModel:
    """The pinned variant of ``bm`` (the filter's prediction model)."""
    return bm if bm.foot_variant == "pinned" else load_model(bm.name, foot="pinned")


class SiteFilter:
    """One EKF of the bank: joint state and the push force at one point."""

    def __init__(self, pm: BalanceModel, location: str, config: EstimatorConfig, scale: float = 1.0) -> None:
        """``pm``: the pinned model; ``location``: the push point; ``scale``: push state units per newton at the point
        (1 for a force; h for one_link's moment, so that the state is F*h)."""
        self.pm = pm
        self.location = location
        self.scale = scale
        self.config = config
        m = pm.model
        self._m = m
        self._d = mujoco.MjData(m)
        self._body, self._point = pm.push_point(location)
        n = pm.n_joints
        self.n = n
        if m.nv != n or not np.array_equal(pm.dof_adr, np.arange(n)) or not np.all(m.actuator_gear[:, 0] == 1):
            raise MjBalanceError(f"{pm.name}: the estimator needs a pinned model with one unit-gear motor per joint")
        self._substeps = round(C.CONTROL_PERIOD_S / m.opt.timestep)
        self._jacp = np.zeros((3, m.nv))
        self._a1 = np.zeros((2 * m.nv, 2 * m.nv))
        self._b1 = np.zeros((2 * m.nv, m.nu))
        self._act_of_dof = np.empty(n, dtype=int)
        for j in range(n):
            self._act_of_dof[j] = pm.actuator_ids[j]
        dim_x = 2 * n + 1
        self.ekf = _MujocoEKF(dim_x, n, self._fx)
        self.restarts = 0
        """How often the bank restarted this filter after it went singular (``PushEstimator.observe``)."""
        self._h = np.hstack([np.eye(n), np.zeros((n, n + 1))])
        period = C.CONTROL_PERIOD_S
        self.ekf.Q = np.diag(
            [config.angle_process_std_rad**2] * n
            + [config.velocity_process_std_rad_s**2] * n
            + [(scale * config.force_walk_n_per_sqrt_s) ** 2 * period]
        )
        self.ekf.R = np.eye(n) * max(config.noise_rad, MIN_NOISE_RAD) ** 2
        if config.jump_test == "nis":
            self._jump_threshold = float(scipy.stats.chi2.isf(config.jump_probability, n * config.jump_window))
        else:
            self._jump_threshold = float(scipy.stats.norm.isf(config.jump_probability / 2))
        self.reset()

    def reset(self, q0: np.ndarray | None = None, qd0: np.ndarray | None = None) -> None:
        """Start from a known state (default upright at rest) and an unknown push."""
        n = self.n
        x = np.zeros((2 * n + 1, 1))
        if q0 is not None:
            x[:n, 0] = q0
        if qd0 is not None:
            x[n : 2 * n, 0] = qd0
        self.ekf.x = x
        p0 = np.zeros(2 * n + 1)
        p0[:n] = max(self.config.noise_rad, MIN_NOISE_RAD) ** 2
        p0[n : 2 * n] = (10 * self.config.velocity_process_std_rad_s) ** 2
        p0[-1] = (self.scale * self.config.initial_force_std_n) ** 2
        self.ekf.P = np.diag(p0)
        self._nis: list[tuple[float, float]] = []
        self.jumped = False
        keep = max((*self.config.jump_replay_lags, *self.config.end_test_lags), default=0)
        self._hist: collections.deque = collections.deque(maxlen=keep)
        self.replays: list[tuple[int, int]] = []
        """(period of the jump, lag chosen) for every replay, periods counted from the first ``step``."""
        self.ends: list[tuple[int, int]] = []
        """(period, lag) for every end the end test took (``end_test``)."""
        self._periods = 0

    # --- the model -------------------------------------------------------------------------------------------
    def push_dofs(self, q: np.ndarray) -> np.ndarray:
        """Generalized force of a unit x-force at the push point, at posture q (the x row of mj_jac)."""
        m, d = self._m, self._d
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        world = d.xpos[self._body] + d.xmat[self._body].reshape(3, 3) @ self._point
        mujoco.mj_jac(m, d, self._jacp, None, world, self._body)
        return self._jacp[0].copy()

    def _load(self, x: np.ndarray, tau: np.ndarray, g: np.ndarray) -> None:
        n = self.n
        d = self._d
        d.qpos[:] = x[:n]
        d.qvel[:] = x[n : 2 * n]
        d.ctrl[:] = 0.0
        d.act[:] = 0.0
        d.qfrc_applied[:] = tau + g * (x[2 * n] / self.scale)
        d.xfrc_applied[:] = 0.0
        d.time = 0.0

    def _fx(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nonlinear prediction over one control period; also sets ``ekf.F`` (the state Jacobian)."""
        n = self.n
        m, d = self._m, self._d
        xf = np.asarray(x, float).ravel()
        tau = np.zeros(m.nv)
        tau[:] = np.asarray(u, float).ravel()
        g = self.push_dofs(xf[:n])
        # Jacobian at the start of the period: one substep from transitionFD, composed over the substeps.
        self._load(xf, tau, g)
        mujoco.mj_forward(m, d)
        mujoco.mjd_transitionFD(m, d, FD_EPS, True, self._a1, self._b1, None, None)
        a1 = self._a1
        b1 = self._b1[:, self._act_of_dof]  # columns in dof order (ctrl = 0, so no clamping in the FD)
        a, b = np.eye(2 * n), np.zeros((2 * n, n))
        for _ in range(self._substeps):
            a, b = a1 @ a, a1 @ b + b1
        jac = np.eye(2 * n + 1)
        jac[: 2 * n, : 2 * n] = a
        jac[: 2 * n, 2 * n] = b @ g / self.scale
        self.ekf.F = jac
        # the rollout itself
        self._load(xf, tau, g)
        for _ in range(self._substeps):
            mujoco.mj_step(m, d)
        out = xf.copy()
        out[:n] = d.qpos
        out[n : 2 * n] = d.qvel
        return out.reshape(-1, 1)

    def step(self, tau_applied: np.ndarray, z: np.ndarray) -> float:
        """Predict over one period with the applied torques, update with the encoder angles; the log-likelihood.

        Before the update the jump test of ``EstimatorConfig.jump_test`` runs over the last ``jump_window``
        periods; a jump re-filters from the most likely change time (``_replay``), or without replay lags raises
        the force and velocity variances now (see ``EstimatorConfig``).
        """
        ekf = self.ekf
        self._periods += 1
        lags = self.config.jump_replay_lags
        if self._hist.maxlen:
            self._hist.append([ekf.x.copy(), ekf.P.copy(), np.array(tau_applied, float), np.array(z, float), 0.0])
        ekf.predict(np.asarray(tau_applied, float))
        zc = np.asarray(z, float).reshape(-1, 1)
        h = self._h
        y = zc - h @ ekf.x
        s = h @ ekf.P @ h.T + ekf.R
        if self.config.jump_test == "nis":
            self._nis.append((float((y.T @ np.linalg.solve(s, y)).item()), 0.0))
        else:
            k_f = ekf.P[2 * self.n] @ h.T @ np.linalg.inv(s)  # the force row of the Kalman gain
            self._nis.append((float(k_f @ y[:, 0]), float(k_f @ s @ k_f)))
        if len(self._nis) > self.config.jump_window:
            self._nis.pop(0)
        self.jumped = False
        if len(self._nis) == self.config.jump_window:
            if self.config.jump_test == "nis":
                stat = sum(a for a, _ in self._nis)
            else:
                stat = abs(sum(a for a, _ in self._nis)) / math.sqrt(max(sum(v for _, v in self._nis), 1e-300))
            jump = stat > self._jump_threshold
        else:
            jump = False
        if jump:
            self._nis.clear()
            self.jumped = True
            ll = self._replay() if lags else None
            if ll is not None:
                return ll
            self._inflate(self.config.jump_velocity_std_rad_s)  # no replay (or none survived): raise them now
        ll = self._update(zc)
        if self._hist.maxlen:
            self._hist[-1][4] = ll
        return ll

    def _refilter(self, periods: list) -> list[tuple[np.ndarray, np.ndarray, float]] | None:
        """Filter the stored periods ([x, P, torques, angles, log-likelihood] each) again from the filter's current x
        and P: per period the (x, P) before it and its new log-likelihood; None when the filter does not survive."""
        ekf = self.ekf
        replayed = []
        try:
            for _, _, tau, z, _ in periods:
                before = (ekf.x.copy(), ekf.P.copy())
                ekf.predict(tau)
                replayed.append((*before, self._update(z.reshape(-1, 1))))
        except (np.linalg.LinAlgError, ValueError):
            return None
        return replayed

    def end_test(self) -> float:
        """After ``step`` during a burst: whether the push stopped ``end_test_lags`` periods ago (``END_TEST_LAGS``).
        For each lag, the filter as it was then with its force set to zero (standard deviation ``end_force_std_n``)
        filters the stored torques and angles again; the lag whose measurements are most likely is taken when it beats
        the filter's own by the likelihood ratio of ``end_test_probability``. Returns the gain in log-likelihood over
        those periods (0 when the push is not taken as ended, the filter unchanged)."""
        ekf, i = self.ekf, 2 * self.n
        hist = list(self._hist)
        kept = (ekf.x.copy(), ekf.P.copy())
        best = None
        for lag in self.config.end_test_lags:
            if lag > len(hist):
                continue  # not yet that many periods stored
            x, p = hist[-lag][0].copy(), hist[-lag][1].copy()
            x[i] = 0.0
            p[i, :] = 0.0
            p[:, i] = 0.0
            p[i, i] = (self.scale * self.config.end_force_std_n) ** 2
            ekf.x, ekf.P = x, p
            replayed = self._refilter(hist[-lag:])
            if replayed is None:
                continue
            gain = sum(r[2] for r in replayed) - sum(r[4] for r in hist[-lag:])
            finite = math.isfinite(gain) and np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))
            if finite and (best is None or gain > best[0]):
                best = (gain, ekf.x.copy(), ekf.P.copy(), replayed, lag)
        if best is None or best[0] < -math.log(self.config.end_test_probability):
            ekf.x, ekf.P = kept
            return 0.0
        gain, ekf.x, ekf.P, replayed, lag = best
        for r, (x, p, ll) in zip(hist[-lag:], replayed, strict=True):
            r[0], r[1], r[4] = x, p, ll
        self._nis.clear()
        self.ends.append((self._periods, lag))
        return gain

    def _inflate(self, velocity_std_rad_s: float) -> None:
        """Raise the force variance (and the velocities', to at least ``velocity_std_rad_s``) after a jump."""
        p = self.ekf.P
        i = 2 * self.n
        p[i, i] = max(p[i, i], (self.scale * self.config.jump_force_std_n) ** 2)
        for j in range(self.n, 2 * self.n):
            p[j, j] = max(p[j, j], velocity_std_rad_s**2)

    def _update(self, zc: np.ndarray) -> float:
        """The EKF update with the encoder angles; the measurement's log-likelihood."""
        h = self._h
        self.ekf.update(zc, lambda _x: h, lambda x: h @ x)
        y, s = self.ekf.y, self.ekf.S
        _, logdet = np.linalg.slogdet(s)
        return -0.5 * float((y.T @ np.linalg.solve(s, y)).item()) - 0.5 * logdet - 0.5 * self.n * math.log(2 * math.pi)

    def _replay(self) -> float | None:
        """A jump with ``jump_replay_lags``: for each lag L, go back to the filter as it was L periods ago, raise the
        force variance there (the push changed then) and filter the stored torques and angles again; keep the lag
        whose measurements since the oldest lag are most likely (the stored log-likelihoods before L, the replayed
        ones after). The velocities need little raise (``replay_velocity_std_rad_s``): at the change they were still
        right. Returns the current period's log-likelihood, or None when no lag's replay survived (the filter is
        left as predicted)."""
        ekf = self.ekf
        predicted = (ekf.x.copy(), ekf.P.copy())
        hist = list(self._hist)  # [x, P before the period, torques, angles, log-likelihood], the current one last
        oldest = min(max(self.config.jump_replay_lags), len(hist))
        best = None
        for lag in sorted({min(lag, oldest) for lag in self.config.jump_replay_lags}):
            ekf.x, ekf.P = hist[-lag][0].copy(), hist[-lag][1].copy()
            self._inflate(self.config.replay_velocity_std_rad_s)
            replayed = self._refilter(hist[-lag:])
            if replayed is None:
                continue  # a filter far off (a wrong site's, after a fall) may not survive a replay
            score = sum(r[4] for r in hist[len(hist) - oldest : len(hist) - lag]) + sum(r[2] for r in replayed)
            if not (math.isfinite(score) and np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))):
                continue
            if best is None or score > best[0]:
                best = (score, ekf.x.copy(), ekf.P.copy(), replayed, lag)
        if best is None:  # no replay survived: back to the predicted filter, for ``step`` to go on without
            ekf.x, ekf.P = predicted
            return None
        _, ekf.x, ekf.P, replayed, lag = best
        for r, (x, p, ll) in zip(hist[-lag:], replayed, strict=True):
            r[0], r[1], r[4] = x, p, ll  # the replayed periods as the filter now saw them
        self.replays.append((self._periods, lag))
        return replayed[-1][2]

    @property
    def x(self) -> np.ndarray:
        return self.ekf.x.ravel()

    @property
    def force_n(self) -> float:
        return float(self.ekf.x[2 * self.n, 0] / self.scale)

    @property
    def force_std_n(self) -> float:
        return float(math.sqrt(max(self.ekf.P[2 * self.n, 2 * self.n], 0.0)) / self.scale)


@dataclass
class PushDetector:
    """Tells a short burst (impulse) from a lasting (constant) push in a stream of force estimates.

    Phases: ``none`` -> ``burst`` when |F| leaves the dead band; ``burst`` -> ``impulse`` if it returns within
    ``impulse_max_s`` (size: the integral of the estimate over the burst), ``burst`` -> ``constant`` if it does
    not. ``impulse`` and ``constant`` go back to ``burst`` at the next onset (``impulse``) or to ``none`` when the
    constant push ends.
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
    burst_site: str | None = None
    events: list[dict] = field(default_factory=list)

    def reset(self) -> None:
        self.phase = "none"
        self.burst_site = None
        self.burst_start_s = 0.0
        self.burst_impulse_ns = 0.0
        self.last_impulse_ns = 0.0
        self.last_impulse_time_s = -math.inf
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
                self.burst_site = site
        elif self.phase == "burst":
            lasted = t_s - self.burst_start_s >= MIN_BURST_PERIODS * dt_s - 1e-9
            if out and lasted and force_n * self.burst_impulse_ns < 0:
                if site is not None and self.burst_site is not None and site != self.burst_site:
                    return self.phase  # another site's filter, the other way: wait for the evidence to settle
                out = False  # the estimate swung through zero: the burst is over (the swing is the correction)
            else:
                self.burst_impulse_ns += force_n * dt_s
                if out and site is not None:
                    self.burst_site = site
            if not out:
                if abs(self.burst_impulse_ns) < self.onset_force_n * MIN_BURST_PERIODS * dt_s:
                    self.phase = "none"  # a blip of a period or two: encoder noise, not a push
                    return self.phase
                self.phase = "impulse"
                self.last_impulse_ns = self.burst_impulse_ns
                self.last_impulse_time_s = t_s
                self.events.append({"time_s": round(t_s, 6), "kind": "impulse", "size": self.burst_impulse_ns})
            elif t_s - self.burst_start_s > self.impulse_max_s:
                self.phase = "constant"
                self.events.append({"time_s": round(t_s, 6), "kind": "constant", "size": force_n})
        elif self.phase == "constant" and not out:
            self.phase = "none"
            self.events.append({"time_s": round(t_s, 6), "kind": "end", "size": 0.0})
        return self.phase


class PushEstimator:
    """The estimator of one case: a bank of site filters, the site choice and the impulse/constant detector.

    Call ``observe(time_s, q_measured, tau_applied_before)`` once per control period with the encoder angles at
    ``time_s`` and the torques applied over the period that ended then (ignored at the first call).
    """

    def __init__(self, bm: BalanceModel, config: EstimatorConfig = EstimatorConfig()) -> None:
        self.config = config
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

    def site_probabilities(self) -> np.ndarray:
        s = self._score - self._score.max()
        p = np.exp(s)
        return p / p.sum()

    def observe(self, time_s: float, q_measured: np.ndarray, tau_applied: np.ndarray | None) -> PushEstimate:
        """One control step of the bank; returns the current estimate."""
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
