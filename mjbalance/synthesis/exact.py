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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mjbalance.core.lqr import radius_function, solve_lqr
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import check_gains
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis.exact_config import STARTS, ExactConfig, ShootingConfig
from mjbalance.synthesis.exact_nlp import ExactNlp, closed_loop_objective, solve_continued
from mjbalance.synthesis.fit import bound_fit
from mjbalance.synthesis.optimize import OptimizeConfig, OptimizeResult, evaluate_gains, push_cases, verify_gains
from mjbalance.synthesis.shooting import solve_continued_shooting


@dataclass
class ExactResult(OptimizeResult):
    """An entry made by ``optimize_exact``: ``OptimizeResult``'s record, whether the gains are an NLP solution
    (``optimized``) and every start's run."""

    optimized: bool = True
    starts: dict[str, dict[str, Any]] = field(default_factory=dict)
    optimizer: str = "exact"

    def record(self) -> dict:
        return {**super().record(), "optimizer": self.optimizer, "optimized": self.optimized, "starts": self.starts}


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
    exact: ExactConfig | None = None,
    extra_penalty: Any = None,
    extra_starts: dict[str, np.ndarray] | None = None,
    shooting: ShootingConfig | None = None,
) -> ExactResult:
    """Optimize K for ``push`` over its five cases with exact derivatives, from every start that exists
    (``previous``: ``start_gains``) and ``extra_starts``; each solution verified in MuJoCo. ``config.optimizer``
    picks the solver: ``exact``, IPOPT on the multiple-shooting NLP (module docstring, ``exact``'s settings), or
    ``shooting``, SLSQP on the single-shooting problem (``synthesis.shooting``, ``shooting``'s settings).
    ``extra_penalty`` enters the verification and the cost, not the NLP."""
    t_start = time.perf_counter()
    config = config or OptimizeConfig()
    exact = exact or ExactConfig()
    shooting = shooting or ShootingConfig()
    use_shooting = config.optimizer == "shooting"
    start_names = shooting.starts if use_shooting else exact.starts
    n = bm.n_joints
    cases = push_cases(bm, push)
    k_lqr = solve_lqr(bm).gains
    starts: dict[str, np.ndarray] = {}
    notes: dict[str, dict[str, Any]] = {}
    if "lqr" in start_names:
        starts["lqr"] = k_lqr
    if "previous" in start_names and start_gains is not None:
        starts["previous"] = check_gains(np.asarray(start_gains, float), n)
    if "bound_fit" in start_names:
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
        raise MjBalanceError(f"no start for the {config.optimizer} optimizer (starts {list(start_names)})")
    radius_of = radius_function(bm, push, cases.desired_state) if config.max_radius > 0 else None
    solutions: dict[str, np.ndarray] = {}
    for name, k0 in starts.items():
        try:
            if use_shooting:  # continuation in size is what the previous entry is for; the other starts solve once
                solves = 8 if name == "previous" else 1
                run = solve_continued_shooting(bm, push, k0, config, shooting, max_solves=solves)
            else:
                run = solve_continued(bm, push, k0, config, exact)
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
        optimizer="shooting" if use_shooting else "exact",
    )


__all__ = ["STARTS", "ExactConfig", "ExactNlp", "ExactResult", "ShootingConfig", "closed_loop_objective",
           "optimize_exact", "solve_continued"]  # fmt: skip
