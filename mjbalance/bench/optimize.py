"""``mjbalance bench --optimize``: what one push-table entry costs, and what the batched gradient saves.

For each model, one entry (an impulse at the head of ``BENCH_IMPULSE`` N.s on the contact foot, five cases, the
optimizer's defaults) is optimized from LQR; the wall time and the number of objective evaluations are reported.
Then one finite-difference gradient is timed twice on the same gains: as ONE batched ``simulate`` call of all
(1 + n_par) gain sets x 5 cases (what the optimizer does), and as (1 + n_par) x 5 separate single-case simulations
(finite differences one simulation at a time). Their ratio is the speed-up; the entry's time without batching is
estimated as the gradient share of its time multiplied by it.
"""

from __future__ import annotations

import time

import numpy as np

from mjbalance import constants as C
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.synthesis.optimize import OptimizeConfig, evaluate_gains, optimize_gains, push_cases

BENCH_IMPULSE = 8.0
"""N.s at the head: below every model's LQR max on the contact foot, so the entry is a typical balanced one."""


def _gradient_sets(bm, cfg: OptimizeConfig) -> np.ndarray:
    k = solve_lqr(bm).gains
    n_par = k.size
    ks = np.repeat(k[None], n_par + 1, axis=0)
    flat = ks.reshape(n_par + 1, -1)
    flat[1:] += cfg.fd_step * np.abs(k).max() * np.eye(n_par)
    return ks


def bench_optimize(foot: str = "contact", nthread: int = 2, models: tuple[str, ...] = C.MODEL_NAMES) -> dict:
    """Per model: entry wall time, evaluations, and the batched gradient's speed-up over one simulation at a time."""
    rows = []
    for name in models:
        bm = load_model(name, foot=foot)
        cfg = OptimizeConfig(nthread=nthread)
        push = Push("impulse", BENCH_IMPULSE, 1, "head")
        r = optimize_gains(bm, push, config=cfg)
        cases = push_cases(bm, push)
        ks = _gradient_sets(bm, cfg)
        t = time.perf_counter()
        evaluate_gains(bm, ks, cases, cfg.horizon_s, cfg.fall_penalty, nthread)
        t_batched = time.perf_counter() - t
        t = time.perf_counter()
        one = SimConfig(horizon_s=cfg.horizon_s, nthread=1, record=True)
        for k in ks:
            for c in range(len(cases.pushes)):
                ctrl = LinearFeedback(gains=k, desired_state=cases.desired_state)
                simulate(bm, ctrl, [cases.pushes[c]], q0=cases.q0[c], cost_reference=cases.desired_state, config=one)
        t_serial = time.perf_counter() - t
        speedup = t_serial / t_batched
        # the gradient batches dominate; line-search evaluations (5 cases each) are left as they are
        grad_batches = r.batches - 2 - max(0, r.evaluations - r.iterations - 1)
        est_serial = r.wall_time_s + max(grad_batches, 0) * (t_serial - t_batched)
        rows.append({
            "model": name, "foot": foot, "push": push.text(), "n_gains": int(ks[0].size), "cases": len(cases.pushes),
            "nthread": nthread, "wall_time_s": round(r.wall_time_s, 3), "evaluations": r.evaluations,
            "iterations": r.iterations, "gain_sets_simulated": r.gain_sets_simulated, "batches": r.batches,
            "cost": r.cost, "lqr_cost": r.lqr_cost, "all_balanced": r.all_balanced,
            "gradient_batched_s": round(t_batched, 4), "gradient_one_at_a_time_s": round(t_serial, 4),
            "gradient_speedup": round(speedup, 2), "entry_one_at_a_time_estimate_s": round(est_serial, 2),
        })  # fmt: skip
    return {"optimize": rows, "horizon_s": OptimizeConfig().horizon_s, "maxiter": OptimizeConfig().maxiter}
