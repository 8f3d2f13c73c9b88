"""The largest recoverable push as a sparse multiple-shooting NLP with exact derivatives (CasADi), solved by IPOPT.

Decision variables: the state x_k = (q, qd) at every control period k = 0..N (0.01 s apart), the torque of every
period (scaled by the limit), the velocity increment h qdd of every 2 ms substep, and the push size s (N.s for an
impulse, N for a constant push). Constraints: x_0 upright at rest; x_{k+1} = the chain's period step (five
substeps of semi-implicit Euler, exactly ``core.sim``'s physics and push: ``chain``); at every substep the equations
of motion M qdd + h = tau + push (inverse dynamics, in torque fractions); |tau| <= (1 - torque_reserve) tau_max;
every joint inside its range shrunk by ``range_reserve_rad`` at every substep; at the horizon zero velocity in a
posture whose static holding torques (under the push, for a constant one) are within the torque bound. With the
contact foot (the foot held still as the base) also the ground wrench's centre of pressure on the sole with
``cop_margin_m`` to spare and the ground force inside the friction cone of ``mu - friction_margin``, at every substep
and in the final posture. Objective: maximize s, with a tiny torque regularizer.

A solution is a recovery *found*: a lower estimate of what physics allows (exact only at the global optimum),
independent of any controller (the starts are the zero trajectory and the LQR's rollout, never a tuned
controller). ``certificate`` replays one in MuJoCo.

Formulation notes. Inverse dynamics keeps every expression small (no symbolic solve of M), so the exact Hessian
is cheap. The substep unknowns are velocity increments h qdd (rad/s, the scale of the velocities), not the
accelerations (hundreds of rad/s^2, entering the states through h and h^2): with the accelerations IPOPT's
adaptive barrier often collapsed far from the optimum and crawled for hundreds of iterations. The push moment's
posture (the simulator's positions at the start of the last substep before the period) is q_k - h qd_k, a linear
function of the node state, so it needs no variables. The push size is copied per period and chained by equalities
so the KKT matrix stays banded (one size variable in every period made MUMPS fill in). One solver is built per
model, site, horizon and margins (kind and direction enter as the parameter p, reserves as bounds).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from mjbalance import constants as C
from mjbalance.analysis.bounds.chain import PlanarChain, build_chain
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import push_schedule
from mjbalance.errors import MjBalanceError

KINDS: tuple[str, ...] = ("impulse", "constant")
UNITS: dict[str, str] = {"impulse": "N.s", "constant": "N"}
STARTS: tuple[str, ...] = ("zero", "lqr")
SYM = ca.SX
_SOLVERS: dict[tuple, tuple[ca.Function, dict[str, int]]] = {}
SOLVER_OPTIONS: tuple[tuple[str, Any], ...] = (
    ("linear_solver", "mumps"),
    ("hessian_approximation", "exact"),
    ("mu_strategy", "adaptive"),
    ("mumps_mem_percent", 20),
)
"""IPOPT's options for the bound NLP: exact Hessian, MUMPS, the adaptive barrier update, and MUMPS's work space
20 % above its estimate (IPOPT's default of 1000 % made every factorization's allocation cost a tenth of the
solve in system time; MUMPS asks for more when it needs it)."""


@dataclass(frozen=True)
class BoundNlpConfig:
    """What the NLP asks and how IPOPT solves it.

    Attributes:
        horizon_s: time the robot has to come to rest (s).
        torque_reserve: fraction of every torque limit left unused (0: full limits).
        range_reserve_rad: margin kept inside every joint range (rad), capped per joint at half the distance from
            upright to the bound.
        torque_weight: regularizer weight on the sum over periods of (tau / tau_max)^2 (push units per unit).
        cop_margin_m: contact foot: how far inside the sole the centre of pressure must stay (m).
        friction_margin: contact foot: the friction cone used is mu - friction_margin.
        starts: initial guesses, each solved: ``zero`` (upright, no torque, no push) and/or ``lqr`` (the LQR's
            rollout under a push it survives).
        max_iter, tol: IPOPT's iteration limit and tolerance.
        feasibility_tol: largest constraint violation a solution may keep (scaled units: rad, rad/s, torque
            fractions).
        ipopt_options: IPOPT's options as (name, value) pairs (``SOLVER_OPTIONS`` by default; IPOPT's own
            defaults for any option not named).
    """

    horizon_s: float = 3.0
    torque_reserve: float = 0.0
    range_reserve_rad: float = 0.0
    torque_weight: float = 1e-6
    cop_margin_m: float = 0.005
    friction_margin: float = 0.05
    starts: tuple[str, ...] = ("zero", "lqr")
    max_iter: int = 3000
    tol: float = 1e-8
    feasibility_tol: float = 1e-6
    ipopt_options: tuple[tuple[str, Any], ...] = SOLVER_OPTIONS

    def __post_init__(self) -> None:
        if not (math.isfinite(self.horizon_s) and self.horizon_s > 0):
            raise MjBalanceError(f"horizon must be a finite number of seconds > 0, got {self.horizon_s!r}")
        if round(self.horizon_s / C.CONTROL_PERIOD_S) < 20:
            raise MjBalanceError(f"horizon must be at least 0.2 s (20 control periods), got {self.horizon_s!r}")
        if not 0 <= self.torque_reserve < 1:
            raise MjBalanceError(f"torque reserve must be a fraction in [0, 1), got {self.torque_reserve!r}")
        for name in ("range_reserve_rad", "torque_weight", "cop_margin_m", "friction_margin"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise MjBalanceError(f"{name} must be a finite number >= 0, got {value!r}")
        bad = [s for s in self.starts if s not in STARTS]
        if bad or not self.starts:
            raise MjBalanceError(f"unknown NLP start(s) {bad or self.starts!r}; valid: {', '.join(STARTS)}")

    @property
    def n_periods(self) -> int:
        return round(self.horizon_s / C.CONTROL_PERIOD_S)


@dataclass(frozen=True)
class BoundNlpResult:
    """One solved bound NLP.

    Attributes:
        size: the largest push found recoverable (N.s or N), the best over the starts.
        success: IPOPT converged and the constraints hold within ``feasibility_tol``.
        status: IPOPT's return status; start: the start that gave the result.
        iterations, solve_s: IPOPT iterations and wall time of that solve (s); total_s over all starts.
        times_s (N+1,), states (N+1, 2n), torques (N, n), push_force_n (N,): the trajectory (per control period).
        violation: largest constraint violation of the solution.
    """

    model: str
    foot: str
    kind: str
    site: str
    direction: int
    size: float
    unit: str
    success: bool
    status: str
    start: str
    iterations: int
    solve_s: float
    total_s: float
    violation: float
    times_s: np.ndarray
    states: np.ndarray
    torques: np.ndarray
    push_force_n: np.ndarray
    config: BoundNlpConfig
    per_start: dict[str, dict[str, Any]] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """JSON-ready numbers (no trajectory)."""
        keys = ("model", "foot", "kind", "site", "direction", "size", "unit", "success", "status", "start",
                "iterations", "solve_s", "total_s", "violation")  # fmt: skip
        out = {k: getattr(self, k) for k in keys}
        out["config"] = asdict(self.config)
        out["per_start"] = self.per_start
        return out


class BoundNlp:
    """The NLP of one model, push kind, site and direction (built once, solved from several starts)."""

    def __init__(self, bm: BalanceModel, kind: str, site: str = "head", direction: int = 1,
                 config: BoundNlpConfig = BoundNlpConfig()) -> None:  # fmt: skip
        if kind not in KINDS:
            raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
        if direction not in (1, -1):
            raise MjBalanceError(f"push direction must be +1 or -1, got {direction!r}")
        if bm.foot_variant not in ("pinned", "contact"):
            raise MjBalanceError(f"the bound NLP needs the pinned or contact foot, got {bm.foot_variant!r}")
        self.bm, self.kind, self.site, self.direction, self.config = bm, kind, site, direction, config
        self.chain: PlanarChain = build_chain(bm)
        self.chain.site_link(site)  # raises for an unknown site or one off the chain
        self.contact = bm.foot_variant == "contact"
        n, N = self.chain.n, config.n_periods
        self.n, self.N = n, N
        # the force per unit push size in every period, exactly as the simulator schedules it
        unit, _, _ = push_schedule(bm, [Push(kind, 1.0, direction, site)], N)
        self.unit_force = unit[0]
        self._build()

    # --- construction ---------------------------------------------------------------------------------------------
    def _build(self) -> None:
        """The solver (cached per model, site, horizon and margins: kind, direction and reserves only change the
        parameter and the bounds) and this problem's bounds."""
        ch, cfg, n, N = self.chain, self.config, self.n, self.N
        key = (id(self.bm.model), self.bm.fingerprint, self.site, N, cfg.cop_margin_m, cfg.friction_margin,
               cfg.torque_weight, cfg.max_iter, cfg.tol, cfg.ipopt_options)  # fmt: skip
        if key not in _SOLVERS:
            if len(_SOLVERS) > 8:
                _SOLVERS.clear()
            _SOLVERS[key] = self._structure()
        self.solver, self._g_sizes = _SOLVERS[key]
        self._period = ch.period_function(self.site)
        # the reserve, capped per joint at half the distance from upright to the bound (the knee of three_link and
        # four_link stands 0.01 rad from its range at upright; the start must stay inside)
        r_lo = np.minimum(cfg.range_reserve_rad, -0.5 * ch.joint_range_rad[:, 0])
        r_hi = np.minimum(cfg.range_reserve_rad, 0.5 * ch.joint_range_rad[:, 1])
        lo, hi = ch.joint_range_rad[:, 0] + r_lo, ch.joint_range_rad[:, 1] - r_hi
        tmax = 1.0 - cfg.torque_reserve
        sizes = self._g_sizes
        n_inner = sizes["ranges"] // n
        bounds: dict[str, tuple[float | np.ndarray, float | np.ndarray]] = {
            "dynamics": (0.0, 0.0),
            "eom": (0.0, 0.0),
            "ranges": (np.tile(lo, n_inner), np.tile(hi, n_inner)),
            "hold": (-tmax, tmax),
            "foot": (0.0, np.inf),
            "size": (0.0, 0.0),
        }
        self.lbg = np.concatenate([np.broadcast_to(bounds[g][0], (m,)) for g, m in sizes.items()])
        self.ubg = np.concatenate([np.broadcast_to(bounds[g][1], (m,)) for g, m in sizes.items()])
        inf = np.inf
        xlb = np.tile(np.concatenate([lo, np.full(n, -inf)]), (N + 1, 1)).T
        xub = np.tile(np.concatenate([hi, np.full(n, inf)]), (N + 1, 1)).T
        xlb[:, 0] = xub[:, 0] = 0.0  # upright at rest
        xlb[n:, N] = xub[n:, N] = 0.0  # at rest at the horizon
        nv = n * ch.substeps * N
        self.lbx = np.concatenate([np.zeros(N), xlb.ravel("F"), np.full(n * N, -tmax), np.full(nv, -inf)])
        self.ubx = np.concatenate([np.full(N, inf), xub.ravel("F"), np.full(n * N, tmax), np.full(nv, inf)])

    def _structure(self) -> tuple[ca.Function, dict[str, int]]:
        """The NLP's expressions and its IPOPT solver; the push profile per unit size is the parameter p (N,)."""
        ch, cfg, n, N = self.chain, self.config, self.n, self.N
        tau_max, h, k_sub = ch.torque_limit_nm, ch.timestep_s, ch.substeps
        S = SYM.sym("s", N)  # the push size, one copy per period chained by equalities: keeps the KKT banded
        X = SYM.sym("X", 2 * n, N + 1)
        U = SYM.sym("U", n, N)  # torque / tau_max
        # each substep's velocity increment h qdd (rad/s, the scale of the velocities; the accelerations themselves,
        # hundreds of rad/s^2 entering the states as h qdd and h^2 qdd, made IPOPT crawl: 681 iterations on
        # three_link against 71)
        V = SYM.sym("V", n, k_sub * N)
        P = SYM.sym("p", N)  # the push force per unit size in every period (N per N.s or N)
        w = ca.vertcat(S, ca.vec(X), ca.vec(U), ca.vec(V))
        force = (S * P).T
        tau = ca.DM(np.diag(tau_max)) @ U
        # the posture the push moment of period k uses: q at the start of the last substep before it, which is
        # q_k - h qd_k under semi-implicit Euler (and q_0 for the first period, which starts at rest)
        q_stale = X[:n, :N] - h * X[n:, :N]
        period = ch.period_residual_function(self.site, wrench=self.contact)
        outs = period.map(N)(X[:, :N], tau, V / h, force, q_stale)
        x_next, q_sub = outs[0], outs[1]
        groups: dict[str, ca.SX] = {
            "dynamics": X[:, 1:] - x_next,  # multiple shooting
            "eom": ca.DM(np.diag(1 / tau_max)) @ outs[3],  # equations of motion at every substep (torque fractions)
            "ranges": q_sub[:, [j for j in range(k_sub * N) if j % k_sub != k_sub - 1]],  # ranges between nodes
        }
        q_end = X[:n, N]
        f_end = force[N - 1]  # zero for an impulse, the push for a constant one
        groups["hold"] = ch.hold_torques(q_end, self.site, f_end) / tau_max
        if self.contact:
            static = ch.ground_wrench(q_end, np.zeros(n), np.zeros(n), self.site, f_end, q_end)
            groups["foot"] = ca.horzcat(self._foot_rows(outs[4]), self._foot_rows(static))
        groups["size"] = S[1:] - S[:-1]
        g = {k: ca.vec(e) for k, e in groups.items()}
        objective = -S[0] + cfg.torque_weight * ca.sumsqr(U)
        nlp = {"x": w, "p": P, "f": objective, "g": ca.vertcat(*g.values())}
        opts = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": cfg.max_iter,
            "ipopt.tol": cfg.tol,
            **{"ipopt." + k: v for k, v in cfg.ipopt_options},
        }
        return ca.nlpsol("bound", "ipopt", nlp, opts), {k: e.shape[0] for k, e in g.items()}

    def _foot_rows(self, wrench: ca.SX) -> ca.SX:
        """CoP on the sole and force in the friction cone as rows >= 0, scaled by the body weight (3, m) -> (4, m)."""
        bm, cfg = self.bm, self.config
        weight = bm.total_mass_kg * self.chain.gravity_m_s2
        fx, fz, my = wrench[0, :], wrench[1, :], wrench[2, :]
        h_a = float(bm.ankle_pos[2])
        moment = my + h_a * fx  # the CoP (ahead of the ankle) is -moment / fz
        toe, heel = bm.foot.toe_m - cfg.cop_margin_m, bm.foot.heel_m - cfg.cop_margin_m
        mu = bm.foot.friction - cfg.friction_margin
        if toe <= 0 or heel <= 0 or mu <= 0:
            raise MjBalanceError("the CoP or friction margin leaves no support: reduce cop_margin_m/friction_margin")
        return ca.vertcat(-moment + heel * fz, toe * fz + moment, mu * fz - fx, mu * fz + fx) / weight

    def pack(self, size: float, states: np.ndarray, torques: np.ndarray) -> np.ndarray:
        """The NLP's variable vector of a trajectory: a start for ``solve_from``.

        Args:
            size: the push size (N.s or N).
            states: (N+1, 2n) the state at every control period (rad, rad/s).
            torques: (N, n) the torque of every period (N m).
        """
        n, N, k_sub = self.n, self.N, self.chain.substeps
        if states.shape != (N + 1, 2 * n) or torques.shape != (N, n):
            raise MjBalanceError(f"a start needs states ({N + 1}, {2 * n}) and torques ({N}, {n}), got "
                                 f"{states.shape} and {torques.shape}")  # fmt: skip
        dv = np.zeros((n, k_sub * N))
        h = self.chain.timestep_s
        for k in range(N):  # the velocity increments the trajectory implies
            q_stale = states[k, :n] - h * states[k, n:]
            qdd = self._period(states[k], torques[k], size * self.unit_force[k], q_stale)[3]
            dv[:, k * k_sub : (k + 1) * k_sub] = h * np.array(qdd)
        u = torques / self.chain.torque_limit_nm
        return np.concatenate([np.full(N, size), states.T.ravel("F"), u.T.ravel("F"), dv.ravel("F")])

    def constraint_groups(self, w: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The constraint values at ``w`` by group (``dynamics``, ``eom``, ``ranges``, ``hold``, [``foot``,]
        ``size``), each with its lower and upper bound: {group: (values, lower, upper)}."""
        g = np.array(self.solver.get_function("nlp_g")(w, self.unit_force)).ravel()
        out, i = {}, 0
        for name, m in self._g_sizes.items():
            out[name] = (g[i : i + m], self.lbg[i : i + m], self.ubg[i : i + m])
            i += m
        return out

    def _unpack(self, w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        n, N = self.n, self.N
        s = float(w[0])
        i = N
        X = w[i : i + 2 * n * (N + 1)].reshape((2 * n, N + 1), order="F")
        i += 2 * n * (N + 1)
        U = w[i : i + n * N].reshape((n, N), order="F")
        return s, X.T.copy(), (U.T * self.chain.torque_limit_nm).copy()

    # --- starts --------------------------------------------------------------------------------------------------
    def rollout(self, gains: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
        """States (N+1, 2n) and torques (N, n) of tau = clip(-K x) on the chain under a push of ``size``."""
        x = np.zeros(2 * self.n)
        q_stale = np.zeros(self.n)
        lim = self.chain.torque_limit_nm * (1 - self.config.torque_reserve)
        xs, us = [x], []
        for k in range(self.N):
            u = np.clip(-gains @ x, -lim, lim)
            xn, _, st, _ = self._period(x, u, size * self.unit_force[k], q_stale)
            x, q_stale = np.array(xn).ravel(), np.array(st).ravel()
            xs.append(x)
            us.append(u)
        return np.array(xs), np.array(us)

    def lqr_start(self) -> np.ndarray:
        """The LQR's rollout under the largest push (of a doubling series) it keeps inside the joint ranges."""
        gains = solve_lqr(load_model(self.bm.name, foot="pinned")).gains
        lo, hi = self.chain.joint_range_rad.T
        best = (0.0, *self.rollout(gains, 0.0))
        size = 1.0
        while size < 1e4:
            xs, us = self.rollout(gains, size)
            q = xs[:, : self.n]
            if not (np.all(np.isfinite(xs)) and np.all(q >= lo) and np.all(q <= hi)):
                break
            best = (size, xs, us)
            size *= 1.5
        return self.pack(*best)

    def zero_start(self) -> np.ndarray:
        return np.zeros(self.lbx.shape)

    # --- solve ---------------------------------------------------------------------------------------------------
    def solve_from(self, w0: np.ndarray) -> dict[str, Any]:
        """One IPOPT solve from ``w0``: the size, trajectory and stats."""
        t0, c0 = time.perf_counter(), time.process_time()
        sol = self.solver(x0=w0, p=self.unit_force, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        stats = self.solver.stats()
        w = np.array(sol["x"]).ravel()
        gval = np.array(sol["g"]).ravel()
        viol = max(
            float(np.max(np.maximum(self.lbg - gval, 0), initial=0)),
            float(np.max(np.maximum(gval - self.ubg, 0), initial=0)),
            float(np.max(np.maximum(self.lbx - w, 0), initial=0)),
            float(np.max(np.maximum(w - self.ubx, 0), initial=0)),
        )
        size, states, torques = self._unpack(w)
        return {
            "size": size,
            "states": states,
            "torques": torques,
            "status": str(stats["return_status"]),
            "converged": bool(stats["success"]),
            "iterations": int(stats["iter_count"]),
            "solve_s": seconds,
            "cpu_s": cpu,
            "violation": viol,
            "w": w,
        }

    def solve(self) -> BoundNlpResult:
        """Solve from every configured start; the result is the largest feasible size."""
        runs: dict[str, dict[str, Any]] = {}
        for start in self.config.starts:
            w0 = self.zero_start() if start == "zero" else self.lqr_start()
            runs[start] = self.solve_from(w0)
        tol = self.config.feasibility_tol
        ok = {k: r for k, r in runs.items() if r["violation"] <= tol}
        pool = ok or runs
        best_key = max(pool, key=lambda k: pool[k]["size"])
        best = runs[best_key]
        return BoundNlpResult(
            model=self.bm.name,
            foot=self.bm.foot_variant,
            kind=self.kind,
            site=self.site,
            direction=self.direction,
            size=best["size"],
            unit=UNITS[self.kind],
            success=bool(best["converged"] and best["violation"] <= tol),
            status=best["status"],
            start=best_key,
            iterations=best["iterations"],
            solve_s=best["solve_s"],
            total_s=sum(r["solve_s"] for r in runs.values()),
            violation=best["violation"],
            times_s=np.arange(self.N + 1) * C.CONTROL_PERIOD_S,
            states=best["states"],
            torques=best["torques"],
            push_force_n=best["size"] * self.unit_force,
            config=self.config,
            per_start={
                k: {kk: r[kk] for kk in ("size", "status", "iterations", "solve_s", "cpu_s", "violation")}
                for k, r in runs.items()
            },  # fmt: skip
        )


def solve_bound(bm: BalanceModel, kind: str, site: str = "head", direction: int = 1,
                config: BoundNlpConfig = BoundNlpConfig()) -> BoundNlpResult:  # fmt: skip
    """The largest push of ``kind`` at ``site`` toward ``direction`` (+1: +x) that the NLP finds recoverable."""
    return BoundNlp(bm, kind, site, direction, config).solve()


def bench_bound_solve(model_name: str, kind: str = "impulse", foot: str = "pinned") -> dict[str, Any]:
    """Time one solve (zero start, full limits, head push toward +x; IPOPT and MUMPS run on one core unless the
    BLAS is told otherwise, so set ``OMP_NUM_THREADS=1``): seconds (wall, solve only), cpu_seconds (this process's
    CPU time of the solve, the honest figure on a shared machine), build_s and build_cpu_s (expressions,
    derivatives and IPOPT set-up), iterations, size, status."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0, c0 = time.perf_counter(), time.process_time()
    nlp = BoundNlp(load_model(model_name, foot=foot), kind, "head", 1, replace(BoundNlpConfig(), starts=("zero",)))
    build, build_cpu = time.perf_counter() - t0, time.process_time() - c0
    run = nlp.solve_from(nlp.zero_start())
    keys = ("iterations", "size", "status")
    return {"seconds": run["solve_s"], "cpu_seconds": run["cpu_s"], "build_s": build, "build_cpu_s": build_cpu,
            **{k: run[k] for k in keys}}  # fmt: skip
