"""Late entries: constant-push gains for a push that the controller sees late.

The table's constant entries (``mjbalance.synthesis.optimize``) are optimized, as in the paper, for a push known from
its first instant: every case starts at rest and the entry acts from t = 0. The online controller
(``mjbalance.control.online``) cannot do that: it keeps the zero-push entry until the estimator has told the push
from encoder noise (0.03-0.1 s at the head, 0.1 degree encoders), and near the constant frontier the table's entries
do not survive that delay. A **late entry** for force F is one gain set optimized for that start (our addition; the
paper's Fig. 2 does not say what a push seen late gets):

- **Cases.** The constant push F at ``site`` from t = 0, the robot upright at rest; until each of
  ``start_delays_s`` the table's zero-push entry acts (the smallest impulse entry at the head, upright: what the online
  controller applies before it sees a push), after it the late entry's gains with the desired state whose closed loop
  rests at the least-effort posture ``margin_rad`` inside every joint range under F (``equilibrium.rest_desired_state``,
  the online controller's rest target); one ``feedback.SwitchingFeedback``. Every case on the true state (the
  estimator's noise is not modelled here).
- **Joint-limit guard.** ``limit_guard`` (default ``feedback.LimitGuard()``, the online controller's) is added to the
  torques throughout, before and after the switch, as the online controller adds it: without it a push to the left
  bends three_link's and four_link's knee past its stop under the zero-push entry before any late entry acts. Chains
  recorded without the setting were made without the guard.
- **Cost** as ``mjbalance.synthesis.optimize``: the paper's cost measured from that desired state plus the fall
  penalty per failed case (``optimize.penalized_case_costs``). The simulation is the max-push rule's own
  (``recovery.verify_config``: ``horizon_s``, at rest over its last 0.5 s), so "balanced" during the search is the
  verified result.
- **Optimizer.** SciPy's ``differential_evolution`` (vectorized: one generation is one batched simulation), its first
  population around the cheapest start (the table's constant entry at or above F, and the previous late entry of the
  chain), stopped as soon as the best set keeps every case balanced. The delays make the cost a plateau of fall
  penalties where SLSQP's finite differences find no slope; a population crosses it.

Entries live in the push table's ``late`` section (``PushTable.put_late``), keyed by foot, site and direction, each
with its force, gains, desired state and search record. The online controller adds the balanced ones to its
predicted choice's candidates (``OnlineConfig.late_entries``); the oracle and ``mjbalance table1`` never use them.
Measurements: ``docs/notes/2026-12-18-online-controller-findings.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import cast

import numpy as np
import scipy.optimize

from mjbalance import constants as C
from mjbalance.control.feedback import Guarded, LimitGuard, SwitchingFeedback
from mjbalance.core.equilibrium import rest_desired_state
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import simulate
from mjbalance.errors import MjBalanceError, TableError
from mjbalance.synthesis.optimize import gain_scale, penalized_case_costs


@dataclass(frozen=True)
class LateConfig:
    """Cases and search settings of the late entries (module docstring)."""

    start_delays_s: tuple[float, ...] = (0.0, 0.03, 0.06, 0.1)
    horizon_s: float = 6.0
    margin_rad: float = C.REST_MARGIN_RAD
    generations: int = 100
    population: int = 100
    spread: float = 0.3
    bound: float = 6.0
    fall_penalty: float = 1.0
    seed: int = 0
    nthread: int = 1
    limit_guard: LimitGuard | None = LimitGuard()

    def __post_init__(self) -> None:
        if self.limit_guard is not None and not isinstance(self.limit_guard, LimitGuard):
            raise MjBalanceError(f"late limit_guard must be a feedback.LimitGuard or None, got {self.limit_guard!r}")
        d = self.start_delays_s
        if isinstance(d, str) or not d or any(not (math.isfinite(x) and 0 <= x < 1) for x in d):
            raise MjBalanceError(f"late start_delays_s must be delays in [0, 1) s, got {d!r}")
        if not (math.isfinite(self.horizon_s) and self.horizon_s > max(d) + C.CONTROL_PERIOD_S):
            raise MjBalanceError(f"late horizon_s must be a finite time beyond the last delay, got {self.horizon_s!r}")
        if self.generations < 1 or self.population < 5:
            raise MjBalanceError(
                f"late generations must be >= 1 and population >= 5, got {self.generations} and {self.population}"
            )
        if not (math.isfinite(self.spread) and self.spread > 0 and math.isfinite(self.bound) and self.bound > 0):
            raise MjBalanceError("late spread and bound must be finite numbers > 0")

    def describe(self) -> dict:
        """The settings a table records."""
        return {**asdict(self), "start_delays_s": list(self.start_delays_s)}

    @classmethod
    def from_record(cls, settings: dict) -> LateConfig:
        """The settings a table recorded (``describe``) as a config; a record without ``limit_guard`` was made before
        that setting, without a guard."""
        guard = settings.get("limit_guard")
        return cls(**{**settings, "start_delays_s": tuple(settings["start_delays_s"]),
                      "limit_guard": None if guard is None else LimitGuard(**guard)})  # fmt: skip


@dataclass(frozen=True)
class LateCases:
    """One late entry's cases: the push, the zero-push entry acting before each delay."""

    push: Push
    delays_s: np.ndarray
    zero_gains: np.ndarray
    zero_desired: np.ndarray


