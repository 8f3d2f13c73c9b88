"""The paper's gain optimization (section 1.2): every entry of K for one push, over its five push cases.

For one push (model, foot, kind, site, direction, size p):

- **Cases.** Impulse: five pushes of size p/5, 2p/5, ..., p from upright at rest, desired state upright.
  Constant: the push of size p acting throughout, from five initial postures k/5 of the way from upright to the
  equilibrium x_d (k = 0..4: upright included, x_d itself left out since it costs nothing), desired state x_d
  (``mjbalance.core.equilibrium``). The paper says "five initial states ... including the posture where the robot stands
  straight" without giving the others; evenly spaced is our choice.
- **Cost.** The paper's eq. (3/6/9) summed over ``horizon_s`` (default 3 s, our choice: the paper gives no horizon;
  3 s covers the push and the recovery of every model; with 2 s, gains that drift slowly into a joint limit between
  2 and 3 s looked balanced to the optimizer) and over the five cases, plus,
  for each case that fails (a joint leaves its range, i.e. the paper's violated state constraint, or the robot falls),
  ``P (1 + remaining/horizon)`` with P = ``fall_penalty`` x the torque cost of every joint saturated for the whole
  horizon (more than any balanced case's torque cost), and ``remaining`` the time left after the failure, the
  joint-limit crossing interpolated between control samples so that it varies continuously with the gains: the
  optimizer is pulled toward failing later, and then not at all.
  ``extra_penalty(bm, result)`` (per case, e.g. foot-aware terms) is added when given; the cases are then recorded.
- **Optimizer.** SQP as in the paper (SNOPT is proprietary; SciPy's SLSQP), on scaled variables z = K / S with
  S_ij = max(|K_lqr,ij|, 0.1 max_j |K_lqr,ij|) (every gain of order 1), bounds |z| <= ``bound``, the objective
  divided by its starting value, at most ``maxiter`` iterations. The gradient is a forward finite difference
  (step ``fd_step`` in z) computed as **one** batched ``simulate`` call of all perturbed gain sets x all cases.
- **Start (continuation).** The paper starts from the LQR gains and each size from the previous size's optimum; we
  evaluate both (in one batch) and start from the better, so an entry is never worse than LQR on its own cases.
  The result is the best point evaluated (SLSQP may end on a worse one after a failed line search).
- **Weighted-LQR starts** (``lqr_starts`` > 0, our addition): the paper's LQR is one point of a family of
  stabilizing gains. Before SLSQP, ``lqr_starts`` LQR gains with random diagonal weights (log-uniform, state weights
  10^-1.5..10^2 and torque weights 10^-1.5..10^1.5 times the paper's) are evaluated on the entry's cases in one batch,
  then ``lqr_starts`` more with the best one's weights perturbed (0.25 decades, log-normal); the best of these joins
  the other starts. SLSQP with finite differences is local and stalls on the fall-penalty plateau beyond the
  frontier; a start that already keeps more cases balanced moves the frontier (measured: three_link and four_link
  impulses at the head, see ``data/tables/README.md``). Seeded by ``start_seed``, so a table is reproducible.
- **Stiff-joint start** (``stiff_joints``, our addition): the LQR with the angles of the given joints weighted
  ``STIFF_ANGLE_WEIGHT`` times the paper's joins the starts (``lqr_stiff``). three_link and four_link stand with the
  knee 0.01 rad from its stop (the paper's range starts at -0.01 rad); the paper's LQR lets a -x push bend it past
  the stop at once (LQR max 0.44 N.s on three_link), and SLSQP from it stalls on the fall-penalty plateau. With the
  knee held stiff the same LQR family keeps far larger pushes (``data/tables/README.md``). A smaller model's gains
  lifted onto the bigger body (``lift_gains``) do not do this: they are unstable at the control period there.
- **Differential-evolution start** (``de_generations`` > 0, our addition): SciPy's ``differential_evolution``
  (``vectorized``: each generation's whole population x all cases is one batched ``simulate``), its population of
  ``de_population`` drawn around the best of the starts above (``de_spread`` in z, that start itself included,
  seeded by ``start_seed``), within the same bounds, for at most ``de_generations`` generations, stopped early once
  its best set keeps every case balanced over the horizon; SLSQP then starts from its best (``started_from``
  ``de:<start>``). Beyond a frontier where SLSQP and every start above stall (three_link's +x head impulses at
  16.05 N.s after 96 weighted-LQR starts), a population crosses the fall-penalty plateau that a local method
  cannot (``data/tables/README.md``).
- **Local stability** (``max_radius``, our addition): the spectral radius of A - B K where the gains hold the robot
  at rest (the control-period linearization, ``lqr.linearize``: upright for an impulse; for a constant push the
  gains' own ``lqr.closed_loop_equilibrium`` under the push, with the static torques) must not exceed
  ``max_radius`` (0.999). Gains above it add ``P (1 + 100 (radius - max_radius))`` per
  gain set, P the fall penalty (the radius is continuous in K, so the gradient points back). Without it the
  optimizer accepted gains with an eigenvalue below -1 that balance for 3 s while swinging at half the control rate,
  held by the torque limits (measured: three_link's pinned head impulse entries of 11.76 to 16.55 N.s, radius
  1.007 to 2.84), which never come to rest. ``max_radius`` 0 turns the term off (the tables made before it).
- **Check.** The result's cases are simulated again over ``verify_horizon_s`` (6 s, the max-push horizon) with the
  max push's rest test (every joint's RMS speed below ``sim.REST_SPEED_RAD_S`` over the last ``rest_window_s``);
  ``all_balanced`` is that, and the radius within ``max_radius``. The entry records ``closed_loop_radius``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import scipy.optimize

from mjbalance.core.equilibrium import desired_state
from mjbalance.core.lqr import radius_function, solve_lqr
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, SimResult, check_gains, simulate
from mjbalance.errors import MjBalanceError

N_CASES = 5
"""The paper's five push cases per optimization."""
FALL_PENALTY = 1.0
"""Weight of the per-failed-case penalty, in units of the torque cost of all joints saturated for the horizon
(an upper bound of a balanced case's torque cost), so any failure costs more than any balanced case's torque."""
GAIN_SCALE_FLOOR = 0.1
"""Scale of a gain relative to the largest LQR gain of its row, for gains that LQR sets near zero."""

