"""One decision rule for the online controller: the candidate entry of least expected score over the push belief.

At every re-plan the rule takes the belief's ``hypotheses`` most probable push hypotheses
(``control.belief.PushBelief``; weights renormalized over them). Candidates are every kind of entry the table offers
near them:

- the zero-push entry (the table's smallest impulse entry at the head), always;
- per push hypothesis, the entries of its kind at its mean size and at mean +- sqrt(3) std
  (``ENTRY_OFFSETS_STD``): the impulse entry, or the constant entry and the late entry (``synthesis.late``) nearest
  that force (a site without entries: the nearest site at the same ankle moment);
- per push hypothesis, ``candidates`` balanced entries of its kind (and as many late entries for a constant push)
  spread evenly in size over the whole chain: the table's entries assume the push known from its first instant,
  and the one that answers a push met late, from a state it has already moved, may be made for another size (a
  stiffer one, or a late entry for a smaller force); the prediction, not the size, decides;
- the entry in use (so that staying is always an option).

Each candidate is simulated under each hypothesis from the belief's joint state over ``horizon_s`` on the filter's
pinned model (``control.predict.predict``, paired, one ``mujoco.batch`` call per round). Under a hypothesis, a
candidate made for its push (same kind, site and direction; the zero-push entry for ``none``) runs the whole
horizon; any other runs ``learn_s`` and is then replaced by the hypothesis' own entry (the table's entry of its kind
at the size predicted): the controller re-plans once the push is known, so committing now to the wrong push costs
what it does in those first ``learn_s``, and waiting is worth what it is. That time is ``learn_s`` x (1 - W), W the
weight of the hypothesis' push: the whole of it when nothing is known of the push, none once it is certain. For the
entry in use it counts from when it was chosen: the switch its choice counted on is not put off at every re-plan
(once that time is over, it answers for the whole horizon like any entry made for the push).

A push's size is known only to its standard deviation, and near the limits of what the table holds, the candidates
differ in how much more than the mean they can hold. So the rule predicts each pair first at the mean size, then
bisects the size from which the candidate falls (``FallThreshold``, ``size_tests`` predictions in all), and takes
P(fall) as the belief's probability that the push is larger. The score of candidate c, w_j the weight of
hypothesis j:

    S_c = sum_j w_j [fall_weight F_cj + (1 - F_cj) (J_cj + N_cj)] + switch_penalty [c != in use]

F_cj: P(fall) of c under j; J_cj: the paper's cost over the horizon (from the hypothesis' rest state), predicted
nearest the mean size held; N_cj: the encoder noise's expected cost at rest over the horizon of the entry running at
the end (``control.noise.cost_rate`` at the rest under the hypothesis' force), ``fall_weight`` where that loop with
the filter is not stable (it falls at rest). The least score is chosen; ties go to the first (the entry in use, then
the zero-push entry). The switching penalty (cost units) also absorbs the spread of predicted costs that the
estimate's own noise makes at rest (its jitter reaches 0.4 rad/s), which would otherwise switch among near-equal
entries every re-plan.

How a hypothesis is predicted:

- ``none``, and an impulse that is over: no push from now on; cost about upright's rest.
- an impulse going on (a burst): the push goes on at the site filter's force until the total size tested is
  delivered, then stops. The belief sizes a young burst as the paper's impulse at its force (0.1 s of it), so what
  it has delivered is that force since its onset, taken one period before the detector saw it (the force estimate
  leaves the dead band a period late: the detector's integral misses that part, which the estimated state already
  carries); an older burst's, the detector's integral. The bisection over its size is one over its remaining
  duration, down to "it ends now". Whether a burst is an impulse at all the belief weighs by its force and its duration
  (``control.belief.KindPrior``). No special rule is needed.
- a constant push: that force from now on; cost about its rest posture.

When to re-plan: on the clock of ``replan_period_s``, a re-plan is made only where the belief has moved since the last
one by at least ``replan_change`` (``belief_change``: the probability that changed hypothesis, plus that of the
hypotheses whose size moved by more than its standard deviation). A decision is a function of the belief, so a
belief that has not moved gives the same decision; the predictions are spent where something was learned (the push's
onset, its end, its size settling), not at rest. The first step always plans; a decision whose score counted on
switching after ``learn_s`` under some hypothesis is planned again then (the switch its score assumed is considered),
and any other when its prediction's horizon ends (the state it was planned from has moved on: a recovery that came to
rest may call for the zero-push entry's quieter loop).

There are no phases, timers or holds: what the controller believed before enters only through the switching
penalty. Trajectory entries are not candidates yet: they track a push known from its onset.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.special import ndtr

from mjbalance.constants import IMPULSE_DURATION_S
from mjbalance.control.belief import PushBelief, PushHypothesis
from mjbalance.control.noise import RestNoiseCost
from mjbalance.control.predict import Candidate, Hypothesis, predict
from mjbalance.control.table import spread_by_size
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError

if TYPE_CHECKING:
    from mjbalance.control.feedback import LimitGuard
    from mjbalance.control.table import PushTable
    from mjbalance.core.models import BalanceModel

POLICIES = ("rules", "score")
"""The online controller's policies: today's rules (``control.online``) or this module's expected score."""

