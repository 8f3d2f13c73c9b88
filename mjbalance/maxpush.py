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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjbalance.errors import MjBalanceError, TableError
from mjbalance.lqr import solve_lqr
from mjbalance.models import BalanceModel
from mjbalance.pushes import PUSH_UNITS, Push
from mjbalance.sim import LinearFeedback, SimConfig, simulate

RESOLUTION = 0.01
"""Relative resolution of the answer (the issue's 1%)."""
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

    def as_dict(self) -> dict:
        return dict(self.__dict__)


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
    sims = 0
    lo, hi = 0.0, None
    if upper is not None:
        hi = float(upper)
        ok = balanced_sizes(bm, kind, site, direction, np.array([hi]), gains_for, horizon_s, nthread)
        sims += 1
        if ok[0]:
            return hi, None, sims
    else:
        g = float(guess or GUESS[kind])
        while hi is None:
            grid = np.linspace(lo, g, candidates + 1)[1:]
            ok = balanced_sizes(bm, kind, site, direction, grid, gains_for, horizon_s, nthread)
            sims += len(grid)
            if ok.all():
                lo, g = g, 2 * g
                if g > MAX_SIZE[kind]:
                    return lo, None, sims
            else:
                first = int(np.argmin(ok))
                lo = float(grid[first - 1]) if first > 0 else lo
                hi = float(grid[first])
    lo, hi, s2 = _bisect(lambda sizes: balanced_sizes(bm, kind, site, direction, sizes, gains_for, horizon_s, nthread),
                         lo, hi, resolution, candidates)  # fmt: skip
    return lo, hi, sims + s2


def lqr_gains_for(bm: BalanceModel, kind: str = "impulse", site: str = "head", direction: int = 1,
                  upright: bool = False, gains: np.ndarray | None = None) -> GainsFor:  # fmt: skip
    """LQR gains (or the fixed ``gains``) with the paper's desired state for each size (upright for an impulse, the
    equilibrium for a constant push; None where no equilibrium lies within the joint limits), or always upright
    (``upright``)."""
    from mjbalance.equilibrium import NoEquilibriumError, desired_state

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


def max_push(
    bm: BalanceModel,
    kind: str,
    site: str = "head",
    direction: int = 1,
    controller: str = "lqr",
    table: str | Path | None = None,
    resolution: float = RESOLUTION,
    horizon_s: float = VERIFY_HORIZON_S,
    nthread: int = 1,
) -> MaxPushResult:
    """The largest push of ``kind`` at ``site`` the controller recovers (``lqr`` or ``table``), to 1% (module
    docstring: every size below it on a 1% grid is recovered too)."""
    from mjbalance.table import cached_table, foot_key

    if controller in ("lqr", "lqr_upright"):
        gains_for = lqr_gains_for(bm, kind, site, direction, upright=controller == "lqr_upright")
        upper = None
    elif controller == "table":
        t = table if hasattr(table, "lookup") else cached_table(bm.name, table)
        key = t.check_model(bm)
        if site not in t.sites(key, kind):
            bm.push_point(site)
            raise TableError(f"table has no {kind} entries at {site!r} for {bm.name} ({key})")
        es = t.balanced_entries(key, kind, site, direction)
        if not es:
            raise TableError(f"table has no balanced {kind} entries at {site} direction {direction:+d} ({key})")
        gains_for = table_gains_for(bm, t, kind, site, direction)
        upper = es[-1]["size"]
        frontier_failed = t.frontier(key, kind, site, direction)["smallest_failed"]
    else:
        raise MjBalanceError(f"unknown controller {controller!r} for maxpush; valid: lqr, lqr_upright, table")
    sims = 0
    if upper is None:
        upper, hi, sims = bisect_max(bm, kind, site, direction, gains_for, resolution, horizon_s=horizon_s,
                                     nthread=nthread)  # fmt: skip
    else:
        hi = frontier_failed
    lo = 0.0
    if upper > 0:
        # every size on a grid of spacing resolution x upper, each with its own controller, in one batch; bisect
        # below the first failure if there is one
        n = math.ceil(1.0 / resolution - 1e-9)
        lo, failed, s2 = grid_max(
            lambda sizes: balanced_sizes(bm, kind, site, direction, sizes, gains_for, horizon_s, nthread),
            upper * np.arange(1, n + 1) / n,
            resolution,
        )
        sims += s2
        hi = hi if failed is None else failed
    deviation, speed = _final_state(bm, kind, site, direction, gains_for, lo, horizon_s) if lo > 0 else (None, None)
    return MaxPushResult(
        model=bm.name,
        foot=foot_key(bm),
        controller=controller,
        kind=kind,
        site=site,
        direction=direction,
        max=float(lo),
        unit=PUSH_UNITS[kind],
        smallest_failed=None if hi is None else float(hi),
        resolution=resolution,
        simulations=sims,
        horizon_s=horizon_s,
        final_deviation_rad=deviation,
        final_speed_rad_s=speed,
    )


def _final_state(bm, kind, site, direction, gains_for, size, horizon_s) -> tuple[float | None, float | None]:
    """(largest |q - q_d|, largest |qdot|) at the horizon of the case at ``size`` (one more simulation)."""
    g = gains_for(float(size))
    if g is None:
        return None, None
    res = simulate(bm, LinearFeedback(gains=g[0], desired_state=g[1]), [Push(kind, float(size), direction, site)],
                   config=verify_config(horizon_s))  # fmt: skip
    n = bm.n_joints
    q, qd = res.final_qpos[0][bm.qpos_adr], res.final_qvel[0][bm.dof_adr]
    return float(np.abs(q - np.asarray(g[1])[:n]).max()), float(np.abs(qd).max())


def grid_max(
    recovered: Callable[[np.ndarray], np.ndarray], grid: np.ndarray, resolution: float, candidates: int = CANDIDATES
) -> tuple[float, float | None, int]:
    """(largest size below the first failure on ``grid``, that failure or None, simulations): the whole grid in one
    batch (``recovered(sizes) -> bool array``), then bisection between the last recovered grid size and the first
    failed one, ``candidates`` sizes per batch, to ``resolution`` (the module's rule for the max)."""
    ok = recovered(grid)
    sims = len(grid)
    if ok.all():
        return float(grid[-1]), None, sims
    first = int(np.argmin(ok))
    lo, hi, s2 = _bisect(recovered, float(grid[first - 1]) if first > 0 else 0.0, float(grid[first]), resolution,
                         candidates)  # fmt: skip
    return lo, hi, sims + s2


def _bisect(recovered, lo: float, hi: float, resolution: float, candidates: int) -> tuple[float, float, int]:
    """Narrow (lo recovered, hi not) to ``resolution``: ``candidates`` sizes evenly spaced inside per batch, the new
    bracket the last recovered size before the first failure and that failure."""
    sims = 0
    while hi - lo > resolution * max(lo, 1e-6) and hi - lo > 1e-6:
        sizes = np.linspace(lo, hi, candidates + 2)[1:-1]
        ok = recovered(sizes)
        sims += len(sizes)
        first = int(np.argmin(ok)) if not ok.all() else len(sizes)
        if first > 0:
            lo = float(sizes[first - 1])
        if first < len(sizes):
            hi = float(sizes[first])
    return lo, hi, sims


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
    from mjbalance.sweep import ChainSpec, run_chain
    from mjbalance.table import foot_key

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
