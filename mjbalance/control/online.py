"""The online controller of the paper's Fig. 2: push estimator -> push table -> torque controller.

Per case and control step (``control.estimating.EstimatingController`` does the sensing) the encoder angles (with
noise) and the torques applied go to the EKF bank, which gives the joint state and the push (site, size, direction,
and whether it is a burst, an impulse or a constant push). Gains K and desired state x_d are chosen from the push
table (``control.table``) and tau = -K (x_hat - x_d), plus the joint-limit guard, clipped to the torque limits. It
never reads the true push: the builder ignores the push it is given. Of the estimator it reads only its belief
(``control.belief.PushBelief``, the case's latest in ``beliefs``): the point estimate, the bank's filters and the
detector's state there.

What is chosen, by the estimator's phase:

- ``none`` (no push detected): the table's smallest impulse entry at the head (the zero-push entry), upright.
- ``burst`` (a push began, impulse or constant not yet known), once the estimate is significant
  (``SIGNIFICANT_SIGMA``, ``SIGNIFICANT_SIGMA_LINKS``) and the bank's likely sites agree on its direction
  (``AGREE_MIN_PROBABILITY``): up to ``IMPULSE_FORCE_FACTOR`` x the table's constant frontier, the constant entry
  for the force, capped at ``burst_constant_cap`` x the frontier (a constant push is resisted from its first
  instant, as the oracle does); above it, where no constant push can be balanced, the impulse entry for the larger
  of the impulse delivered so far and the force times the paper's 0.1 s impulse duration. A burst still on
  ``BURST_NOT_IMPULSE_S`` after its start is no impulse of the paper's kind: it gets the uncapped constant entry.
- ``impulse`` (the burst ended within ``impulse_max_s``): the controller chosen for the impulse is held for
  ``hold_s`` (about the time the impulse entries take to bring the robot back upright), then the ``none`` one. A
  larger push during the hold takes over; a smaller one (the filter's rebound after a large impulse) does not.
- ``constant``: the constant entry for the current estimate, following it (steps, ramps, reversals) while it is
  confident (``CONFIDENT_STD_N``), else holding the last confident choice.

The site is the bank's likeliest filter's; a site without entries is looked up at the nearest site with entries at
the same ankle moment (``PushTable.at_nearest_site``; for one_link, whose estimator sees only the moment, this is
exact). A size beyond the table's largest entry gets the largest entry (the table refuses to extrapolate; the
controller must still command something).

Added to the paper's loop (findings and measurements: ``docs/notes/2026-12-18-online-controller-findings.md``):

- **Rest target** (``limit_margin_rad``, ``rest_target``): every desired state is replaced by the one whose closed
  loop comes to rest, under the push the controller believes in, at the least-effort posture with zero ankle torque
  ``limit_margin_rad`` inside every joint range, since the table's upright state puts the knee 0.01 rad from its
  stop and the estimate's noise would push it past.
- **Joint-limit guard** (``limit_guard``, ``feedback.LimitGuard``): a one-sided spring-damper engaged only within
  a few mrad of a state constraint, which keeps the transients off the knee's stop.
- **Predicted choice** (``predict_horizon_s``, ``control.predict``): the table's entries are optimized for a push
  known from its first instant; started late from a moved state they can fail. So for a constant push, a burst and
  a detected impulse the controller simulates candidate entries from the estimated state on the filter's pinned
  model, under the pushes the estimate still allows (the push staying; during a burst also ending 0.1 s after its
  onset), and takes the best (``predict.best_candidate``). Candidates: the entry at the estimate and up to
  ``PREDICT_CANDIDATES`` entries from ``PREDICT_FLOOR`` x the estimate up, with the late entries
  (``late_entries``, ``synthesis.late``: gains optimized for a push seen up to 0.1 s late) where the table has
  them. The choice is made again when the estimate moves by ``RESELECT_FRACTION``, when the last choice was
  predicted to fall, and every ``RESELECT_MAX_S`` while the robot moves.
- **Noise at rest** (``NOISE_COST``, ``control.noise``): near rest each candidate's predicted cost also gets the
  encoder noise's expected share, which a prediction from one estimated state cannot see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from mjbalance import constants as C
from mjbalance.control.decide import POLICIES, ControllerView, DecisionConfig, ScoreRule
from mjbalance.control.estimating import EstimatingController
from mjbalance.control.estimator import EstimatorConfig, PushBelief, PushEstimate, pinned_model
from mjbalance.control.feedback import LimitGuard
from mjbalance.control.noise import RestNoiseCost, rest_force
from mjbalance.control.predict import Candidate, Hypothesis, best_candidate, predict
from mjbalance.control.table import spread_by_size
from mjbalance.core.equilibrium import cached_equilibrium_posture, equilibrium_posture, rest_desired_state
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError, TableError

IMPULSE_FORCE_FACTOR = 1.5
"""During a burst, an estimated force up to this multiple of the table's constant frontier is still treated as a
constant push: the estimate overshoots the true force in its first 0.1 s, while impulses of the table's sizes push
with several times the frontier."""

SIGNIFICANT_SIGMA = 0.5
"""one_link: a burst is acted on once its estimate is this many standard deviations from zero. Its single encoder
must see a constant push at once to hold one near its bound, so it acts on weak evidence."""

SIGNIFICANT_SIGMA_LINKS = 3.0
"""Two links and more: a burst is acted on only at this many standard deviations. Their encoders pin the force down
within 0.05-0.1 s, and at lower thresholds the force prior's 60 N standard deviation turns encoder noise into leans
that the controller follows."""

AGREE_MIN_PROBABILITY = 0.05
"""A burst is acted on only when no filter of the bank with at least this posterior probability is significantly
(``SIGNIFICANT_SIGMA_LINKS``) sure of the other direction (``OnlineController._sites_agree``)."""

BURST_CONSTANT_CAP = 0.65
"""Default ``OnlineConfig.burst_constant_cap``: a burst is looked up as a constant push of at most this fraction of
the table's constant frontier, since the entries near the frontier lean far into a push that may be an impulse."""