def late_cases(bm: BalanceModel, table, force_n: float, direction: int, site: str, config: LateConfig) -> LateCases:
    """The cases of the late entry for ``force_n`` (module docstring)."""
    if not (math.isfinite(force_n) and force_n > 0):
        raise MjBalanceError(f"a late entry needs a force > 0 N, got {force_n!r}")
    zero = table.lookup(bm, "impulse", 0.0, 1, site="head" if "head" in bm.site_names else bm.site_names[0])
    return LateCases(Push("constant", float(force_n), direction, site), np.asarray(config.start_delays_s, float),
                     zero.gains, np.zeros(2 * bm.n_joints))  # fmt: skip


class _Search:
    """Batched evaluation of gain sets on the late cases."""

    def __init__(self, bm: BalanceModel, cases: LateCases, config: LateConfig) -> None:
        self.bm, self.cases, self.config = bm, cases, config
        self.scale = gain_scale(bm)
        self.sets = self.batches = 0

    def desired(self, gains: np.ndarray) -> np.ndarray:
        c = self.cases
        x = rest_desired_state(self.bm, gains, c.push.direction * c.push.size, c.push.location, self.config.margin_rad)
        return np.zeros(2 * self.bm.n_joints) if x is None else x

    def controller(self, gains: np.ndarray) -> tuple[SwitchingFeedback | Guarded, np.ndarray]:
        """(the batched controller of every gain set (m, n, 2n) x every delay, the desired state of each case)."""
        c, d = self.cases, len(self.cases.delays_s)
        post = np.repeat(gains, d, axis=0)
        post_x = np.repeat(np.stack([self.desired(k) for k in gains]), d, axis=0)
        zero_k, zero_x = np.broadcast_to(c.zero_gains, post.shape), np.broadcast_to(c.zero_desired, post_x.shape)
        ctl = SwitchingFeedback(zero_k, zero_x, np.tile(c.delays_s, len(gains)), post, post_x)
        if self.config.limit_guard is None:
            return ctl, post_x
        return Guarded(ctl, self.config.limit_guard, self.bm.joint_range_rad), post_x

    def run(self, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(cost per set, balanced per set, failure reasons of every case) for gain sets (m, n, 2n)."""
        from mjbalance.core.recovery import verify_config

        m, d = len(gains), len(self.cases.delays_s)
        self.sets += m
        self.batches += 1
        ctl, post_x = self.controller(gains)
        res = simulate(self.bm, ctl, [self.cases.push] * (m * d), cost_reference=post_x,
                       config=verify_config(self.config.horizon_s, self.config.nthread))  # fmt: skip
        per_case = penalized_case_costs(self.bm, res, self.config.horizon_s, self.config.fall_penalty)
        balanced = cast(np.ndarray, ~res.failed.reshape(m, d).any(axis=1))  # any(axis=1) of a 2-D array is an array
        return per_case.reshape(m, d).sum(axis=1), balanced, list(res.fail_reason)


def optimize_late(
    bm: BalanceModel,
    table,
    force_n: float,
    direction: int,
    site: str = "head",
    config: LateConfig = LateConfig(),
    previous: dict | None = None,
) -> dict:
    """Optimize the late entry for ``force_n`` (module docstring); the JSON-ready record."""
    t0 = time.perf_counter()
    cases = late_cases(bm, table, force_n, direction, site, config)
    search = _Search(bm, cases, config)
    starts: dict[str, np.ndarray] = {}
    try:
        starts["table"] = table.lookup(bm, "constant", force_n, direction, site=site).gains
    except TableError:  # beyond the table's largest entry: its largest
        es = table.balanced_entries(table.check_model(bm), "constant", site, direction)
        if es:
            starts["table"] = np.asarray(es[-1]["gains"], float)
    if previous is not None:
        starts["previous"] = np.asarray(previous["gains"], float)
    if not starts:
        raise TableError(f"table has no balanced constant entries at {site} (direction {direction:+d}) to start from")
    names = list(starts)
    c0, ok0, _ = search.run(np.stack([starts[k] for k in names]))
    i0 = int(np.argmin(c0))
    scale, bound = search.scale, config.bound
    z0 = np.clip((starts[names[i0]] / scale).ravel(), -bound, bound)
    best = {"f": float(c0[i0]), "z": z0, "balanced": bool(ok0[i0])}
    generations = {"n": 0}
    if not best["balanced"]:
        rng = np.random.default_rng(config.seed)
        init = np.clip(z0 + config.spread * rng.standard_normal((config.population, z0.size)), -bound, bound)
        init[0] = z0

        def cost(zs: np.ndarray) -> np.ndarray:  # zs (n_par, S): scipy's vectorized layout
            z = np.atleast_2d(zs.T)
            f, ok, _ = search.run(z.reshape(len(z), *starts[names[i0]].shape) * scale)
            i = int(np.argmin(f))
            if f[i] < best["f"]:
                best.update(f=float(f[i]), z=z[i].copy(), balanced=bool(ok[i]))
            return f

        def stop(*_a, **_k) -> bool:
            generations["n"] += 1
            return best["balanced"]

        scipy.optimize.differential_evolution(
            cost, [(-bound, bound)] * z0.size, init=init, vectorized=True, updating="deferred",
            maxiter=config.generations, polish=False, seed=config.seed, tol=0.0, callback=stop,
        )  # fmt: skip
    gains = best["z"].reshape(starts[names[i0]].shape) * scale
    _, ok, reasons = search.run(gains[None])
    return {
        "size": round(float(force_n), 4),
        "unit": "N",
        "gains": np.round(gains, 8).tolist(),
        "desired_state": np.round(search.desired(gains), 10).tolist(),
        "cost": best["f"],
        "start_cost": float(c0[i0]),
        "started_from": names[i0],
        "generations": generations["n"],
        "gain_sets_simulated": search.sets,
        "batches": search.batches,
        "wall_time_s": round(time.perf_counter() - t0, 3),
        "all_balanced": bool(ok[0]),
        "fail_reasons": sorted({r for r in reasons if r}),
    }


def default_forces(table, foot: str, site: str, direction: int, step_n: float = 2.0, from_fraction: float = 0.6):
    """Forces from ``from_fraction`` x the table's constant frontier up to it, every ``step_n`` (and the frontier)."""
    frontier = table.frontier(foot, "constant", site, direction)["largest_balanced"]
    if not frontier:
        raise TableError(f"table has no balanced constant entries at {site} (direction {direction:+d}, {foot})")
    start = math.ceil(from_fraction * frontier / step_n) * step_n
    forces = list(np.arange(start, frontier - 1e-9, step_n)) + [frontier]
    return [round(float(f), 4) for f in forces]


def late_chain(
    bm: BalanceModel,
    table_path: str | Path,
    direction: int,
    site: str = "head",
    forces: Sequence[float] | None = None,
    config: LateConfig = LateConfig(),
    progress: Callable[[dict], None] | None = None,
    retry_failed: bool = False,
) -> dict:
    """Optimize late entries for ``forces`` (default ``default_forces``) in increasing order into the table file,
    saving it after every entry; each starts also from the previous balanced one. A rerun reads back the forces
    already there and goes on; with ``retry_failed`` a force whose entry is not balanced is searched again (under
    ``config``, e.g. another seed or more generations), and the new record replaces it only if it is balanced or
    cheaper. Returns the chain's summary."""
    from mjbalance.control.table import load_table

    table = load_table(bm.name, table_path)
    foot = table.check_model(bm)  # the model's foot key; raises for a table of another body or foot
    bm.push_point(site)  # an unknown site: the model's message
    forces = sorted(default_forces(table, foot, site, direction) if forces is None else forces)
    done = {round(e["size"], 4): e for e in table.late_entries(foot, site, direction, balanced_only=False)}
    previous = None
    for force in forces:
        rec = done.get(round(float(force), 4))
        if rec is None or (retry_failed and not rec["all_balanced"]):
            new = optimize_late(bm, table, float(force), direction, site, config, previous)
            if rec is None or new["all_balanced"] or new["cost"] < rec["cost"]:
                rec = new
                table.put_late(foot, site, direction, rec, config.describe())
                table.save(table_path)
        if progress is not None:
            progress(rec)
        if rec["all_balanced"]:
            previous = rec
    chain = [e["size"] for e in table.late_entries(foot, site, direction)]
    asked = {round(float(f), 4) for f in forces}
    return {"model": bm.name, "foot": foot, "site": site, "direction": direction, "forces": list(forces),
            "balanced": [f for f in chain if round(f, 4) in asked], "chain_balanced": chain}  # fmt: skip
