"""The paper's gain optimization with exact gradients by single shooting: K the only variable, SLSQP on CasADi's
reverse-mode derivatives of the closed loop rolled out on the chain.

The multiple-shooting NLP (``exact_nlp``) carries every state and substep acceleration as a variable; for four_link
its build alone takes minutes. Here the five cases are rolled out from K through the same 2 ms steps and smooth
saturation (``exact_nlp.closed_loop_objective``), and the constraints are few and smooth:

- **Range** (one row per case): the soft minimum over every control period, joint and side of the margin to the
  joint's range, -logsumexp(-beta m) / beta >= ``range_margin_rad`` (conservative by at most log(periods x 2n) /
  beta rad, so every sample inside the range implies the row holds).
- **Rest at the horizon** (one row per case): sum of squared joint speeds at the horizon <= n ``rest_speed_rad_s``^2.
- **Local stability** (one row): the spectral radius of A - B K at the rest posture (``lqr.radius_function``'s
  linearization) <= ``nlp_radius``, its gradient from the eigenvalue's left and right eigenvectors
  (d|lambda| = Re(conj(lambda) w' dA v / (w' v)) / |lambda|, A and B held at the current rest posture).

Why these: without the last two the optimum found balanced for the 3 s horizon and left the knee's range after it
(spectral radius 1.002), measured on four_link (``docs/notes``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.optimize

from mjbalance import constants as C
from mjbalance.core.lqr import closed_loop_equilibrium, linearize
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import push_schedule
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis.exact_config import ShootingConfig
from mjbalance.synthesis.exact_nlp import _chain
from mjbalance.synthesis.fit import smooth_clip
from mjbalance.synthesis.optimize import OptimizeConfig, PushCases, gain_scale, push_cases

RANGE_SOFTNESS_PER_RAD = 3000.0
"""beta of the range rows' soft minimum: 1 / beta is the scale below which margins are told apart."""


