"""The closed-loop NLP of ``synthesis.exact``: K and the five cases' states on the chain, solved by IPOPT.

The formulation (multiple shooting on the chain's 2 ms steps, smooth saturation, ranges, rest, the Lyapunov
constraint) is described in ``synthesis.exact``; this module builds it, rolls out starts and solves it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.optimize

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import check_gains, push_schedule
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis.exact_config import ExactConfig
from mjbalance.synthesis.fit import smooth_clip
from mjbalance.synthesis.optimize import OptimizeConfig, PushCases, gain_scale, push_cases

MAXIMIZE_COST_WEIGHT = 1e-3
"""When the push size is maximized, the weight of the paper's cost (over the start's) beside the size (over the
start's): a tie-break among the gains that hold the largest push."""
_STRUCTURES: dict[tuple, _Structure] = {}
_CHAINS: dict[tuple[str, str, str], Any] = {}
_STEPS: dict[tuple, ca.Function] = {}


def _tril_count(m: int) -> int:
    return m * (m + 1) // 2


def _tril(v: ca.SX, m: int) -> ca.SX:
    """A lower-triangular (m, m) matrix from its entries row by row."""
    r = ca.SX.zeros(m, m)
    i = 0
    for a in range(m):
        for b in range(a + 1):
            r[a, b] = v[i]
            i += 1
    return r


def _chain(bm: BalanceModel) -> Any:
    """The planar chain of ``bm`` (``analysis.bounds.chain``: the one generated copy of its dynamics), cached."""
    from mjbalance.analysis.bounds.chain import build_chain

    key = (bm.name, bm.foot_variant, bm.fingerprint)
    if key not in _CHAINS:
        _CHAINS[key] = build_chain(bm)
    return _CHAINS[key]


def _linearization(chain: Any, site: str) -> ca.Function:
    """(x, tau, force) -> (A, B) of one period with the push moment at the current posture (as at rest)."""
    n = chain.n
    x, tau, f = ca.SX.sym("x", 2 * n), ca.SX.sym("tau", n), ca.SX.sym("f")
    x_next = chain.period_function(site)(x, tau, f, x[:n])[0]
    return ca.Function("lin", [x, tau, f], [ca.jacobian(x_next, x), ca.jacobian(x_next, tau)])


@dataclass(eq=False)
class _Structure:
    """The NLP's solver and functions for one chain, site, number of cases and periods, and ``ExactConfig``."""

    solver: ca.Function
    objective: ca.Function
    constraints: ca.Function
    sizes: dict[str, int]


def _closed_period(chain: Any, site: str, scale: np.ndarray, sharpness: int) -> ca.Function:
    """One closed-loop period in implicit form: (x, z, x_d, qdd_sub, force, q_stale) -> (x_next, q_stale_next,
    residual / tau_max, stage cost), the torque -K (x - x_d) smoothly saturated and held over the substeps."""
    n, k = chain.n, chain.substeps
    x, z, xd = ca.SX.sym("x", 2 * n), ca.SX.sym("z", n, 2 * n), ca.SX.sym("xd", 2 * n)
    acc, f, q_stale = ca.SX.sym("a", n, k), ca.SX.sym("f"), ca.SX.sym("qs", n)
    tau_max = ca.DM(chain.torque_limit_nm)
    e = x - xd
    tau = smooth_clip(-(ca.DM(scale) * z) @ e, tau_max, sharpness)
    x_next, _, stale_next, res = chain.period_residual_function(site)(x, tau, acc, f, q_stale)
    stage = C.CONTROL_PERIOD_S * (ca.sumsqr(e) + C.TORQUE_COST_WEIGHT * ca.sumsqr(tau))
    res = ca.DM(np.diag(1 / chain.torque_limit_nm)) @ res
    return ca.Function("closed_period", [x, z, xd, acc, f, q_stale], [x_next, stale_next, res, stage])


def _rest_function(chain: Any, site: str, scale: np.ndarray, ex: ExactConfig, stable: bool) -> ca.Function:
    """(q*, z, x_d, f_end, r) -> (equilibrium rows, Lyapunov rows, trace row): the gains hold the chain at rest at
    q*, and (``stable``) A_cl' R R' A_cl - r^2 R R' + I = 0 there, trace(R R') / ``lyapunov_trace_max``."""
    n, m = chain.n, 2 * chain.n
    qs, z, xd, f_end = ca.SX.sym("qs", n), ca.SX.sym("z", n, 2 * n), ca.SX.sym("xd", 2 * n), ca.SX.sym("f_end")
    rv = ca.SX.sym("r", _tril_count(m) if stable else 0)
    K = ca.DM(scale) * z
    hold = chain.hold_torques(qs, site, f_end)
    outs = [(hold + K[:, :n] @ (qs - xd[:n])) / ca.DM(chain.torque_limit_nm)]
    if stable:
        a_lin, b_lin = _linearization(chain, site)(ca.vertcat(qs, ca.DM.zeros(n)), hold, f_end)
        a_cl = a_lin - b_lin @ K
        R = _tril(rv, m)
        P = R @ R.T
        lyap = a_cl.T @ P @ a_cl - ex.nlp_radius**2 * P + ca.DM.eye(m)
        outs += [ca.vertcat(*[lyap[a, b] for a in range(m) for b in range(a, m)]),
                 ca.sumsqr(rv) / ex.lyapunov_trace_max]  # fmt: skip
    return ca.Function("rest", [qs, z, xd, f_end, rv], outs)


def _build(chain: Any, site: str, n_cases: int, n_periods: int, scale: np.ndarray, ex: ExactConfig,
           stable: bool) -> _Structure:  # fmt: skip
    """The NLP (MX over the mapped SX period, so building stays fast for thousands of periods) and its solver."""
    n, N, k = chain.n, n_periods, chain.substeps
    M = n_cases * N
    Z = ca.MX.sym("z", n, 2 * n)
    X = ca.MX.sym("X", 2 * n, n_cases * (N + 1))
    QS = ca.MX.sym("QS", n, M)
    A = ca.MX.sym("A", n, k * M)
    qs = ca.MX.sym("qs", n)
    S = ca.MX.sym("s")  # the push size over the entry's (1, or a variable when maximized)
    Rv = ca.MX.sym("r", _tril_count(2 * n) if stable else 0)
    F = ca.MX.sym("F", M)
    xd = ca.MX.sym("xd", 2 * n)
    f_end = ca.MX.sym("f_end")
    w_cost, w_size = ca.MX.sym("w_cost"), ca.MX.sym("w_size")
    starts = [c * (N + 1) + j for c in range(n_cases) for j in range(N)]
    nexts = [i + 1 for i in starts]
    finals = [c * (N + 1) + N for c in range(n_cases)]
    x_next, stale_next, res, stage = _closed_period(chain, site, scale, ex.sharpness).map(M)(
        X[:, starts], Z, xd, A, S * F.T, QS
    )
    stale_to = [c * N + j + 1 for c in range(n_cases) for j in range(N - 1)]
    stale_from = [c * N + j for c in range(n_cases) for j in range(N - 1)]
    rest = _rest_function(chain, site, scale, ex, stable)(qs, Z, xd, S * f_end, Rv)
    groups = {
        "dynamics": ca.vec(X[:, nexts] - x_next),
        "stale": ca.vec(QS[:, stale_to] - stale_next[:, stale_from]),
        "eom": ca.vec(res),
        "rest": ca.vec(X[:n, finals] - ca.repmat(qs, 1, n_cases)),
        "equilibrium": rest[0],
    }
    if stable:
        groups["stability"], groups["lyapunov_trace"] = rest[1], rest[2]
    cost = ca.sum2(stage)
    w = ca.vertcat(ca.vec(Z), ca.vec(X), ca.vec(QS), ca.vec(A), qs, S, Rv)
    p = ca.vertcat(F, xd, f_end, w_cost, w_size)
    g = ca.vertcat(*groups.values())
    opts = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.linear_solver": "mumps",
        "ipopt.hessian_approximation": "exact",
        "ipopt.max_iter": ex.max_iter,
        "ipopt.tol": ex.tol,
        "ipopt.mu_strategy": "adaptive",
        **{"ipopt." + key: v for key, v in ex.ipopt_options},
    }
    solver = ca.nlpsol("exact_gains", "ipopt", {"x": w, "p": p, "f": w_cost * cost - w_size * S, "g": g}, opts)
    objective = ca.Function("cost", [w, p], [cost])
    constraints = ca.Function("g", [w, p], [g])
    sizes = {name: int(e.shape[0]) for name, e in groups.items()}
    sizes.update(z=Z.numel(), X=X.numel(), QS=QS.numel(), A=A.numel(), qs=n, s=1, r=int(Rv.shape[0]))
    return _Structure(solver, objective, constraints, sizes)


