"""The paper's figures redrawn from our simulations (matplotlib, no display needed).

=========  ===========  ==========  ======================================  ==================================
figure     model        push        sizes at the head                       panels
=========  ===========  ==========  ======================================  ==================================
Fig. 3     one_link     impulse     2.5, 5, 8, 10 N.s                       ankle angle, ankle torque
Fig. 4     one_link     constant    10, 20, 30, 35, 38 N                    ankle angle, ankle torque
Fig. 6     two_link     impulse     2.5, 5, 8, 10, 11 N.s                   angles and torques
Fig. 7     two_link     constant    10, 20, 30, 35, 40 N                    angles and torques
Fig. 8     two_link     constant    10, 20, 30, 35 N                        ankle-hip path, LQR dashed vs optimized
Fig. 10    three_link   constant    10, 20, 30, 40, 45 N                    joint angles
Fig. 12    four_link    constant    10, 20, 30, 40, 50, 60 N                joint angles
=========  ===========  ==========  ======================================  ==================================

The paper's curves come from its optimized controller, so each curve uses the ``table`` controller (the shipped push
table) where the table has an entry for the push; Fig. 8 adds the LQR it compares with, whose desired state is, as
in the paper ("moves to the equilibrium state") and in ``maxpush``'s LQR rows, the equilibrium of the constant push.
Where a model has no table yet, the figure uses ``lqr`` and says so in its title. A push beyond the table's largest
balanced entry (its frontier) is simulated with the gains and desired state of that largest entry, which is the best
the table holds, and the legend says so. Every push size is drawn: a case that fails is drawn up to its failure,
with an ``x`` at the failure and "fell at T s (reason)" in the legend, so pushes our models cannot hold are shown,
not dropped.

The default foot is ``pinned`` (the paper's welded ankle); ``foot="contact"`` redraws them on the real foot.
"""

from __future__ import annotations

import io
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.core.sim import LinearFeedback, SimConfig, SimResult, simulate
from mjbalance.errors import MjBalanceError, TableError
from mjbalance.io import atomic_write_bytes, atomic_write_json

IMPULSE_HORIZON_S = 3.0
"""Simulated time of an impulse figure: the recovery settles within about 2 s."""
CONSTANT_HORIZON_S = 4.0
"""Simulated time of a constant-push figure: large pushes approach their equilibrium slowly (paper Fig. 4)."""
QUICK_HORIZON_S = 1.5
"""Horizon of every figure with ``quick=True`` (the test suite and ``report --quick``)."""
DPI = 110
QUICK_DPI = 70


@dataclass(frozen=True)
class FigureSpec:
    """One of the paper's figures.

    Attributes:
        name: file stem, ``fig3`` ...
        paper: the paper's caption number and what it shows.
        model: which humanoid.
        kind: ``impulse`` or ``constant``.
        sizes: push sizes at ``site``, to the right (+x).
        panels: ``angles_torques`` (each joint's angle and torque), ``angles`` or ``paths`` (ankle vs hip angle).
        controllers: the controllers drawn (``table`` and, for Fig. 8, ``lqr``).
    """

    name: str
    paper: str
    model: str
    kind: str
    sizes: tuple[float, ...]
    panels: str
    controllers: tuple[str, ...] = ("table",)
    site: str = "head"

    @property
    def unit(self) -> str:
        return PUSH_UNITS[self.kind]

    @property
    def horizon_s(self) -> float:
        return IMPULSE_HORIZON_S if self.kind == "impulse" else CONSTANT_HORIZON_S


FIGURES: dict[str, FigureSpec] = {
    s.name: s
    for s in (
        FigureSpec("fig3", "Fig. 3: one-link, impulsive pushes at the head", "one_link", "impulse",
                   (2.5, 5.0, 8.0, 10.0), "angles_torques"),
        FigureSpec("fig4", "Fig. 4: one-link, constant pushes at the head", "one_link", "constant",
                   (10.0, 20.0, 30.0, 35.0, 38.0), "angles_torques"),
        FigureSpec("fig6", "Fig. 6: two-link, impulsive pushes at the head", "two_link", "impulse",
                   (2.5, 5.0, 8.0, 10.0, 11.0), "angles_torques"),
        FigureSpec("fig7", "Fig. 7: two-link, constant pushes at the head", "two_link", "constant",
                   (10.0, 20.0, 30.0, 35.0, 40.0), "angles_torques"),
        FigureSpec("fig8", "Fig. 8: two-link joint paths, LQR (dashed) vs optimized (solid)", "two_link",
                   "constant", (10.0, 20.0, 30.0, 35.0), "paths", controllers=("lqr", "table")),
        FigureSpec("fig10", "Fig. 10: three-link, constant pushes at the head", "three_link", "constant",
                   (10.0, 20.0, 30.0, 40.0, 45.0), "angles"),
        FigureSpec("fig12", "Fig. 12: four-link, constant pushes at the head", "four_link", "constant",
                   (10.0, 20.0, 30.0, 40.0, 50.0, 60.0), "angles"),
    )
}  # fmt: skip
"""The paper's trajectory figures, by file stem."""


