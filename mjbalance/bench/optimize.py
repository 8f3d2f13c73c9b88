"""``mjbalance bench --optimize``: what one push-table entry costs, and what the batched gradient saves.

For each model, one entry (an impulse at the head of ``BENCH_IMPULSE`` N.s on the contact foot, five cases, the
optimizer's defaults) is optimized from LQR; the wall time and the number of objective evaluations are reported.
Then one finite-difference gradient is timed twice on the same gains: as ONE batched ``simulate`` call of all
(1 + n_par) gain sets x 5 cases (what the optimizer does), and as (1 + n_par) x 5 separate single-case simulations
(finite differences one simulation at a time). Their ratio is the speed-up; the entry's time without batching is
estimated as the gradient share of its time multiplied by it.

``exact_vs_slsqp``: one four_link entry (the same impulse, pinned foot) made by the three optimizers in the same run,
from LQR alone: wall and CPU seconds of each (the exact one's NLP build apart, since a chain builds it once; the
shooting one's build, about a second, included), MuJoCo's cost and the verdict of each.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from mjbalance import constants as C
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.synthesis.optimize import OptimizeConfig, OptimizeResult, evaluate_gains, optimize_gains, push_cases

BENCH_IMPULSE = 8.0
"""N.s at the head: below every model's LQR max on the contact foot, so the entry is a typical balanced one."""


def _gradient_sets(bm, cfg: OptimizeConfig) -> np.ndarray:
    k = solve_lqr(bm).gains
    n_par = k.size
    ks = np.repeat(k[None], n_par + 1, axis=0)
    flat = ks.reshape(n_par + 1, -1)
    flat[1:] += cfg.fd_step * np.abs(k).max() * np.eye(n_par)
    return ks


def _entry(r: OptimizeResult, seconds: float, cpu: float) -> dict:
    return {"seconds": round(seconds, 2), "cpu_seconds": round(cpu, 2), "cost": r.cost, "lqr_cost": r.lqr_cost,
            "all_balanced": r.all_balanced, "iterations": r.iterations, "status": r.status}  # fmt: skip


def bench_exact_vs_slsqp(model: str = "four_link", foot: str = "pinned", nthread: int = 2,
                         horizon_s: float | None = None) -> dict:  # fmt: skip
    """One entry of ``model`` by the SLSQP optimizer, the exact one and the shooting one (LQR start), in one run."""
    from mjbalance.synthesis.exact import ExactConfig, ExactNlp, ShootingConfig, optimize_exact

    bm = load_model(model, foot=foot)
    push = Push("impulse", BENCH_IMPULSE, 1, "head")
    cfg = OptimizeConfig(nthread=nthread, horizon_s=horizon_s or OptimizeConfig().horizon_s)
    t, c = time.perf_counter(), time.process_time()
    old = optimize_gains(bm, push, config=cfg)
    slsqp = _entry(old, time.perf_counter() - t, time.process_time() - c)
    exact = ExactConfig(starts=("lqr",))
    xcfg = replace(cfg, optimizer="exact")
    t, c = time.perf_counter(), time.process_time()
    ExactNlp(bm, push, xcfg, exact).problem(False)
    build_s, build_cpu = time.perf_counter() - t, time.process_time() - c
    t, c = time.perf_counter(), time.process_time()
    new = optimize_exact(bm, push, config=xcfg, exact=exact)
    row = _entry(new, time.perf_counter() - t, time.process_time() - c)
    row.update(build_s=round(build_s, 2), build_cpu_s=round(build_cpu, 2), optimized=new.optimized)
    t, c = time.perf_counter(), time.process_time()
    shot = optimize_exact(bm, push, config=replace(cfg, optimizer="shooting"), shooting=ShootingConfig(starts=("lqr",)))
    shooting = _entry(shot, time.perf_counter() - t, time.process_time() - c)
    shooting["optimized"] = shot.optimized
    return {"model": model, "foot": foot, "push": push.text(), "horizon_s": cfg.horizon_s, "slsqp": slsqp,
            "exact": row, "shooting": shooting,
            "exact_to_slsqp_seconds": round(row["seconds"] / max(slsqp["seconds"], 1e-9), 3),
            "shooting_to_slsqp_seconds": round(shooting["seconds"] / max(slsqp["seconds"], 1e-9), 3)}  # fmt: skip


def bench_optimize(foot: str = "contact", nthread: int = 2, models: tuple[str, ...] = C.MODEL_NAMES,
                   exact_model: str | None = "four_link") -> dict:  # fmt: skip
    """Per model: entry wall time, evaluations, and the batched gradient's speed-up over one simulation at a time;
    with ``exact_model``, that model's entry by both optimizers (``bench_exact_vs_slsqp``)."""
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
    doc = {"optimize": rows, "horizon_s": OptimizeConfig().horizon_s, "maxiter": OptimizeConfig().maxiter}
    if exact_model is not None:
        doc["exact_vs_slsqp"] = bench_exact_vs_slsqp(exact_model, nthread=nthread)
    return doc