ENTRY_OFFSETS_STD = (0.0, -math.sqrt(3.0), math.sqrt(3.0))
"""A hypothesis' candidates include the table's entries at its mean size and these many std from it."""
SIZE_BRACKET_STD = 3.0
"""A candidate's fall threshold is sought within a hypothesis' mean size +- this many std (P(size outside) 0.003)."""


@dataclass(frozen=True)
class DecisionConfig:
    """The decision rule's settings (at most 10; every JSON output that used them records them).

    Attributes:
        fall_weight: score of a predicted fall (cost units; a recovery predicted over the 2 s horizon costs 0.1-700,
            the most on four_link near its constant frontier, so a fall must weigh far more).
        switch_penalty: score added to every candidate but the entry in use (cost units).
        replan_period_s: time between re-plans (s); a multiple of the control period.
        horizon_s: prediction horizon of each candidate under each hypothesis (s).
        hypotheses: how many of the belief's most probable hypotheses are weighed (renormalized).
        size_tests: predictions per candidate and push hypothesis: at its mean size, then bisecting the size from
            which the candidate falls (``FallThreshold``); 1: the mean alone (a fall there counts whole).
        late_entries: constant hypotheses also get the table's late entries as candidates (where it has them).
        learn_s: under each hypothesis a candidate runs this long (s), then that hypothesis' own entry (the
            controller will have learned the push and re-planned); 0: every candidate for the whole horizon.
        candidates: per push hypothesis, how many of the table's entries of its kind are weighed beside those at
            its sizes (spread evenly in size over the chain; as many late entries for a constant push).
        replan_change: the belief change (``belief_change``, in [0, 1]) since the last re-plan that calls for a new
            one; 0: re-plan on every tick of the clock.
    """

    fall_weight: float = 10000.0
    switch_penalty: float = 5.0
    replan_period_s: float = 0.01
    horizon_s: float = 2.0
    hypotheses: int = 3
    size_tests: int = 4
    late_entries: bool = True
    learn_s: float = 0.1
    candidates: int = 6
    replan_change: float = 0.05

    def __post_init__(self) -> None:
        for name in ("fall_weight", "switch_penalty"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise MjBalanceError(f"decision {name} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.replan_period_s, (int, float)) and 0 < self.replan_period_s <= 1.0):
            raise MjBalanceError(f"decision replan_period_s must be in (0, 1] s, got {self.replan_period_s!r}")
        if not (isinstance(self.horizon_s, (int, float)) and 0 < self.horizon_s <= 10.0):
            raise MjBalanceError(f"decision horizon_s must be in (0, 10] s, got {self.horizon_s!r}")
        if isinstance(self.hypotheses, bool) or not isinstance(self.hypotheses, int) or self.hypotheses < 1:
            raise MjBalanceError(f"decision hypotheses must be a whole number >= 1, got {self.hypotheses!r}")
        if isinstance(self.size_tests, bool) or not isinstance(self.size_tests, int) or not 1 <= self.size_tests <= 8:
            raise MjBalanceError(f"decision size_tests must be a whole number in [1, 8], got {self.size_tests!r}")
        if not (isinstance(self.learn_s, (int, float)) and 0 <= self.learn_s <= self.horizon_s):
            raise MjBalanceError(f"decision learn_s must be in [0, horizon_s] s, got {self.learn_s!r}")
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or self.candidates < 0:
            raise MjBalanceError(f"decision candidates must be a whole number >= 0, got {self.candidates!r}")
        if not (isinstance(self.replan_change, (int, float)) and 0 <= self.replan_change <= 1):
            raise MjBalanceError(f"decision replan_change must be in [0, 1], got {self.replan_change!r}")
        if not isinstance(self.late_entries, bool):
            raise MjBalanceError(f"decision late_entries must be true or false, got {self.late_entries!r}")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> DecisionConfig:
        """The config from ``to_json``'s dict; unknown keys are refused."""
        names = {f.name for f in fields(cls)}
        unknown = set(doc) - names
        if unknown:
            raise MjBalanceError(f"unknown decision settings: {', '.join(sorted(unknown))}; valid: {', '.join(names)}")
        return cls(**doc)


@dataclass(frozen=True)
class ControllerView:
    """What the rule reads of the online controller that owns it (the table, the rest targets, the noise costs): the
    rule touches nothing else of it.

    Attributes:
        bm: the controlled model.
        table, foot: the push table and the model's foot key in it (the late entries are read there).
        rest_site: the site of the zero-push entry, and of a rest under no push.
        zero_gains: the zero-push entry's gains (the table's smallest impulse entry at the head).
        rest_posture: upright's rest posture (n,), inside the ranges.
        predict_model: the filter's pinned model the candidates are simulated on.
        prediction_guard: the joint-limit guard the predictions add (None: the feedback alone).
        lookup: (kind, size, direction, site) -> the table entry's (gains, desired state) as the controller looks it
            up (the nearest site with entries at the same ankle moment; the largest entry beyond the table).
        rest_target: (gains, force_n, site) -> the desired state whose closed loop rests inside the ranges under
            that push; None where there is none.
        upright_target: gains -> their rest target under no push (upright where there is none).
        rest_state: (force_n, site) -> the state (2n,) the closed loop should rest at under that push.
        noise_costs: the encoder noise's cost rates at rest (shared with the controller's rules).
    """

    bm: BalanceModel
    table: PushTable
    foot: str
    rest_site: str
    zero_gains: np.ndarray
    rest_posture: np.ndarray
    predict_model: BalanceModel
    prediction_guard: LimitGuard | None
    lookup: Callable[[str, float, int, str], tuple[np.ndarray, np.ndarray]]
    rest_target: Callable[[np.ndarray, float, str], np.ndarray | None]
    upright_target: Callable[[np.ndarray], np.ndarray]
    rest_state: Callable[[float, str], np.ndarray]
    noise_costs: RestNoiseCost


@dataclass(frozen=True)
class Entry:
    """One candidate: the entry's gains and desired state, and what it is (kind ``none``, ``impulse``,
    ``constant`` or ``late``) and the push it is set up for (size, site, direction: its desired state is that push's
    rest), whatever size the table made its gains for."""

    kind: str
    size: float
    site: str
    direction: int
    gains: np.ndarray
    desired_state: np.ndarray

    def same(self, other: Entry | None) -> bool:
        return (
            other is not None
            and np.array_equal(self.gains, other.gains)
            and np.array_equal(self.desired_state, other.desired_state)
        )


@dataclass(frozen=True)
class Decision:
    """One re-plan's outcome: when, the entry chosen, its score and P(fall), how many candidates and predictions,
    and when it must be planned again at the latest, whether or not the belief has moved (``replan_by_s``: where its
    score counted on a switch after ``learn_s`` under some hypothesis, then, so that switch is considered; otherwise
    when its prediction's horizon ends, beyond which its score says nothing)."""

    time_s: float
    entry: Entry
    score: float
    fall_probability: float
    candidates: int
    predictions: int
    replan_by_s: float | None = None

    def summary(self) -> dict[str, Any]:
        e = self.entry
        return {"time_s": round(self.time_s, 6), "kind": e.kind, "size": e.size, "site": e.site,
                "score": self.score, "fall_probability": self.fall_probability}  # fmt: skip


def _label(h: PushHypothesis) -> tuple:
    """What a hypothesis says of the push from now on, apart from its size: kind, site and direction; an impulse
    that is over says what ``none`` says (no push from now on)."""
    if h.kind == "none" or (h.kind == "impulse" and h.ended_s is not None):
        return ("none", None, 0)
    return (h.kind, h.site, h.direction)


def _by_label(b: PushBelief) -> dict[tuple, tuple[float, float, float]]:
    """Per label: the total weight, and the size and size_std of its most probable hypothesis."""
    out: dict[tuple, tuple[float, float, float]] = {}
    for h in sorted(b.hypotheses, key=lambda h: -h.weight):
        k = _label(h)
        w, size, std = out.get(k, (0.0, h.size, h.size_std))
        out[k] = (w + h.weight, size, std)
    return out


def belief_change(before: PushBelief, after: PushBelief) -> float:
    """How far the push belief has moved, in [0, 1]: the total-variation distance between the two beliefs' weights
    over what the hypotheses say of the push from now on (``_label``), plus the weight both give a push whose size
    moved by more than its standard deviation then."""
    w0, w1 = _by_label(before), _by_label(after)
    labels = set(w0) | set(w1)
    tv = 0.5 * sum(abs(w0.get(k, (0.0, 0.0, 0.0))[0] - w1.get(k, (0.0, 0.0, 0.0))[0]) for k in labels)
    moved = sum(
        min(w0[k][0], w1[k][0])
        for k in set(w0) & set(w1)
        if k[0] != "none" and abs(w1[k][1] - w0[k][1]) > max(w0[k][2], 1e-9)
    )
    return min(tv + moved, 1.0)


def entry_sizes(h: PushHypothesis) -> list[float]:
    """The sizes whose table entries are a hypothesis' candidates: its mean and mean +- ``ENTRY_OFFSETS_STD`` std
    (clipped at 0); the mean alone where it has no spread."""
    if h.kind == "none" or h.size_std <= 0:
        return [h.size]
    return [max(h.size + z * h.size_std, 0.0) for z in ENTRY_OFFSETS_STD]


def _sized(h: PushHypothesis) -> bool:
    """Whether a hypothesis' prediction depends on its size: a constant push, or an impulse going on, with spread."""
    going_on = h.kind == "constant" or (h.kind == "impulse" and h.ended_s is None)
    return going_on and h.site is not None and h.size_std > 0 and h.size > 0


class FallThreshold:
    """Per candidate and hypothesis, the push size from which the candidate's prediction falls, found by bisection,
    and the probability of a fall it gives under the hypothesis' Gaussian size (truncated at 0).

    Every pair is first predicted at the hypothesis' mean size. Where the prediction depends on the size
    (``_sized``), each candidate then has ``tests - 1`` more, each at the midpoint of its bracket [largest size
    held, smallest size lost], which starts as mean +- ``SIZE_BRACKET_STD`` std. The threshold s* is the final
    bracket's midpoint and P(fall) = P(size > s* | size > 0). Elsewhere (or with ``tests`` = 1) P(fall) is 1 where
    the mean falls, 0 where it holds. The bisection assumes that a candidate that holds a push holds every smaller
    one of the same kind; the fall probability then varies with the candidate's margin, not only with which of a few
    fixed sizes it holds. The cost is the prediction's nearest the mean size among those held (0 where none is)."""

    def __init__(self, hyps: list[PushHypothesis], n_cands: int, tests: int) -> None:
        self.mean = np.array([h.size for h in hyps], float)
        self.std = np.array([h.size_std for h in hyps], float)
        self.sized = np.array([_sized(h) for h in hyps], bool) & (tests > 1)
        shape = (n_cands, len(hyps))
        self.lo = np.tile(np.maximum(self.mean - SIZE_BRACKET_STD * self.std, 0.0), (n_cands, 1))
        self.hi = np.tile(self.mean + SIZE_BRACKET_STD * self.std, (n_cands, 1))
        self.size = np.tile(self.mean, (n_cands, 1))
        """The size each pair is predicted at next."""
        self.fell_at_mean = np.zeros(shape, bool)
        self._cost = np.zeros(shape)
        self._cost_gap = np.full(shape, np.inf)
        self.tests, self.done = tests, 0

    def next_tests(self) -> list[tuple[int, int]]:
        """The (candidate, hypothesis) pairs to predict next, at ``size``; empty when done."""
        n_c, n_h = self.size.shape
        if self.done == 0:
            return [(i, j) for i in range(n_c) for j in range(n_h)]
        if self.done >= self.tests:
            return []
        return [(i, j) for i in range(n_c) for j in range(n_h) if self.sized[j]]

    def record(self, pairs: list[tuple[int, int]], failed: np.ndarray, cost: np.ndarray) -> None:
        """The predictions of ``pairs`` at ``size``: narrow each bracket and move ``size`` to its midpoint."""
        for (i, j), fell, c in zip(pairs, failed, cost, strict=True):
            s = self.size[i, j]
            if self.done == 0:
                self.fell_at_mean[i, j] = fell
            if fell:
                self.hi[i, j] = min(self.hi[i, j], s)
            else:
                self.lo[i, j] = max(self.lo[i, j], s)
                gap = abs(s - self.mean[j])
                if gap < self._cost_gap[i, j]:
                    self._cost[i, j], self._cost_gap[i, j] = c, gap
        self.done += 1
        self.size = 0.5 * (self.lo + self.hi)

    def fall_probability(self) -> np.ndarray:
        """P(fall) per candidate and hypothesis (n_cands, hypotheses)."""
        out = self.fell_at_mean.astype(float)
        j = np.flatnonzero(self.sized)
        if j.size:
            z = (0.5 * (self.lo[:, j] + self.hi[:, j]) - self.mean[j]) / self.std[j]
            out[:, j] = ndtr(-z) / ndtr(self.mean[j] / self.std[j])
        return np.clip(out, 0.0, 1.0)

    def cost(self) -> np.ndarray:
        """The paper's cost per candidate and hypothesis, predicted nearest the mean size held (0: none held)."""
        return self._cost


class ScoreRule:
    """The expected-score rule for one ``OnlineController``, read through ``view`` (the controller owns the table,
    the rest targets and the noise costs); ``torques`` is its policy."""

    def __init__(self, view: ControllerView, config: DecisionConfig) -> None:
        self.view = view
        self.config = config
        self.period_steps = max(round(config.replan_period_s / _period()), 1)
        n = view.bm.n_joints
        self.zero = Entry("none", 0.0, view.rest_site, 0, view.zero_gains, view.upright_target(view.zero_gains))
        self._upright_rest = np.concatenate([view.rest_posture, np.zeros(n)])

    def reset(self, n_cases: int) -> None:
        self.current: list[Entry] = [self.zero] * n_cases
        self.since: list[float] = [0.0] * n_cases
        """Per case: when the entry in use was chosen (s)."""
        self.last_tick: list[float | None] = [None] * n_cases
        self.planned_on: list[PushBelief | None] = [None] * n_cases
        self.decisions: list[list[Decision]] = [[] for _ in range(n_cases)]

    def torques(self, case: int, belief: PushBelief) -> np.ndarray:
        """tau = -K (x_hat - x_d) of the entry in use, re-planned on the re-plan clock where the belief has moved."""
        last = self.last_tick[case]
        if last is None or belief.time_s - last >= self.period_steps * _period() - 1e-9:
            self.last_tick[case] = belief.time_s
            planned = self.planned_on[case]
            due = self.decisions[case][-1].replan_by_s if self.decisions[case] else None
            if (planned is None or belief_change(planned, belief) >= self.config.replan_change
                    or (due is not None and belief.time_s >= due - 1e-9)):  # fmt: skip
                self.planned_on[case] = belief
                d = self.decide(belief, self.current[case], self.since[case])
                self.decisions[case].append(d)
                if not d.entry.same(self.current[case]):
                    self.since[case] = belief.time_s
                self.current[case] = d.entry
        e = self.current[case]
        return -e.gains @ (np.concatenate([belief.q, belief.qd]) - e.desired_state)

    def decide(self, belief: PushBelief, in_use: Entry | None = None, in_use_since_s: float | None = None) -> Decision:
        """The candidate of least expected score (module docstring) for ``belief``; ``in_use_since_s``: when the
        entry in use was chosen (its switch after ``learn_s`` is counted from then; None: from now)."""
        cfg = self.config
        hyps = sorted(belief.hypotheses, key=lambda h: -h.weight)[: cfg.hypotheses]
        total = sum(h.weight for h in hyps)
        if not total > 0:
            raise MjBalanceError("the belief's most probable hypotheses have no weight")
        weights = np.array([h.weight / total for h in hyps])
        cands: list[Entry] = [] if in_use is None else [in_use]
        cands.append(self.zero)
        for h in hyps:
            for size in entry_sizes(h):
                cands.extend(self._entries(h, size))
            cands.extend(self._spread_entries(h))
        unique: list[Entry] = []
        for c in cands:
            if not any(c.same(u) for u in unique):
                unique.append(c)
        n_c = len(unique)
        # a candidate made for a hypothesis' push (same kind, site and direction) is kept under it; others switch
        keeps = np.array([[_answers(c, h) for h in hyps] for c in unique])
        learn = self._learning_times(hyps, total, n_c, in_use is not None, belief.time_s, in_use_since_s)
        keeps |= learn <= 1e-9  # nothing left to learn: the candidate answers for the whole horizon
        threshold = FallThreshold(hyps, n_c, cfg.size_tests)
        predictions = 0
        while pairs := threshold.next_tests():
            run = []
            for i, j in pairs:
                h, size = hyps[j], float(threshold.size[i, j])
                hyp, own = self._push_of(h, size, belief), self._own(h, size)
                run.append(Hypothesis(hyp.push, hyp.rest_state, None if keeps[i, j] else float(learn[i, j]),
                                      None if keeps[i, j] else Candidate(own.gains, own.desired_state)))  # fmt: skip
            tried = [Candidate(unique[i].gains, unique[i].desired_state) for i, _ in pairs]
            p = predict(self.view.predict_model, tried, run, belief.q, belief.qd, cfg.horizon_s,
                        self.view.prediction_guard, pairs=True)  # fmt: skip
            threshold.record(pairs, p.failed[:, 0], p.cost[:, 0])
            predictions += len(pairs)
        fall = threshold.fall_probability()
        cost = threshold.cost()
        noise = np.array([[self._noise_cost(unique[i] if keeps[i, j] else self._own(h, h.size), h)
                           for j, h in enumerate(hyps)] for i in range(n_c)])  # fmt: skip
        score = (fall * cfg.fall_weight + (1 - fall) * (cost + noise)) @ weights
        switch = np.array([0.0 if c.same(in_use) else cfg.switch_penalty for c in unique])
        score = score + switch
        best = int(np.argmin(score))
        # planned again when the switch its score counted on is due, or at the latest when its prediction ends
        due = belief.time_s + (
            cfg.horizon_s if np.all(keeps[best]) else float(np.max(np.where(keeps[best], 0.0, learn[best])))
        )
        return Decision(belief.time_s, unique[best], float(score[best]), float(fall[best] @ weights),
                        n_c, predictions, due)  # fmt: skip

    def _learning_times(self, hyps: list[PushHypothesis], total: float, n_cands: int, first_in_use: bool,
                        time_s: float, in_use_since_s: float | None) -> np.ndarray:  # fmt: skip
        """Per candidate and hypothesis (n_cands, hypotheses): how long until the controller knows the hypothesis'
        push and switches to its own entry: ``learn_s`` x (1 - W), W the weight of its push (its kind, site and
        direction, ``_label``): the whole ``learn_s`` when nothing is known of it, none once it is certain. For the
        entry in use (first where ``first_in_use``) at most what is left of ``learn_s`` since it was chosen: the
        switch its choice counted on is not put off again at each re-plan."""
        cfg = self.config
        if cfg.learn_s <= 0:
            return np.full((n_cands, len(hyps)), cfg.horizon_s)
        known: dict[tuple, float] = {}
        for h in hyps:
            known[_label(h)] = known.get(_label(h), 0.0) + h.weight / total
        per_hyp = np.array([cfg.learn_s * max(1.0 - known[_label(h)], 0.0) for h in hyps])
        out = np.tile(per_hyp, (n_cands, 1))
        if first_in_use and in_use_since_s is not None:
            out[0] = np.minimum(out[0], max(cfg.learn_s - (time_s - in_use_since_s), 0.0))
        return out

    def _own(self, h: PushHypothesis, size: float) -> Entry:
        """The entry a hypothesis calls for once its push is known to be of ``size``: the table's entry of its kind
        at that size (the constant entry for a constant push), the zero-push entry for ``none``."""
        if h.kind == "none" or h.site is None or size <= 0:
            return self.zero
        gains, xd = self.view.lookup(h.kind, size, h.direction, h.site)
        if h.kind == "impulse":
            xd = self.view.upright_target(gains)
        return Entry(h.kind, size, h.site, h.direction, gains, xd)

    def _push_of(self, h: PushHypothesis, size: float, belief: PushBelief) -> Hypothesis:
        """A hypothesis at ``size`` as the push the prediction applies from now on, and the state it should rest at."""
        if h.kind == "constant" and h.site is not None:
            push = Push("constant", size, h.direction, h.site) if size > 0 else None
            return Hypothesis(push, self.view.rest_state(h.direction * size, h.site))
        if h.kind == "impulse" and h.ended_s is None and h.site is not None:  # going on: the rest of it
            force = next((abs(s.force_n) for s in belief.sites if s.site == h.site), 0.0)
            age = belief.time_s - belief.detector.burst_start_s + _period()  # it began a period before it was seen
            if age < IMPULSE_DURATION_S:  # the belief's young burst: the paper's impulse at this force, from onset
                delivered = force * age
            else:  # the belief's older burst: the detector's integral and the rest
                delivered = h.direction * belief.detector.burst_impulse_ns
            remaining = size - delivered
            if force > 0 and remaining > force * _period():
                duration = min(remaining / force, self.config.horizon_s)
                push = Push("impulse", force * duration, h.direction, h.site, duration_s=duration)
                return Hypothesis(push, self._upright_rest)
        return Hypothesis(None, self._upright_rest)

    def _entries(self, h: PushHypothesis, size: float) -> list[Entry]:
        """The table's entries at a hypothesis' ``size``: the impulse entry for an impulse, the constant and late
        entry for a constant push (none for ``none``)."""
        if h.kind == "none" or h.site is None or size <= 0:
            return []
        out = [self._own(h, size)]
        if h.kind == "constant" and self.config.late_entries:
            late = self._late(size, h.direction, h.site)
            if late is not None:
                out.append(late)
        return out

    def _spread_entries(self, h: PushHypothesis) -> list[Entry]:
        """Up to ``candidates`` balanced entries of the hypothesis' kind spread evenly in size over the chain (and
        as many late entries for a constant push), each with its desired state for the hypothesis' push (upright
        for an impulse, the rest under the force for a constant push)."""
        v, n = self.view, self.config.candidates
        if h.kind == "none" or h.site is None or h.size <= 0 or n == 0:
            return []
        kinds = [h.kind] + (["late"] if h.kind == "constant" and self.config.late_entries else [])
        out = []
        for kind in kinds:
            at = v.table.at_nearest_site(v.bm, kind, h.size, h.site, h.direction if kind == "late" else None)
            if at is None:
                continue
            near = at[0]
            chain = (v.table.late_entries(v.foot, near, h.direction) if kind == "late"
                     else v.table.balanced_entries(v.foot, kind, near, h.direction))  # fmt: skip
            for e in spread_by_size(chain, n):
                gains = np.asarray(e["gains"], float)
                if h.kind == "impulse":
                    xd = v.upright_target(gains)
                else:
                    target = v.rest_target(gains, h.direction * h.size, h.site)
                    if target is None:
                        continue
                    xd = target
                out.append(Entry(kind, h.size, h.site, h.direction, gains, xd))  # set up for the hypothesis' push
        return out

    def _late(self, force_n: float, direction: int, site: str) -> Entry | None:
        """The balanced late entry nearest ``force_n`` (at the nearest site that has them, same ankle moment)."""
        v = self.view
        at = v.table.at_nearest_site(v.bm, "late", force_n, site, direction)
        if at is None:
            return None
        near, f_near = at
        es = v.table.late_entries(v.foot, near, direction)
        if not es:
            return None
        e = min(es, key=lambda e: abs(e["size"] - f_near))
        gains = np.asarray(e["gains"], float)
        target = v.rest_target(gains, direction * force_n, site)
        xd = np.zeros(2 * v.bm.n_joints) if target is None else target
        return Entry("late", force_n, site, direction, gains, xd)

    def _noise_cost(self, c: Entry, h: PushHypothesis) -> float:
        """The encoder noise's expected cost at rest over the horizon for entry ``c`` under hypothesis ``h``'s
        force (none and impulses: no push); ``fall_weight`` where the loop is not stable at rest."""
        force = h.direction * h.size if h.kind == "constant" else 0.0
        site = h.site if h.kind == "constant" and h.site is not None else self.view.rest_site
        rate = self.view.noise_costs.rate(c.gains, force, site)
        return self.config.horizon_s * rate if math.isfinite(rate) else self.config.fall_weight


def _answers(c: Entry, h: PushHypothesis) -> bool:
    """Whether entry ``c`` was made for hypothesis ``h``'s push: the zero-push entry for ``none``, an impulse
    entry for an impulse, a constant or late entry for a constant push, at the same site and direction."""
    if h.kind == "none":
        return c.kind == "none"
    kinds = ("impulse",) if h.kind == "impulse" else ("constant", "late")
    return c.kind in kinds and c.site == h.site and c.direction == h.direction


def _period() -> float:
    from mjbalance import constants as C

    return C.CONTROL_PERIOD_S