@dataclass(eq=False)
class ShootingProblem:
    """One entry's single-shooting problem: f(z) -> (cost, grad), g(z) -> (rows, Jacobian), z = K / S column-major."""

    bm: BalanceModel
    push: Push
    cases: PushCases
    scale: np.ndarray
    objective: ca.Function
    constraints: ca.Function
    nlp_radius: float

    def gains_of(self, z: np.ndarray) -> np.ndarray:
        n = self.bm.n_joints
        return self.scale * np.asarray(z, float).reshape(n, 2 * n, order="F")

    def z_of(self, gains: np.ndarray) -> np.ndarray:
        return (np.asarray(gains, float) / self.scale).ravel(order="F")

    def linearization(self, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) where ``gains`` hold the robot at rest (upright for an impulse; their own equilibrium under a
        constant push); raises ``MjBalanceError`` when there is none."""
        if self.push.kind != "constant" or self.push.size == 0:
            return _upright_linearization(self.bm)
        q = closed_loop_equilibrium(self.bm, gains, self.cases.desired_state, self.push)
        n = self.bm.n_joints
        return linearize(self.bm, state=np.concatenate([q, np.zeros(n)]), push=self.push)

    def radius_row(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        """(nlp_radius - rho(A - B K), its gradient in z)."""
        k = self.gains_of(z)
        try:
            a, b = self.linearization(k)
        except MjBalanceError:
            return -1.0, np.zeros_like(z)
        lam, vl, vr = _eig(a - b @ k)
        i = int(np.argmax(np.abs(lam)))
        rho = float(abs(lam[i]))
        w, v = vl[:, i], vr[:, i]
        # d lambda / d K_jk = -(w^H B)_j v_k / (w^H v)
        dlam = -np.outer(w.conj() @ b, v) / (w.conj() @ v)
        drho = np.real(np.conj(lam[i]) * dlam) / max(rho, 1e-12)
        return self.nlp_radius - rho, -(drho * self.scale).ravel(order="F")


_UPRIGHT: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}


def _upright_linearization(bm: BalanceModel) -> tuple[np.ndarray, np.ndarray]:
    key = (bm.name, bm.fingerprint)
    if key not in _UPRIGHT:
        _UPRIGHT[key] = linearize(bm)
    return _UPRIGHT[key]


def _eig(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lam, vl, vr = scipy.linalg.eig(m, left=True, right=True)
    return lam, vl, vr


def _case_function(chain: Any, site: str, n_periods: int, scale: np.ndarray, sharpness: int,
                   lo: np.ndarray, hi: np.ndarray) -> ca.Function:  # fmt: skip
    """(z, x0, x_d, force (n_periods,)) -> (cost, range row, rest speeds squared) of one case."""
    n = chain.n
    z = ca.MX.sym("z", n * 2 * n)
    x0, xd, force = ca.MX.sym("x0", 2 * n), ca.MX.sym("xd", 2 * n), ca.MX.sym("f", n_periods)
    kk = ca.DM(scale) * ca.reshape(z, n, 2 * n)
    lim = ca.DM(chain.torque_limit_nm)
    period = chain.period_function(site)
    x, q_stale, cost, margins = x0, x0[:n], ca.MX(0), []
    for j in range(n_periods):
        tau = smooth_clip(-kk @ (x - xd), lim, sharpness)
        cost += C.CONTROL_PERIOD_S * (ca.sumsqr(x - xd) + C.TORQUE_COST_WEIGHT * ca.sumsqr(tau))
        x, _, q_stale, _ = period(x, tau, force[j], q_stale)
        margins.append(ca.vertcat(x[:n] - ca.DM(lo), ca.DM(hi) - x[:n]))
    m = ca.vec(ca.horzcat(*margins))
    soft_min = -ca.logsumexp(-RANGE_SOFTNESS_PER_RAD * m) / RANGE_SOFTNESS_PER_RAD
    return ca.Function("case", [z, x0, xd, force], [cost, soft_min, ca.sumsqr(x[n:])])


def build_problem(bm: BalanceModel, push: Push, config: OptimizeConfig, shooting: ShootingConfig) -> ShootingProblem:
    """The single-shooting functions of ``push``'s five cases over ``config.horizon_s``."""
    cases = push_cases(bm, push)
    chain = _chain(bm)
    n, n_periods = bm.n_joints, round(config.horizon_s / C.CONTROL_PERIOD_S)
    force, _, _ = push_schedule(bm, list(cases.pushes), n_periods)
    scale = gain_scale(bm)
    lo = bm.joint_range_rad[:, 0] + shooting.range_margin_rad
    hi = bm.joint_range_rad[:, 1] - shooting.range_margin_rad
    case = _case_function(chain, push.location, n_periods, scale, shooting.sharpness, lo, hi)
    n_cases = len(cases.pushes)
    z = ca.MX.sym("z", n * 2 * n)
    x0 = ca.DM(np.hstack([cases.q0, np.zeros((n_cases, n))]).T)
    xd = ca.DM(np.tile(cases.desired_state[:, None], (1, n_cases)))
    cost, rng, rest = case.map(n_cases, "thread", 2)(ca.repmat(z, 1, n_cases), x0, xd, ca.DM(force.T))
    total = ca.sum2(cost)
    rows = ca.vertcat(rng.T, 1.0 - rest.T / (n * shooting.rest_speed_rad_s**2))
    objective = ca.Function("f", [z], [total, ca.gradient(total, z)])
    constraints = ca.Function("g", [z], [rows, ca.jacobian(rows, z)])
    return ShootingProblem(bm, push, cases, scale, objective, constraints, shooting.nlp_radius)


def solve_shooting(problem: ShootingProblem, gains: np.ndarray, shooting: ShootingConfig) -> dict[str, Any]:
    """SLSQP from ``gains``: the run's record with its ``gains`` (the last iterate; verified by the caller)."""
    t0 = time.process_time()
    z0 = problem.z_of(gains)
    f0 = max(float(problem.objective(z0)[0]), 1e-9)
    evals = [0]

    def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
        evals[0] += 1
        v, g = problem.objective(z)
        return float(v) / f0, np.asarray(g, float).ravel() / f0

    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def rows(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = z.tobytes()
        if key not in cache:
            g, jac = problem.constraints(z)
            r, dr = problem.radius_row(z)
            cache.clear()
            cache[key] = (np.append(np.asarray(g, float).ravel(), r), np.vstack([np.asarray(jac, float), dr]))
        return cache[key]

    bound = shooting.gain_bound
    res = scipy.optimize.minimize(
        fun, z0, jac=True, method="SLSQP", bounds=[(-bound, bound)] * len(z0),
        constraints=[{"type": "ineq", "fun": lambda z: rows(z)[0], "jac": lambda z: rows(z)[1]}],
        options={"maxiter": shooting.max_iter, "ftol": shooting.ftol},
    )  # fmt: skip
    g_end = rows(res.x)[0]
    return {
        "gains": problem.gains_of(res.x),
        "status": str(res.message),
        "converged": bool(res.success),
        "iterations": int(res.nit),
        "evaluations": evals[0],
        "objective": float(res.fun) * f0,
        "start_objective": f0,
        "min_constraint": float(g_end.min()),
        "cpu_s": round(time.process_time() - t0, 3),
    }


__all__ = ["RANGE_SOFTNESS_PER_RAD", "ShootingProblem", "build_problem", "solve_shooting"]