OPTIMIZERS: tuple[str, ...] = ("slsqp", "exact", "shooting")
"""How an entry's gains are found: this module's SLSQP, ``synthesis.exact`` (IPOPT, multiple shooting) or
``synthesis.shooting`` (SLSQP on exact single-shooting gradients)."""
MAX_RADIUS = 0.999
"""Largest closed-loop spectral radius at the desired state an optimized entry may have (module docstring)."""
STABILITY_PENALTY_SLOPE = 100.0
"""Growth of the stability penalty per unit of radius above ``max_radius``, in fall penalties."""

ExtraPenalty = Callable[[BalanceModel, SimResult], np.ndarray]


@dataclass(frozen=True)
class OptimizeConfig:
    """Settings of one optimization (every choice the paper leaves open, see the module docstring)."""

    horizon_s: float = 3.0
    verify_horizon_s: float = 6.0
    rest_window_s: float = 0.5
    max_radius: float = MAX_RADIUS
    maxiter: int = 12
    fd_step: float = 1e-3
    ftol: float = 1e-4
    bound: float = 6.0
    fall_penalty: float = FALL_PENALTY
    nthread: int = 1
    lqr_starts: int = 0
    start_seed: int = 0
    stiff_joints: tuple[str, ...] = ()
    """Joints held stiff by the ``lqr_stiff`` start (module docstring); empty: no such start."""
    de_generations: int = 0
    """Most generations of the differential-evolution start (module docstring); 0: no such start."""
    de_population: int = 100
    """Gain sets per differential-evolution generation (one batch)."""
    de_spread: float = 0.3
    """Standard deviation, in scaled gains z, of the first population around the best start."""
    optimizer: str = "slsqp"
    """``slsqp`` (this module: finite differences of the simulated cost) or ``exact`` (``synthesis.exact``: IPOPT on
    the closed loop's exact derivatives, with ``exact.ExactConfig``'s defaults) or ``shooting``
    (``synthesis.shooting``: SLSQP on the exact gradient of the rolled-out closed loop, ``ShootingConfig``'s)."""

    def __post_init__(self) -> None:
        for name in ("horizon_s", "verify_horizon_s", "fd_step", "ftol", "bound"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise MjBalanceError(f"optimize {name} must be a finite number > 0, got {v!r}")
        if self.maxiter < 1:
            raise MjBalanceError(f"optimize maxiter must be >= 1, got {self.maxiter}")
        if self.lqr_starts < 0:
            raise MjBalanceError(f"optimize lqr_starts must be >= 0, got {self.lqr_starts}")
        if self.de_generations < 0:
            raise MjBalanceError(f"optimize de_generations must be >= 0 (0: no such start), got {self.de_generations}")
        if self.de_population < 5:
            raise MjBalanceError(f"optimize de_population must be >= 5, got {self.de_population}")
        if not (math.isfinite(self.de_spread) and self.de_spread > 0):
            raise MjBalanceError(f"optimize de_spread must be a finite number > 0, got {self.de_spread!r}")
        if isinstance(self.stiff_joints, str) or len(set(self.stiff_joints)) != len(self.stiff_joints):
            raise MjBalanceError(f"optimize stiff_joints must be distinct joint names, got {self.stiff_joints!r}")
        if not (math.isfinite(self.rest_window_s) and 0 <= self.rest_window_s <= self.verify_horizon_s):
            raise MjBalanceError(
                f"optimize rest_window_s must be within 0..verify_horizon_s, got {self.rest_window_s!r}"
            )
        if not (math.isfinite(self.max_radius) and self.max_radius >= 0):
            raise MjBalanceError(f"optimize max_radius must be >= 0 (0: no stability term), got {self.max_radius!r}")
        if self.optimizer not in OPTIMIZERS:
            raise MjBalanceError(f"unknown optimizer {self.optimizer!r}; valid: {', '.join(OPTIMIZERS)}")
        if self.optimizer != "slsqp" and (self.lqr_starts or self.de_generations):
            raise MjBalanceError(f"the {self.optimizer} optimizer has its own starts: no lqr_starts or de_generations")

    def describe(self) -> dict:
        """The settings a table records (the start search only when it is on, so older records stay equal)."""
        d = asdict(self)
        if not self.lqr_starts:
            d.pop("lqr_starts")
        if not (self.lqr_starts or self.de_generations):
            d.pop("start_seed")  # it seeds both searches
        if self.stiff_joints:
            d["stiff_joints"] = list(self.stiff_joints)
        else:
            d.pop("stiff_joints")
        if not self.de_generations:
            for k in ("de_generations", "de_population", "de_spread"):
                d.pop(k)
        if self.optimizer == "slsqp":
            d.pop("optimizer")
        else:
            from mjbalance.synthesis.exact_config import ExactConfig, ShootingConfig

            for k in ("maxiter", "fd_step", "ftol", "bound"):  # SLSQP's alone
                d.pop(k)
            if self.optimizer == "exact":
                d["exact"] = ExactConfig().describe()
            else:
                d["shooting"] = ShootingConfig().describe()
        return d


@dataclass(frozen=True)
class PushCases:
    """The five cases of one optimization: pushes, initial angles (5, n) and the desired state (2n,)."""

    pushes: tuple[Push, ...]
    q0: np.ndarray
    desired_state: np.ndarray


def push_cases(bm: BalanceModel, push: Push) -> PushCases:
    """The paper's five cases for ``push`` (see the module docstring)."""
    n = bm.n_joints
    if push.kind == "impulse":
        pushes = tuple(push.scaled(push.size * (k + 1) / N_CASES) for k in range(N_CASES))
        return PushCases(pushes, np.zeros((N_CASES, n)), np.zeros(2 * n))
    xd = desired_state(bm, push)
    q0 = np.array([xd[:n] * k / N_CASES for k in range(N_CASES)])
    return PushCases(tuple([push] * N_CASES), q0, xd)


@dataclass
class Evaluation:
    """Penalized cost of each gain set and whether all its cases balanced."""

    cost: np.ndarray
    raw_cost: np.ndarray
    balanced: np.ndarray
    case_failed: np.ndarray
    fail_reason: list[list[str]]
    closed_loop_radius: np.ndarray | None = None


def fall_penalty_nm2s(bm: BalanceModel, horizon_s: float, weight: float = FALL_PENALTY) -> float:
    """Penalty per failed case: ``weight`` x the torque cost of every joint saturated over the whole horizon."""
    from mjbalance import constants as C

    return weight * C.TORQUE_COST_WEIGHT * horizon_s * float(np.sum(bm.torque_limit_nm**2))


def crossing_time_s(bm: BalanceModel, res: SimResult) -> np.ndarray:
    """Per case: when it failed, with a joint-limit failure interpolated between control samples (continuous in
    the gains, unlike the sampled failure time); the horizon's end for cases that did not fail."""
    from mjbalance import constants as C

    t_end = float(res.time_s[-1])
    out = np.where(res.failed, np.nan_to_num(res.fail_time_s, nan=t_end), t_end)
    if res.q is None:
        return out
    lo, hi = bm.joint_range_rad[:, 0], bm.joint_range_rad[:, 1]
    for i in np.nonzero(res.failed)[0]:
        if not res.fail_reason[i].startswith("joint_limit:"):
            continue
        k = int(round(res.fail_time_s[i] / C.CONTROL_PERIOD_S))
        if k < 1:
            continue
        q1, q0 = res.q[i, k], res.q[i, k - 1]
        ex1 = np.maximum(q1 - hi, lo - q1)
        ex0 = np.maximum(q0 - hi, lo - q0)
        j = int(np.argmax(ex1))
        if ex1[j] > 0 and ex0[j] <= 0 and np.isfinite(ex1[j]):
            out[i] = res.time_s[k] - C.CONTROL_PERIOD_S * ex1[j] / (ex1[j] - ex0[j])
    return out


def penalized_case_costs(bm: BalanceModel, res: SimResult, horizon_s: float, fall_penalty: float) -> np.ndarray:
    """Per case: the paper's cost, plus ``P (1 + remaining / horizon)`` for a failed case (P from
    ``fall_penalty_nm2s``, ``remaining`` the time left after ``crossing_time_s``)."""
    p_fall = fall_penalty_nm2s(bm, horizon_s, fall_penalty)
    remaining = np.clip(horizon_s - crossing_time_s(bm, res), 0.0, horizon_s) / horizon_s
    return np.nan_to_num(res.cost, nan=0.0) + np.where(res.failed, p_fall * (1.0 + remaining), 0.0)


def evaluate_gains(
    bm: BalanceModel,
    gains: np.ndarray,
    cases: PushCases,
    horizon_s: float,
    fall_penalty: float = FALL_PENALTY,
    nthread: int = 1,
    extra_penalty: ExtraPenalty | None = None,
    rest_window_s: float = 0.0,
    radius_of: Callable[[np.ndarray], np.ndarray] | None = None,
    max_radius: float = 0.0,
) -> Evaluation:
    """Simulate every gain set in ``gains`` (m, n, 2n) on every case in ONE batch; sum the penalized cost per set.

    Each failed case adds ``P (1 + remaining / horizon)`` with P from ``fall_penalty_nm2s`` and ``remaining`` the
    time left after the failure (``crossing_time_s``, continuous in the gains for joint-limit failures). With
    ``rest_window_s`` a case must also be at rest at the end (``SimConfig``). With ``radius_of`` (gains -> closed-loop
    radius, ``lqr.radius_function``) and ``max_radius`` > 0, a set whose radius exceeds it (or has none) adds the
    stability penalty and is not balanced.
    """
    k = np.asarray(gains, float)
    m, c = k.shape[0], len(cases.pushes)
    kk = np.repeat(k, c, axis=0)
    pushes = list(cases.pushes) * m
    q0 = np.tile(cases.q0, (m, 1))
    ctrl = LinearFeedback(gains=kk, desired_state=cases.desired_state)
    cfg = SimConfig(horizon_s=horizon_s, nthread=nthread, record=True, stop_on_failure=True,
                    rest_window_s=rest_window_s)  # fmt: skip
    res = simulate(bm, ctrl, pushes, q0=q0, cost_reference=cases.desired_state, config=cfg)
    p_fall = fall_penalty_nm2s(bm, horizon_s, fall_penalty)
    per_case = penalized_case_costs(bm, res, horizon_s, fall_penalty)
    if extra_penalty is not None:
        per_case = per_case + np.asarray(extra_penalty(bm, res), float).reshape(-1)
    failed = res.failed.reshape(m, c)
    reasons = [res.fail_reason[i * c : (i + 1) * c] for i in range(m)]
    cost = per_case.reshape(m, c).sum(axis=1)
    radius = np.full(m, np.nan)
    stable = np.ones(m, dtype=bool)
    if radius_of is not None:
        radius = np.asarray(radius_of(k), float)
        if max_radius > 0:
            excess = np.nan_to_num(radius - max_radius, nan=1.0)
            stable = excess <= 0
            cost = cost + np.where(stable, 0.0, p_fall * (1.0 + STABILITY_PENALTY_SLOPE * excess))
    return Evaluation(
        cost=cost,
        raw_cost=res.cost.reshape(m, c).sum(axis=1),
        balanced=~failed.any(axis=1) & stable,
        case_failed=failed,
        fail_reason=reasons,
        closed_loop_radius=radius,
    )


@dataclass
class OptimizeResult:
    """One optimized entry: the record a push table keeps."""

    gains: np.ndarray
    desired_state: np.ndarray
    cost: float
    lqr_cost: float
    start_cost: float
    started_from: str
    iterations: int
    evaluations: int
    gain_sets_simulated: int
    batches: int
    wall_time_s: float
    status: str
    all_balanced: bool
    lqr_balanced: bool
    fail_reasons: list[str] = field(default_factory=list)
    closed_loop_radius: float | None = None

    def record(self) -> dict:
        """JSON-ready record."""
        return {
            "gains": np.round(self.gains, 8).tolist(),
            "desired_state": np.round(self.desired_state, 10).tolist(),
            "cost": self.cost,
            "lqr_cost": self.lqr_cost,
            "start_cost": self.start_cost,
            "started_from": self.started_from,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "gain_sets_simulated": self.gain_sets_simulated,
            "batches": self.batches,
            "wall_time_s": round(self.wall_time_s, 3),
            "status": self.status,
            "all_balanced": self.all_balanced,
            "lqr_balanced": self.lqr_balanced,
            "fail_reasons": self.fail_reasons,
            "closed_loop_radius": self.closed_loop_radius,
        }


def gain_scale(bm: BalanceModel) -> np.ndarray:
    """S (n, 2n): the scale of each gain, from the LQR gains."""
    k = np.abs(solve_lqr(bm).gains)
    return np.maximum(k, GAIN_SCALE_FLOOR * k.max(axis=1, keepdims=True))


LQR_STATE_WEIGHT_DECADES = (-1.5, 2.0)
"""Range of the random state weights of the weighted-LQR starts, in decades around the paper's (1)."""
LQR_TORQUE_WEIGHT_DECADES = (-1.5, 1.5)
"""Range of the random torque weights, in decades around the paper's (0.02)."""
LQR_WEIGHT_STEP_DECADES = 0.25
"""Spread of the second stage's perturbations of the best weights, in decades."""


def weighted_lqr_start(bm: BalanceModel, count: int, seed: int, run: Callable[[np.ndarray], Evaluation]) -> np.ndarray:
    """The best of ``2 count`` LQR gains with random diagonal weights on the entry's cases (``run`` evaluates a
    stack of gain sets in one batch): ``count`` log-uniform draws, then ``count`` perturbations of the best draw."""
    from mjbalance import constants as C
    from mjbalance.core.lqr import weighted_lqr_gains

    n = bm.n_joints
    rng = np.random.default_rng(seed)

    def gains(log_w: np.ndarray) -> np.ndarray | None:
        try:
            return weighted_lqr_gains(bm, 10 ** log_w[: 2 * n], C.TORQUE_COST_WEIGHT * 10 ** log_w[2 * n :])
        except MjBalanceError:
            return None

    best_log_w, best_cost, best_k = np.zeros(3 * n), math.inf, solve_lqr(bm).gains
    for stage in range(2):
        if stage == 0:
            lw = np.concatenate(
                [rng.uniform(*LQR_STATE_WEIGHT_DECADES, (count, 2 * n)),
                 rng.uniform(*LQR_TORQUE_WEIGHT_DECADES, (count, n))], axis=1)  # fmt: skip
        else:
            lw = best_log_w + LQR_WEIGHT_STEP_DECADES * rng.standard_normal((count, 3 * n))
        ks = [(w, k) for w in lw if (k := gains(w)) is not None]
        if not ks:
            continue
        ev = run(np.stack([k for _, k in ks]))
        i = int(np.argmin(ev.cost))
        if ev.cost[i] < best_cost:
            best_cost, best_log_w, best_k = float(ev.cost[i]), ks[i][0], ks[i][1]
    return best_k


def differential_evolution_start(
    k0: np.ndarray, scale: np.ndarray, config: OptimizeConfig, run: Callable[[np.ndarray], Evaluation]
) -> tuple[np.ndarray, float]:
    """(gains, cost) of the best set that SciPy's ``differential_evolution`` finds from a population around ``k0``
    (module docstring); ``run`` evaluates a stack of gain sets in one batch. ``k0`` itself is in the first population,
    so the result never costs more than it."""
    z0 = np.clip((k0 / scale).ravel(), -config.bound, config.bound)
    rng = np.random.default_rng(config.start_seed)
    init = np.clip(z0 + config.de_spread * rng.standard_normal((config.de_population, z0.size)),
                   -config.bound, config.bound)  # fmt: skip
    init[0] = z0
    best: dict = {"f": math.inf, "z": z0, "balanced": False}

    def cost(zs: np.ndarray) -> np.ndarray:  # zs (n_par, S): scipy's vectorized layout
        z = np.atleast_2d(zs.T)
        ev = run(z.reshape(len(z), *k0.shape) * scale)
        i = int(np.argmin(ev.cost))
        if ev.cost[i] < best["f"]:
            best.update(f=float(ev.cost[i]), z=z[i].copy(), balanced=bool(ev.balanced[i]))
        return ev.cost

    scipy.optimize.differential_evolution(
        cost, [(-config.bound, config.bound)] * z0.size, init=init, vectorized=True, updating="deferred",
        maxiter=config.de_generations, polish=False, seed=config.start_seed, tol=0.0,
        callback=lambda *_a, **_k: best["balanced"],
    )  # fmt: skip
    return best["z"].reshape(k0.shape) * scale, best["f"]


STIFF_ANGLE_WEIGHT = 1e7
"""State weight (times the paper's 1) on the angle of each joint the ``lqr_stiff`` start holds stiff. On three_link
the knee's angle gain rises from 448 (the paper's LQR) to 1,533 N.m/rad; a larger weight barely changes it (1e8:
1,594 N.m/rad; ``stiff_lqr_gains``)."""


def stiff_lqr_gains(bm: BalanceModel, joints: tuple[str, ...]) -> np.ndarray:
    """The LQR gains of the upright pinned model with the paper's weights, except ``STIFF_ANGLE_WEIGHT`` on the
    angles of ``joints``: those joints held nearly locked, by gains that are stable at the control period by
    construction (a DARE solution), unlike a smaller model's gains lifted onto this body."""
    from mjbalance import constants as C
    from mjbalance.core.lqr import weighted_lqr_gains

    n = bm.n_joints
    bad = [j for j in joints if j not in bm.joint_names]
    if bad:
        valid = ", ".join(bm.joint_names)
        raise MjBalanceError(f"{bm.name} has no joint {', '.join(bad)} to hold stiff; valid: {valid}")
    w = np.ones(2 * n)
    for j in joints:
        w[bm.joint_names.index(j)] = STIFF_ANGLE_WEIGHT
    return weighted_lqr_gains(bm, w, C.TORQUE_COST_WEIGHT * np.ones(n))


def verify_gains(
    bm: BalanceModel,
    gains: np.ndarray,
    cases: PushCases,
    config: OptimizeConfig,
    radius_of: Callable[[np.ndarray], np.ndarray] | None = None,
    extra_penalty: ExtraPenalty | None = None,
) -> tuple[bool, list[str], float | None]:
    """The check of one gain set (module docstring): (all balanced, the failure reasons, the closed-loop radius or
    None). ``radius_of`` as ``evaluate_gains``; with ``max_radius`` > 0 it is made here when not given."""
    if radius_of is None and config.max_radius > 0:
        radius_of = radius_function(bm, cases.pushes[-1], cases.desired_state)
    ev = evaluate_gains(bm, np.asarray(gains, float)[None], cases, config.verify_horizon_s, config.fall_penalty,
                        config.nthread, extra_penalty, rest_window_s=config.rest_window_s, radius_of=radius_of,
                        max_radius=config.max_radius)  # fmt: skip
    reasons = sorted({r for r in ev.fail_reason[0] if r})
    assert ev.closed_loop_radius is not None  # evaluate_gains always fills it (NaN without radius_of)
    radius = None if radius_of is None else float(ev.closed_loop_radius[0])
    if radius is not None and not radius <= config.max_radius:
        reasons.append("closed_loop_radius")
    if radius is not None and not math.isfinite(radius):
        radius = None  # no closed-loop equilibrium found (JSON has no NaN)
    return bool(ev.balanced[0]), reasons, radius


def lift_gains(small_gains: np.ndarray, small_joints: tuple[str, ...], bm: BalanceModel) -> np.ndarray:
    """A smaller model's gains (n_s, 2 n_s) on ``bm``: rows and columns matched by joint name, and each joint the
    smaller model lacks held by its own angle and velocity gains of ``bm``'s paper LQR (a stiff joint, so the bigger
    body moves like the smaller one: four_link with its shoulder held is three_link's body). A start, not a claim."""
    n, ns = bm.n_joints, len(small_joints)
    small = check_gains(np.asarray(small_gains, float), ns)
    missing = [j for j in small_joints if j not in bm.joint_names]
    if missing:
        raise MjBalanceError(f"cannot lift gains: {bm.name} has no joint {', '.join(missing)}")
    idx = [bm.joint_names.index(j) for j in small_joints]
    k = np.zeros((n, 2 * n))
    cols = idx + [n + i for i in idx]
    k[np.ix_(idx, cols)] = small
    k_lqr = solve_lqr(bm).gains
    for j in set(range(n)) - set(idx):
        k[j, j], k[j, n + j] = k_lqr[j, j], k_lqr[j, n + j]
    return k


def optimize_gains(
    bm: BalanceModel,
    push: Push,
    start_gains: np.ndarray | None = None,
    config: OptimizeConfig = OptimizeConfig(),
    extra_penalty: ExtraPenalty | None = None,
    extra_starts: dict[str, np.ndarray] | None = None,
) -> OptimizeResult:
    """Optimize all entries of K for ``push`` over its five cases (module docstring), from the cheapest of LQR,
    ``start_gains`` (the previous entry), the weighted-LQR search and ``extra_starts`` (name -> gains, e.g. a
    smaller model's entry lifted by ``lift_gains``)."""
    t_start = time.perf_counter()
    n = bm.n_joints
    cases = push_cases(bm, push)
    k_lqr = solve_lqr(bm).gains
    scale = gain_scale(bm)
    n_par = scale.size
    counters = {"evals": 0, "sets": 0, "batches": 0}
    radius_of = radius_function(bm, push, cases.desired_state) if config.max_radius > 0 else None

    def run(ks: np.ndarray) -> Evaluation:
        counters["batches"] += 1
        counters["sets"] += len(ks)
        return evaluate_gains(bm, ks, cases, config.horizon_s, config.fall_penalty, config.nthread, extra_penalty,
                              radius_of=radius_of, max_radius=config.max_radius)  # fmt: skip

    starts = [k_lqr] + ([np.asarray(start_gains, float)] if start_gains is not None else [])
    names = ["lqr", "previous"][: len(starts)]
    for name, k in (extra_starts or {}).items():
        starts.append(check_gains(np.asarray(k, float), n))
        names.append(name)
    if config.stiff_joints:
        starts.append(stiff_lqr_gains(bm, config.stiff_joints))
        names.append("lqr_stiff")
    if config.lqr_starts:
        starts.append(weighted_lqr_start(bm, config.lqr_starts, config.start_seed, run))
        names.append("lqr_weights")
    ev0 = run(np.stack(starts))
    lqr_cost, lqr_balanced = float(ev0.cost[0]), bool(ev0.balanced[0])
    i0 = int(np.argmin(ev0.cost))
    k0 = starts[i0]
    start_cost = float(ev0.cost[i0])
    started_from = names[i0]
    if config.de_generations:
        k_de, de_cost = differential_evolution_start(k0, scale, config, run)
        if de_cost < start_cost:
            k0, started_from, start_cost = k_de, f"de:{started_from}", de_cost
    ref = max(start_cost, 1e-9)
    z0 = np.clip((k0 / scale).ravel(), -config.bound, config.bound)
    best: dict[str, Any] = {"f": start_cost, "k": k0.copy()}  # "f": float cost, "k": (n, 2n) gains
    cache: dict[bytes, float] = {}

    def gains_of(z: np.ndarray) -> np.ndarray:
        return z.reshape(n, 2 * n) * scale

    def note(z: np.ndarray, f: float) -> None:
        cache[z.tobytes()] = f
        if f < best["f"]:
            best["f"], best["k"] = f, gains_of(z).copy()

    def fun(z: np.ndarray) -> float:
        key = z.tobytes()
        if key not in cache:
            counters["evals"] += 1
            note(z.copy(), float(run(gains_of(z)[None]).cost[0]))
        return cache[key] / ref

    def jac(z: np.ndarray) -> np.ndarray:
        counters["evals"] += 1
        h = config.fd_step
        zs = np.repeat(z[None], n_par + 1, axis=0)
        zs[1:] += h * np.eye(n_par)
        ev = run(np.stack([gains_of(zi) for zi in zs]))
        note(z.copy(), float(ev.cost[0]))
        for i in range(1, n_par + 1):
            if ev.cost[i] < best["f"]:
                best["f"], best["k"] = float(ev.cost[i]), gains_of(zs[i]).copy()
        return (ev.cost[1:] - ev.cost[0]) / h / ref

    res = scipy.optimize.minimize(
        fun,
        z0,
        jac=jac,
        method="SLSQP",
        bounds=[(-config.bound, config.bound)] * n_par,
        options={"maxiter": config.maxiter, "ftol": config.ftol},
    )
    k_best = best["k"]
    counters["batches"] += 1
    counters["sets"] += 1
    all_balanced, failed_reasons, radius = verify_gains(bm, k_best, cases, config, radius_of, extra_penalty)
    return OptimizeResult(
        gains=k_best,
        desired_state=cases.desired_state,
        cost=float(best["f"]),
        lqr_cost=lqr_cost,
        start_cost=start_cost,
        started_from=started_from,
        iterations=int(getattr(res, "nit", 0)),
        evaluations=counters["evals"],
        gain_sets_simulated=counters["sets"],
        batches=counters["batches"],
        wall_time_s=time.perf_counter() - t_start,
        status=str(res.message),
        all_balanced=all_balanced,
        lqr_balanced=lqr_balanced,
        fail_reasons=failed_reasons,
        closed_loop_radius=radius,
    )
