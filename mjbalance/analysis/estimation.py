"""Estimation experiments: one push, the estimator in the loop, the estimate against the truth over time.

``run_estimate`` is what ``mjbalance estimate`` runs; ``settle_time_s`` says when an estimate came within 5% of the
true push and stayed there.
"""

from __future__ import annotations

import numpy as np

from mjbalance import constants as C
from mjbalance.control.estimating import EstimatingController
from mjbalance.control.estimator import EstimatorConfig
from mjbalance.core.models import BalanceModel
from mjbalance.errors import MjBalanceError

TARGET_FRACTION = 0.05
"""Settled means: the estimate within this fraction (5%) of the true size."""


def settle_time_s(time_s: np.ndarray, estimate: np.ndarray, truth: np.ndarray, fraction: float = TARGET_FRACTION):
    """First time from which |estimate - truth| <= fraction |truth| holds to the end (None if it never settles).

    Only samples where the true push is non-zero count (before a push starts there is nothing to estimate).
    """
    on = truth != 0
    ok = np.abs(estimate - truth) <= fraction * np.abs(truth)
    ok = ok | ~on
    bad = np.nonzero(~ok)[0]
    if not len(bad):
        first_on = np.nonzero(on)[0]
        return float(time_s[first_on[0]]) if len(first_on) else None
    if bad[-1] + 1 >= len(time_s):
        return None
    return float(time_s[bad[-1] + 1])


def run_estimate(
    bm: BalanceModel,
    push,
    config: EstimatorConfig | None = None,
    seed: int = 0,
    horizon_s: float = 2.0,
    controller: str = "compensate",
    table=None,
) -> dict:
    """Simulate one push with the estimator in the loop; the true and estimated push over time (JSON-ready).

    ``controller``: ``compensate`` (upright LQR on the estimated state plus cancellation of the estimated push's
    generalized force; needs no table; for constant pushes), ``lqr`` (upright LQR on the estimated state only; for
    impulses, where cancelling a still uncertain estimate feeds its errors back) or ``online`` (the table-driven
    controller, ``mjbalance.control.online``).
    The true force is compared as the force at the true location; for one_link, whose filter estimates the moment,
    as the force at the assumed site with the same moment.
    """
    from mjbalance.core.sim import SimConfig, simulate

    config = config or EstimatorConfig()
    for loc in push.locations():
        bm.push_point(loc)
    if controller in ("compensate", "lqr"):
        ctl: EstimatingController = EstimatingController(bm, config, seed=seed, compensate=controller == "compensate")
    elif controller == "online":
        from mjbalance.control.online import OnlineConfig, OnlineController

        ctl = OnlineController(bm, table, OnlineConfig(seed=seed), config)
    else:
        raise MjBalanceError(f"unknown estimate controller {controller!r}; valid: compensate, lqr, online")
    res = simulate(bm, ctl, [push], config=SimConfig(horizon_s=horizon_s, nthread=1))
    hist = ctl.history[0]
    n = len(hist)
    t = np.array([e.time_s for e in hist])
    est = np.array([e.force_n for e in hist])
    # the true force acting over the period that ended at each measurement (what the estimate can know)
    assert res.push_force_n is not None  # record=True
    true = np.zeros(n)
    true[1:] = res.push_force_n[0, : n - 1]
    true_loc = [push.location_at(max(0.0, float(x) - C.CONTROL_PERIOD_S)) for x in t]
    if bm.n_joints == 1:
        h_assumed = bm.site_height_m(config.one_link_assumed_site)
        scale = np.array([_height(bm, loc) / h_assumed for loc in true_loc])
        true = true * scale
    settle = settle_time_s(t, est, true)
    sites = [e.site for e in hist]
    final_loc = push.location_at(horizon_s)
    return {
        "model": bm.name,
        "foot": bm.foot_variant,
        "push": push.text(),
        "controller": controller,
        "noise_deg": config.noise_deg,
        "seed": seed,
        "horizon_s": horizon_s,
        "site_observable": bm.n_joints > 1,
        "note": None
        if bm.n_joints > 1
        else f"one_link: only the moment F*h is observable; sizes are the force at {config.one_link_assumed_site} "
        "with the estimated moment",
        "balanced": bool(not res.failed[0]),
        "fail_reason": res.fail_reason[0] or None,
        "time_to_5pct_s": settle,
        "site_chosen": sites[-1],
        "site_true": final_loc,
        "site_correct": None if bm.n_joints == 1 else sites[-1] == final_loc,
        "final_site_probabilities": hist[-1].site_probabilities,
        "events": ctl.estimators[0].detector.events,
        "time_s": t.round(6).tolist(),
        "true_force_n": true.round(4).tolist(),
        "estimated_force_n": est.round(4).tolist(),
        "estimated_std_n": [round(e.force_std_n, 4) for e in hist],
        "moment_nm": [round(e.moment_nm, 4) for e in hist],
        "site": sites,
        "phase": [e.phase for e in hist],
    }


def _height(bm: BalanceModel, location: str) -> float:
    """Height above the ankle of a push location in the stand pose (a site, or BODY+HEIGHT)."""
    if location in bm.site_names:
        return bm.site_height_m(location)
    body, point = bm.push_point(location)
    d = bm._stand_data
    world = d.xpos[body] + d.xmat[body].reshape(3, 3) @ point
    return float(world[2] - bm.ankle_pos[2])
