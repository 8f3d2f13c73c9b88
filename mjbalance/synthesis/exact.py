"""The paper's gain optimization with exact gradients: one sparse NLP over K and the closed loop's states (IPOPT).

For one push the family and the cost are ``synthesis.optimize``'s: tau = clip(-K (x - x_d)), x_d from
``core.equilibrium``, the five cases of ``optimize.push_cases`` and the paper's cost T sum(|x - x_d|^2 +
0.02 |tau|^2) over ``horizon_s``. What changes is how K is found:

- **Physics.** The chain of ``analysis.bounds.chain`` (dynamics generated from the compiled ``MjModel``, the same
  2 ms semi-implicit Euler steps and push as ``core.sim``; the foot held still, so it is exact for the pinned foot
  and the contact foot's sole is checked only by the verification).
- **Multiple shooting.** Decision variables: the scaled gains Z = K / S (``optimize.gain_scale``), the state of
  every case at every control period, the posture each period's push moment uses, and every substep's acceleration
  (inverse dynamics as equality constraints, as in ``analysis.bounds.nlp``). The torque of every period is a
  function of K and that period's state, through a smooth saturation u / (1 + (u / tau_max)^m)^(1/m) (``sharpness``
  m; the hard clip's value within 0.1 % below 0.7 tau_max). IPOPT solves it with CasADi's exact first and second
  derivatives.
- **Constraints.** Every joint inside its range (less ``range_margin_rad``) at every control period (where
  ``core.sim`` checks it); at the horizon every joint speed within ``rest_speed_rad_s`` and every angle within
  ``rest_angle_rad`` of q*, the posture where the gains hold the robot at rest (a variable: the static torques at q*
  equal -K_q (q* - q_d)); and, with ``stability``, the closed loop locally stable there with spectral radius below
  ``nlp_radius``: A_cl' P A_cl - r^2 P + I = 0 with P = R R' (R lower triangular, a variable), which has a solution
  exactly when every eigenvalue of A_cl = A - B K lies inside |z| < r (A, B: the chain's period linearization at q*).
- **Starts.** ``lqr`` (the paper's), ``previous`` (the previous entry: continuation) and ``bound_fit`` (gains fitted
  by least squares to the bound's certified recovery, ``fit_trajectory_gains``, where ``data/bounds`` has one);
  IPOPT runs from each.
- **Verification** is the old optimizer's (``optimize.verify_gains``): the five cases simulated in MuJoCo with the
  hard clip over ``verify_horizon_s``, at rest, spectral radius at most ``max_radius``. The result is the cheapest
  verified solution (MuJoCo's cost, ``optimize.evaluate_gains``); when no solution verifies, the cheapest verified
  start unoptimized (``optimized`` false); else the cheapest solution. It records its start and every start's run.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.optimize

from mjbalance import constants as C
from mjbalance.core.lqr import radius_function, solve_lqr
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import check_gains, push_schedule
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis.fit import bound_fit, smooth_clip
from mjbalance.synthesis.optimize import (
    OptimizeConfig,
    OptimizeResult,
    PushCases,
    evaluate_gains,
    gain_scale,
    push_cases,
    verify_gains,
)

STARTS: tuple[str, ...] = ("lqr", "previous", "bound_fit")
_STRUCTURES: dict[tuple, _Structure] = {}


@dataclass(frozen=True)
class ExactConfig:
    """The NLP's settings (the cost, cases, horizon and verification are ``OptimizeConfig``'s).

    Attributes:
        sharpness: m of the smooth saturation u / (1 + (u / tau_max)^m)^(1/m) (even; larger is closer to the clip).
        range_margin_rad: how far inside every joint range the states stay (the verification's clip differs a
            little from the smooth saturation).
        rest_speed_rad_s, rest_angle_rad: at the horizon, the largest joint speed and distance from q*.
        stability: constrain the closed loop's spectral radius at q* below ``nlp_radius`` (Lyapunov equation).
        nlp_radius: that radius (below the verification's ``max_radius``, which MuJoCo's linearization checks).
        lyapunov_trace_max: the largest trace of P: closes the set of stable gains (P grows without bound as the
            radius nears ``nlp_radius``, so without it an optimum on that edge is not attained).
        gain_bound: bound on every scaled gain |K_ij / S_ij|.
        starts: the starts IPOPT runs from (``STARTS``); a start that does not exist for an entry is skipped.
        max_iter, tol: IPOPT's iteration limit and tolerance.
        ipopt_options: extra IPOPT options as (name, value) pairs.
    """

    sharpness: int = 16
    range_margin_rad: float = 1e-3
    rest_speed_rad_s: float = 0.05
    rest_angle_rad: float = 0.05
    stability: bool = True
    nlp_radius: float = 0.995
    lyapunov_trace_max: float = 1e4
    gain_bound: float = 20.0
    starts: tuple[str, ...] = STARTS
    max_iter: int = 1000
    tol: float = 1e-6
    ipopt_options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.sharpness, int) and self.sharpness >= 2 and self.sharpness % 2 == 0):
            raise MjBalanceError(f"exact sharpness must be an even integer >= 2, got {self.sharpness!r}")
        for name in (
            "range_margin_rad",
            "rest_speed_rad_s",
            "rest_angle_rad",
            "gain_bound",
            "tol",
            "lyapunov_trace_max",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0) or (name != "range_margin_rad" and v == 0):
                raise MjBalanceError(f"exact {name} must be a finite number > 0 (margin >= 0), got {v!r}")
        if not 0 < self.nlp_radius < 1:
            raise MjBalanceError(f"exact nlp_radius must be in (0, 1), got {self.nlp_radius!r}")
        bad = [s for s in self.starts if s not in STARTS]
        if bad or not self.starts or isinstance(self.starts, str):
            raise MjBalanceError(f"unknown exact start(s) {bad or self.starts!r}; valid: {', '.join(STARTS)}")
        if self.max_iter < 1:
            raise MjBalanceError(f"exact max_iter must be >= 1, got {self.max_iter}")

    def describe(self) -> dict:
        """JSON-ready settings."""
        d = asdict(self)
        d["starts"] = list(self.starts)
        d["ipopt_options"] = [list(o) for o in self.ipopt_options]
        return d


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
    from mjbalance.analysis.bounds.chain import build_chain

    return build_chain(bm)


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
    Rv = ca.MX.sym("r", _tril_count(2 * n) if stable else 0)
    F = ca.MX.sym("F", M)
    xd = ca.MX.sym("xd", 2 * n)
    f_end = ca.MX.sym("f_end")
    w_scale = ca.MX.sym("w_scale")
    starts = [c * (N + 1) + j for c in range(n_cases) for j in range(N)]
    nexts = [i + 1 for i in starts]
    finals = [c * (N + 1) + N for c in range(n_cases)]
    x_next, stale_next, res, stage = _closed_period(chain, site, scale, ex.sharpness).map(M)(
        X[:, starts], Z, xd, A, F.T, QS
    )
    stale_to = [c * N + j + 1 for c in range(n_cases) for j in range(N - 1)]
    stale_from = [c * N + j for c in range(n_cases) for j in range(N - 1)]
    rest = _rest_function(chain, site, scale, ex, stable)(qs, Z, xd, f_end, Rv)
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
    w = ca.vertcat(ca.vec(Z), ca.vec(X), ca.vec(QS), ca.vec(A), qs, Rv)
    p = ca.vertcat(F, xd, f_end, w_scale)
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
    solver = ca.nlpsol("exact_gains", "ipopt", {"x": w, "p": p, "f": w_scale * cost, "g": g}, opts)
    objective = ca.Function("cost", [w, p], [cost])
    constraints = ca.Function("g", [w, p], [g])
    sizes = {name: int(e.shape[0]) for name, e in groups.items()}
    sizes.update(z=Z.numel(), X=X.numel(), QS=QS.numel(), A=A.numel(), qs=n, r=int(Rv.shape[0]))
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
                              np.full(s["A"], -inf), lo, r_lo])  # fmt: skip
        ubx = np.concatenate([np.full(s["z"], ex.gain_bound), x_hi.ravel("F"), qs_hi.ravel("F"),
                              np.full(s["A"], inf), hi, np.full(s["r"], inf)])  # fmt: skip
        zero = {k: np.zeros(s[k]) for k in ("dynamics", "stale", "eom", "equilibrium")}
        rest = np.full(s["rest"], ex.rest_angle_rad)
        lbg = [zero["dynamics"], zero["stale"], zero["eom"], -rest, zero["equilibrium"]]
        ubg = [zero["dynamics"], zero["stale"], zero["eom"], rest, zero["equilibrium"]]
        if "stability" in s:
            lbg += [np.zeros(s["stability"]), np.full(1, -inf)]
            ubg += [np.zeros(s["stability"]), np.ones(1)]
        return lbx, ubx, np.concatenate(lbg), np.concatenate(ubg)

    def params(self, w_scale: float = 1.0) -> np.ndarray:
        return np.concatenate([self.force.ravel(), self.cases.desired_state, [self.f_end, w_scale]])

    @cached_property
    def _step(self) -> ca.Function:
        """(x, K, xd, force, q_stale) -> (x_next, q_stale_next, qdd_sub, tau): one closed-loop period."""
        n = self.n
        x, kk, xd = ca.SX.sym("x", 2 * n), ca.SX.sym("K", n, 2 * n), ca.SX.sym("xd", 2 * n)
        f, q_stale = ca.SX.sym("f"), ca.SX.sym("qs", n)
        tau = smooth_clip(-kk @ (x - xd), ca.DM(self.chain.torque_limit_nm), self.exact.sharpness)
        x_next, _, stale_next, qdd = self.chain.period_function(self.push.location)(x, tau, f, q_stale)
        return ca.Function("closed_loop_step", [x, kk, xd, f, q_stale], [x_next, stale_next, qdd, tau])

    def rollout(self, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States (cases, N+1, 2n), push postures (cases, N, n) and accelerations (cases, N, n, substeps) of the
        smooth-saturated closed loop on the chain."""
        n, N, nc, k = self.n, self.N, self.n_cases, self.chain.substeps
        xs, qss, accs = np.zeros((nc, N + 1, 2 * n)), np.zeros((nc, N, n)), np.zeros((nc, N, n, k))
        xd = self.cases.desired_state
        for c in range(nc):
            x = np.concatenate([self.cases.q0[c], np.zeros(n)])
            q_stale = self.cases.q0[c].copy()
            xs[c, 0] = x
            for j in range(N):
                qss[c, j] = q_stale
                xn, st, qdd, _ = self._step(x, gains, xd, self.force[c, j], q_stale)
                x, q_stale = np.array(xn).ravel(), np.array(st).ravel()
                if not np.all(np.isfinite(x)):
                    x = xs[c, j]  # a start only: hold the last finite state
                xs[c, j + 1] = x
                accs[c, j] = np.nan_to_num(np.array(qdd))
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
        return np.concatenate([z.ravel("F"), x_mat.ravel("F"), qs_mat.ravel("F"), a_mat.ravel("F"), q_star, r])

    def gains_of(self, w: np.ndarray) -> np.ndarray:
        z = np.asarray(w[: self.n * 2 * self.n]).reshape((self.n, 2 * self.n), order="F")
        return z * self.scale

    def objective(self, w: np.ndarray) -> float:
        """The paper's cost (smooth saturation, the chain's states) of a decision vector."""
        return float(self.problem(False)[0].objective(w[: self.problem(False)[1][0].size], self.params()))

    def solve_from(self, gains: np.ndarray, stable: bool) -> dict[str, Any]:
        """One IPOPT solve from the closed loop of ``gains``: the gains found and the solver's record."""
        t0, c0 = time.perf_counter(), time.process_time()
        structure, (lbx, ubx, lbg, ubg) = self.problem(stable)
        w0 = self.start_vector(gains, stable)
        j0 = self.objective(w0)
        p = self.params(1.0 / max(j0, 1e-9))
        sol = structure.solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = structure.solver.stats()
        w = np.array(sol["x"]).ravel()
        g = np.array(sol["g"]).ravel()
        viol = max(float(np.max(np.maximum(lbg - g, 0), initial=0)), float(np.max(np.maximum(g - ubg, 0), initial=0)))
        gains_found = self.gains_of(w)
        return {
            "gains": gains_found,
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

    def solve(self, gains: np.ndarray) -> dict[str, Any]:
        """IPOPT from ``gains``: first without the stability constraint; when the solution's radius exceeds
        ``nlp_radius``, again with it from that solution (IPOPT's steps from a start far inside the stable set
        overshoot the Lyapunov constraint's steep edge; from the unconstrained optimum they reach it)."""
        first = self.solve_from(gains, stable=False)
        if self.exact.stability and first["chain_radius"] > self.exact.nlp_radius:
            second = self.solve_from(first["gains"], stable=True)
            second["phases"] = [{k: v for k, v in first.items() if k != "gains"}]
            for k in ("iterations", "solve_s", "cpu_s"):
                second[k] = round(second[k] + first[k], 3)
            second["nlp_cost_start"] = first["nlp_cost_start"]
            return second
        return first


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


@dataclass
class ExactResult(OptimizeResult):
    """An entry made by ``optimize_exact``: ``OptimizeResult``'s record, whether the gains are an NLP solution
    (``optimized``) and every start's run."""

    optimized: bool = True
    starts: dict[str, dict[str, Any]] = field(default_factory=dict)

    def record(self) -> dict:
        return {**super().record(), "optimizer": "exact", "optimized": self.optimized, "starts": self.starts}


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, np.ndarray):
            out[k] = np.round(v, 8).tolist()
        elif isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        elif isinstance(v, list):
            out[k] = [_jsonable(x) if isinstance(x, dict) else x for x in v]
        else:
            out[k] = v
    return out