# --- simulating the curves -----------------------------------------------------------------------------------------
@dataclass
class CaseController:
    """How one curve was controlled: the controller asked for, what was used, and why if they differ."""

    requested: str
    used: str
    note: str
    gains: np.ndarray
    desired_state: np.ndarray


def _table_module() -> Any | None:
    try:
        import mjbalance.control.table as table
    except ModuleNotFoundError as e:
        if e.name != "mjbalance.control.table":
            raise
        return None
    return table


def choose_controller(
    bm: BalanceModel, name: str, push: Push, table: str | os.PathLike | None = None
) -> CaseController:
    """The gains and desired state of one curve (see the module docstring for the table's frontier and fallback)."""
    if name == "lqr":
        xd, note = lqr_desired_state(bm, push)
        from mjbalance.core.lqr import solve_lqr

        return CaseController("lqr", "lqr", note, solve_lqr(bm).gains, xd)
    if name != "table":
        raise MjBalanceError(f"figures draw the table or lqr controller, not {name!r}")
    mod = _table_module()
    if mod is None:
        return _lqr_fallback(bm, "mjbalance.control.table is not available", push)
    try:
        t = mod.cached_table(bm.name, table)
        e = t.lookup_push(bm, push)
        return CaseController("table", "table", "", e.gains, e.desired_state)
    except TableError as err:
        try:
            t = mod.cached_table(bm.name, table)
            foot = t.check_model(bm)
            es = t.balanced_entries(foot, push.kind, push.location, push.direction)
        except TableError:
            return _lqr_fallback(bm, f"no push table for {bm.name} ({bm.foot_variant}): {err}", push)
        if not es or push.size <= es[-1]["size"]:
            return _lqr_fallback(bm, str(err), push)
        top = es[-1]
        note = f"beyond the table's frontier: gains of its largest entry, {top['size']:.4g} {PUSH_UNITS[push.kind]}"
        return CaseController(
            "table", "table", note, np.asarray(top["gains"], float), np.asarray(top["desired_state"], float)
        )


def lqr_desired_state(bm: BalanceModel, push: Push) -> tuple[np.ndarray, str]:
    """The LQR's desired state as in the paper's comparison (and ``maxpush``'s LQR rows): upright for an impulse,
    the equilibrium leaning into a constant push (``mjbalance.core.equilibrium``); upright, with a note, where there is
    none within the joint limits or the module is missing."""
    upright = np.zeros(2 * bm.n_joints)
    if push.kind == "impulse" or push.size == 0:
        return upright, ""
    try:
        from mjbalance.core.equilibrium import NoEquilibriumError, desired_state
    except ModuleNotFoundError as e:
        if e.name != "mjbalance.core.equilibrium":
            raise
        return upright, "LQR to upright: mjbalance.core.equilibrium is not available"
    try:
        return np.asarray(desired_state(bm, push), float), ""
    except NoEquilibriumError as e:
        return upright, f"LQR to upright: {e}"


def _lqr_fallback(bm: BalanceModel, why: str, push: Push) -> CaseController:
    from mjbalance.core.lqr import solve_lqr

    xd, note = lqr_desired_state(bm, push)
    return CaseController("table", "lqr", "; ".join(n for n in (why, note) if n), solve_lqr(bm).gains, xd)


@dataclass
class Curves:
    """The simulated cases of one figure and controller."""

    controller: str
    pushes: list[Push]
    chosen: list[CaseController]
    result: SimResult

    def case(self, i: int) -> dict:
        """JSON-ready summary of curve i (push, controller used, outcome, extreme angles)."""
        r = self.result
        end = curve_end(r, i)
        q = _recorded(r.q)[i, : end + 1]
        return {
            "push": self.pushes[i].text(),
            "size": self.pushes[i].size,
            "controller": self.controller,
            "controller_used": self.chosen[i].used,
            "note": self.chosen[i].note or None,
            **r.case_summary(i),
            "min_angle_rad": q.min(axis=0).round(5).tolist(),
            "max_angle_rad": q.max(axis=0).round(5).tolist(),
            "final_angle_rad": q[-1].round(5).tolist(),
            "desired_state": self.chosen[i].desired_state.tolist(),
        }


def _recorded(a: np.ndarray | None) -> np.ndarray:
    if a is None:
        raise MjBalanceError("figures need a SimResult recorded with record=True")
    return a


def curve_end(result: SimResult, i: int) -> int:
    """Index of the last recorded sample of case i worth drawing: its failure, or the end."""
    if result.failed[i] and math.isfinite(result.fail_time_s[i]):
        return min(int(round(result.fail_time_s[i] / C.CONTROL_PERIOD_S)), len(result.time_s) - 1)
    return len(result.time_s) - 1


