"""How large a push the paper's controller family holds, found with exact gradients, against the bound.

For one row (model, foot, kind, site, direction) and each start gain set (``lqr``: the paper's; ``previous``: the
shipped table's largest balanced entry, what finite differences and their patch steps reached; ``bound_fit``: the
gains fitted to the bound's certified recovery, ``synthesis.fit``):

- **Impulse.** The largest size s at which the start's closed loop meets the NLP's constraints on the chain
  (bisection on rollouts), then one NLP (``synthesis.exact_nlp``) with s a variable: the largest impulse whose five
  cases s/5 ... s one K keeps inside the ranges and brings to rest, the radius within bounds.
- **Constant.** The desired state and the cases move with the size, so the size cannot be one variable: the fixed-size
  NLP is continued from the start's feasible size toward the bound (``exact_nlp.solve_continued``), and the reach is
  the largest size it converged at.
- **Verification.** The K found is checked by ``optimize.verify_gains`` (MuJoCo, hard clip, at rest within 6 s,
  radius <= 0.999) at that size and, where it fails there, at fractions of it (``verify_fractions``): the verified
  reach.
- **Why it stops.** The bound's certified recovery fitted by one K (``fit_trajectory_gains``): the residual of its
  torques on its own state error, and its torque history beside the fit's over the first periods.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from mjbalance import constants as C
from mjbalance.core.equilibrium import NoEquilibriumError, desired_state
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis.exact import ExactConfig, ExactNlp, solve_continued
from mjbalance.synthesis.fit import bound_trajectory, fit_trajectory_gains
from mjbalance.synthesis.optimize import OptimizeConfig, push_cases, verify_gains

REACH_STARTS: tuple[str, ...] = ("lqr", "previous", "bound_fit")


@dataclass(frozen=True)
class ReachConfig:
    """Settings of ``family_reach``.

    Attributes:
        starts: the start gain sets (``REACH_STARTS``); one that does not exist for the row is skipped.
        horizon_s: the NLP's horizon (the optimizer's 3 s).
        max_solves: constant pushes: the most NLP solves of the continuation toward the bound.
        verify_fractions: the fractions of the NLP's size at which its K is verified in MuJoCo, in this order.
        history_periods: periods of the bound's torque history reported beside the fit's.
    """

    starts: tuple[str, ...] = REACH_STARTS
    horizon_s: float = 3.0
    max_solves: int = 8
    verify_fractions: tuple[float, ...] = (1.0, 0.995, 0.99, 0.98, 0.97, 0.95, 0.9)
    history_periods: int = 40

    def __post_init__(self) -> None:
        bad = [s for s in self.starts if s not in REACH_STARTS]
        if bad or not self.starts or isinstance(self.starts, str):
            raise MjBalanceError(f"unknown start(s) {bad or self.starts!r}; valid: {', '.join(REACH_STARTS)}")
        if not (math.isfinite(self.horizon_s) and self.horizon_s > 0) or self.max_solves < 1:
            raise MjBalanceError("horizon must be > 0 s and max_solves >= 1")
        if not self.verify_fractions or any(not 0 < f <= 1 for f in self.verify_fractions):
            raise MjBalanceError(f"verify fractions must be in (0, 1], got {self.verify_fractions!r}")


def _shipped_frontier(bm: BalanceModel, kind: str, site: str, direction: int) -> dict[str, Any] | None:
    from mjbalance.control.table import foot_key, load_table

    entries = load_table(bm.name).balanced_entries(foot_key(bm), kind, site, direction)
    return entries[-1] if entries else None


def _feasible_size(bm: BalanceModel, kind: str, site: str, direction: int, gains: np.ndarray, top: float,
                   config: OptimizeConfig) -> float:  # fmt: skip
    """The largest size up to ``top`` (bisection to 1 % of ``top``) at which ``gains``' closed loop meets the NLP's
    constraints; 0 where it meets them at none above 1 % of ``top``."""
    lo, hi = 0.0, top
    while hi - lo > 0.01 * top:
        mid = 0.5 * (lo + hi)
        try:
            ok = ExactNlp(bm, Push(kind, mid, direction, site), config).start_violation(gains) == 0
        except NoEquilibriumError:
            ok = False
        lo, hi = (mid, hi) if ok else (lo, mid)
    return lo


def _verified(bm: BalanceModel, kind: str, site: str, direction: int, gains: np.ndarray, size: float,
              fractions: tuple[float, ...]) -> dict[str, Any]:  # fmt: skip
    """The first fraction of ``size`` at which ``gains`` pass ``verify_gains``, and the reasons where they did not."""
    tried = []
    for f in fractions:
        try:
            cases = push_cases(bm, Push(kind, f * size, direction, site))
        except NoEquilibriumError:
            continue
        ok, reasons, radius = verify_gains(bm, gains, cases, OptimizeConfig())
        tried.append({"fraction": f, "size": f * size, "balanced": ok, "fail_reasons": reasons, "radius": radius})
        if ok:
            return {"verified_size": f * size, "tried": tried}
    return {"verified_size": None, "tried": tried}


def fit_history(bm: BalanceModel, kind: str, site: str, direction: int, periods: int) -> dict[str, Any] | None:
    """The bound's certified recovery fitted by one K (``fit_trajectory_gains``, the desired state of its size):
    residuals and the first ``periods`` torques of both."""
    cert = bound_trajectory(bm, kind, site, direction)
    if cert is None:
        return None
    xd = desired_state(bm, Push(kind, cert.certified, direction, site))
    fit = fit_trajectory_gains(cert.states, cert.torques, xd, bm.torque_limit_nm)
    e = cert.states[: len(cert.torques)] - xd
    fitted = np.clip(-e @ fit.gains.T, -bm.torque_limit_nm, bm.torque_limit_nm)
    return {
        "certified": cert.certified,
        "bound": cert.bound,
        **fit.record(),
        "gains": np.round(fit.gains, 4).tolist(),
        "time_s": np.round(cert.times_s[:periods], 3).tolist(),
        "torques_nm": np.round(cert.torques[:periods], 2).tolist(),
        "fitted_torques_nm": np.round(fitted[:periods], 2).tolist(),
    }


def family_reach(bm: BalanceModel, kind: str, site: str = "head", direction: int = 1,
                 config: ReachConfig = ReachConfig()) -> dict[str, Any]:  # fmt: skip
    """The family's reach for one row from every start (module docstring), the bound and the shipped frontier."""
    from mjbalance.analysis.bounds.cache import viability_bound

    if kind not in PUSH_UNITS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(PUSH_UNITS)}")
    bound = viability_bound(bm, kind, site, direction)
    cfg = OptimizeConfig(horizon_s=config.horizon_s)
    exact = ExactConfig()
    shipped = _shipped_frontier(bm, kind, site, direction)
    history = fit_history(bm, kind, site, direction, config.history_periods)
    starts: dict[str, np.ndarray] = {}
    if "lqr" in config.starts:
        starts["lqr"] = solve_lqr(bm).gains
    if "previous" in config.starts and shipped is not None:
        starts["previous"] = np.asarray(shipped["gains"], float)
    if "bound_fit" in config.starts and history is not None:
        starts["bound_fit"] = np.asarray(history["gains"], float)
    rows: list[dict[str, Any]] = []
    for name, k0 in starts.items():
        t0, c0 = time.perf_counter(), time.process_time()
        s0 = _feasible_size(bm, kind, site, direction, k0, bound.bound, cfg)
        row: dict[str, Any] = {"start": name, "start_feasible_size": s0}
        if s0 <= 0:
            rows.append({**row, "status": "no size at which the start meets the constraints", "nlp_size": None,
                         "verified_size": None})  # fmt: skip
            continue
        if kind == "impulse":
            run = ExactNlp(bm, Push(kind, s0, direction, site), cfg, exact).solve(k0, maximize=True)
            size = run["size"]
        else:
            run = solve_continued(bm, Push(kind, bound.bound, direction, site), k0, cfg, exact, config.max_solves)
            size = bound.bound * run["reached"]
        gains = run["gains"]
        row.update(nlp_size=size, status=run["status"], converged=run["converged"], iterations=run["iterations"],
                   chain_radius=run["chain_radius"], continuation=run.get("continuation"),
                   gains=np.round(gains, 6).tolist())  # fmt: skip
        row.update(_verified(bm, kind, site, direction, gains, size, config.verify_fractions))
        row.update(wall_s=round(time.perf_counter() - t0, 1), cpu_s=round(time.process_time() - c0, 1))
        rows.append(row)
    verified = [float(r["verified_size"]) for r in rows if r.get("verified_size")]
    best = max(verified) if verified else None
    return {
        "model": bm.name, "foot": bm.foot_variant, "kind": kind, "site": site, "direction": direction,
        "unit": PUSH_UNITS[kind], "bound": bound.bound, "certified": bound.details.get("certified"),
        "shipped_frontier": None if shipped is None else shipped["size"],
        "best_verified": best, "best_of_bound": None if best is None else best / bound.bound,
        "starts": rows, "fit": history, "config": asdict(config), "exact": exact.describe(),
        "period_s": C.CONTROL_PERIOD_S,
    }  # fmt: skip
