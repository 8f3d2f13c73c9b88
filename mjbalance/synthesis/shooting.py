"""The paper's gain optimization with exact gradients by single shooting: K the only variable, SLSQP on CasADi's
reverse-mode derivatives of the closed loop rolled out on the chain.

The multiple-shooting NLP (``exact_nlp``) carries every state and substep acceleration as a variable; for four_link
its build alone takes minutes. Here the five cases are rolled out from K through the same 2 ms steps and smooth
saturation (``exact_nlp.closed_loop_objective``), and the constraints are few and smooth:

- **Range** (one row per case): the soft minimum over every control period, joint and side of the margin to the
  joint's range less ``range_margin_rad``, -logsumexp(-beta m) / beta >= 0. It lies below the true minimum by at
  most log(periods x 2n) / beta rad, so a row that holds means every sample is inside the range.
- **Rest at the horizon** (one row per case): the norm of the joint speeds at the horizon <= sqrt(n)
  ``rest_speed_rad_s`` (times ``REST_ROW_S``, so that every row is in rad).
- **Local stability** (one row): the spectral radius of A - B K at the rest posture (``lqr.radius_function``'s
  linearization) <= ``nlp_radius``, its gradient from the eigenvalue's left and right eigenvectors
  (d|lambda| = Re(conj(lambda) w' dA v / (w' v)) / |lambda|, A and B held at the current rest posture).

Without the last two, the optimum balanced for the 3 s horizon and left the knee's range after it (spectral radius
1.002), measured on four_link.

A rolled-out case stops about ``STOP_BEYOND_RAD`` beyond its range, as ``core.sim`` stops a failed case (a fallen
chain's state grows without bound and its derivatives turn to NaN). From a start that breaks a row:

- **Phase zero**, where a case falls: along a fall the torques saturate and the rows' gradients vanish, but the
  time the case stays inside its range still moves with K; L-BFGS-B maximizes the cases' smooth time inside.
- **Phase one**, once no case falls: max t s.t. every row >= t, up to ``FEASIBLE_MARGIN``.
- Then the cost, by SLSQP with every row.

``solve_continued_shooting`` also carries a start by continuation in the push's size (the previous entry's start).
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
from mjbalance.synthesis.exact_nlp import _chain, largest_feasible_fraction
from mjbalance.synthesis.fit import smooth_clip
from mjbalance.synthesis.optimize import OptimizeConfig, PushCases, gain_scale, push_cases

RANGE_SOFTNESS_PER_RAD = 3000.0
"""beta of the range rows' soft minimum: 1 / beta is the scale below which margins are told apart."""
REST_ROW_S = 0.1
"""The rest rows (rad/s) times this are in rad, like the range rows: every row is of order its margin."""
FEASIBLE_MARGIN = 1e-3
"""Phase one (from a start that violates a row) stops once every row is at least this."""
STOP_BEYOND_RAD = 0.3
STOP_SOFTNESS_PER_RAD = 200.0
"""A rolled-out case stops once a joint is about ``STOP_BEYOND_RAD`` outside its range (a logistic gate of this
slope, 1/rad): inside the range the gate is 1 to double precision (1 - 1e-26), so a case that holds is unchanged."""
INSIDE_SOFTNESS_PER_RAD = 100.0
"""Slope of the logistic that counts a period as inside the range (1/rad): half at the edge, 0.73 at 10 mrad."""
HEADROOM_RAD = 0.05
"""A continuation's intermediate sizes widen the smallest range margin up to this (rad)."""
FEASIBLE_TOL = 1e-4
"""A solution whose smallest row is above -this is feasible: SLSQP ends up to about 1e-4 outside an active row
(measured), a tenth of the range rows' 1 mrad margin."""


