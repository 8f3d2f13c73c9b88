"""LQR, the table with the true push known (oracle) and the online (estimated) controller side by side.

For each model, push kind and direction at one site (the head by default), the largest push each controller keeps
balanced:

- ``lqr`` and ``oracle`` (the ``table`` controller, told the true push): ``mjbalance.analysis.maxpush.max_push``.
- ``online``: the same rule (``online_max_push``; recovered means no failure and at rest at the end of the 6 s
  horizon, as in ``maxpush``), on a coarser grid because every online case runs the estimator bank in Python: a
  grid of ``ONLINE_GRID_POINTS`` sizes up to ``ONLINE_GRID_TOP`` x the larger of the oracle's and LQR's max in
  one batch, then bisection to ``resolution`` between the last recovered grid size and the first failed one.
  Every grid size below the answer is recovered; the grid is 5.5% of the top apart, where ``maxpush``'s is 1%.
  Each case has its own encoder noise (seeded); the online controller never sees the true push. With ``draws`` > 1
  every size is run with that many encoder-noise draws and counts as recovered only if every draw recovers (the
  online max then holds for all of them; one draw, the default, leaves the max to that draw's luck near the edge).

The ratio online / oracle is held against ``TARGET_RATIO`` (0.9) for every model and kind. With ``target_draws`` > 0
each row also runs that many encoder-noise draws of the push at 90% of the oracle's max and counts those recovered
(``target_held``): the target's own test as a success rate, where the max above rests on one draw per size.

For one_link each row also gives ``detection_limited``: the largest push that the hardest brake recovers when it
starts only once an *ideal* detector (push known but for the noise) sees it, at ``false_alarm`` per decision
(``mjbalance.analysis.detection``, exact for one degree of freedom), its ratio to the oracle, and
``false_alarm_needed``: the
false-alarm probability per decision at which an ideal detector would see 90% of the oracle's push by its braking
deadline, and ``noise_deg_needed``: the largest encoder noise at which it sees that push by then at
``false_alarm`` (None: no brake is needed). Where the oracle reaches the physical bound (the constant rows), they
show the 0.9 target to be beyond any controller that brakes only once it has seen the push, unless it accepts that
rate of false alarms (braking fully on noise) or has encoders that quiet.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import cast

import numpy as np

from mjbalance.analysis.detection import FALSE_ALARM, detection_limited_max
from mjbalance.analysis.maxpush import max_push
from mjbalance.control.estimator import EstimatorConfig
from mjbalance.control.online import OnlineConfig, OnlineController
from mjbalance.core.models import load_model
from mjbalance.core.pushes import PUSH_KINDS, PUSH_UNITS, Push
from mjbalance.core.recovery import RESOLUTION, VERIFY_HORIZON_S, grid_max, verify_config
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError, TableError

TARGET_RATIO = 0.9
"""The ratio online / oracle max push that a row must reach to pass (0.9)."""
ONLINE_GRID_TOP = 1.1
"""The first online grid reaches this multiple of the oracle's max (the online controller may do a bit better)."""
ONLINE_GRID_POINTS = 20
"""Sizes of the first online grid (one batch), evenly spaced up to its top."""
ONLINE_CANDIDATES = 8
"""Sizes per online bisection batch (each case runs the estimator bank in Python, so batches stay small)."""


