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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.core.recovery import (
    RESOLUTION,
    VERIFY_HORIZON_S,
    balanced_sizes,
    bisect_max,
    grid_max,
    lqr_gains_for,
    table_gains_for,
    verify_config,
)
from mjbalance.core.sim import LinearFeedback, simulate
from mjbalance.errors import MjBalanceError, TableError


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
    from mjbalance.control.table import cached_table, foot_key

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
