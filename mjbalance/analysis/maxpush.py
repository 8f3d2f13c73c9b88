"""The largest push a controller keeps balanced (paper Table 1), found by batched simulation.

**Recovered** means: nothing failed within ``VERIFY_HORIZON_S`` (6 s) and the robot is at rest at the end, every
joint's RMS speed below ``sim.REST_SPEED_RAD_S`` (0.1 rad/s) over the last ``REST_WINDOW_S`` (0.5 s)
(``SimConfig.rest_window_s``). Without the rest test a case still falling or swinging at the horizon counted:
at 3 s, one_link's LQR "max" impulse to the left was 0.78 rad out at 2 rad/s and hit the ankle's range at 3.01 s.

**The max** is the largest size s such that every size up to s on a grid of spacing ``resolution`` x the grid's top
(the bisection's answer for LQR, the largest entry for a table) is recovered, refined to ``resolution`` (1%)
between the last recovered grid size and the first failed one. A
controller need not be monotone in the push (a table entry is used for sizes between its five optimized cases,
and an optimized gain can lose a small push it was not optimized for), so every size below the answer is checked,
all in one batch, not only the ones a bisection visits.

- ``lqr``: the paper's LQR baseline: LQR gains with the paper's desired state, upright for an impulse and the
  leaning equilibrium for a constant push (section 2.2: its trajectories "move to the equilibrium state"; with it
  two_link handles 35.6 N at the head, the paper's 35 N). The top of the grid comes from a batched bisection
  (each round ``candidates`` sizes evenly spaced in the bracket; before that, doubling from a guess).
- ``lqr_upright``: LQR gains with the upright desired state for every push (``controllers.lqr``); against a
  constant push this holds only about half as much (the steady lean adds to the ankle torque).
- ``table``: each candidate size uses the table entry the lookup gives for that size (``table.PushTable.lookup``);
  sizes above the table's largest entry have no controller and count as not balanced, so the table's max is at most
  its largest entry, the top of the grid (``smallest_failed`` is then where the optimization failed).
- any callable ``gains_for(size) -> (gains, desired_state)`` for other uses (e.g. a single optimized entry).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.core.recovery import (
    RESOLUTION,
    VERIFY_HORIZON_S,
    Search,
    SearchRow,
    bisect_max_steps,
    grid_max_steps,
    lqr_gains_for,
    run_searches,
    table_gains_for,
    verify_config,
)
from mjbalance.core.sim import LinearFeedback, simulate
from mjbalance.errors import MjBalanceError, TableError

if TYPE_CHECKING:
    from mjbalance.control.table import PushTable


@dataclass(frozen=True)
class MaxPushResult:
    model: str
    foot: str
    controller: str
    kind: str
    site: str
    direction: int
    max: float
    unit: str
    smallest_failed: float | None
    resolution: float
    simulations: int
    horizon_s: float
    final_deviation_rad: float | None = None
    """At the horizon, the largest joint distance from the desired state of the max-size case (None when max is 0):
    the case is at rest there (it was recovered), so this is how far from x_d it came to rest."""
    final_speed_rad_s: float | None = None
    """At the horizon, the largest joint speed of the max-size case."""
    grid_top: float | None = None
    """The top of the grid every size below the max was checked on (module docstring; None when nothing balanced)."""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class MaxPushQuery:
    """One max push to find (``max_pushes``): the push's kind, site and direction, and the controller (``lqr``,
    ``lqr_upright`` or ``table``, with ``table`` a path, a loaded table or None for the shipped one)."""

    kind: str
    site: str = "head"
    direction: int = 1
    controller: str = "lqr"
    table: Any = None


def max_push(
    bm: BalanceModel,
    kind: str,
    site: str = "head",
    direction: int = 1,
    controller: str = "lqr",
    table: PushTable | str | Path | None = None,
    resolution: float = RESOLUTION,
    horizon_s: float = VERIFY_HORIZON_S,
    nthread: int = 1,
) -> MaxPushResult:
    """The largest push of ``kind`` at ``site`` the controller recovers (``lqr`` or ``table``; the trajectory
    controller's: ``analysis.trajectory_reach``), to 1% (module docstring: every size below it on a 1% grid is
    recovered too)."""
    out = max_pushes(bm, [MaxPushQuery(kind, site, direction, controller, table)], resolution, horizon_s, nthread)[0]
    if isinstance(out, MjBalanceError):
        raise out
    return out


def max_pushes(
    bm: BalanceModel,
    queries: Sequence[MaxPushQuery],
    resolution: float = RESOLUTION,
    horizon_s: float = VERIFY_HORIZON_S,
    nthread: int = 1,
    on_round: Callable[[int, int], None] | None = None,
) -> list[MaxPushResult | MjBalanceError]:
    """``max_push`` for every query on one model at once: all their searches share each round's ``simulate`` call
    (``recovery.run_searches``), with the same answers as one at a time. Per query its result, or the
    ``MjBalanceError`` it raised (the others go on). ``on_round(queries finished, simulations)`` reports progress."""
    rows: list[SearchRow] = []
    searches: list[Search] = []
    live: list[int] = []
    out: list[Any] = [None] * len(queries)
    for i, q in enumerate(queries):
        try:
            gains_for, upper, frontier_failed = query_controller(bm, q)
        except MjBalanceError as e:
            out[i] = e
            continue
        rows.append(SearchRow(q.kind, q.site, q.direction, gains_for))
        searches.append(_max_push_steps(q.kind, upper, frontier_failed, resolution))
        live.append(i)
    found = run_searches(bm, rows, searches, horizon_s, nthread, on_round)
    finals = [(row, lo) for row, r in zip(rows, found, strict=True) if not isinstance(r, MjBalanceError)
              for lo in [r[0]] if lo > 0]  # fmt: skip
    states = iter(_final_states(bm, finals, horizon_s, nthread))
    from mjbalance.control.table import foot_key

    for i, row, r in zip(live, rows, found, strict=True):
        if isinstance(r, MjBalanceError):
            out[i] = r
            continue
        lo, hi, sims, top = r
        deviation, speed = next(states) if lo > 0 else (None, None)
        out[i] = MaxPushResult(
            model=bm.name,
            foot=foot_key(bm),
            controller=queries[i].controller,
            kind=row.kind,
            site=row.site,
            direction=row.direction,
            max=float(lo),
            unit=PUSH_UNITS[row.kind],
            smallest_failed=None if hi is None else float(hi),
            resolution=resolution,
            simulations=sims,
            horizon_s=horizon_s,
            final_deviation_rad=deviation,
            final_speed_rad_s=speed,
            grid_top=float(top) if top else None,
        )
    return out


def query_controller(bm: BalanceModel, q: MaxPushQuery) -> tuple[Callable, float | None, float | None]:
    """(gains_for, the grid's top or None to bisect for it, the frontier's smallest failed size) of a query."""
    from mjbalance.control.table import cached_table

    kind, site, direction = q.kind, q.site, q.direction
    if q.controller in ("lqr", "lqr_upright"):
        if kind not in PUSH_UNITS:
            raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(PUSH_UNITS)}")
        gains_for = lqr_gains_for(bm, kind, site, direction, upright=q.controller == "lqr_upright")
        bm.push_point(site)
        return gains_for, None, None
    if q.controller == "table":
        t = q.table if hasattr(q.table, "lookup") else cached_table(bm.name, q.table)
        key = t.check_model(bm)
        if site not in t.sites(key, kind):
            bm.push_point(site)
            raise TableError(f"table has no {kind} entries at {site!r} for {bm.name} ({key})")
        es = t.balanced_entries(key, kind, site, direction)
        if not es:
            raise TableError(f"table has no balanced {kind} entries at {site} direction {direction:+d} ({key})")
        frontier_failed = t.frontier(key, kind, site, direction)["smallest_failed"]
        return table_gains_for(bm, t, kind, site, direction), es[-1]["size"], frontier_failed
    raise MjBalanceError(f"unknown controller {q.controller!r} for maxpush; valid: lqr, lqr_upright, table")


def _max_push_steps(kind: str, upper: float | None, hi: float | None, resolution: float) -> Search:
    """The max (module docstring) as a search: the grid's top by bisection unless given, then every size on a grid of
    spacing ``resolution`` x top, bisecting below its first failure; returns (max, smallest failed, simulations,
    top)."""
    sims = 0
    if upper is None:
        upper, hi, sims = yield from bisect_max_steps(kind, resolution)
    lo = 0.0
    if upper > 0:
        lo, failed, s2 = yield from grid_max_steps(grid_sizes(upper, resolution), resolution)
        sims += s2
        hi = hi if failed is None else failed
    return lo, hi, sims, upper


def grid_sizes(top: float, resolution: float = RESOLUTION) -> np.ndarray:
    """The grid of the max's check: ``top`` x k / n, k = 1..n, n = ceil(1 / resolution)."""
    n = math.ceil(1.0 / resolution - 1e-9)
    return top * np.arange(1, n + 1) / n