class ExactNlp:
    """The NLP of one push's five cases (built once per model, site, horizon and settings; solved from any K)."""

    def __init__(self, bm: BalanceModel, push: Push, config: OptimizeConfig | None = None,
                 exact: ExactConfig = ExactConfig(), cases: PushCases | None = None) -> None:  # fmt: skip
        config = config or OptimizeConfig()
        self.bm, self.push, self.config, self.exact = bm, push, config, exact
        self.cases = cases or push_cases(bm, push)
        self.chain = _chain(bm)
        self.chain.site_link(push.location)  # a site off the chain raises here
        self.n, self.N = bm.n_joints, round(config.horizon_s / C.CONTROL_PERIOD_S)
        self.n_cases = len(self.cases.pushes)
        self.scale = gain_scale(bm)
        force, _, _ = push_schedule(bm, list(self.cases.pushes), self.N)
        self.force = force  # (cases, N), N
        self.f_end = float(push.force_n) if push.kind == "constant" else 0.0
        self._problems: dict[bool, tuple[_Structure, tuple[np.ndarray, ...]]] = {}

    def problem(self, stable: bool) -> tuple[_Structure, tuple[np.ndarray, ...]]:
        """The solver structure (cached across entries) and this entry's bounds (lbx, ubx, lbg, ubg); ``stable``:
        with the Lyapunov constraint."""
        if stable not in self._problems:
            ex = self.exact
            key = (self.bm.name, self.bm.fingerprint, self.push.location, self.n_cases, self.N, ex.sharpness, stable,
                   ex.nlp_radius, ex.lyapunov_trace_max, ex.max_iter, ex.tol, ex.ipopt_options)  # fmt: skip
            if key not in _STRUCTURES:
                if len(_STRUCTURES) > 8:
                    _STRUCTURES.clear()
                _STRUCTURES[key] = _build(self.chain, self.push.location, self.n_cases, self.N, self.scale, ex,
                                          stable)  # fmt: skip
            structure = _STRUCTURES[key]
            self._problems[stable] = (structure, self._bounds(structure.sizes))
        return self._problems[stable]

    def _bounds(self, s: dict[str, int]) -> tuple[np.ndarray, ...]:
        n, N, nc, ex = self.n, self.N, self.n_cases, self.exact
        lo, hi = self.chain.joint_range_rad.T
        inf = np.inf
        x_lo = np.tile(np.concatenate([lo + ex.range_margin_rad, np.full(n, -inf)]), (nc * (N + 1), 1)).T
        x_hi = np.tile(np.concatenate([hi - ex.range_margin_rad, np.full(n, inf)]), (nc * (N + 1), 1)).T
        qs_lo, qs_hi = np.full((n, nc * N), -inf), np.full((n, nc * N), inf)
        for c in range(nc):
            x0 = np.concatenate([self.cases.q0[c], np.zeros(n)])
            x_lo[:, c * (N + 1)] = x_hi[:, c * (N + 1)] = x0
            x_lo[n:, c * (N + 1) + N], x_hi[n:, c * (N + 1) + N] = -ex.rest_speed_rad_s, ex.rest_speed_rad_s
            qs_lo[:, c * N] = qs_hi[:, c * N] = self.cases.q0[c]
        r_lo = np.full(s["r"], -inf)
        if s["r"]:
            diag = [i * (i + 1) // 2 + i for i in range(2 * n)]
            r_lo[diag] = 0.1  # P >= I, so every diagonal entry of its Cholesky factor is >= 1 (the sign fixed)
        lbx = np.concatenate([np.full(s["z"], -ex.gain_bound), x_lo.ravel("F"), qs_lo.ravel("F"),
                              np.full(s["A"], -inf), lo, [1.0], r_lo])  # fmt: skip
        ubx = np.concatenate([np.full(s["z"], ex.gain_bound), x_hi.ravel("F"), qs_hi.ravel("F"),
                              np.full(s["A"], inf), hi, [1.0], np.full(s["r"], inf)])  # fmt: skip
        zero = {k: np.zeros(s[k]) for k in ("dynamics", "stale", "eom", "equilibrium")}
        rest = np.full(s["rest"], ex.rest_angle_rad)
        lbg = [zero["dynamics"], zero["stale"], zero["eom"], -rest, zero["equilibrium"]]
        ubg = [zero["dynamics"], zero["stale"], zero["eom"], rest, zero["equilibrium"]]
        if "stability" in s:
            lbg += [np.zeros(s["stability"]), np.full(1, -inf)]
            ubg += [np.zeros(s["stability"]), np.ones(1)]
        return lbx, ubx, np.concatenate(lbg), np.concatenate(ubg)

    def params(self, w_cost: float = 1.0, w_size: float = 0.0) -> np.ndarray:
        """Forces, desired state, constant force at rest, and the objective's weights on the cost and the size."""
        return np.concatenate([self.force.ravel(), self.cases.desired_state, [self.f_end, w_cost, w_size]])

    @property
    def _step(self) -> ca.Function:
        """(x, K, xd, force, q_stale) -> (x_next, q_stale_next, qdd_sub): one closed-loop period of every case
        (inputs and outputs with a column per case)."""
        key = (self.bm.name, self.bm.fingerprint, self.push.location, self.exact.sharpness, self.n_cases)
        if key not in _STEPS:
            n = self.n
            x, kk, xd = ca.SX.sym("x", 2 * n), ca.SX.sym("K", n, 2 * n), ca.SX.sym("xd", 2 * n)
            f, q_stale = ca.SX.sym("f"), ca.SX.sym("qs", n)
            tau = smooth_clip(-kk @ (x - xd), ca.DM(self.chain.torque_limit_nm), self.exact.sharpness)
            x_next, _, stale_next, qdd = self.chain.period_function(self.push.location)(x, tau, f, q_stale)
            step = ca.Function("closed_loop_step", [x, kk, xd, f, q_stale], [x_next, stale_next, ca.vec(qdd)])
            _STEPS[key] = step.map(self.n_cases)
        return _STEPS[key]

    def rollout(self, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States (cases, N+1, 2n), push postures (cases, N, n) and accelerations (cases, N, n, substeps) of the
        smooth-saturated closed loop on the chain."""
        n, N, nc, k = self.n, self.N, self.n_cases, self.chain.substeps
        xs, qss, accs = np.zeros((nc, N + 1, 2 * n)), np.zeros((nc, N, n)), np.zeros((nc, N, n, k))
        xd = self.cases.desired_state
        x = np.concatenate([self.cases.q0, np.zeros((nc, n))], axis=1).T  # (2n, cases)
        q_stale = self.cases.q0.T.copy()
        xs[:, 0] = x.T
        step = self._step
        for j in range(N):
            qss[:, j] = q_stale.T
            xn, st, qdd = step(x, gains, xd, self.force[:, j][None, :], q_stale)
            xn, q_stale = np.array(xn), np.array(st)
            bad = ~np.all(np.isfinite(xn), axis=0)
            xn[:, bad] = x[:, bad]  # a start only: hold the last finite state
            x = xn
            xs[:, j + 1] = x.T
            accs[:, j] = np.nan_to_num(np.array(qdd)).T.reshape(nc, k, n).transpose(0, 2, 1)
        return xs, qss, accs

    def equilibrium(self, gains: np.ndarray) -> np.ndarray:
        """q* where the gains hold the chain at rest (from q_d; q_d itself when no root is found)."""
        n, site = self.n, self.push.location
        qd = self.cases.desired_state[:n]
        k_q = np.asarray(gains, float)[:, :n]

        def f(q: np.ndarray) -> np.ndarray:
            return np.array(self.chain.hold_torques(q, site, self.f_end)).ravel() + k_q @ (q - qd)

        sol = scipy.optimize.root(f, qd)
        return sol.x if sol.success else qd.copy()

    def closed_loop(self, gains: np.ndarray, q_star: np.ndarray) -> np.ndarray:
        """A - B K of the chain at rest at q*."""
        n, site = self.n, self.push.location
        hold = np.array(self.chain.hold_torques(q_star, site, self.f_end)).ravel()
        a, b = _linearization(self.chain, site)(np.concatenate([q_star, np.zeros(n)]), hold, self.f_end)
        return np.array(a) - np.array(b) @ np.asarray(gains, float)

    def radius(self, gains: np.ndarray) -> float:
        """The chain's closed-loop spectral radius where ``gains`` hold it at rest."""
        a_cl = self.closed_loop(gains, self.equilibrium(gains))
        return float(np.abs(np.linalg.eigvals(a_cl)).max())

    def start_vector(self, gains: np.ndarray, stable: bool) -> np.ndarray:
        """The decision vector of the closed loop with ``gains`` (rolled out; q*, and with ``stable`` R from the
        Lyapunov equation)."""
        gains = check_gains(gains, self.n)
        xs, qss, accs = self.rollout(gains)
        q_star = self.equilibrium(gains)
        r = np.zeros(0)
        if stable:
            a_cl = self.closed_loop(gains, q_star)
            rho = float(np.abs(np.linalg.eigvals(a_cl)).max())
            target = self.exact.nlp_radius
            if rho >= target:  # an unstable start: the P of a contracted copy (infeasible, but a start)
                a_cl = a_cl * (0.99 * target / rho)
            p = scipy.linalg.solve_discrete_lyapunov((a_cl / target).T, np.eye(2 * self.n) / target**2)
            try:
                low = np.linalg.cholesky(0.5 * (p + p.T))
            except np.linalg.LinAlgError:
                low = np.eye(2 * self.n)
            r = np.concatenate([low[i, : i + 1] for i in range(2 * self.n)])
        z = np.clip(gains / self.scale, -self.exact.gain_bound, self.exact.gain_bound)
        x_mat = xs.reshape(-1, 2 * self.n).T  # (2n, cases (N+1)), case-major columns
        qs_mat = qss.reshape(-1, self.n).T
        a_mat = accs.transpose(2, 0, 1, 3).reshape(self.n, -1)  # (n, cases N substeps)
        w = [z.ravel("F"), x_mat.ravel("F"), qs_mat.ravel("F"), a_mat.ravel("F"), q_star, [1.0], r]
        return np.concatenate(w)

    def gains_of(self, w: np.ndarray) -> np.ndarray:
        z = np.asarray(w[: self.n * 2 * self.n]).reshape((self.n, 2 * self.n), order="F")
        return z * self.scale

    def objective(self, w: np.ndarray) -> float:
        """The paper's cost (smooth saturation, the chain's states) of a decision vector."""
        return float(self.problem(False)[0].objective(w[: self.problem(False)[1][0].size], self.params()))

    def solve_from(self, gains: np.ndarray, stable: bool, maximize: bool = False) -> dict[str, Any]:
        """One IPOPT solve from the closed loop of ``gains``: the gains found and the solver's record. With
        ``maximize`` (impulses: the cases scale with the size) the push size is a variable and the objective is the
        largest size, the cost a tie-break (``MAXIMIZE_COST_WEIGHT``); the record's ``size`` is the size found."""
        if maximize and self.push.kind != "impulse":
            raise MjBalanceError("only an impulse's cases scale with its size; maximize a constant push by sizes")
        t0, c0 = time.perf_counter(), time.process_time()
        structure, (lbx, ubx, lbg, ubg) = self.problem(stable)
        i_size = sum(structure.sizes[k] for k in ("z", "X", "QS", "A", "qs"))
        if maximize:
            lbx, ubx = lbx.copy(), ubx.copy()
            lbx[i_size], ubx[i_size] = 0.0, np.inf
        w0 = self.start_vector(gains, stable)
        j0 = max(self.objective(w0), 1e-9)
        p = self.params(MAXIMIZE_COST_WEIGHT / j0, 1.0) if maximize else self.params(1.0 / j0)
        sol = structure.solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = structure.solver.stats()
        w = np.array(sol["x"]).ravel()
        g = np.array(sol["g"]).ravel()
        viol = max(float(np.max(np.maximum(lbg - g, 0), initial=0)), float(np.max(np.maximum(g - ubg, 0), initial=0)))
        gains_found = self.gains_of(w)
        return {
            "gains": gains_found,
            "size": float(w[i_size]) * self.push.size,
            "stability_constraint": stable,
            "status": str(stats["return_status"]),
            "converged": bool(stats["success"]),
            "iterations": int(stats["iter_count"]),
            "solve_s": round(time.perf_counter() - t0, 3),
            "cpu_s": round(time.process_time() - c0, 3),
            "nlp_cost_start": j0,
            "nlp_cost": self.objective(w),
            "violation": viol,
            "chain_radius": self.radius(gains_found),
        }

    def solve(self, gains: np.ndarray, maximize: bool = False) -> dict[str, Any]:
        """IPOPT from ``gains``: first without the stability constraint; when the solution's radius exceeds
        ``nlp_radius``, again with it from that solution (IPOPT's steps from a start far inside the stable set
        overshoot the Lyapunov constraint's steep edge; from the unconstrained optimum they reach it)."""
        first = self.solve_from(gains, stable=False, maximize=maximize)
        if self.exact.stability and first["chain_radius"] > self.exact.nlp_radius:
            nlp = self
            if maximize:
                nlp = ExactNlp(self.bm, self.push.scaled(first["size"]), self.config, self.exact)
            second = nlp.solve_from(first["gains"], stable=True, maximize=maximize)
            second["phases"] = [{k: v for k, v in first.items() if k != "gains"}]
            for k in ("iterations", "solve_s", "cpu_s"):
                second[k] = round(second[k] + first[k], 3)
            second["nlp_cost_start"] = first["nlp_cost_start"]
            return second
        return first

    def start_violation(self, gains: np.ndarray) -> float:
        """How far the closed loop of ``gains`` on the chain is from the NLP's constraints (rad, rad/s; 0: feasible):
        the largest excursion past a joint range, speed above the rest bound or distance from q* at the horizon."""
        xs, _, _ = self.rollout(check_gains(gains, self.n))
        n, ex = self.n, self.exact
        lo, hi = self.chain.joint_range_rad.T
        q = xs[:, 1:, :n]
        worst = [np.max(q - (hi - ex.range_margin_rad)), np.max((lo + ex.range_margin_rad) - q),
                 np.max(np.abs(xs[:, -1, n:])) - ex.rest_speed_rad_s,
                 np.max(np.abs(xs[:, -1, :n] - self.equilibrium(gains))) - ex.rest_angle_rad]  # fmt: skip
        return float(max(0.0, *worst)) if np.all(np.isfinite(xs)) else math.inf


def largest_feasible_fraction(feasible: Callable[[float], bool], bisections: int = 7) -> float:
    """The largest fraction of a push's size in (0, 1) where ``feasible`` holds, by bisection to 2^-bisections
    (0: none found); a continuation in size starts there."""
    lo, hi = 0.0, 1.0
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if feasible(mid) else (lo, mid)
    return lo


def solve_continued(bm: BalanceModel, push: Push, gains: np.ndarray, config: OptimizeConfig,
                    exact: ExactConfig = ExactConfig(), max_solves: int = 6) -> dict[str, Any]:  # fmt: skip
    """``ExactNlp.solve`` for ``push`` from ``gains``; when their closed loop breaks a constraint at this size (a
    start IPOPT would first have to repair), by continuation in the push's size: from the largest fraction of it
    where the start is feasible (bisection on rollouts), toward the full size from each solution, halving the step
    after a solve that does not converge, in at most ``max_solves`` solves. The record's ``continuation`` lists the
    fractions solved, ``reached`` the largest one a solve converged at (0: none)."""
    nlp = ExactNlp(bm, push, config, exact)
    if nlp.start_violation(gains) == 0:
        run = nlp.solve(gains)
        return {**run, "continuation": [1.0], "reached": 1.0 if run["converged"] else 0.0}

    def at(fraction: float) -> ExactNlp:
        return ExactNlp(bm, push.scaled(push.size * fraction), config, exact)

    def feasible(fraction: float) -> bool:
        try:
            return at(fraction).start_violation(gains) == 0
        except MjBalanceError:  # no equilibrium at that size
            return False

    lo = largest_feasible_fraction(feasible)
    if lo == 0.0:
        run = nlp.solve(gains)
        return {**run, "continuation": [1.0], "reached": 1.0 if run["converged"] else 0.0}
    done, k, path, cpu, its, reached = lo, gains, [], 0.0, 0, 0.0
    run = at(lo).solve(gains)
    path.append(lo)
    solves, step_to = 1, 1.0
    while True:
        cpu, its = cpu + run["cpu_s"], its + run["iterations"]
        if run["converged"]:
            done, k, reached = path[-1], run["gains"], path[-1]
            if done >= 1.0:
                break
            step_to = 1.0
        else:
            step_to = 0.5 * (done + path[-1])
            if step_to - done < 0.01:
                break
        if solves >= max_solves:
            break
        run = (nlp if step_to >= 1.0 else at(step_to)).solve(k)
        path.append(step_to)
        solves += 1
    if path[-1] < 1.0 or not run["converged"]:
        run = {**run, "status": f"continuation stopped at {done:.3f} of the size: {run['status']}", "converged": False,
               "gains": k}  # fmt: skip
    run.update(continuation=[round(f, 4) for f in path], reached=reached, cpu_s=round(cpu, 3), iterations=its)
    return run


def closed_loop_objective(bm: BalanceModel, push: Push, horizon_s: float, sharpness: int | None = 16,
                          cases: PushCases | None = None) -> ca.Function:  # fmt: skip
    """K (n, 2n) -> the paper's cost of the five cases rolled out on the chain (single shooting, MX): with the
    smooth saturation of ``sharpness``, or the hard clip for None (the simulator's torque; not differentiable)."""
    cases = cases or push_cases(bm, push)
    chain = _chain(bm)
    n, N = bm.n_joints, round(horizon_s / C.CONTROL_PERIOD_S)
    force, _, _ = push_schedule(bm, list(cases.pushes), N)
    period = chain.period_function(push.location)
    kk = ca.MX.sym("K", n, 2 * n)
    lim = ca.DM(chain.torque_limit_nm)
    xd = ca.DM(cases.desired_state)
    cost = ca.MX(0)
    for c in range(len(cases.pushes)):
        x = ca.MX(ca.DM(np.concatenate([cases.q0[c], np.zeros(n)])))
        q_stale = ca.MX(ca.DM(cases.q0[c]))
        for j in range(N):
            u = -kk @ (x - xd)
            tau = ca.fmin(ca.fmax(u, -lim), lim) if sharpness is None else smooth_clip(u, lim, sharpness)
            cost += C.CONTROL_PERIOD_S * (ca.sumsqr(x - xd) + C.TORQUE_COST_WEIGHT * ca.sumsqr(tau))
            x_next, _, q_stale, _ = period(x, tau, float(force[c, j]), q_stale)
            x = x_next
    return ca.Function("closed_loop_cost", [kk], [cost])