PREDICT_HORIZON_S = 2.0
"""Default ``OnlineConfig.predict_horizon_s`` (s): how far ahead the candidate controllers are simulated; it covers
the lean and the saturated-ankle phase in which the table's entries, started late, fall."""

PREDICT_CANDIDATES = 8
"""At most this many table entries are predicted per choice: the entry at the estimate, the largest eligible one and
entries spread evenly in size between them (not by their order: a chain is denser near its frontier)."""

PREDICT_FLOOR = 0.9
"""Candidate entries start at this fraction of the estimated size (an entry just below the estimate may hold it
better from the state reached; the estimate itself is uncertain by a few percent)."""

LATE_CEILING = 1.5
"""Late entries (``mjbalance.synthesis.late``) are candidates only up to this multiple of the estimated force: larger
ones lean far into a push that is smaller, and lost small pushes to the left."""

LATE_BURST_FRONTIER = True
"""During a burst the late entries are candidates only while the estimated force is within the table's constant
frontier (a push the robot could bear for good); above it the burst is more likely an impulse, and the late entries
lean into a push that stays."""

PREDICT_BURST_IMPULSE = True
"""A burst taken as an impulse gets the impulse entry whose predicted closed loop is best
(``OnlineController._predicted_burst_impulse``), not the entry at the projected size unpredicted."""

BURST_IMPULSE_FLOOR = 1.0
"""The candidates of a burst taken as an impulse are the impulse entries of at least this multiple of the projected
impulse."""

NOISE_COST = True
"""A known constant push's candidates, and the held impulse's once back near upright, are also ranked by the encoder
noise's expected share of their cost at rest (``mjbalance.control.noise``): the table's entries differ there by a
factor of several, and some are not stable at rest with the filter in the loop."""

NEAR_REST_RAD = 0.05
NEAR_REST_RAD_S = 0.5
"""...once the estimated state is within 0.05 rad of the rest posture and every joint slower than 0.5 rad/s (the
noise's own jitter reaches 0.4 rad/s); earlier, in the recovery itself, the linearization at rest says little."""

HOLD_SETTLED_RAD = 0.15
"""During an impulse's hold, once the estimated state is this close (rad) to upright's rest (and every joint slower
than ``NEAR_REST_RAD_S``), the held controller is chosen once more, the zero-push entry among the candidates and the
noise's share of the cost counted: the largest impulse entries bring the robot back but shake it under the noise."""

DOOMED_RETRY = True
DOOMED_SIGMAS = 2.0
DOOMED_FLOOR = 0.8
"""When no candidate is predicted to hold the push staying at the estimated force, the choice is predicted once more
for the smallest force the estimate allows (``DOOMED_SIGMAS`` standard deviations below it, not below
``DOOMED_FLOOR`` x it), and taken if some candidate holds the push there: in a burst's first periods the estimate
overshoots, and a choice made for a push that nothing holds drifts the robot where the true one is lost too."""

BURST_ONSET_LEAD_S = C.CONTROL_PERIOD_S
"""The impulse hypotheses date a burst's start this long (s) before the period that first saw it (the push began
after the last period that saw none); dated at the detection, the hypothesis over-delivers the impulse."""

HOLD_KEEPS_BURST_GAINS = True
"""The held impulse's candidates include the gains the burst was resisted with (``_predicted_burst_impulse``): from
the state at the detected end, the chain's entries spread over its sizes can all be predicted to fall where the
burst's own choice recovers."""

BLIP_MERGE_S = 0.05
"""A burst that began within this long (s) after the estimator left ``none`` (a blip before it: the wrong site's
filter in the first periods, booked as a tiny impulse) is dated from that first departure in the impulse
hypotheses."""

KEEP_SAFE_IN_RECOVERY = True
"""During a known constant push's recovery (not yet near rest), the choice predicted again keeps the gains in use
while they are predicted to keep balance as well as any other candidate: a lower predicted cost alone does not
replace them (``predict.best_candidate``'s ``keep``)."""

IMPULSE_END_LAG_S = 0.06
"""How long (s) after an impulse's end the estimator sees it: the predicted impulse hypothesis switches to the
impulse entry then, as the controller will."""

BURST_NOT_IMPULSE_S = C.IMPULSE_DURATION_S + IMPULSE_END_LAG_S
"""A burst still on this long (s) after its detected start is no impulse of the paper's kind (0.1 s; its end would
have been seen ``IMPULSE_END_LAG_S`` after it): from then on it is looked up as the constant push it will be
declared at ``EstimatorConfig.impulse_max_s``, without the burst's cap and the impulse hypothesis."""