def simulate_curves(
    bm: BalanceModel,
    controller: str,
    kind: str,
    sizes: Sequence[float],
    site: str = "head",
    direction: int = 1,
    horizon_s: float = IMPULSE_HORIZON_S,
    table: str | os.PathLike | None = None,
) -> Curves:
    """One batch of recorded simulations, one case per push size, each with its own gains and desired state."""
    pushes = [Push(kind, float(s), direction, site) for s in sizes]
    chosen = [choose_controller(bm, controller, p, table) for p in pushes]
    ctrl = LinearFeedback(
        gains=np.stack([c.gains for c in chosen]), desired_state=np.stack([c.desired_state for c in chosen])
    )
    result = simulate(bm, ctrl, pushes, config=SimConfig(horizon_s=horizon_s, nthread=1, record=True))
    return Curves(controller, pushes, chosen, result)


# --- drawing ---------------------------------------------------------------------------------------------------------
def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(0.9 * i / max(1, n - 1)) for i in range(n)]


def _legend_label(spec: FigureSpec, curves: Curves, i: int) -> str:
    p = curves.pushes[i]
    label = f"{p.size:g} {spec.unit}"
    r = curves.result
    if r.failed[i]:
        label += f": fell at {r.fail_time_s[i]:.2f} s ({r.fail_reason[i]})"
    ch = curves.chosen[i]
    if ch.used != ch.requested:
        label += f" [{ch.used}]"
    elif ch.note:
        label += " [frontier gains]"
    return label


def _plot_time_series(ax: Any, spec: FigureSpec, curves: Curves, values: np.ndarray, colors: list, style: str,
                      label: bool) -> None:  # fmt: skip
    r = curves.result
    for i in range(len(curves.pushes)):
        end = curve_end(r, i)
        t = r.time_s[: end + 1]
        y = values[i, : end + 1] if values.shape[1] > end else values[i, :end]
        t = t[: len(y)]
        ax.plot(
            t, y, style, color=colors[i], lw=1.4, gid="curve", label=_legend_label(spec, curves, i) if label else None
        )
        if r.failed[i] and len(t):
            ax.plot(t[-1], y[-1], "x", color=colors[i], ms=8, mew=2, gid="fall")