def optimize_exact(
    bm: BalanceModel,
    push: Push,
    start_gains: np.ndarray | None = None,
    config: OptimizeConfig | None = None,
    exact: ExactConfig = ExactConfig(),
    extra_penalty: Any = None,
    extra_starts: dict[str, np.ndarray] | None = None,
) -> ExactResult:
    """Optimize K for ``push`` over its five cases by IPOPT on the exact closed-loop NLP (module docstring), from
    every start of ``exact.starts`` that exists (``previous``: ``start_gains``) and ``extra_starts``; each solution
    verified in MuJoCo. ``extra_penalty`` enters the verification and the cost, not the NLP."""
    t_start = time.perf_counter()
    config = config or OptimizeConfig()
    n = bm.n_joints
    cases = push_cases(bm, push)
    k_lqr = solve_lqr(bm).gains
    starts: dict[str, np.ndarray] = {}
    notes: dict[str, dict[str, Any]] = {}
    if "lqr" in exact.starts:
        starts["lqr"] = k_lqr
    if "previous" in exact.starts and start_gains is not None:
        starts["previous"] = check_gains(np.asarray(start_gains, float), n)
    if "bound_fit" in exact.starts:
        fit = bound_fit(bm, push, cases.desired_state)
        if fit is not None:
            starts["bound_fit"] = fit.gains
            notes["bound_fit"] = {"fit": fit.record()}
    if config.stiff_joints:
        from mjbalance.synthesis.optimize import stiff_lqr_gains

        starts["lqr_stiff"] = stiff_lqr_gains(bm, config.stiff_joints)
    for name, k in (extra_starts or {}).items():
        starts[name] = check_gains(np.asarray(k, float), n)
    if not starts:
        raise MjBalanceError(f"no start for the exact optimizer (starts {list(exact.starts)})")
    radius_of = radius_function(bm, push, cases.desired_state) if config.max_radius > 0 else None
    nlp = ExactNlp(bm, push, config, exact, cases)
    solutions: dict[str, np.ndarray] = {}
    for name, k0 in starts.items():
        try:
            run = nlp.solve(k0)
        except RuntimeError as e:  # CasADi raises when a function evaluation fails outright
            notes.setdefault(name, {})["status"] = f"error: {str(e).splitlines()[0][:200]}"
            continue
        solutions[name] = run.pop("gains")
        notes.setdefault(name, {}).update(_jsonable(run))
    stack = np.stack([starts[s] for s in starts] + [solutions[s] for s in solutions])
    ev = evaluate_gains(bm, stack, cases, config.horizon_s, config.fall_penalty, config.nthread, extra_penalty,
                        radius_of=radius_of, max_radius=config.max_radius)  # fmt: skip
    cost_of = {("start", s): float(ev.cost[i]) for i, s in enumerate(starts)}
    cost_of.update({("solution", s): float(ev.cost[len(starts) + i]) for i, s in enumerate(solutions)})
    verdict: dict[tuple[str, str], tuple[bool, list[str], float | None]] = {}
    for kind_, pool in (("solution", solutions), ("start", starts)):
        for s, k in pool.items():
            verdict[kind_, s] = verify_gains(bm, k, cases, config, radius_of, extra_penalty)
            rec = notes.setdefault(s, {})
            rec[f"{kind_}_cost"] = cost_of[kind_, s]
            rec[f"{kind_}_balanced"] = verdict[kind_, s][0]
            if kind_ == "solution":
                rec["gains"] = np.round(k, 8).tolist()
                rec["fail_reasons"] = verdict[kind_, s][1]
                rec["closed_loop_radius"] = verdict[kind_, s][2]
    ok_solutions = [s for s in solutions if verdict["solution", s][0]]
    ok_starts = [s for s in starts if verdict["start", s][0]]
    if ok_solutions:
        pick = ("solution", min(ok_solutions, key=lambda s: cost_of["solution", s]))
    elif ok_starts:
        pick = ("start", min(ok_starts, key=lambda s: cost_of["start", s]))
    elif solutions:
        pick = ("solution", min(solutions, key=lambda s: cost_of["solution", s]))
    else:
        pick = ("start", min(starts, key=lambda s: cost_of["start", s]))
    kind_, name = pick
    gains = (solutions if kind_ == "solution" else starts)[name]
    balanced, reasons, radius = verdict[pick]
    lqr_key = ("start", "lqr") if "lqr" in starts else None
    return ExactResult(
        gains=gains,
        desired_state=cases.desired_state,
        cost=cost_of[pick],
        lqr_cost=cost_of[lqr_key] if lqr_key else float("nan"),
        start_cost=cost_of["start", name],
        started_from=name,
        iterations=int(notes.get(name, {}).get("iterations", 0)),
        evaluations=sum(int(r.get("iterations", 0)) for r in notes.values()),
        gain_sets_simulated=len(stack) + len(verdict),
        batches=1 + len(verdict),
        wall_time_s=time.perf_counter() - t_start,
        status=str(notes.get(name, {}).get("status", "start kept")) if kind_ == "solution" else "start kept",
        all_balanced=balanced,
        lqr_balanced=verdict[lqr_key][0] if lqr_key else False,
        fail_reasons=reasons,
        closed_loop_radius=radius,
        optimized=kind_ == "solution",
        starts=notes,
    )