RESELECT_FRACTION = 0.03
"""The choice is predicted again when the estimated force moved by more than this fraction since the last one..."""

RESELECT_MIN_S = 0.05
"""...and at least this long (s) after it (the estimate settles within 0.1-0.3 s; each choice is one batch)."""

RESELECT_MAX_S = 0.1
"""...and, while the robot moves (a joint faster than ``RESELECT_MOVING_RAD_S``), at least this often (s): a
prediction from an early estimate can be wrong, and the state it leads to shows it."""

RESELECT_MOVING_RAD_S = 0.05
"""Joint speed (estimated, rad/s) above which the robot is not at rest for ``RESELECT_MAX_S``."""


LIMIT_MARGIN_RAD = C.REST_MARGIN_RAD
"""Default ``OnlineConfig.limit_margin_rad``: where the closed loop comes to rest, at least this far (rad) inside
every joint range. Every looked-up x_d is replaced by ``OnlineController.rest_target``, the desired state whose
closed loop rests at that posture (``equilibrium.equilibrium_posture``); clipping x_d into the ranges instead would
move the target, not the rest point. Where no such posture exists the table's x_d is kept."""

CONFIDENT_STD_FRACTION = 0.2
CONFIDENT_STD_N = 2.0
"""During a constant push the controller follows the estimate only while its standard deviation is below
0.2 |F| + 2 N; after a detected change the variance is raised and the estimate swings for about 0.1 s, so meanwhile
the last confident choice is held."""


