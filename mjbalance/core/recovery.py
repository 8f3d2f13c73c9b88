"""Whether a push is recovered, and the largest push size a controller recovers, by batched simulation.

**Recovered** means: nothing failed within ``VERIFY_HORIZON_S`` (6 s) and the robot is at rest at the end, every
joint's RMS speed below ``sim.REST_SPEED_RAD_S`` (0.1 rad/s) over the last ``REST_WINDOW_S`` (0.5 s)
(``SimConfig.rest_window_s``). A case still falling or swinging at the horizon is not recovered.

A controller enters as ``gains_for(size) -> (gains, desired_state) | None``: ``lqr_gains_for`` (the paper's LQR with
its desired state), ``table_gains_for`` (the push table's lookup), or any callable. Sizes are searched in batches of
``CANDIDATES`` simulations (``bisect_max``, ``grid_max``), which is what makes the search fast on ``mujoco.batch``.

Each search is also a generator (``bisect_max_steps``, ``grid_max_steps``) that yields the sizes it wants simulated
and is sent back whether each was recovered. ``run_searches`` drives many such searches of one model at once: every
round it puts all their pending sizes into one ``simulate`` call, so rows of a table share batches (fewer Python
control loops, every thread busy). A case's outcome does not depend on the other cases in its batch, so each search
visits the same sizes and returns the same answer as on its own.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.core.sim import LinearFeedback, SimConfig, check_gains, check_state, simulate
from mjbalance.errors import MjBalanceError, TableError

RESOLUTION = 0.01
"""Relative resolution of the answer (1%)."""
CANDIDATES = 16
"""Sizes simulated per round (one batch)."""
VERIFY_HORIZON_S = 6.0
"""Simulated time per candidate: the push, the recovery and the rest window. The optimizer's cost runs over 3 s, and
slow recoveries take longer to come to rest (measured: the tables of 14 Dec 19:30 UTC on two_link's contact foot at
14.97 N.s still moved at 0.22 rad/s at 3 s, and at 0.05 rad/s at 6 s)."""
REST_WINDOW_S = 0.5
"""The last part of the horizon over which a recovered case must be at rest (``SimConfig.rest_window_s``)."""
GUESS = {"impulse": 8.0, "constant": 30.0}
"""Where the search for a failing size starts (N.s, N)."""
MAX_SIZE = {"impulse": 200.0, "constant": 2000.0}
"""Give up doubling beyond this (nothing balances there: well above any physical bound of a 50 kg robot)."""

GainsFor = Callable[[float], tuple[np.ndarray, np.ndarray] | None]
Search = Generator[np.ndarray, np.ndarray, Any]
"""A search: yields arrays of sizes, is sent a bool array (recovered) for each, returns its answer."""


def verify_config(horizon_s: float = VERIFY_HORIZON_S, nthread: int = 1) -> SimConfig:
    """The simulation that decides "recovered": the horizon, with the rest window at its end."""
    return SimConfig(horizon_s=horizon_s, nthread=nthread, record=False, rest_window_s=min(REST_WINDOW_S, horizon_s))


def balanced_sizes(
    bm: BalanceModel,
    kind: str,
    site: str,
    direction: int,
    sizes: np.ndarray,
    gains_for: GainsFor,
    horizon_s: float = VERIFY_HORIZON_S,
    nthread: int = 1,
) -> np.ndarray:
    """Whether each size is recovered (module docstring), all in one batch (a size without a controller is not)."""
    pushes, ks, xds, idx = [], [], [], []
    ok = np.zeros(len(sizes), dtype=bool)
    for i, s in enumerate(sizes):
        g = gains_for(float(s))
        if g is None:
            continue
        pushes.append(Push(kind, float(s), direction, site))
        ks.append(g[0])
        xds.append(g[1])
        idx.append(i)
    if not idx:
        return ok
    ctrl = LinearFeedback(gains=np.stack(ks), desired_state=np.stack(xds))
    res = simulate(bm, ctrl, pushes, config=verify_config(horizon_s, nthread))
    ok[idx] = res.balanced
    return ok


def bisect_max(
    bm: BalanceModel,
    kind: str,
    site: str,
    direction: int,
    gains_for: GainsFor,
    resolution: float = RESOLUTION,
    candidates: int = CANDIDATES,
    horizon_s: float = VERIFY_HORIZON_S,
    guess: float | None = None,
    upper: float | None = None,
    nthread: int = 1,
) -> tuple[float, float | None, int]:
    """(largest balanced size, smallest failing size or None, simulations) by batched bisection."""
    if kind not in PUSH_UNITS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(PUSH_UNITS)}")
    bm.push_point(site)
    return run_search(
        bisect_max_steps(kind, resolution, candidates, guess, upper),
        lambda sizes: balanced_sizes(bm, kind, site, direction, sizes, gains_for, horizon_s, nthread),
    )


def bisect_max_steps(
    kind: str,
    resolution: float = RESOLUTION,
    candidates: int = CANDIDATES,
    guess: float | None = None,
    upper: float | None = None,
) -> Search:
    """``bisect_max`` as a search (module docstring): doubling from ``guess`` in grids of ``candidates`` sizes until
    one fails (or only ``upper``), then ``_bisect_steps``; returns (max, smallest failed or None, simulations)."""
    sims = 0
    lo, hi = 0.0, None
    if upper is not None:
        hi = float(upper)
        ok = yield np.array([hi])
        sims += 1
        if ok[0]:
            return hi, None, sims
    else:
        g = float(guess or GUESS[kind])
        while hi is None:
            grid = np.linspace(lo, g, candidates + 1)[1:]
            ok = yield grid
            sims += len(grid)
            if ok.all():
                lo, g = g, 2 * g
                if g > MAX_SIZE[kind]:
                    return lo, None, sims
            else:
                first = int(np.argmin(ok))
                lo = float(grid[first - 1]) if first > 0 else lo
                hi = float(grid[first])
    lo, hi, s2 = yield from _bisect_steps(lo, hi, resolution, candidates)
    return lo, hi, sims + s2


def lqr_gains_for(bm: BalanceModel, kind: str = "impulse", site: str = "head", direction: int = 1,
                  upright: bool = False, gains: np.ndarray | None = None) -> GainsFor:  # fmt: skip
    """LQR gains (or the fixed ``gains``) with the paper's desired state for each size (upright for an impulse, the
    equilibrium for a constant push; None where no equilibrium lies within the joint limits), or always upright
    (``upright``)."""
    from mjbalance.core.equilibrium import NoEquilibriumError, desired_state

    k = solve_lqr(bm).gains if gains is None else np.asarray(gains, float)
    x0 = np.zeros(2 * bm.n_joints)
    if upright or kind == "impulse":
        return lambda size: (k, x0)

    def f(size: float):
        try:
            return k, desired_state(bm, Push(kind, size, direction, site))
        except NoEquilibriumError:
            return None

    return f


def table_gains_for(bm: BalanceModel, table, kind: str, site: str, direction: int) -> GainsFor:
    """Per size, the table lookup's gains and desired state; None above the table's largest entry."""

    def f(size: float):
        try:
            e = table.lookup(bm, kind, size, direction, site=site)
        except TableError as err:
            if "beyond the table's largest entry" in str(err):
                return None
            raise
        return e.gains, e.desired_state

    return f


def grid_max(
    recovered: Callable[[np.ndarray], np.ndarray], grid: np.ndarray, resolution: float, candidates: int = CANDIDATES
) -> tuple[float, float | None, int]:
    """(largest size below the first failure on ``grid``, that failure or None, simulations): the whole grid in one
    batch (``recovered(sizes) -> bool array``), then bisection between the last recovered grid size and the first
    failed one, ``candidates`` sizes per batch, to ``resolution`` (the module's rule for the max)."""
    return run_search(grid_max_steps(grid, resolution, candidates), recovered)


def grid_max_steps(grid: np.ndarray, resolution: float, candidates: int = CANDIDATES) -> Search:
    """``grid_max`` as a search (module docstring)."""
    ok = yield np.asarray(grid, float)
    sims = len(grid)
    if ok.all():
        return float(grid[-1]), None, sims
    first = int(np.argmin(ok))
    lo, hi, s2 = yield from _bisect_steps(float(grid[first - 1]) if first > 0 else 0.0, float(grid[first]),
                                          resolution, candidates)  # fmt: skip
    return lo, hi, sims + s2


def _bisect(recovered, lo: float, hi: float, resolution: float, candidates: int) -> tuple[float, float, int]:
    """Narrow (lo recovered, hi not) to ``resolution`` (``_bisect_steps``)."""
    return run_search(_bisect_steps(lo, hi, resolution, candidates), recovered)


def _bisect_steps(lo: float, hi: float, resolution: float, candidates: int) -> Search:
    """Narrow (lo recovered, hi not) to ``resolution``: ``candidates`` sizes evenly spaced inside per batch, the new
    bracket the last recovered size before the first failure and that failure; returns (lo, hi, simulations)."""
    sims = 0
    while hi - lo > resolution * max(lo, 1e-6) and hi - lo > 1e-6:
        sizes = np.linspace(lo, hi, candidates + 2)[1:-1]
        ok = yield sizes
        sims += len(sizes)
        first = int(np.argmin(ok)) if not ok.all() else len(sizes)
        if first > 0:
            lo = float(sizes[first - 1])
        if first < len(sizes):
            hi = float(sizes[first])
    return lo, hi, sims


def run_search(search: Search, recovered: Callable[[np.ndarray], np.ndarray]) -> Any:
    """Drive one search with ``recovered(sizes) -> bool array``; its answer."""
    try:
        sizes = next(search)
        while True:
            sizes = search.send(np.asarray(recovered(sizes), bool))
    except StopIteration as stop:
        return stop.value


@dataclass(frozen=True)
class SearchRow:
    """One push searched by ``run_searches``: its kind, site, direction and controller (``gains_for``)."""

    kind: str
    site: str
    direction: int
    gains_for: GainsFor


def run_searches(
    bm: BalanceModel,
    rows: Sequence[SearchRow],
    searches: Sequence[Search],
    horizon_s: float = VERIFY_HORIZON_S,
    nthread: int = 1,
    on_round: Callable[[int, int], None] | None = None,
) -> list[Any]:
    """Drive every ``searches[i]`` (for ``rows[i]``) at once on ``bm``, each round one ``simulate`` call holding
    every search's pending sizes; per search its answer, or the ``MjBalanceError`` its controller raised (the
    others go on). A size without a controller is not recovered (as in ``balanced_sizes``).

    ``on_round(searches finished, simulations run)`` is called after each round (progress)."""
    results: list[Any] = [None] * len(searches)
    pending: dict[int, np.ndarray] = {}
    gens = list(searches)

    def advance(i: int, ok: np.ndarray | None) -> None:
        try:
            pending[i] = next(gens[i]) if ok is None else gens[i].send(ok)
        except StopIteration as stop:
            pending.pop(i, None)
            results[i] = stop.value

    for i in range(len(gens)):
        advance(i, None)
    n = bm.n_joints
    done, sims = 0, 0
    while pending:
        pushes, ks, xds, owner, slot = [], [], [], [], []
        oks = {i: np.zeros(len(sizes), dtype=bool) for i, sizes in pending.items()}
        failed_rows: dict[int, MjBalanceError] = {}
        for i, sizes in pending.items():
            row = rows[i]
            cases = []
            try:
                for j, size in enumerate(sizes):
                    g = row.gains_for(float(size))
                    if g is None:
                        continue
                    cases.append((Push(row.kind, float(size), row.direction, row.site), check_gains(g[0], n),
                                  check_state(g[1], n, 1, "desired state")[0], j))  # fmt: skip
            except MjBalanceError as e:
                failed_rows[i] = e
                continue
            for push, k, xd, j in cases:
                pushes.append(push)
                ks.append(k)
                xds.append(xd)
                owner.append(i)
                slot.append(j)
        if pushes:
            res = simulate(bm, LinearFeedback(gains=np.stack(ks), desired_state=np.stack(xds)), pushes,
                           config=verify_config(horizon_s, nthread))  # fmt: skip
            for c, (i, j) in enumerate(zip(owner, slot, strict=True)):
                oks[i][j] = res.balanced[c]
            sims += len(pushes)
        for i, err in failed_rows.items():
            pending.pop(i)
            gens[i].close()
            results[i] = err
        for i in list(pending):
            advance(i, oks[i])
        done = len(searches) - len(pending)
        if on_round is not None:
            on_round(done, sims)
    return results