def final_deviation(
    bm: BalanceModel, qpos: np.ndarray, qvel: np.ndarray, desired_state: np.ndarray
) -> tuple[float, float]:
    """(largest |q - q_d|, largest |qdot|) of one case's final MuJoCo state."""
    q, qd = qpos[bm.qpos_adr], qvel[bm.dof_adr]
    return float(np.abs(q - np.asarray(desired_state)[: bm.n_joints]).max()), float(np.abs(qd).max())


def _final_states(bm: BalanceModel, cases: Sequence[tuple[SearchRow, float]], horizon_s: float,
                  nthread: int = 1) -> list[tuple[float | None, float | None]]:  # fmt: skip
    """Per (row, size), (largest |q - q_d|, largest |qdot|) at the horizon of that case, all in one batch."""
    chosen = [(i, row, size, row.gains_for(float(size))) for i, (row, size) in enumerate(cases)]
    out: list[tuple[float | None, float | None]] = [(None, None)] * len(cases)
    run = [(i, row, size, g) for i, row, size, g in chosen if g is not None]
    if not run:
        return out
    ctrl = LinearFeedback(gains=np.stack([g[0] for *_, g in run]), desired_state=np.stack([g[1] for *_, g in run]))
    pushes = [Push(row.kind, float(size), row.direction, row.site) for _, row, size, _ in run]
    res = simulate(bm, ctrl, pushes, config=verify_config(horizon_s, nthread))
    assert res.final_qpos is not None and res.final_qvel is not None  # simulate always sets the final state
    for c, (i, _, _, g) in enumerate(run):
        out[i] = final_deviation(bm, res.final_qpos[c], res.final_qvel[c], g[1])
    return out


def optimized_frontier(
    bm: BalanceModel,
    kind: str,
    site: str = "head",
    direction: int = 1,
    resolution: float = 0.02,
    config_kwargs: dict | None = None,
) -> dict:
    """The frontier of optimization itself (no file): optimize at increasing sizes until the optimization can no
    longer keep every case balanced, then bisect with warm-started optimizations (``sweep.run_chain``).

    Returns ``largest_balanced``, ``smallest_failed``, ``lqr_max``, ``stop_reason``, ``unit`` and the ``entries``.
    """
    from mjbalance.control.table import foot_key
    from mjbalance.synthesis.sweep import ChainSpec, run_chain

    spec = ChainSpec(bm.name, bm.foot_variant, kind, site, direction, None, resolution)
    if foot_key(bm) not in ("pinned", "contact"):
        raise MjBalanceError("optimized_frontier runs on the standard pinned or contact foot")
    out: dict = {"entries": [], "unit": PUSH_UNITS[kind]}

    def sink(msg: tuple) -> None:
        what, _, payload = msg
        if what == "entry":
            out["entries"].append(payload)
        else:
            out.update({k: v for k, v in payload.items() if k != "size"})

    run_chain(spec, {}, {}, sink, dict(config_kwargs or {}))
    return out