@dataclass(frozen=True)
class CompareConfig:
    """What ``compare`` runs.

    Attributes:
        foot: ``pinned`` or ``contact``.
        site: where the pushes act.
        kinds, directions: the push kinds and directions compared.
        resolution: relative resolution of every max (1%, as maxpush).
        horizon_s: simulated time per candidate.
        seed: encoder noise seed of the online runs.
        noise_deg: encoder noise of the online runs, degrees.
        burst_constant_cap: the online controller's ``OnlineConfig.burst_constant_cap``.
        limit_margin_rad: the online controller's ``OnlineConfig.limit_margin_rad``.
        limit_guard: the online controller with its default ``OnlineConfig.limit_guard`` (True) or none (False).
        predict_horizon_s: the online controller's ``OnlineConfig.predict_horizon_s`` (0: no predicted choice).
        late_entries: the online controller's ``OnlineConfig.late_entries``.
        guard_in_prediction: the online controller's ``OnlineConfig.guard_in_prediction``.
        false_alarm: the ideal detector's false-alarm probability per decision for one_link's detection-limited max
            (module docstring).
        draws: encoder-noise draws per online size; a size is recovered only if every draw is (module docstring).
        target_draws: encoder-noise draws of the push at 90% of the oracle's max; each row's ``target_held`` counts
            those the online controller recovers (0: not run).
    """

    foot: str = "pinned"
    site: str = "head"
    kinds: tuple[str, ...] = PUSH_KINDS
    directions: tuple[int, ...] = (1, -1)
    resolution: float = RESOLUTION
    horizon_s: float = VERIFY_HORIZON_S
    seed: int = 0
    noise_deg: float = 0.1
    burst_constant_cap: float = OnlineConfig.burst_constant_cap
    limit_margin_rad: float = OnlineConfig.limit_margin_rad
    limit_guard: bool = True
    predict_horizon_s: float = OnlineConfig.predict_horizon_s
    late_entries: bool = OnlineConfig.late_entries
    guard_in_prediction: bool = OnlineConfig.guard_in_prediction
    false_alarm: float = FALSE_ALARM
    draws: int = 1
    target_draws: int = 0

    def __post_init__(self) -> None:
        for k in self.kinds:
            if k not in PUSH_KINDS:
                raise MjBalanceError(f"unknown push kind {k!r}; valid: {', '.join(PUSH_KINDS)}")
        for d in self.directions:
            if d not in (1, -1):
                raise MjBalanceError(f"push direction must be +1 or -1, got {d!r}")
        if not 0 < self.resolution < 1 or self.horizon_s <= 0:
            raise MjBalanceError("compare needs 0 < resolution < 1 and a horizon > 0 s")
        if self.noise_deg < 0:
            raise MjBalanceError(f"encoder noise must be >= 0 degrees, got {self.noise_deg!r}")
        _check_count("draws", self.draws, 1)
        _check_count("target_draws", self.target_draws, 0)
        if not 0 < self.false_alarm < 1:
            raise MjBalanceError(
                f"false_alarm must be a probability strictly between 0 and 1, got {self.false_alarm!r}"
            )
        OnlineConfig(burst_constant_cap=self.burst_constant_cap,
                     limit_margin_rad=self.limit_margin_rad,
                     predict_horizon_s=self.predict_horizon_s)  # its checks, up front  # fmt: skip