def draw_figure(spec: FigureSpec, curves: dict[str, Curves], bm: BalanceModel, quick: bool = False) -> Any:
    """The matplotlib Figure of one spec from its simulated curves (no file written)."""
    from matplotlib.figure import Figure

    joints = bm.joint_names
    n = len(joints)
    colors = _colors(len(spec.sizes))
    main = curves["table"] if "table" in curves else next(iter(curves.values()))
    used = sorted({c.used for c in main.chosen})
    ctrl_text = "optimized (push table)" if used == ["table"] else "LQR" if used == ["lqr"] else "table/LQR"
    if spec.panels == "paths":
        fig = Figure(figsize=(6.4, 5.2), layout="constrained")
        ax = fig.add_subplot()
        ia, ih = joints.index("ankle"), joints.index("hip")
        for ctrl, c in curves.items():
            style = "--" if ctrl == "lqr" else "-"
            for i in range(len(c.pushes)):
                end = curve_end(c.result, i)
                q = _recorded(c.result.q)[i, : end + 1]
                lab = f"{_legend_label(spec, c, i)} ({'LQR' if ctrl == 'lqr' else 'optimized'})"
                ax.plot(q[:, ia], q[:, ih], style, color=colors[i], lw=1.4, gid="curve", label=lab)
                if c.result.failed[i]:
                    ax.plot(q[-1, ia], q[-1, ih], "x", color=colors[i], ms=8, mew=2, gid="fall")
                xd = c.chosen[i].desired_state
                if ctrl == "table" and xd is not None:
                    ax.plot(xd[ia], xd[ih], "o", color=colors[i], ms=5, mfc="none", gid="desired")
        ax.plot(0, 0, "ks", ms=5, gid="x0")
        ax.annotate("x0", (0, 0), textcoords="offset points", xytext=(4, 4))
        ax.set_xlabel("ankle angle (rad)")
        ax.set_ylabel("hip angle (rad)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="best")
    else:
        two_rows = spec.panels == "angles_torques"
        # angles only: four joints go on a 2x2 grid, fewer on one row
        ncols = 2 if (not two_rows and n == 4) else n
        nrows = 2 if two_rows or n == 4 else 1
        fig = Figure(figsize=(3.6 * ncols + 1.2, 3.0 * nrows + 0.7), layout="constrained")
        grid = fig.subplots(nrows, ncols, squeeze=False)
        angle_axes = list(grid[0]) if two_rows else list(grid.ravel())
        r = main.result
        for j, joint in enumerate(joints):
            ax = angle_axes[j]
            _plot_time_series(ax, spec, main, _recorded(r.q)[:, :, j], colors, "-", label=(j == 0))
            lo, hi = bm.joint_range_rad[j]
            ax.set_title(f"{joint} angle", fontsize=9)
            ax.set_ylabel("rad")
            ax.set_xlabel("time (s)")
            ax.grid(alpha=0.3)
            for lim in (lo, hi):
                ax.axhline(lim, color="0.6", lw=0.8, ls=":", gid="limit")
            ymin = min(float(np.nanmin(_recorded(r.q)[:, :, j])), 0.0)
            ymax = max(float(np.nanmax(_recorded(r.q)[:, :, j])), 0.0)
            pad = 0.1 * (ymax - ymin or 0.1)
            ax.set_ylim(max(lo, ymin) - pad, min(hi, ymax) + pad)
            if two_rows:
                ax = grid[1, j]
                _plot_time_series(ax, spec, main, _recorded(main.result.tau)[:, :, j], colors, "-", label=False)
                ax.set_title(f"{joint} torque", fontsize=9)
                ax.set_ylabel("N.m")
                ax.set_xlabel("time (s)")
                ax.grid(alpha=0.3)
                lim = bm.torque_limit_nm[j]
                for s in (-lim, lim):
                    ax.axhline(s, color="0.6", lw=0.8, ls=":", gid="limit")
        axes = grid
        axes[0, 0].legend(fontsize=6.5, loc="best")
    if spec.panels == "paths":
        ctrl_text = f"solid: {ctrl_text}; dashed: LQR to the equilibrium"
    quick_text = ", quick: short horizon" if quick else ""
    fig.suptitle(f"{spec.paper}\n({ctrl_text}, {bm.foot_variant} foot{quick_text})", fontsize=10)
    return fig


def count_curves(fig: Any) -> list[int]:
    """Number of push curves (lines with gid ``curve``) in each axes of a figure."""
    return [sum(1 for ln in ax.get_lines() if ln.get_gid() == "curve") for ax in fig.axes]


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = DPI) -> Path:
    """Write a figure as PNG atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


@dataclass
class FigureResult:
    """A written figure: its file, its cases, and the number of curves per axes."""

    name: str
    path: Path
    spec: FigureSpec
    cases: dict[str, list[dict]]
    curves_per_axes: list[int]
    wall_s: float
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        return {
            "name": self.name,
            "paper": self.spec.paper,
            "file": self.path.name,
            "model": self.spec.model,
            "kind": self.spec.kind,
            "sizes": list(self.spec.sizes),
            "unit": self.spec.unit,
            "cases": self.cases,
            "curves_per_axes": self.curves_per_axes,
            "notes": self.notes,
            "wall_s": round(self.wall_s, 2),
        }


def make_figure(
    spec: FigureSpec,
    out_dir: str | os.PathLike,
    foot: str = "pinned",
    quick: bool = False,
    table: str | os.PathLike | None = None,
) -> FigureResult:
    """Simulate and draw one figure into ``out_dir/<name>.png``."""
    start = time.perf_counter()
    bm = load_model(spec.model, foot=foot)
    horizon = QUICK_HORIZON_S if quick else spec.horizon_s
    curves = {c: simulate_curves(bm, c, spec.kind, spec.sizes, spec.site, 1, horizon, table) for c in spec.controllers}
    fig = draw_figure(spec, curves, bm, quick)
    path = save_figure(fig, Path(out_dir) / f"{spec.name}.png", QUICK_DPI if quick else DPI)
    notes = sorted({ch.note for c in curves.values() for ch in c.chosen if ch.note})
    return FigureResult(
        name=spec.name,
        path=path,
        spec=spec,
        cases={c: [cv.case(i) for i in range(len(cv.pushes))] for c, cv in curves.items()},
        curves_per_axes=count_curves(fig),
        wall_s=time.perf_counter() - start,
        notes=notes,
    )


def make_figures(
    out_dir: str | os.PathLike,
    names: Sequence[str] | None = None,
    foot: str = "pinned",
    quick: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[FigureResult]:
    """Every figure (or ``names``) into ``out_dir``, plus ``figures.json`` with each curve's outcome."""
    names = list(names or FIGURES)
    unknown = [n for n in names if n not in FIGURES]
    if unknown:
        raise MjBalanceError(f"unknown figure(s) {', '.join(unknown)}; valid: {', '.join(FIGURES)}")
    out = Path(out_dir)
    results = []
    for name in names:
        results.append(make_figure(FIGURES[name], out, foot, quick))
        if progress is not None:
            progress(name)
    atomic_write_json(out / "figures.json", {"foot": foot, "quick": quick, "figures": [r.summary() for r in results]})
    return results
