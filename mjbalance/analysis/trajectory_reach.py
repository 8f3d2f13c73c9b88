"""The largest push the trajectory controller recovers (``control.trajectory``), by the max-push rule.

The same definition as ``analysis.maxpush`` for a table: every size on a grid of spacing ``resolution`` x the
largest balanced trajectory entry is simulated in one batch, each with the entry the lookup gives for it (nearest at
or above); sizes above the largest entry have no controller, so the max is at most that entry. Below the first
failed grid size the max is refined by bisection to ``resolution``. Recovered: nothing fails within the horizon
(6 s) and at rest over its last 0.5 s (``recovery.verify_config``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mjbalance.analysis.maxpush import MaxPushResult, grid_sizes
from mjbalance.control.table import PushTable
from mjbalance.control.trajectory import MODES, Trajectory, TrajectoryController, decode, trajectory_table
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.core.recovery import RESOLUTION, VERIFY_HORIZON_S, verify_config
from mjbalance.core.sim import simulate
from mjbalance.errors import MjBalanceError, TableError

CANDIDATES = 8
"""Sizes per bisection round (one batch)."""


def _recovered(bm: BalanceModel, table: PushTable, kind: str, site: str, direction: int,
               sizes: Sequence[float] | np.ndarray, horizon_s: float, mode: str,
               cache: dict[float, Trajectory]) -> np.ndarray:  # fmt: skip
    pushes = [Push(kind, float(s), direction, site) for s in sizes]
    entries = []
    for p in pushes:
        e = table.lookup_trajectory(bm, p)
        if e["size"] not in cache:
            cache[e["size"]] = decode(e)
        entries.append(cache[e["size"]])
    ctrl = TrajectoryController(bm, entries, pushes, mode=mode)
    return ~simulate(bm, ctrl, pushes, config=verify_config(horizon_s)).failed


def trajectory_max_push(
    bm: BalanceModel,
    kind: str,
    site: str = "head",
    direction: int = 1,
    table: PushTable | str | Path | None = None,
    resolution: float = RESOLUTION,
    horizon_s: float = VERIFY_HORIZON_S,
    mode: str = "feedforward",
) -> MaxPushResult:
    """The largest push of ``kind`` at ``site`` toward ``direction`` the trajectory controller recovers (module
    docstring), with the table's trajectory entries (by default the shipped ``control.trajectory.default_path``)."""
    if kind not in PUSH_UNITS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(PUSH_UNITS)}")
    if not 0 < resolution < 1:
        raise MjBalanceError(f"resolution must be a fraction in (0, 1), got {resolution!r}")
    bm.push_point(site)
    t = trajectory_table(bm.name, table)
    foot = t.check_model(bm)
    es = t.trajectory_entries(foot, kind, site, direction)
    if not es:
        raise TableError(f"table has no balanced trajectory entries for {bm.name} {kind} at {site} direction "
                         f"{direction:+d} ({foot}); make them with: mjbalance trajectory")  # fmt: skip
    top = float(es[-1]["size"])
    cache: dict[float, Trajectory] = {}
    grid = grid_sizes(top, resolution)
    ok = _recovered(bm, t, kind, site, direction, grid, horizon_s, mode, cache)
    sims = len(grid)
    if ok.all():
        lo, hi = top, None
    else:
        first = int(np.argmin(ok))
        lo, hi_f = (float(grid[first - 1]) if first else 0.0), float(grid[first])
        while hi_f - lo > resolution * top * 0.5:
            cand = lo + (hi_f - lo) * np.arange(1, CANDIDATES + 1) / (CANDIDATES + 1)
            ok_c = _recovered(bm, t, kind, site, direction, cand, horizon_s, mode, cache)
            sims += len(cand)
            j = int(np.argmin(ok_c)) if not ok_c.all() else len(cand)
            lo, hi_f = (float(cand[j - 1]) if j else lo), (float(cand[j]) if j < len(cand) else hi_f)
        hi = hi_f
    return MaxPushResult(model=bm.name, foot=foot, controller="trajectory", kind=kind, site=site,
                         direction=direction, max=lo, unit=PUSH_UNITS[kind], smallest_failed=hi,
                         resolution=resolution, simulations=sims, horizon_s=horizon_s, grid_top=top)  # fmt: skip


def trajectory_report(
    bm: BalanceModel,
    kind: str,
    site: str,
    direction: int,
    table: PushTable | str | Path | None = None,
    modes: Sequence[str] = MODES,
    offsets: Sequence[float] = (0.02, 0.05, 0.1),
    horizon_s: float = VERIFY_HORIZON_S,
) -> dict[str, Any]:
    """One row's trajectory entries against its bound: every balanced entry's basin (``synthesis.trajectory.basin``)
    under each tracking ``mode``, the trajectory controller's max push (default mode) and the shipped bound
    (``analysis.bounds.cache.viability_bound``)."""
    from mjbalance.analysis.bounds.cache import viability_bound
    from mjbalance.synthesis.trajectory import basin

    t = trajectory_table(bm.name, table)
    foot = t.check_model(bm)
    bound = viability_bound(bm, kind, site, direction).bound
    entries = []
    for e in t.trajectory_entries(foot, kind, site, direction):
        traj = decode(e)
        b = {m: basin(bm, traj, offsets, horizon_s, m) for m in modes}
        entries.append(
            {
                "size": e["size"],
                "fraction": e["size"] / bound,
                "cost": e["cost"],
                "n_knots": e["n_knots"],
                "basin": {m: {"below": v["below"], "above": v["above"]} for m, v in b.items()},
                "fail": {m: {"below": v["fail_below"], "above": v["fail_above"]} for m, v in b.items()},
            }
        )
    mp = trajectory_max_push(bm, kind, site, direction, t, horizon_s=horizon_s)
    return {
        "model": bm.name,
        "foot": foot,
        "kind": kind,
        "site": site,
        "direction": direction,
        "unit": PUSH_UNITS[kind],
        "bound": bound,
        "max": mp.max,
        "max_over_bound": mp.max / bound,
        "smallest_failed": mp.smallest_failed,
        "simulations": mp.simulations,
        "offsets": list(offsets),
        "entries": entries,
    }


__all__ = ["trajectory_max_push", "trajectory_report"]
