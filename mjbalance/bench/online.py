"""``mjbalance bench --online``: what the online controller (EKF bank, table lookup, predicted choice) costs per
simulated second, against the table controller told the push (the oracle) on the same cases, in one run.

Both run the same batch: constant pushes of ``BENCH_FORCE_N`` at the head, alternately to +x and -x, on the pinned
foot, every case for the whole horizon (a failure does not shorten the work). The two are timed interleaved
(``bench._best_interleaved``), so their ratio holds on a shared, noisy machine.
"""

from __future__ import annotations

import numpy as np

from mjbalance.bench.simulation import _best_interleaved
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate

BENCH_FORCE_N = 20.0
"""N at the head: below every model's online and oracle constant max in both directions (``mjbalance compare``)."""


def bench_online(model: str = "two_link", n_cases: int = 8, horizon_s: float = 2.0, repeats: int = 2) -> dict:
    """Wall time of the online and the oracle controller on the same batch, per case and simulated second."""
    from mjbalance.control.online import OnlineConfig, OnlineController
    from mjbalance.control.table import load_table

    bm = load_model(model, foot="pinned")
    table = load_table(model)
    pushes = [Push("constant", BENCH_FORCE_N, 1 if i % 2 == 0 else -1, "head") for i in range(n_cases)]
    entries = [table.lookup(bm, p.kind, p.size, p.direction, site=p.location) for p in pushes]
    oracle = LinearFeedback(gains=np.stack([e.gains for e in entries]),
                            desired_state=np.stack([e.desired_state for e in entries]))  # fmt: skip
    config = SimConfig(horizon_s=horizon_s, nthread=1, record=False, stop_on_failure=False)
    held: dict[str, np.ndarray] = {}
    predictions: list[int] = []

    def run_online() -> None:
        ctl = OnlineController(bm, None, OnlineConfig(seed=0))
        held["online"] = simulate(bm, ctl, pushes, config=config).balanced
        predictions[:] = ctl.predictions

    def run_oracle() -> None:
        held["oracle"] = simulate(bm, oracle, pushes, config=config).balanced

    best = _best_interleaved({"online": run_online, "oracle": run_oracle}, repeats)
    per = n_cases * horizon_s
    return {
        "model": model,
        "cases": n_cases,
        "horizon_s": horizon_s,
        "push": f"constant {BENCH_FORCE_N:g} N at the head, +x and -x alternately",
        "online_wall_s": best["online"],
        "oracle_wall_s": best["oracle"],
        "online_s_per_case_second": best["online"] / per,
        "oracle_s_per_case_second": best["oracle"] / per,
        "online_to_oracle": best["online"] / best["oracle"],
        "predictions_per_case": float(np.mean(predictions)),
        "balanced": {k: int(v.sum()) for k, v in held.items()},
    }


def bench_control_step(
    model: str = "four_link", policies: tuple[str, ...] = ("rules", "score"), horizon_s: float = 1.5
) -> dict:
    """Wall time of each control step (estimator and policy, ms) of the online controller on one case, one thread:
    a constant push at the head toward +x of the model's judged size at 0.1 degree (``data/judged_sizes.json``),
    per policy (``OnlineConfig.policy``): mean, p99 and max, and whether the case kept balance."""
    from mjbalance.analysis.judged_sizes import judged_size, load_judged_sizes
    from mjbalance.control.estimator import EstimatorConfig
    from mjbalance.control.online import OnlineConfig, OnlineController
    from mjbalance.control.table import cached_table

    bm = load_model(model, foot="pinned")
    size = judged_size(load_judged_sizes(), model, "constant", 1, 0.1)["size"]
    push = Push("constant", float(size), 1, "head")
    out: dict = {"model": model, "push": push.text(), "horizon_s": horizon_s, "threads": 1, "policies": {}}
    for policy in policies:
        ctl = OnlineController(bm, cached_table(model), OnlineConfig(seed=0, policy=policy), EstimatorConfig())
        timed = _TimedController(ctl)
        r = simulate(bm, timed, [push], config=SimConfig(horizon_s=horizon_s, nthread=1, record=False))
        ms = 1e3 * np.array(timed.steps_s)
        entry: dict = {"steps": len(ms), "mean_ms": float(ms.mean()), "p99_ms": float(np.percentile(ms, 99)),
                          "max_ms": float(ms.max()), "failed": bool(r.failed[0])}  # fmt: skip
        if ctl.rule is not None:
            entry["decision"] = ctl.rule.config.to_json()
        out["policies"][policy] = entry
    return out


class _TimedController:
    """A controller that times each of the wrapped controller's ``torques`` calls (wall seconds, ``steps_s``)."""

    def __init__(self, ctl) -> None:
        self.ctl = ctl
        self.steps_s: list[float] = []

    def reset(self, n_cases: int) -> None:
        self.ctl.reset(n_cases)

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        import time

        t0 = time.perf_counter()
        tau = self.ctl.torques(time_s, q, qd)
        self.steps_s.append(time.perf_counter() - t0)
        return tau
