"""One extended Kalman filter of the estimator's bank: joint state and the push force at one site.

- **State**: joint angles q (n), velocities qdot (n) and the push force F (1, signed, N) at the filter's site, the
  push a random walk (``EstimatorConfig.force_walk_n_per_sqrt_s``) so that one filter follows a constant push, a
  step, a ramp or a reversal. For one_link the push state is the moment F h (only it is observable).
- **Prediction** on the pinned model itself: the joint torques and the push's generalized force J_x(point)^T F
  (the x row of ``mujoco.mj_jac``) enter ``qfrc_applied`` and MuJoCo steps the control period (torques and push
  held); the state Jacobian is ``mujoco.mjd_transitionFD`` of one substep composed over the substeps, the push's
  column B J_x^T.
- **Measurement**: the encoder angles, z = q + v, v ~ N(0, noise_deg^2) per joint (velocities are not measured).
- **Jump test** (``step``): the random walk is slow, so before every update the sum of the last ``jump_window``
  force corrections K_F y is tested against its standard deviation (one degree of freedom, along the direction a
  push change shows in). Past the threshold the filter goes back to the most likely change time among
  ``jump_replay_lags``, raises the force variance there and filters the stored measurements again (``_replay``).
- **End test** (``end_test``): during a burst, whether the push stopped 1-3 periods ago, by the likelihood of the
  stored measurements filtered again with the force set to zero; a push that ends has a known size (zero)
  afterwards, so this is seen sooner than by the jump test.
"""

from __future__ import annotations

import collections
import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np
import scipy.stats
from filterpy.kalman import ExtendedKalmanFilter

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel
from mjbalance.errors import MjBalanceError

if TYPE_CHECKING:
    from mjbalance.control.estimator_config import EstimatorConfig

MIN_NOISE_RAD = 1e-6
"""Floor on the encoder noise the filter assumes, so a noise-free encoder (0 deg) keeps R invertible."""

FD_EPS = 1e-6
"""Finite-difference step of ``mjd_transitionFD`` (the same as the LQR linearization)."""


class _MujocoEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear prediction done by a MuJoCo rollout (``predict_x``)."""

    x: np.ndarray  # filterpy's state estimate (dim_x, 1); declared because filterpy is untyped

    def __init__(self, dim_x: int, dim_z: int, fx) -> None:
        super().__init__(dim_x, dim_z)
        self._fx = fx

    def predict_x(self, u=0) -> None:
        self.x = self._fx(self.x, u)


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
        self._corrections: list[tuple[float, float]] = []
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

        Before the update the jump test runs over the last ``jump_window`` periods; a jump re-filters from the most
        likely change time (``_replay``), or without replay lags raises the force and velocity variances now.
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
        k_f = ekf.P[2 * self.n] @ h.T @ np.linalg.inv(s)  # the force row of the Kalman gain
        self._corrections.append((float(k_f @ y[:, 0]), float(k_f @ s @ k_f)))
        if len(self._corrections) > self.config.jump_window:
            self._corrections.pop(0)
        self.jumped = False
        if len(self._corrections) == self.config.jump_window:
            total, var = sum(a for a, _ in self._corrections), sum(v for _, v in self._corrections)
            stat = abs(total) / math.sqrt(max(var, 1e-300))
            jump = stat > self._jump_threshold
        else:
            jump = False
        if jump:
            self._corrections.clear()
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
        self._corrections.clear()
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
