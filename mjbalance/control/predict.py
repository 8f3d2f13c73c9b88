"""Choosing among the push table's controllers by predicting their closed loops (our addition to the paper's Fig. 2).

The table's entries are optimized for a push that the controller knows from its first instant, the robot upright
and at rest. The online controller acts later (it must first tell the push from encoder noise) and from a state
the push has already moved, and during a burst it does not yet know whether the push will stop (an impulse) or
stay (a constant push). So it does not take the entry at the estimated size on faith: it simulates each candidate
controller (gains and desired state) from the *estimated* state under each push the estimate still allows
(``Hypothesis``), on the filter's own pinned model, and takes the best (``best_candidate``): the one that keeps
balance under the most hypotheses; then under the most of those the caller must not lose (the push staying); then,
where some are lost, the latest failure; then the least cost (the paper's, from the rest posture of each
hypothesis).

All candidates x hypotheses are one batched ``sim.simulate`` call. ``online.OnlineController`` builds the candidates
(the table's entries at and above the estimate) and decides when to choose again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjbalance.control.feedback import Guarded, LimitGuard, SwitchingFeedback
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import Controller, LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError


@dataclass(frozen=True)
class Candidate:
    """One controller to predict: tau = -K (x - x_d), K (n, 2n), x_d (2n,)."""

    gains: np.ndarray
    desired_state: np.ndarray


@dataclass(frozen=True)
class Hypothesis:
    """A push the estimate still allows (None: no push) and the state (2n,) the robot should come to rest at.

    ``switch_s`` and ``switch_to``: under this hypothesis the controller will change its mind after that long (an
    impulse's end, once seen, gives the impulse entry): each candidate runs until then, ``switch_to`` after."""

    push: Push | None
    rest_state: np.ndarray
    switch_s: float | None = None
    switch_to: Candidate | None = None


@dataclass(frozen=True)
class Prediction:
    """Per candidate (rows) and hypothesis (columns): failed, failure time (s; the horizon where none) and cost."""

    failed: np.ndarray
    fail_time_s: np.ndarray
    cost: np.ndarray

    @property
    def survived(self) -> np.ndarray:
        """Per candidate: the number of hypotheses under which it keeps balance."""
        return np.sum(~self.failed, axis=1)


def predict(
    bm: BalanceModel,
    candidates: list[Candidate],
    hypotheses: list[Hypothesis],
    q: np.ndarray,
    qd: np.ndarray,
    horizon_s: float,
    limit_guard: LimitGuard | None = None,
    pairs: bool = False,
) -> Prediction:
    """Simulate every candidate under every hypothesis from joint state (q, qd) for ``horizon_s``, in one batch;
    ``limit_guard``: added to every candidate's torques, as the online controller adds it. ``pairs``: candidate k
    under hypothesis k only (equal lengths; the result has one column)."""
    if not candidates or not hypotheses:
        raise MjBalanceError("predict needs at least one candidate and one hypothesis")
    if pairs and len(candidates) != len(hypotheses):
        raise MjBalanceError(f"paired prediction needs as many hypotheses as candidates, got {len(hypotheses)}")
    n_c, n_h = (len(candidates), 1) if pairs else (len(candidates), len(hypotheses))
    hyps = list(hypotheses) if pairs else list(hypotheses) * n_c
    gains = np.repeat(np.stack([c.gains for c in candidates]), n_h, axis=0)
    xd = np.repeat(np.stack([c.desired_state for c in candidates]), n_h, axis=0)
    pushes = [h.push for h in hyps]
    ref = np.stack([h.rest_state for h in hyps])
    if any(h.switch_to is not None for h in hyps):
        switch = np.array([np.inf if h.switch_to is None else float(h.switch_s or 0.0) for h in hyps])
        k_after = np.stack([(h.switch_to or candidates[0]).gains for h in hyps])
        xd_after = np.stack([(h.switch_to or candidates[0]).desired_state for h in hyps])
        controller: Controller = SwitchingFeedback(gains, xd, switch, k_after, xd_after)
    else:
        controller = LinearFeedback(gains=gains, desired_state=xd)
    if limit_guard is not None:
        controller = Guarded(controller, limit_guard, bm.joint_range_rad)
    cfg = SimConfig(horizon_s=horizon_s, nthread=1, record=False, stop_on_failure=True)
    res = simulate(bm, controller, pushes, q0=np.tile(q, (len(pushes), 1)), qd0=np.tile(qd, (len(pushes), 1)),
                   cost_reference=ref, config=cfg)  # fmt: skip
    fail_time = np.where(res.failed, np.nan_to_num(res.fail_time_s, nan=0.0), horizon_s)
    return Prediction(
        failed=res.failed.reshape(n_c, n_h),
        fail_time_s=fail_time.reshape(n_c, n_h),
        cost=np.nan_to_num(res.cost, nan=np.inf).reshape(n_c, n_h),
    )


def best_candidate(
    prediction: Prediction,
    first: np.ndarray | None = None,
    extra_cost: np.ndarray | None = None,
    keep: int | None = None,
) -> int:
    """Index of the best candidate: most hypotheses kept; then most of the ``first`` ones kept (a mask of the
    hypotheses that must not be lost, e.g. a push that stays); then the latest failures (summed over the
    hypotheses lost); then the least cost under the hypotheses kept. Ties: the first candidate (callers put the
    table's own choice first). ``extra_cost``: per candidate, added to its cost (the noise's share at rest,
    ``mjbalance.control.noise``); where it is infinite (a loop not stable at rest) the candidate ranks after every
    finite
    one among those that keep balance as well. ``keep``: the candidate in use; it stays unless another keeps balance
    better (the first three criteria): a lower cost alone does not replace it."""
    p = prediction
    n_c, n_h = p.failed.shape
    first = np.zeros(n_h, bool) if first is None else np.asarray(first, bool)
    kept_first = np.sum(~p.failed & first, axis=1)
    kept_cost = np.where(p.failed, 0.0, p.cost).sum(axis=1)
    lost_time = np.where(p.failed, p.fail_time_s, 0.0).sum(axis=1)
    extra = np.zeros(n_c) if extra_cost is None else np.asarray(extra_cost, float)
    if extra.shape != (n_c,):
        raise MjBalanceError(f"extra_cost must have one value per candidate ({n_c}), got shape {extra.shape}")
    unstable = ~np.isfinite(extra)
    keys = [
        (-int(p.survived[i]), -int(kept_first[i]), 0.0 if p.survived[i] == n_h else -float(lost_time[i]),
         bool(unstable[i]), float(kept_cost[i]) + (0.0 if unstable[i] else float(extra[i])), i)
        for i in range(n_c)
    ]  # fmt: skip
    best = min(keys)
    if keep is not None and best[:3] >= keys[keep][:3]:
        return keep
    return best[-1]