@dataclass(frozen=True, eq=False)
class _Functions:
    """The CasADi functions of one model, site, horizon and config: (z, x0, x_d, force) -> cost and gradient, rows
    and their Jacobian, rows alone (the five cases' initial states, desired states and push forces as inputs, so
    that one build serves every size of a chain)."""

    objective: ca.Function
    constraints: ca.Function
    rows: ca.Function
    inside: ca.Function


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
    _last: tuple[bytes, tuple[np.ndarray, np.ndarray]] | None = None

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
        """Every row (range and rest per case, then the radius row) and their Jacobian; >= 0 where satisfied. The
        last point's answer is kept: SLSQP asks for the rows and the Jacobian at each iterate separately."""
        key = np.asarray(z, float).tobytes()
        if self._last is None or self._last[0] != key:
            g, jac = self.functions.constraints(z, *self.params)
            r, dr = self.radius_row(z)
            self._last = (key, (np.append(np.asarray(g, float).ravel(), r), np.vstack([np.asarray(jac, float), dr])))
        return self._last[1]

    def inside(self, z: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """The cases' smooth time inside their ranges summed (s), its gradient, and per case."""
        v, g, per_case = self.functions.inside(z, *self.params)
        return float(v), np.asarray(g, float).ravel(), np.asarray(per_case, float).ravel()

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
        lam, vl, vr = scipy.linalg.eig(a - b @ k, left=True, right=True)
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
    gate = 1.0
    for j in range(n_periods):
        tau = smooth_clip(-kk @ (x - xd), lim, sharpness)
        cost += C.CONTROL_PERIOD_S * (ca.sumsqr(x - xd) + C.TORQUE_COST_WEIGHT * ca.sumsqr(tau))
        x_next, _, stale_next, _ = period(x, tau, force[j], q_stale)
        # a case far outside its range stops (as core.sim stops a failed case): a fallen chain's state would grow
        # without bound and turn the derivatives to NaN
        x, q_stale = x + gate * (x_next - x), q_stale + gate * (stale_next - q_stale)
        margins.append(ca.vertcat(x[:n] - ca.DM(lo), ca.DM(hi) - x[:n]))
        worst = -ca.logsumexp(-RANGE_SOFTNESS_PER_RAD * margins[-1]) / RANGE_SOFTNESS_PER_RAD
        gate = gate / (1 + ca.exp(-STOP_SOFTNESS_PER_RAD * (worst + STOP_BEYOND_RAD)))
    m = ca.vec(ca.horzcat(*margins))
    soft_min = -ca.logsumexp(-RANGE_SOFTNESS_PER_RAD * m) / RANGE_SOFTNESS_PER_RAD
    # time inside the range: per period a logistic of the period's worst margin, summed (s)
    worst = ca.vertcat(*[-ca.logsumexp(-RANGE_SOFTNESS_PER_RAD * mj) / RANGE_SOFTNESS_PER_RAD for mj in margins])
    inside_s = C.CONTROL_PERIOD_S * ca.sum1(1 / (1 + ca.exp(-INSIDE_SOFTNESS_PER_RAD * worst)))
    speed = ca.sqrt(ca.sumsqr(x[n:]) + 1e-12)
    return ca.Function("case", [z, x0, xd, force], [cost, soft_min, speed, inside_s])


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
    cost, rng, rest, inside = case.map(n_cases, "thread", 2)(ca.repmat(z, 1, n_cases), x0, xd, force)
    inside_total = ca.sum2(inside)
    total = ca.sum2(cost)
    rows = ca.vertcat(rng.T, REST_ROW_S * (np.sqrt(n) * shooting.rest_speed_rad_s - rest.T))
    ins = [z, x0, xd, force]
    _FUNCTIONS[key] = _Functions(
        objective=ca.Function("f", ins, [total, ca.gradient(total, z)]),
        constraints=ca.Function("g", ins, [rows, ca.jacobian(rows, z)]),
        rows=ca.Function("rows", ins, [rows]),
        inside=ca.Function("inside", ins, [inside_total, ca.gradient(inside_total, z), inside.T]),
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
    """Where ``gains`` break a row, ``_repair`` (phase zero, phase one); then SLSQP on the cost: the run's record
    with its ``gains`` (the last iterate; verified by the caller)."""
    t0 = time.process_time()
    z = problem.z_of(gains)
    rows = problem.constraints
    bounds = [(-shooting.gain_bound, shooting.gain_bound)] * len(z)
    record: dict[str, Any] = {"start_min_constraint": float(rows(z)[0].min())}
    if record["start_min_constraint"] < 0:
        z, phases = _repair(problem, z, bounds, shooting)
        record.update(phases)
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


def _phase_one(z0: np.ndarray, rows: Any, bounds: list[tuple[float, float]], shooting: ShootingConfig,
               cap: float = FEASIBLE_MARGIN,
               lifted: slice | None = None) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """max t s.t. rows(z) >= t, t <= ``cap``: the point where the worst row is best, and its record. With
    ``lifted``, only those rows are lifted by t and the others are kept >= 0 (from a feasible point)."""
    r0 = rows(z0)[0]
    y0 = np.append(z0, (r0 if lifted is None else r0[lifted]).min())
    grad = np.zeros(len(y0))
    grad[-1] = -1.0
    m = len(r0)
    lift = np.ones(m) if lifted is None else np.isin(np.arange(m), np.arange(m)[lifted]).astype(float)

    def cons(y: np.ndarray) -> np.ndarray:
        return rows(y[:-1])[0] - lift * y[-1]

    def cons_jac(y: np.ndarray) -> np.ndarray:
        jac = rows(y[:-1])[1]
        return np.hstack([jac, -lift[:, None]])

    res = scipy.optimize.minimize(
        lambda y: (-y[-1], grad), y0, jac=True, method="SLSQP", bounds=[*bounds, (None, cap)],
        constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
        options={"maxiter": shooting.max_iter, "ftol": 1e-9},
    )  # fmt: skip
    z = res.x[:-1]
    if rows(z)[0].min() < r0.min():  # SLSQP may end worse than it began (a failed line search): keep the start
        z = z0
    return z, {"status": str(res.message), "iterations": int(res.nit), "min_constraint": float(rows(z)[0].min())}


def _phase_zero(problem: ShootingProblem, z0: np.ndarray, bounds: list[tuple[float, float]],
                shooting: ShootingConfig) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """Where a case leaves its range (a fall, every torque saturated, so the rows' gradients vanish): maximize the
    cases' smooth time inside their ranges (``ShootingProblem.inside``), which grows as the exit comes later, by
    L-BFGS-B within the gain bounds; the record says how the time inside changed."""
    horizon_s = problem.params[2].shape[0] * C.CONTROL_PERIOD_S * len(problem.cases.pushes)
    start = problem.inside(z0)[0]

    def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
        v, g, _ = problem.inside(z)
        return (horizon_s - v) / horizon_s, -g / horizon_s

    res = scipy.optimize.minimize(fun, z0, jac=True, method="L-BFGS-B", bounds=bounds,
                                  options={"maxiter": shooting.max_iter})  # fmt: skip
    if problem.inside(res.x)[0] < start:
        res.x = z0
    return res.x, {"iterations": int(res.nit), "inside_s": [round(start, 4), round(problem.inside(res.x)[0], 4)],
                   "horizon_s": horizon_s}  # fmt: skip


def _repair(problem: ShootingProblem, z: np.ndarray, bounds: list[tuple[float, float]],
            shooting: ShootingConfig) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """Phase zero where a case falls, then phase one once none does: the repaired point and both phases' records."""
    n_cases = len(problem.cases.pushes)
    rows = problem.constraints
    record: dict[str, Any] = {}

    def falls(z: np.ndarray) -> bool:  # a range row near the stop: a case left its range by far
        return bool(rows(z)[0][:n_cases].min() < -0.5 * STOP_BEYOND_RAD)

    fallen = falls(z)
    if fallen:  # a fall: the rows' gradients vanish along it, its exit time's do not
        z, record["phase_zero"] = _phase_zero(problem, z, bounds, shooting)
        fallen = falls(z)
    if fallen:  # the rows cannot tell a late fall from an early one: phase one would be blind here
        record["phase_one"] = {"status": "skipped: a case still falls", "iterations": 0,
                               "min_constraint": float(rows(z)[0].min())}  # fmt: skip
    else:
        z, record["phase_one"] = _phase_one(z, rows, bounds, shooting)
    return z, record


def _headroom_step(problem: ShootingProblem, gains: np.ndarray, shooting: ShootingConfig) -> dict[str, Any]:
    """One intermediate size of a continuation: repair the rows where ``gains`` break one (``_repair``), then widen
    the smallest range margin up to ``HEADROOM_RAD`` with every other row kept (not the cost: only the full size's
    cost matters, and a cost optimum sits on its constraints, where the next size breaks them)."""
    t0 = time.process_time()
    bounds = [(-shooting.gain_bound, shooting.gain_bound)] * problem.scale.size
    z = problem.z_of(gains)
    its = 0
    if problem.rows(z).min() < 0:
        z, rec = _repair(problem, z, bounds, shooting)
        its += rec["phase_one"]["iterations"] + rec.get("phase_zero", {}).get("iterations", 0)
    feasible = problem.rows(z).min() >= -FEASIBLE_TOL
    if feasible:
        n_cases = len(problem.cases.pushes)
        z_wide, rec = _phase_one(z, problem.constraints, bounds, shooting, HEADROOM_RAD, slice(0, n_cases))
        its += rec["iterations"]
        if rec["min_constraint"] >= -FEASIBLE_TOL:  # else keep the feasible point it started from
            z = z_wide
    return {"gains": problem.gains_of(z), "feasible": feasible, "iterations": its, "status": "headroom step",
            "min_constraint": float(problem.rows(z).min()), "cpu_s": round(time.process_time() - t0, 3)}  # fmt: skip


def solve_continued_shooting(bm: BalanceModel, push: Push, gains: np.ndarray, config: OptimizeConfig,
                             shooting: ShootingConfig, max_solves: int = 8) -> dict[str, Any]:  # fmt: skip
    """``solve_shooting`` for ``push`` from ``gains``; when they break a row at this size and no feasible point is
    found from them, by continuation in the push's size: from the largest fraction of the size where the start is
    feasible (bisection on rollouts), headroom steps (``_headroom_step``) toward the full size, each from the last
    feasible one, halving the step after one that is not, and the full size's solve once a step is within reach, in
    at most ``max_solves`` solves (1: no continuation). The record's ``continuation`` lists the fractions solved,
    ``reached`` the largest one with a feasible solution (0: none)."""
    problem = build_problem(bm, push, config, shooting)
    run = solve_shooting(problem, gains, shooting)
    if run["feasible"] or run["start_min_constraint"] >= 0 or max_solves <= 1:
        return {**run, "continuation": [1.0], "reached": 1.0 if run["feasible"] else 0.0}

    def at(fraction: float) -> ShootingProblem:
        return build_problem(bm, push.scaled(push.size * fraction), config, shooting)

    def feasible(fraction: float) -> bool:
        p = at(fraction)
        return bool(p.rows(p.z_of(gains)).min() >= 0)

    lo = largest_feasible_fraction(feasible)
    cpu, its, path = run["cpu_s"], run["iterations"], [1.0]
    if lo == 0.0:
        return {**run, "continuation": path, "reached": 0.0}
    done, k, reached = lo, np.asarray(gains, float), 0.0
    step_to = lo  # first widen the start's margins where it is feasible
    solves = 1
    while solves < max_solves:
        full = step_to >= 1.0
        run = solve_shooting(problem, k, shooting) if full else _headroom_step(at(step_to), k, shooting)
        path.append(step_to)
        solves += 1
        cpu, its = cpu + run["cpu_s"], its + run["iterations"]
        if run["feasible"]:
            done, k, reached = step_to, run["gains"], step_to
            if full:
                break
            step_to = min(1.0, done + 2 * max(done - lo, 0.5 * (1.0 - lo)))
        else:
            step_to = 0.5 * (done + step_to)
            if step_to - done < 0.005:
                break
    if reached < 1.0:
        run = {**run, "status": f"continuation stopped at {done:.3f} of the size: {run['status']}", "gains": k,
               "feasible": False}  # fmt: skip
    run.update(continuation=[round(f, 4) for f in path], reached=reached, cpu_s=round(cpu, 3), iterations=its)
    return run


__all__ = ["RANGE_SOFTNESS_PER_RAD", "ShootingProblem", "build_problem", "solve_continued_shooting", "solve_shooting"]