def _check_count(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise MjBalanceError(f"{name} must be a whole number >= {minimum}, got {value!r}")


def online_balanced(bm, kind: str, site: str, direction: int, sizes, table, config: CompareConfig) -> np.ndarray:
    """Whether the online controller recovers each size (``maxpush``'s rule: no failure, at rest at the end) in
    every one of ``config.draws`` encoder-noise draws; all sizes and draws in one batch."""
    sizes = np.asarray(sizes, float)
    pushes = [Push(kind, float(s), direction, site) for s in sizes] * config.draws
    recovered = online_recovered(bm, pushes, table, config).reshape(config.draws, len(sizes))
    return cast(np.ndarray, recovered.all(axis=0))  # all(axis=0) of a 2-D array is an array


def online_recovered(bm, pushes: list[Push], table, config: CompareConfig) -> np.ndarray:
    """Per push, whether the online controller recovers it (``maxpush``'s rule), each case with its own encoder
    noise (seeded by ``config.seed``); one batch."""
    est = EstimatorConfig(noise_deg=config.noise_deg)
    ctl = OnlineController(
        bm,
        table,
        OnlineConfig(
            seed=config.seed,
            burst_constant_cap=config.burst_constant_cap,
            limit_margin_rad=config.limit_margin_rad,
            limit_guard=OnlineConfig.limit_guard if config.limit_guard else None,
            predict_horizon_s=config.predict_horizon_s,
            late_entries=config.late_entries,
            guard_in_prediction=config.guard_in_prediction,
        ),  # fmt: skip
        est,
    )
    return np.asarray(simulate(bm, ctl, pushes, config=verify_config(config.horizon_s)).balanced, bool)


def online_max_push(bm, kind: str, site: str, direction: int, table, upper: float, config: CompareConfig) -> dict:
    """The online controller's max push: the grid below ``ONLINE_GRID_TOP`` x ``upper``, then bisection below its
    first failure (module docstring)."""
    grid = np.linspace(0.0, ONLINE_GRID_TOP * upper, ONLINE_GRID_POINTS + 1)[1:]
    lo, hi, sims = grid_max(lambda sizes: online_balanced(bm, kind, site, direction, sizes, table, config), grid,
                            config.resolution, ONLINE_CANDIDATES)  # fmt: skip
    return {"max": lo, "smallest_failed": hi, "simulations": sims}


def compare(models: Sequence[str], config: CompareConfig = CompareConfig(), table_paths: dict | None = None) -> dict:
    """One row per model x kind x direction: the max push of lqr, oracle and online, and the online/oracle ratio."""
    from mjbalance.control.table import cached_table

    rows = []
    for name in models:
        bm = load_model(name, foot=config.foot)
        path = (table_paths or {}).get(name)
        try:
            table = cached_table(name, path)
            table.check_model(bm)
        except TableError as e:
            rows.append({"model": name, "foot": config.foot, "error": str(e)})
            continue
        for kind in config.kinds:
            for direction in config.directions:
                row: dict = {"model": name, "foot": config.foot, "kind": kind, "site": config.site,
                             "direction": direction, "unit": PUSH_UNITS[kind]}  # fmt: skip
                lqr = max_push(bm, kind, config.site, direction, "lqr", resolution=config.resolution,
                               horizon_s=config.horizon_s)  # fmt: skip
                row["lqr"] = lqr.max
                try:
                    oracle = max_push(bm, kind, config.site, direction, "table", table=table,
                                      resolution=config.resolution, horizon_s=config.horizon_s)  # fmt: skip
                except TableError as e:
                    row.update(oracle=None, online=None, ratio=None, target_met=None, note=str(e))
                    rows.append(row)
                    continue
                row["oracle"] = oracle.max
                if bm.n_joints == 1 and config.noise_deg > 0 and oracle.max > 0:
                    det = detection_limited_max(bm, kind, config.site, direction, config.noise_deg,
                                                config.false_alarm, target=TARGET_RATIO * oracle.max)  # fmt: skip
                    row["detection_limited"] = round(det["max"], 6)
                    row["detection_limited_ratio"] = round(det["max"] / oracle.max, 4)
                    row["false_alarm_needed"] = round(det["target"]["false_alarm_needed"], 4)
                    needed = det["target"]["noise_deg_needed"]
                    row["noise_deg_needed"] = round(needed, 6) if math.isfinite(needed) else None
                upper = max(oracle.max, lqr.max)
                online = online_max_push(bm, kind, config.site, direction, table, upper, config)
                row["online"] = round(online["max"], 6)
                row["online_smallest_failed"] = online["smallest_failed"]
                row["ratio"] = round(online["max"] / oracle.max, 4) if oracle.max > 0 else None
                row["target_met"] = None if row["ratio"] is None else bool(row["ratio"] >= TARGET_RATIO)
                if config.target_draws and oracle.max > 0:
                    size = TARGET_RATIO * oracle.max
                    pushes = [Push(kind, size, direction, config.site)] * config.target_draws
                    row["target_size"] = round(size, 6)
                    row["target_held"] = int(np.sum(online_recovered(bm, pushes, table, config)))
                    row["target_draws"] = config.target_draws
                rows.append(row)
    default_guard = OnlineConfig.limit_guard
    assert default_guard is not None  # OnlineConfig's default is a LimitGuard
    return {
        "foot": config.foot,
        "site": config.site,
        "noise_deg": config.noise_deg,
        "seed": config.seed,
        "burst_constant_cap": config.burst_constant_cap,
        "limit_margin_rad": config.limit_margin_rad,
        "limit_guard": asdict(default_guard) if config.limit_guard else None,
        "predict_horizon_s": config.predict_horizon_s,
        "late_entries": config.late_entries,
        "guard_in_prediction": config.guard_in_prediction,
        "false_alarm": config.false_alarm,
        "draws": config.draws,
        "target_draws": config.target_draws,
        "resolution": config.resolution,
        "horizon_s": config.horizon_s,
        "target_ratio": TARGET_RATIO,
        "rows": rows,
    }


def format_table(result: dict) -> str:
    """The comparison as a text table."""
    lines = [
        f"max push at the {result['site']} ({result['foot']} foot), online with {result['noise_deg']} deg encoder "
        f"noise (seed {result['seed']}, {result.get('draws', 1)} draw(s) per size); target online >= "
        f"{result['target_ratio']:.0%} of oracle",
        f"{'model':<11} {'kind':<9} {'dir':>3} {'unit':<4} {'lqr':>8} {'oracle':>8} {'online':>8} {'ratio':>6}  met"
        f"  {'det.lim':>8}",
    ]
    for r in result["rows"]:
        if "error" in r:
            lines.append(f"{r['model']:<11} {r['error']}")
            continue

        def num(v):
            return f"{v:8.2f}" if isinstance(v, (int, float)) else f"{'-':>8}"

        ratio = f"{r['ratio']:6.2f}" if r.get("ratio") is not None else f"{'-':>6}"
        met = {True: "yes", False: "NO", None: "-"}[r.get("target_met")]
        lines.append(
            f"{r['model']:<11} {r['kind']:<9} {r['direction']:>+3d} {r['unit']:<4} {num(r['lqr'])} "
            f"{num(r.get('oracle'))} {num(r.get('online'))} {ratio}  {met:<3}  {num(r.get('detection_limited'))}"
            + (f"  at 90%: {r['target_held']}/{r['target_draws']}" if "target_held" in r else "")
            + (f"  ({r['note']})" if r.get("note") else "")
        )
    if any("target_held" in r for r in result["rows"]):
        lines.append("at 90%: draws of the push at 90% of the oracle's max the online controller recovers")
    if any("detection_limited" in r for r in result["rows"]):
        lines.append(
            f"det.lim (one_link): the largest push braked in time when an ideal detector sees it at false alarm "
            f"{result.get('false_alarm', FALSE_ALARM):g} per decision (mjbalance detection)"
        )
    return "\n".join(lines)


class OracleProfileController:
    """The table controller told a time-varying push: at each step, the constant entry for the true force then.

    This is the oracle the online controller is held to under step changes (it switches entries at the instant of
    the change, which no estimator can).
    """

    def __init__(self, bm, profile, table) -> None:
        from mjbalance.control.table import cached_table

        self.bm = bm
        self.profile = profile
        self.table = table if hasattr(table, "lookup") else cached_table(bm.name, table)
        self._lookups: dict = {}

    def reset(self, n_cases: int) -> None:
        self.n_cases = n_cases

    def _entry(self, force: float, location: str):
        key = (round(force, 6), location)
        if key not in self._lookups:
            n = self.bm.n_joints
            if abs(force) < 1e-9:
                e = self.table.lookup(self.bm, "impulse", 0.0, 1, site="head")
                self._lookups[key] = (e.gains, np.zeros(2 * n))
            else:
                # as the online controller does: the nearest site with entries, at the same ankle moment
                found = self.table.at_nearest_site(self.bm, "constant", abs(force), location)
                assert found is not None  # None only for a table without constant entries, which cannot serve here
                near, size = found
                e = self.table.lookup(self.bm, "constant", size, 1 if force > 0 else -1, site=near)
                self._lookups[key] = (e.gains, e.desired_state)
        return self._lookups[key]

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        k, xd = self._entry(self.profile.force_at_n(time_s), self.profile.location_at(time_s))
        x = np.concatenate([q, qd], axis=1)
        return -(x - xd) @ k.T


def step_following(bm, profile, change_s: float, table=None, seed: int = 0, horizon_s: float = 3.0) -> dict:
    """Oracle and online under one time-varying push: did each keep balance, and how long after ``change_s`` the
    online estimate took to stay within 5% of the true force (``estimate.settle_time_s``)."""
    from mjbalance.analysis.estimation import run_estimate, settle_time_s

    oracle = simulate(bm, OracleProfileController(bm, profile, table), [profile],
                      config=SimConfig(horizon_s=horizon_s, nthread=1, record=False))  # fmt: skip
    out = run_estimate(bm, profile, seed=seed, horizon_s=horizon_s, controller="online", table=table)
    t = np.array(out["time_s"])
    after = t > change_s
    settle = settle_time_s(t[after], np.array(out["estimated_force_n"])[after], np.array(out["true_force_n"])[after])
    return {
        "model": bm.name,
        "foot": bm.foot_variant,
        "push": profile.text(),
        "oracle_balanced": bool(oracle.balanced[0]),
        "online_balanced": out["balanced"],
        "online_fail_reason": out["fail_reason"],
        "follow_time_s": None if settle is None else round(settle - change_s, 4),
        "target_met": (not bool(oracle.balanced[0]))
        or (out["balanced"] and settle is not None and settle - change_s <= 0.5),
    }