@dataclass(frozen=True)
class OnlineConfig:
    """The online controller's own settings (the estimator's are in ``EstimatorConfig``).

    Attributes:
        hold_s: how long (s) the controller chosen for a detected impulse is held after the impulse ended.
        seed: seed of the encoder noise.
        burst_constant_cap: a burst's constant lookup uses at most this fraction of the constant frontier
            (``BURST_CONSTANT_CAP``; 1: no cap).
        limit_margin_rad: every desired state is replaced by the one whose closed loop rests at least this far
            inside every joint range under the believed push (``LIMIT_MARGIN_RAD``, ``rest_target``; 0: rests may
            touch a range).
        limit_guard: added to the feedback on the estimated state (``feedback.LimitGuard``); None: the feedback
            alone.
        predict_horizon_s: a constant push, a burst and a detected impulse get the table entry whose predicted
            closed loop, from the estimated state, is best (``mjbalance.control.predict``), simulated this far
            ahead (s); 0: the entry at the estimate, unpredicted.
        late_entries: the predicted choice also weighs the table's late entries (``mjbalance.synthesis.late``)
            from ``PREDICT_FLOOR`` to ``LATE_CEILING`` x the estimate, where the table has them; False: the table's
            constant entries only.
        guard_in_prediction: the predicted choice's simulations add ``limit_guard`` as the controller will (the
            guard changes what the impulse entries do near the knee's stop); False: the candidates' feedback alone.
        policy: ``rules`` (this module's) or ``score`` (``control.decide``: the one expected-score rule).
        decision: the ``score`` policy's settings (``decide.DecisionConfig``).
    """

    hold_s: float = 2.0
    seed: int = 0
    burst_constant_cap: float = BURST_CONSTANT_CAP
    limit_margin_rad: float = LIMIT_MARGIN_RAD
    limit_guard: LimitGuard | None = LimitGuard()
    predict_horizon_s: float = PREDICT_HORIZON_S
    late_entries: bool = True
    guard_in_prediction: bool = True
    policy: str = "rules"
    decision: DecisionConfig = DecisionConfig()

    def __post_init__(self) -> None:
        if self.policy not in POLICIES or not isinstance(self.decision, DecisionConfig):
            raise MjBalanceError(f"online policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        if not math.isfinite(self.hold_s) or self.hold_s < 0:
            raise MjBalanceError(f"online hold_s must be a finite number >= 0, got {self.hold_s!r}")
        if not (math.isfinite(self.limit_margin_rad) and 0 <= self.limit_margin_rad < 0.5):
            raise MjBalanceError(f"online limit_margin_rad must be in [0, 0.5), got {self.limit_margin_rad!r}")
        if self.limit_guard is not None and not isinstance(self.limit_guard, LimitGuard):
            raise MjBalanceError(f"online limit_guard must be a feedback.LimitGuard or None, got {self.limit_guard!r}")
        if not (math.isfinite(self.predict_horizon_s) and 0 <= self.predict_horizon_s <= 10):
            raise MjBalanceError(
                f"online predict_horizon_s must be in [0, 10] s (0: no prediction), got {self.predict_horizon_s!r}"
            )
        if not (math.isfinite(self.burst_constant_cap) and 0 < self.burst_constant_cap <= IMPULSE_FORCE_FACTOR):
            raise MjBalanceError(
                f"online burst_constant_cap must be in (0, {IMPULSE_FORCE_FACTOR}], got {self.burst_constant_cap!r}"
            )


_ONLINE_FIELDS = frozenset(f.name for f in fields(OnlineConfig))


class OnlineController(EstimatingController):
    """Estimator -> table lookup -> tau = -K (x_hat - x_d) for every case (a Python loop over the cases)."""

    def __init__(
        self,
        bm: BalanceModel,
        table: Any,
        config: OnlineConfig | None = None,
        estimator: EstimatorConfig | None = None,
    ) -> None:
        from mjbalance.control.table import PushTable, cached_table

        config = config or OnlineConfig()
        table = table if isinstance(table, PushTable) else cached_table(bm.name, table)
        foot = table.check_model(bm)  # a table for another model or foot is refused here
        super().__init__(bm, estimator or EstimatorConfig(), seed=config.seed, compensate=False,
                         kind_prior=table.kind_prior(bm))  # fmt: skip
        self.table = table
        self.foot = foot
        self.online = config
        self._none = self.table.lookup(bm, "impulse", 0.0, 1, site="head" if "head" in bm.site_names else None,
                                       height_m=None if "head" in bm.site_names else bm.com_height_m)  # fmt: skip
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._frontiers: dict[tuple[str, int], float] = {}
        self._rest_site = "head" if "head" in bm.site_names else bm.site_names[0]
        self.rest_posture = equilibrium_posture(bm, 0.0, self._rest_site, margin_rad=config.limit_margin_rad)
        self._rest_targets: dict[tuple, np.ndarray | None] = {}
        self.significant_sigma = SIGNIFICANT_SIGMA if bm.n_joints == 1 else SIGNIFICANT_SIGMA_LINKS
        self._predict_model = pinned_model(bm)
        self._prediction_guard = self.online.limit_guard if self.online.guard_in_prediction else None
        self.noise_costs = RestNoiseCost(bm, self.config, self._rest_state)
        """The encoder noise's cost rates at rest, shared by the rules and the decision rule."""
        self.rule = ScoreRule(self._rule_view(), config.decision) if config.policy == "score" else None

    def _rule_view(self) -> ControllerView:
        """What the decision rule reads of this controller (``decide.ControllerView``)."""
        return ControllerView(
            bm=self.bm,
            table=self.table,
            foot=self.foot,
            rest_site=self._rest_site,
            zero_gains=self._none.gains,
            rest_posture=self.rest_posture,
            predict_model=self._predict_model,
            prediction_guard=self._prediction_guard,
            lookup=partial(self._lookup, 0),
            rest_target=self.rest_target,
            upright_target=self._upright_target,
            rest_state=self._rest_state,
            noise_costs=self.noise_costs,
        )

    def reset_policy(self, n_cases: int) -> None:
        self._last_constant: list[tuple[np.ndarray, np.ndarray] | None] = [None] * n_cases
        self._held: list[tuple[float, int, str, float] | None] = [None] * n_cases
        self._predicted: list[tuple[tuple, float, float, tuple[np.ndarray, np.ndarray], bool] | None] = [None] * n_cases
        self.predictions = [0] * n_cases
        self._impulse_choice: list[tuple | None] = [None] * n_cases
        self._burst_gains: list[tuple[float, np.ndarray] | None] = [None] * n_cases
        self._onset: list[float | None] = [None] * n_cases
        """Per case: when the estimator last left ``none`` (s), None while it is there."""
        if self.rule is not None:
            self.rule.reset(n_cases)

    def _lookup(self, case: int, kind: str, size: float, direction: int, site: str) -> tuple[np.ndarray, np.ndarray]:
        """Entry for a push at ``site``; a site without entries uses the nearest site (by height) that has them,
        with the size scaled to the same moment about the ankle (F h / h_near), the quantity the lean depends on."""
        height = self.bm.site_height_m(site)
        key = (kind, round(size, 3), direction, round(height, 4))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        at = self.table.at_nearest_site(self.bm, kind, size, site)
        if at is None:
            return self._none.gains, np.zeros(2 * self.bm.n_joints)
        near, size_near = at
        try:
            e = self.table.lookup(self.bm, kind, size_near, direction, site=near)
        except TableError:
            # beyond the largest entry (or no entries that way): the largest balanced entry of that site
            es = self.table.balanced_entries(self.foot, kind, near, direction)
            if not es:
                return self._none.gains, np.zeros(2 * self.bm.n_joints)
            e = self.table.lookup(self.bm, kind, es[-1]["size"], direction, site=near)
        xd = e.desired_state
        if kind == "constant":  # rest inside the ranges under the push looked up (LIMIT_MARGIN_RAD)
            target = self.rest_target(e.gains, direction * size, site)
            xd = xd if target is None else target
        hit = (e.gains, xd)
        self._cache[key] = hit
        return hit

    def _update_held(self, case: int, est: PushEstimate) -> None:
        """Remember the impulse whose controller is held; a smaller one detected during the hold (the filter's
        rebound after a large impulse) does not replace it."""
        if est.phase != "impulse" or self.beliefs[case].detector.last_impulse_end_s != est.time_s:
            return
        new = (est.size, est.direction, est.site, est.time_s)
        held = self._held[case]
        if held is not None and est.time_s - held[3] <= self.online.hold_s and held[0] >= new[0]:
            return
        self._held[case] = new

    def _active_hold(self, case: int, time_s: float) -> tuple[float, int, str, float] | None:
        held = self._held[case]
        return held if held is not None and time_s - held[3] <= self.online.hold_s else None

    def choose(self, case: int, est: PushEstimate) -> tuple[np.ndarray, np.ndarray]:
        """Gains and desired state for one case's point estimate (module docstring); the detector's state and the
        bank's filters are read from the case's latest belief (``beliefs[case]``)."""
        phase = est.phase
        if phase not in ("burst", "constant"):
            self._predicted[case] = None  # a later push is predicted afresh
        held = self._active_hold(case, est.time_s)
        if phase in ("impulse", "none") and held is not None:
            # also when the detector went back to none during the hold: a blip after the impulse must not put the
            # zero-push entry on mid-recovery
            return self._held_choice(case, est, held)
        if phase == "impulse":
            phase = "none"
        confident = est.force_std_n <= CONFIDENT_STD_FRACTION * abs(est.force_n) + CONFIDENT_STD_N
        last = self._last_constant[case]
        if not confident and last is not None:
            # a constant push changed (a jump raised the variance): hold the last choice while the estimate
            # re-learns, also while it passes through zero (a reversal) or looks like a new burst
            return last
        if phase == "none" or est.direction == 0 or est.size == 0:
            self._last_constant[case] = None
            return self._none.gains, np.zeros(2 * self.bm.n_joints)
        if phase == "constant":
            choice = self._lookup(case, "constant", est.size, est.direction, est.site)
            if self.online.predict_horizon_s > 0:
                choice = self._predicted_choice(case, est, choice, est.size, est.direction, None)
            self._last_constant[case] = choice
            return choice
        self._last_constant[case] = None
        # burst
        force = abs(est.force_n)
        direction = 1 if est.force_n > 0 else -1
        projected = max(est.size, force * C.IMPULSE_DURATION_S)
        if held is not None and projected < held[0]:
            return self._held_choice(case, est, held)  # a smaller burst during the hold
        if force < self.significant_sigma * est.force_std_n or not self._sites_agree(case, direction):
            return self._none.gains, np.zeros(2 * self.bm.n_joints)  # not yet told from noise: stay upright
        return self._burst_choice_for(case, est, force, direction, projected)

    def _burst_choice_for(
        self, case: int, est: PushEstimate, force: float, direction: int, projected: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """A burst's controller once it is told from noise (module docstring, ``burst``)."""
        start = self.beliefs[case].detector.burst_start_s
        if est.time_s - start > BURST_NOT_IMPULSE_S:  # no impulse of the paper's kind: resisted as a constant push
            choice = self._lookup(case, "constant", force, direction, est.site)
            if self.online.predict_horizon_s > 0:
                choice = self._predicted_choice(case, est, choice, force, direction, None)
            return choice
        frontier = self._constant_frontier(est.site, direction)
        if force <= IMPULSE_FORCE_FACTOR * frontier:
            capped = min(force, self.online.burst_constant_cap * frontier)
            choice = self._lookup(case, "constant", capped, direction, est.site)
            if self.online.predict_horizon_s > 0:
                choice = self._predicted_choice(case, est, choice, force, direction, (capped, projected))
            return choice
        choice = self._lookup(case, "impulse", projected, direction, est.site)
        if self.online.predict_horizon_s > 0 and PREDICT_BURST_IMPULSE:
            return self._predicted_burst_impulse(case, est, choice, force, direction, projected)
        self._predicted[case] = None
        return choice

    def _predicted_burst_impulse(
        self,
        case: int,
        est: PushEstimate,
        choice: tuple[np.ndarray, np.ndarray],
        force_n: float,
        direction: int,
        projected_ns: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A burst taken as an impulse: the impulse entry (``choice``, the entry at the projected size, first; then up
        to ``PREDICT_CANDIDATES`` from ``BURST_IMPULSE_FLOOR`` x it up) whose predicted closed loop is best when the
        push goes on at the estimate until 0.1 s after the burst's detected start and then stops. Chosen again when
        the projected impulse moves by ``RESELECT_FRACTION`` or the last choice was predicted to fall, never sooner
        than ``RESELECT_MIN_S``."""
        key = ("burst-impulse", direction, est.site)
        last = self._last_prediction(case, key, projected_ns, est, every_max_s=False)
        if last is not None:
            return last
        n, site = self.bm.n_joints, est.site
        options = [choice]
        for g in self._candidate_gains("impulse", direction, site, BURST_IMPULSE_FLOOR * projected_ns):
            options.append((g, self._upright_target(g)))
        safe = True
        if len(options) > 1:
            ending, _ = self._impulse_ending(case, est, force_n, direction)
            rest = Hypothesis(ending, np.concatenate([self.rest_posture, np.zeros(n)]))
            best, safe = self._best_recovery([Candidate(g, x) for g, x in options], [rest], est)
            choice = options[best]
            self.predictions[case] += 1
        self._predicted[case] = (key, projected_ns, est.time_s, choice, safe)
        self._burst_gains[case] = (self.beliefs[case].detector.burst_start_s, choice[0])
        return choice

    def _last_prediction(
        self, case: int, key: tuple, size: float, est: PushEstimate, every_max_s: bool
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The last predicted choice under ``key`` if it still stands, else None (choose again): again when ``size``
        moved by ``RESELECT_FRACTION`` or the last choice was predicted to fall, with ``every_max_s`` also every
        ``RESELECT_MAX_S`` while the robot moves; never sooner than ``RESELECT_MIN_S``."""
        last = self._predicted[case]
        if last is None or last[0] != key:
            return None
        age = est.time_s - last[2]
        again = abs(size - last[1]) > RESELECT_FRACTION * last[1] or not last[4]
        if every_max_s:
            moving = float(np.max(np.abs(est.qd))) > RESELECT_MOVING_RAD_S
            again = again or (moving and age >= RESELECT_MAX_S)
        return last[3] if age < RESELECT_MIN_S or not again else None

    def _impulse_ending(self, case: int, est: PushEstimate, force_n: float, direction: int) -> tuple[Push, float]:
        """The rest of a burst as an impulse of the paper's kind: ``force_n`` until 0.1 s after the burst's start
        (``BURST_ONSET_LEAD_S`` before its detected start; at least one control period), and that remaining time
        (s)."""
        start = self.beliefs[case].detector.burst_start_s
        onset = self._onset[case]
        if onset is not None and start - onset <= BLIP_MERGE_S:  # a blip just before: the push began with it
            start = onset
        start -= BURST_ONSET_LEAD_S
        remaining = max(start + C.IMPULSE_DURATION_S - est.time_s, C.CONTROL_PERIOD_S)
        return Push("impulse", force_n * remaining, direction, est.site, duration_s=remaining), remaining

    def _upright_target(self, gains: np.ndarray) -> np.ndarray:
        """The desired state ``policy`` gives upright gains: their rest target under no push (upright if none)."""
        target = self.rest_target(gains)
        return np.zeros(2 * self.bm.n_joints) if target is None else target

    def _predicted_choice(
        self,
        case: int,
        est: PushEstimate,
        choice: tuple[np.ndarray, np.ndarray],
        force_n: float,
        direction: int,
        burst: tuple[float, float] | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The candidate whose predicted closed loop is best (module docstring); ``choice`` (the
        entry at the estimate) is the first candidate. ``burst``: (capped force, projected impulse) while the kind
        is not known, which adds the impulse hypothesis and candidates; None for a known constant push."""
        key = ("burst" if burst else "constant", direction, est.site)
        last = self._last_prediction(case, key, force_n, est, every_max_s=True)
        if last is not None:
            return last
        first = choice
        prev = self._predicted[case]
        keep = (
            prev[3]
            if KEEP_SAFE_IN_RECOVERY and burst is None and prev is not None and prev[0] == key and prev[4]
            else None
        )
        choice, safe, kept = self._predict_options(case, est, first, force_n, direction, burst, keep)
        lower = max(force_n - DOOMED_SIGMAS * est.force_std_n, DOOMED_FLOOR * force_n)
        if not kept and DOOMED_RETRY and lower < (1 - RESELECT_FRACTION) * force_n:
            # nothing holds the push at the estimate: choose for the smallest force the estimate allows
            retry, retry_safe, retry_kept = self._predict_options(case, est, first, lower, direction, burst)
            if retry_kept:
                choice, safe = retry, retry_safe
        self._predicted[case] = (key, force_n, est.time_s, choice, safe)  # not safe: predicted again soon
        return choice

    def _predict_options(
        self,
        case: int,
        est: PushEstimate,
        choice: tuple[np.ndarray, np.ndarray],
        force_n: float,
        direction: int,
        burst: tuple[float, float] | None,
        keep: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[tuple[np.ndarray, np.ndarray], bool, bool]:
        """One prediction of ``_predicted_choice`` for a push of ``force_n``: the best candidate, whether it keeps
        balance under every hypothesis, and whether any candidate keeps it under the push staying."""
        pb, site = self._predict_model, est.site
        n = pb.n_joints
        sizes = [force_n] if burst is None else sorted({burst[0], force_n})
        options = [choice]
        late = burst is None or not LATE_BURST_FRONTIER or force_n <= self._constant_frontier(site, direction)
        for f in sizes:
            late_gains = self._late_gains(direction, site, PREDICT_FLOOR * f, LATE_CEILING * f) if late else []
            for entry_gains in self._candidate_gains("constant", direction, site, PREDICT_FLOOR * f) + late_gains:
                target = self.rest_target(entry_gains, direction * f, site)
                if target is not None:
                    options.append((entry_gains, target))
        hypotheses = [Hypothesis(Push("constant", force_n, direction, site),
                                 self._rest_state(direction * force_n, site))]  # fmt: skip
        if burst is not None:  # the impulse entry as a candidate, and the push ending 0.1 s after its onset
            imp_gains, _ = self._lookup(case, "impulse", burst[1], direction, site)
            impulse_choice = (imp_gains, self._upright_target(imp_gains))
            options.append(impulse_choice)
            ending, remaining = self._impulse_ending(case, est, force_n, direction)
            upright_rest = np.concatenate([self.rest_posture, np.zeros(n)])
            hypotheses.append(Hypothesis(ending, upright_rest, remaining + IMPULSE_END_LAG_S,
                                         Candidate(*impulse_choice)))  # fmt: skip
        safe, kept = True, True
        if len(options) > 1:
            p = predict(pb, [Candidate(g, x) for g, x in options], hypotheses, est.q, est.qd,
                        self.online.predict_horizon_s, self._prediction_guard)  # fmt: skip
            extra = None
            near_rest = burst is None and self._near_rest(est, hypotheses[0].rest_state)
            if NOISE_COST and near_rest:
                # a known push, the robot near its rest: the encoder noise's share of each one's cost there
                rates = [self.noise_costs.rate(g, direction * force_n, site) for g, _ in options]
                extra = self.online.predict_horizon_s * np.array(rates)
            incumbent = None
            if keep is not None and not near_rest:  # mid-recovery: a lower predicted cost alone does not switch
                incumbent = next((i for i, (g, _) in enumerate(options) if np.array_equal(g, keep[0])), None)
            best = best_candidate(p, np.arange(len(hypotheses)) == 0, extra, incumbent)
            choice, safe = options[best], bool(p.survived[best] == len(hypotheses))
            kept = bool(np.any(~p.failed[:, 0]))
            self.predictions[case] += 1
        return choice, safe, kept

    def _held_choice(self, case: int, est: PushEstimate, held: tuple[float, int, str, float]) -> tuple:
        """The controller of the held impulse: its entry, or with ``predict_horizon_s`` the predicted one. The same
        during the whole hold, also while a smaller burst (the filter's rebound) is seen."""
        choice = self._lookup(case, "impulse", held[0], held[1], held[2])
        if self.online.predict_horizon_s > 0:
            choice = self._predicted_impulse(case, est, held, choice)
        return choice

    def _predicted_impulse(
        self, case: int, est: PushEstimate, held: tuple[float, int, str, float], choice: tuple[np.ndarray, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """After a detected impulse: the impulse entry (of the whole chain, ``PREDICT_CANDIDATES`` spread over it,
        and ``choice``, the entry at the estimated size, first) whose predicted recovery from the estimated state,
        with no push, is best. The estimated size is rough (the integral runs until the end is seen), the state
        reached is what counts. Predicted once per impulse, and again while the choice is predicted to fall."""
        n = self.bm.n_joints
        upright_rest = np.concatenate([self.rest_posture, np.zeros(n)])
        settled = NOISE_COST and self._near_rest(est, upright_rest, HOLD_SETTLED_RAD)
        last = self._impulse_choice[case]
        if last is not None and last[0] == held and (last[4] or not settled):
            if last[3] or est.time_s - last[1] < RESELECT_MAX_S:
                return last[2]
        options = [choice] + [(g, np.zeros(2 * n)) for g in self._candidate_gains("impulse", held[1], held[2])]
        resisted = self._burst_gains[case]
        if HOLD_KEEPS_BURST_GAINS and resisted is not None and resisted[0] == self.beliefs[case].detector.burst_start_s:
            options.insert(1, (resisted[1], np.zeros(2 * n)))  # the gains this burst was resisted with
        if settled:  # back near upright: the zero-push entry too, and the noise's share of each one's cost
            options.append((self._none.gains, np.zeros(2 * n)))
        safe = True
        if len(options) > 1:
            cands = []
            for g, _ in options:  # the desired state ``policy`` will use: the rest target of the gains, no push
                cands.append(Candidate(g, self._upright_target(g)))
            extra = None
            if settled:
                rates = [self.noise_costs.rate(g, 0.0, self._rest_site) for g, _ in options]
                extra = self.online.predict_horizon_s * np.array(rates)
            best, safe = self._best_recovery(cands, [Hypothesis(None, upright_rest)], est, extra)
            choice = options[best]
            self.predictions[case] += 1
        self._impulse_choice[case] = (held, est.time_s, choice, safe, settled)
        return choice

    def _best_recovery(
        self, cands: list[Candidate], hypotheses: list[Hypothesis], est: PushEstimate, extra=None
    ) -> tuple[int, bool]:
        """The best candidate for an impulse's recovery (``best_candidate``, the joint-limit guard in the prediction
        as the controller adds it) and whether it keeps balance under every hypothesis."""
        p = predict(self._predict_model, cands, hypotheses, est.q, est.qd, self.online.predict_horizon_s,
                    self._prediction_guard)  # fmt: skip
        best = best_candidate(p, extra_cost=extra)
        return best, bool(p.survived[best] == len(hypotheses))

    def _candidate_gains(self, kind: str, direction: int, site: str, floor: float = 0.0) -> list[np.ndarray]:
        """Gains of up to ``PREDICT_CANDIDATES`` balanced ``kind`` entries of size ``floor`` and up (a size at
        ``site``; at the nearest site with entries, scaled to the same ankle moment), spread evenly in size."""
        at = self.table.at_nearest_site(self.bm, kind, floor, site)
        if at is None:
            return []
        near, floor_near = at
        return self._spread_gains(self.table.balanced_entries(self.foot, kind, near, direction), floor_near)

    def _late_gains(self, direction: int, site: str, floor: float, ceiling: float = math.inf) -> list[np.ndarray]:
        """Gains of up to ``PREDICT_CANDIDATES`` balanced late entries (``mjbalance.synthesis.late``) of force
        ``floor`` to ``ceiling`` (N at ``site``), from the nearest site that has them (the forces scaled to the same
        ankle moment), spread evenly in force; none without ``OnlineConfig.late_entries`` or where the table has
        none that way."""
        if not self.online.late_entries:
            return []
        at = self.table.at_nearest_site(self.bm, "late", floor, site, direction)
        if at is None:
            return []
        near, floor_near = at
        at_ceiling = self.table.at_nearest_site(self.bm, "late", ceiling, site, direction)
        ceiling_near = math.inf if at_ceiling is None else at_ceiling[1]
        es = self.table.late_entries(self.foot, near, direction)
        return self._spread_gains([e for e in es if e["size"] <= ceiling_near], floor_near)

    @staticmethod
    def _spread_gains(entries: list[dict], floor: float) -> list[np.ndarray]:
        """The gains of the ``entries`` of size ``floor`` and up, at most ``PREDICT_CANDIDATES`` of them spread
        evenly in size (``table.spread_by_size``)."""
        es = spread_by_size([e for e in entries if e["size"] >= floor], PREDICT_CANDIDATES)
        return [np.asarray(e["gains"], float) for e in es]

    def _near_rest(self, est: PushEstimate, rest_state: np.ndarray, within_rad: float = NEAR_REST_RAD) -> bool:
        """Whether the estimated state is within ``within_rad`` of ``rest_state``'s angles and every estimated joint
        speed below ``NEAR_REST_RAD_S`` (where the noise's share of the cost is what tells gains apart)."""
        n = self.bm.n_joints
        close = np.max(np.abs(est.q - rest_state[:n])) <= within_rad
        return bool(close and np.max(np.abs(est.qd)) <= NEAR_REST_RAD_S)

    def _rest_state(self, force_n: float, site: str) -> np.ndarray:
        """The state (2n,) the closed loop should rest at under ``force_n`` at ``site``: the least-effort posture
        ``limit_margin_rad`` inside the ranges (upright's rest posture where there is none)."""
        q = cached_equilibrium_posture(self.bm.name, float(force_n), site, self.online.limit_margin_rad)
        q = self.rest_posture if q is None else q
        return np.concatenate([q, np.zeros(self.bm.n_joints)])

    def _sites_agree(self, case: int, direction: int) -> bool:
        """Whether no filter of the bank that is at all likely (``AGREE_MIN_PROBABILITY``) sees a significant push
        the other way: in a burst's first periods the head's and the hip's filters of two_link can both be
        confident of opposite signs, and the likelier one is the wrong one for some periods (module docstring)."""
        sites = self.beliefs[case].sites
        if len(sites) < 2:
            return True
        for s in sites:
            sure_other_way = -direction * s.force_n > self.significant_sigma * s.force_std_n
            if s.probability >= AGREE_MIN_PROBABILITY and sure_other_way:
                return False
        return True

    def _constant_frontier(self, site: str, direction: int) -> float:
        """The largest balanced constant entry at the site with entries nearest to ``site`` (0 if none)."""
        key = (site, direction)
        if key not in self._frontiers:
            near = self.table.nearest_site(self.bm, "constant", self.bm.site_height_m(site))
            es = self.table.balanced_entries(self.foot, "constant", near, direction) if near else []
            self._frontiers[key] = es[-1]["size"] if es else 0.0
        return self._frontiers[key]

    def rest_target(self, gains: np.ndarray, force_n: float = 0.0, site: str | None = None) -> np.ndarray | None:
        """``equilibrium.rest_desired_state`` at ``limit_margin_rad`` under ``force_n`` at ``site`` (default: no
        push), the force rounded to ``noise.REST_FORCE_STEP_N`` and the result cached per gain set; None when no
        such posture exists (the caller keeps the table's x_d)."""
        site = site or self._rest_site
        force = rest_force(force_n)
        key = (gains.tobytes(), force, site)
        if key not in self._rest_targets:
            self._rest_targets[key] = rest_desired_state(self.bm, gains, force, site, self.online.limit_margin_rad)
        return self._rest_targets[key]

    def policy(self, case: int, belief: PushBelief) -> np.ndarray:
        """Torques (before clipping) from the case's belief: the gains and desired state ``choose`` gives its point
        estimate, the rest target under a small push the estimate sees within the dead band, the joint-limit
        guard."""
        if self.rule is not None:  # the expected-score policy (control.decide)
            tau = self.rule.torques(case, belief)
            self.predictions[case] = len(self.rule.decisions[case])  # one prediction batch per re-plan
            guard = self.online.limit_guard
            return tau if guard is None else tau + guard.torques(belief.q, belief.qd, self.bm.joint_range_rad)
        est = belief.estimate
        self._update_held(case, est)
        if est.phase == "none":
            self._onset[case] = None
        elif self._onset[case] is None:
            self._onset[case] = est.time_s
        gains, xd = self.choose(case, est)
        if not np.any(xd):  # upright: rest inside the ranges (LIMIT_MARGIN_RAD), under a small push if one is seen
            band = belief.detector.dead_band_n
            small = self.significant_sigma * est.force_std_n <= abs(est.force_n) <= band
            target = self.rest_target(gains, est.force_n if small else 0.0, est.site)
            xd = xd if target is None else target
        tau = -gains @ (np.concatenate([est.q, est.qd]) - xd)
        if self.online.limit_guard is not None:
            tau = tau + self.online.limit_guard.torques(est.q, est.qd, self.bm.joint_range_rad)
        return tau


def online_controller(
    bm: BalanceModel,
    push: Any = None,
    table: str | Path | Any | None = None,
    noise_deg: float | None = None,
    estimator: EstimatorConfig | None = None,
    **options: Any,
) -> OnlineController:
    """The online controller (the ``push`` argument is ignored: the controller must estimate it). ``options`` that
    name an ``OnlineConfig`` field set it (``seed``, ``limit_guard``, ...); the others are other controllers'."""
    est = estimator or EstimatorConfig()
    if noise_deg is not None:
        est = EstimatorConfig(**{**est.__dict__, "noise_deg": float(noise_deg)})
    config = OnlineConfig(**{k: v for k, v in options.items() if k in _ONLINE_FIELDS})
    return OnlineController(bm, table, config, est)
