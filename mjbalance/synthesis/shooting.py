"""The paper's gain optimization with exact gradients by single shooting: K the only variable, SLSQP on CasADi's
reverse-mode derivatives of the closed loop rolled out on the chain.

The multiple-shooting NLP (``exact_nlp``) carries every state and substep acceleration as a variable; for four_link
its build alone takes minutes. Here the five cases are rolled out from K through the same 2 ms steps and smooth
saturation (``exact_nlp.closed_loop_objective``), and the constraints are few and smooth:

- **Range** (one row per case): the soft minimum over every control period, joint and side of the margin to the
  joint's range, -logsumexp(-beta m) / beta >= ``range_margin_rad`` (conservative by at most log(periods x 2n) /
  beta rad, so every sample inside the range implies the row holds).
- **Rest at the horizon** (one row per case): the norm of the joint speeds at the horizon <= sqrt(n)
  ``rest_speed_rad_s`` (times ``REST_ROW_S``, so that every row is in rad).
- **Local stability** (one row): the spectral radius of A - B K at the rest posture (``lqr.radius_function``'s
  linearization) <= ``nlp_radius``, its gradient from the eigenvalue's left and right eigenvectors
  (d|lambda| = Re(conj(lambda) w' dA v / (w' v)) / |lambda|, A and B held at the current rest posture).

From a start that violates a row (the previous entry at a larger push, a fit to the bound), a phase one first
maximizes the smallest row, max t s.t. every row >= t, until every row is at least ``FEASIBLE_MARGIN``; the cost is
then minimized from there.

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
REST_ROW_S = 0.1
"""The rest rows (rad/s) times this are in rad, like the range rows: every row is of order its margin."""
FEASIBLE_MARGIN = 1e-3
"""Phase one (from a start that violates a row) stops once every row is at least this."""
PHASE_ONE_MAX_ITER = 40
"""Most SLSQP iterations of phase one: where it succeeds it takes about ten (measured, two_link); a start it cannot
repair is left to the continuation in size."""
FEASIBLE_TOL = 1e-6
"""A solution whose smallest row is above -this is feasible (SLSQP's constraint tolerance)."""


@dataclass(frozen=True, eq=False)
class _Functions:
    """The CasADi functions of one model, site, horizon and config: (z, x0, x_d, force) -> cost and gradient, rows
    and their Jacobian, rows alone (the five cases' initial states, desired states and push forces as inputs, so
    that one build serves every size of a chain)."""

    objective: ca.Function
    constraints: ca.Function
    rows: ca.Function


@dataclass(eq=False)
class ShootingProblem:
    """One entry's single-shooting problem: cost, rows and their derivatives in z = K / S (column-major)."""

    bm: BalanceModel
    push: Push
    cases: PushCases
    scale: np.ndarray
    functions: _Functions
    params: tuple[ca.DM, ca.DM, ca.DM]
    nlp_radius: float

    def gains_of(self, z: np.ndarray) -> np.ndarray:
        n = self.bm.n_joints
        return self.scale * np.asarray(z, float).reshape(n, 2 * n, order="F")

    def z_of(self, gains: np.ndarray) -> np.ndarray:
        return (np.asarray(gains, float) / self.scale).ravel(order="F")

    def objective(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        """The paper's cost of the five cases and its gradient."""
        v, g = self.functions.objective(z, *self.params)
        return float(v), np.asarray(g, float).ravel()

    def constraints(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every row (range and rest per case, then the radius row) and their Jacobian; >= 0 where satisfied."""
        g, jac = self.functions.constraints(z, *self.params)
        r, dr = self.radius_row(z)
        return np.append(np.asarray(g, float).ravel(), r), np.vstack([np.asarray(jac, float), dr])

    def rows(self, z: np.ndarray) -> np.ndarray:
        """The rows alone (no derivatives)."""
        return np.append(np.asarray(self.functions.rows(z, *self.params), float).ravel(), self.radius_row(z)[0])

    def linearization(self, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) where ``gains`` hold the robot at rest (upright for an impulse; their own equilibrium under a
        constant push); raises ``MjBalanceError`` when there is none."""
        if self.push.kind != "constant" or self.push.size == 0:
            return _upright_linearization(self.bm)
        q = closed_loop_equilibrium(self.bm, gains, self.cases.desired_state, self.push)
        n = self.bm.n_joints
        return linearize(self.bm, state=np.concatenate([q, np.zeros(n)]), push=self.push)

    def radius_row(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        """(nlp_radius - rho(A - B K), its gradient in z); -1 where the gains hold no rest posture."""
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
    return ca.Function("case", [z, x0, xd, force], [cost, soft_min, ca.sqrt(ca.sumsqr(x[n:]) + 1e-12)])


_FUNCTIONS: dict[tuple, _Functions] = {}


def _functions(bm: BalanceModel, site: str, n_periods: int, n_cases: int, shooting: ShootingConfig) -> _Functions:
    key = (bm.name, bm.foot_variant, bm.fingerprint, site, n_periods, n_cases, shooting.sharpness,
           shooting.range_margin_rad, shooting.rest_speed_rad_s)  # fmt: skip
    if key in _FUNCTIONS:
        return _FUNCTIONS[key]
    n = bm.n_joints
    lo = bm.joint_range_rad[:, 0] + shooting.range_margin_rad
    hi = bm.joint_range_rad[:, 1] - shooting.range_margin_rad
    case = _case_function(_chain(bm), site, n_periods, gain_scale(bm), shooting.sharpness, lo, hi)
    z = ca.MX.sym("z", n * 2 * n)
    x0, xd = ca.MX.sym("x0", 2 * n, n_cases), ca.MX.sym("xd", 2 * n, n_cases)
    force = ca.MX.sym("force", n_periods, n_cases)
    cost, rng, rest = case.map(n_cases, "thread", 2)(ca.repmat(z, 1, n_cases), x0, xd, force)
    total = ca.sum2(cost)
    rows = ca.vertcat(rng.T, REST_ROW_S * (np.sqrt(n) * shooting.rest_speed_rad_s - rest.T))
    ins = [z, x0, xd, force]
    _FUNCTIONS[key] = _Functions(
        objective=ca.Function("f", ins, [total, ca.gradient(total, z)]),
        constraints=ca.Function("g", ins, [rows, ca.jacobian(rows, z)]),
        rows=ca.Function("rows", ins, [rows]),
    )
    return _FUNCTIONS[key]


def build_problem(bm: BalanceModel, push: Push, config: OptimizeConfig, shooting: ShootingConfig) -> ShootingProblem:
    """The single-shooting problem of ``push``'s five cases over ``config.horizon_s`` (its functions built once per
    model, site and horizon, and cached)."""
    cases = push_cases(bm, push)
    n, n_periods, n_cases = bm.n_joints, round(config.horizon_s / C.CONTROL_PERIOD_S), len(cases.pushes)
    force, _, _ = push_schedule(bm, list(cases.pushes), n_periods)
    x0 = ca.DM(np.hstack([cases.q0, np.zeros((n_cases, n))]).T)
    xd = ca.DM(np.tile(cases.desired_state[:, None], (1, n_cases)))
    functions = _functions(bm, push.location, n_periods, n_cases, shooting)
    return ShootingProblem(bm, push, cases, gain_scale(bm), functions, (x0, xd, ca.DM(force.T)), shooting.nlp_radius)


def solve_shooting(problem: ShootingProblem, gains: np.ndarray, shooting: ShootingConfig) -> dict[str, Any]:
    """Phase one where ``gains`` violate a row, then SLSQP on the cost: the run's record with its ``gains`` (the last
    iterate; verified by the caller)."""
    t0 = time.process_time()
    z = problem.z_of(gains)
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def rows(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = z.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = problem.constraints(z)
        return cache[key]

    bounds = [(-shooting.gain_bound, shooting.gain_bound)] * len(z)
    record: dict[str, Any] = {"start_min_constraint": float(rows(z)[0].min())}
    if record["start_min_constraint"] < 0:
        z, record["phase_one"] = _phase_one(z, rows, bounds, shooting)
        if record["phase_one"]["min_constraint"] < 0:  # no feasible point found: not worth a cost minimization
            return {**record, "gains": problem.gains_of(z), "status": "phase one found no feasible gains",
                    "converged": False, "feasible": False, "iterations": record["phase_one"]["iterations"],
                    "evaluations": 0, "min_constraint": record["phase_one"]["min_constraint"],
                    "cpu_s": round(time.process_time() - t0, 3)}  # fmt: skip
    f0 = max(problem.objective(z)[0], 1e-9)
    evals = [0]

    def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
        evals[0] += 1
        v, g = problem.objective(z)
        return v / f0, g / f0

    res = scipy.optimize.minimize(
        fun, z, jac=True, method="SLSQP", bounds=bounds,
        constraints=[{"type": "ineq", "fun": lambda z: rows(z)[0], "jac": lambda z: rows(z)[1]}],
        options={"maxiter": shooting.max_iter, "ftol": shooting.ftol},
    )  # fmt: skip
    record.update(
        gains=problem.gains_of(res.x),
        status=str(res.message),
        converged=bool(res.success),
        iterations=int(res.nit),
        evaluations=evals[0],
        objective=float(res.fun) * f0,
        start_objective=f0,
        min_constraint=float(rows(res.x)[0].min()),
        cpu_s=round(time.process_time() - t0, 3),
    )
    record["feasible"] = record["min_constraint"] >= -FEASIBLE_TOL
    return record


def _phase_one(z0: np.ndarray, rows: Any, bounds: list[tuple[float, float]],
               shooting: ShootingConfig) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """max t s.t. rows(z) >= t, t <= ``FEASIBLE_MARGIN``: the point where the worst row is best, and its record."""
    y0 = np.append(z0, rows(z0)[0].min())
    grad = np.zeros(len(y0))
    grad[-1] = -1.0

    def cons(y: np.ndarray) -> np.ndarray:
        return rows(y[:-1])[0] - y[-1]

    def cons_jac(y: np.ndarray) -> np.ndarray:
        jac = rows(y[:-1])[1]
        return np.hstack([jac, -np.ones((jac.shape[0], 1))])

    res = scipy.optimize.minimize(
        lambda y: (-y[-1], grad), y0, jac=True, method="SLSQP", bounds=[*bounds, (None, FEASIBLE_MARGIN)],
        constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
        options={"maxiter": min(shooting.max_iter, PHASE_ONE_MAX_ITER), "ftol": 1e-9},
    )  # fmt: skip
    z = res.x[:-1]
    return z, {"status": str(res.message), "iterations": int(res.nit), "min_constraint": float(rows(z)[0].min())}


def solve_continued_shooting(bm: BalanceModel, push: Push, gains: np.ndarray, config: OptimizeConfig,
                             shooting: ShootingConfig, max_solves: int = 8) -> dict[str, Any]:  # fmt: skip
    """``solve_shooting`` for ``push`` from ``gains``; when they break a row at this size and no feasible point is
    found from them, by continuation in the push's size, as ``exact_nlp.solve_continued``: from the largest fraction
    of the size where the start is feasible (bisection on rollouts) toward the full size from each feasible solution,
    halving the step after one that is not, in at most ``max_solves`` solves. The record's ``continuation`` lists
    the fractions solved, ``reached`` the largest one with a feasible solution (0: none)."""
    problem = build_problem(bm, push, config, shooting)
    run = solve_shooting(problem, gains, shooting)
    if run["feasible"] or run["start_min_constraint"] >= 0:
        return {**run, "continuation": [1.0], "reached": 1.0 if run["feasible"] else 0.0}

    def at(fraction: float) -> ShootingProblem:
        return build_problem(bm, push.scaled(push.size * fraction), config, shooting)

    lo, hi = 0.0, 1.0
    for _ in range(7):
        mid = 0.5 * (lo + hi)
        p_mid = at(mid)
        lo, hi = (mid, hi) if p_mid.rows(p_mid.z_of(gains)).min() >= 0 else (lo, mid)
    cpu, its, path = run["cpu_s"], run["iterations"], [1.0]
    if lo == 0.0:
        return {**run, "continuation": path, "reached": 0.0}
    done, k, reached = lo, np.asarray(gains, float), 0.0
    step_to = 0.5 * (lo + 1.0)  # the full size from the start failed above
    solves = 1
    while solves < max_solves:
        run = solve_shooting(at(step_to) if step_to < 1.0 else problem, k, shooting)
        path.append(step_to)
        solves += 1
        cpu, its = cpu + run["cpu_s"], its + run["iterations"]
        if run["feasible"]:
            done, k, reached = step_to, run["gains"], step_to
            if done >= 1.0:
                break
            step_to = 1.0
        else:
            step_to = 0.5 * (done + step_to)
            if step_to - done < 0.01:
                break
    if reached < 1.0:
        run = {**run, "status": f"continuation stopped at {done:.3f} of the size: {run['status']}", "gains": k,
               "feasible": False}  # fmt: skip
    run.update(continuation=[round(f, 4) for f in path], reached=reached, cpu_s=round(cpu, 3), iterations=its)
    return run


__all__ = ["RANGE_SOFTNESS_PER_RAD", "ShootingProblem", "build_problem", "solve_continued_shooting", "solve_shooting"]
