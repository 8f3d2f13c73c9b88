"""Contact validity of the paper's +-50 N.m assumption: the pinned-foot controllers run on the real foot.

For every model with the contact foot and every controller (the shipped push table's, and the LQR), each push of
the table (both kinds, both directions, each site, every size up to the table's frontier, i.e. the sizes the table
balances on the pinned model) is simulated on the contact foot over ``ValidateConfig.horizon_s``, and the contact
checks (``mjbalance.checks``) give a verdict per row. The per-model summary answers the question: does +-50 N.m keep
the foot flat under these pushes, and with what margin (the smallest CoP margin, and the ankle torque that margin
is worth, M g x margin).

Where a model has no shipped table yet, its pushes come from a stated fallback grid (``paper_grid``: fractions of
the paper's Table 1 maxima at the head, the same ankle moment at the other sites) and the summary says so.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from mjbalance import constants as C
from mjbalance.checks import COP_MARGIN_MIN_M, Thresholds, Verdict, check_result
from mjbalance.controllers import controller_names, make_controller
from mjbalance.errors import MjBalanceError
from mjbalance.models import BalanceModel, load_model
from mjbalance.pushes import Push
from mjbalance.sim import Controller, LinearFeedback, SimConfig, SimResult, simulate

PAPER_TABLE1_HEAD: dict[str, dict[str, float]] = {
    "one_link": {"impulse": 10.0, "constant": 38.0},
    "two_link": {"impulse": 12.0, "constant": 46.0},
    "three_link": {"impulse": 14.0, "constant": 46.0},
    "four_link": {"impulse": 19.0, "constant": 100.0},
}
"""The paper's Table 1: the largest pushes to the right at the head (N.s, N), used only by the fallback grid."""

GRID_FRACTIONS: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
"""Sizes of the fallback grid, as fractions of the paper's maxima."""

CONTROLLERS: tuple[str, ...] = ("table", "lqr")
"""The controllers validated: the shipped table's (the paper's optimized gains) and the LQR baseline."""

TORQUE_SATURATED_FRAC = 0.999
"""An ankle torque at this fraction of its limit counts as saturated (the simulator clips exactly at the limit)."""


@dataclass(frozen=True)
class ValidateConfig:
    """Settings of the validation.

    Attributes:
        horizon_s: simulated time per push (3 s covers every model's recovery).
        nthread: MuJoCo threads.
        thresholds: the contact checks' limits.
    """

    horizon_s: float = 3.0
    nthread: int = 1
    thresholds: Thresholds = Thresholds()

    def __post_init__(self) -> None:
        if not math.isfinite(self.horizon_s) or self.horizon_s <= 0:
            raise MjBalanceError(f"validate horizon must be a finite number of seconds > 0, got {self.horizon_s!r}")


@dataclass(frozen=True)
class PushSet:
    """The pushes one model is validated under, and where they come from (``table:<path>`` or ``paper_grid``)."""

    pushes: tuple[Push, ...]
    source: str


def paper_grid(bm: BalanceModel) -> PushSet:
    """Fallback pushes: GRID_FRACTIONS of the paper's head maxima, both directions, each site at the same moment.

    At a site of height h the size is scaled by h_head / h, so every site sees the head push's ankle moment.
    """
    h_head = bm.site_height_m("head")
    out = []
    for kind, top in PAPER_TABLE1_HEAD[bm.name].items():
        for site in bm.site_names:
            scale = h_head / bm.site_height_m(site)
            for direction in (1, -1):
                for frac in GRID_FRACTIONS:
                    out.append(Push(kind, round(top * frac * scale, 3), direction, site))
    return PushSet(tuple(out), "paper_grid")


def table_pushes(name: str) -> PushSet | None:
    """The shipped table's pushes up to its frontier, or None when ``mjbalance.table`` or the table is missing."""
    try:
        from mjbalance import table as table_mod  # issue 3's module
    except ModuleNotFoundError:
        return None
    path = C.TABLES_DIR / f"{name}.json"
    if not path.is_file():
        return None
    reader: Callable | None = getattr(table_mod, "frontier_pushes", None)
    if reader is None:
        return None
    pushes = tuple(reader(table_mod.load_table(path)))
    return PushSet(pushes, f"table:{path.name}")


def _controllers_for(name: str, bm: BalanceModel, pushes: Sequence[Push]) -> list[Controller]:
    return [make_controller(name, bm, p) for p in pushes]


def run_pushes(
    bm: BalanceModel, controller: str, pushes: Sequence[Push], config: ValidateConfig = ValidateConfig()
) -> tuple[SimResult | list[SimResult], list[Verdict]]:
    """Simulate ``pushes`` on ``bm`` under the named controller (one batch when every case is linear feedback)."""
    ctrls = _controllers_for(controller, bm, pushes)
    sim_cfg = SimConfig(horizon_s=config.horizon_s, nthread=config.nthread, record=True)
    if all(isinstance(c, LinearFeedback) for c in ctrls):
        n = bm.n_joints
        gains = np.stack([np.broadcast_to(c.gains, (n, 2 * n)) if c.gains.ndim == 2 else c.gains[0] for c in ctrls])
        xd = np.stack([np.broadcast_to(c.desired_state, (2 * n,)).reshape(-1)[: 2 * n] for c in ctrls])
        result = simulate(bm, LinearFeedback(gains, xd), list(pushes), config=sim_cfg)
        return result, check_result(bm, result, list(pushes), config.thresholds)
    results, verdicts = [], []
    for c, p in zip(ctrls, pushes, strict=True):
        r = simulate(bm, c, [p], config=sim_cfg)
        results.append(r)
        verdicts.extend(check_result(bm, r, [p], config.thresholds))
    return results, verdicts


def _row(bm: BalanceModel, controller: str, push: Push, v: Verdict) -> dict:
    return {
        "model": bm.name,
        "controller": controller,
        "kind": push.kind,
        "site": push.location,
        "direction": push.direction,
        "size": push.size,
        "unit": push.unit,
        **v.as_dict(),
    }


def static_envelope(bm: BalanceModel) -> dict:
    """Where +-tau_max puts the CoP at rest (tau / (M g)) and its margin to each sole edge."""
    m_g = bm.total_mass_kg * C.GRAVITY_M_S2
    tau = float(bm.torque_limit_nm[0])
    cop = tau / m_g
    return {
        "ankle_torque_limit_nm": tau,
        "total_mass_kg": round(bm.total_mass_kg, 4),
        "cop_at_limit_m": round(cop, 5),
        "toe_m": bm.foot.toe_m,
        "heel_m": bm.foot.heel_m,
        "static_toe_margin_m": round(bm.foot.toe_m - cop, 5),
        "static_heel_margin_m": round(bm.foot.heel_m - cop, 5),
        "tilt_torque_toe_nm": round(m_g * bm.foot.toe_m, 3),
        "tilt_torque_heel_nm": round(m_g * bm.foot.heel_m, 3),
        "static_holds": bool(min(bm.foot.toe_m, bm.foot.heel_m) - cop >= COP_MARGIN_MIN_M),
    }


CONTACT_CHECKS: frozenset[str] = frozenset({"foot_tilt", "cop_margin", "slip", "penetration", "foot_lifted"})
"""Reasons that are the foot's (a fall alone is the controller's)."""


def _contact_reasons(row: dict) -> list[str]:
    return [r for r in row["reasons"] if r.split(":")[0] in CONTACT_CHECKS]


def _push_text(row: dict) -> str:
    return f"{row['kind']}:{row['direction'] * row['size']:g}@{row['site']}"


def summarize(bm: BalanceModel, rows: list[dict], source: str) -> dict:
    """Per-model answer: does +-50 N.m keep the foot flat under these pushes, and with what margin."""
    m_g = bm.total_mass_kg * C.GRAVITY_M_S2
    out: dict = {"model": bm.name, "pushes": source, "static": static_envelope(bm), "controllers": {}}
    for ctrl in sorted({r["controller"] for r in rows}):
        mine = [r for r in rows if r["controller"] == ctrl]
        bad = [r for r in mine if r["verdict"] == "violated"]
        foot_bad = [r for r in bad if _contact_reasons(r)]
        kinds = Counter(reason.split(":")[0] for r in bad for reason in r["reasons"])
        worst = min(mine, key=lambda r: r["min_cop_margin_m"])
        margin = worst["min_cop_margin_m"]
        out["controllers"][ctrl] = {
            "rows": len(mine),
            "holds": len(mine) - len(bad),
            "violated": len(bad),
            "contact_violated": len(foot_bad),
            "fell_with_flat_foot": len(bad) - len(foot_bad),
            "foot_flat": not foot_bad,
            "violation_kinds": dict(kinds),
            "max_ankle_torque": max(r["max_ankle_torque"] for r in mine),
            "min_cop_margin_m": margin,
            "min_cop_margin_torque_reserve_nm": round(margin * m_g, 3),
            "max_pitch_rad": max(r["max_pitch_rad"] for r in mine),
            "max_slip_m": max(r["max_slip_m"] for r in mine),
            "worst_push": _push_text(worst),
            "violated_pushes": [_push_text(r) for r in bad],
        }
    answers = []
    for ctrl, s in out["controllers"].items():
        fell = f" ({s['fell_with_flat_foot']} fell with the foot flat)" if s["fell_with_flat_foot"] else ""
        if s["foot_flat"]:
            answers.append(
                f"{ctrl}: yes, the foot stays flat in all {s['rows']} pushes{fell}; smallest CoP margin "
                f"{1000 * s['min_cop_margin_m']:.1f} mm (= {s['min_cop_margin_torque_reserve_nm']:.1f} N.m of ankle "
                f"torque) at {s['worst_push']}"
            )
        else:
            answers.append(
                f"{ctrl}: no, the foot tilts or slides in {s['contact_violated']} of {s['rows']} pushes{fell}; "
                + ", ".join(f"{k} {n}" for k, n in s["violation_kinds"].items())
                + f"; worst CoP margin {1000 * s['min_cop_margin_m']:.1f} mm at {s['worst_push']}"
            )
    out["answer"] = "; ".join(answers)
    return out


def validate_model(
    name: str, controllers: Sequence[str] = CONTROLLERS, config: ValidateConfig = ValidateConfig()
) -> tuple[list[dict], dict]:
    """Rows and summary of one model (contact foot)."""
    bm = load_model(name, foot="contact")
    push_set = table_pushes(name) or paper_grid(bm)
    available = controller_names()
    rows: list[dict] = []
    skipped = []
    for ctrl in controllers:
        if ctrl not in available or (ctrl == "table" and not push_set.source.startswith("table")):
            skipped.append(ctrl)
            continue
        _, verdicts = run_pushes(bm, ctrl, push_set.pushes, config)
        rows += [_row(bm, ctrl, p, v) for p, v in zip(push_set.pushes, verdicts, strict=True)]
    summary = summarize(bm, rows, push_set.source)
    if skipped:
        summary["skipped_controllers"] = {c: "no shipped table for this model" for c in skipped}
    return rows, summary


def validate(
    models: Sequence[str] = C.MODEL_NAMES,
    controllers: Sequence[str] = CONTROLLERS,
    config: ValidateConfig = ValidateConfig(),
) -> dict:
    """The ``mjbalance validate`` computation: rows and a summary per model."""
    for m in models:
        if m not in C.MODEL_NAMES:
            raise MjBalanceError(f"unknown model {m!r}; valid: {', '.join(C.MODEL_NAMES)}")
    t0 = time.perf_counter()
    rows: list[dict] = []
    summaries = {}
    for m in models:
        r, s = validate_model(m, controllers, config)
        rows += r
        summaries[m] = s
    return {
        "config": {"horizon_s": config.horizon_s, "thresholds": asdict(config.thresholds)},
        "summary": summaries,
        "rows": rows,
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def limiting_factor(
    bm: BalanceModel,
    controller: str,
    kind: str,
    site: str = "head",
    direction: int = 1,
    sizes: Sequence[float] = (),
    config: ValidateConfig = ValidateConfig(),
) -> dict:
    """The largest of ``sizes`` (ascending) that the contact foot holds, and which limit stops the next one.

    ``limit`` is ``foot_tilt`` (the CoP reached a sole edge / the foot rolled or lifted: the foot bounds the push),
    ``slip``, ``torque_limit`` (the robot fell with a flat foot and a saturated ankle: the +-50 N.m bound itself),
    ``fall:<reason>`` (fell with a flat foot, ankle not saturated), or ``none`` (every size held).
    For Table 1 with the real foot: pass the pinned table's sizes up to and beyond its frontier.
    """
    sizes = sorted(float(s) for s in sizes)
    if not sizes:
        raise MjBalanceError("limiting_factor needs at least one push size")
    pushes = [Push(kind, s, direction, site) for s in sizes]
    _, verdicts = run_pushes(bm, controller, pushes, config)
    best = None
    for s, v in zip(sizes, verdicts, strict=True):
        if not v.holds:
            names = {r.split(":")[0] for r in v.reasons}
            if names & {"foot_tilt", "cop_margin", "foot_lifted"}:
                limit = "foot_tilt"
            elif "slip" in names:
                limit = "slip"
            elif v.max_ankle_torque_nm >= TORQUE_SATURATED_FRAC * float(bm.torque_limit_nm[0]):
                limit = "torque_limit"
            else:
                limit = "fall:" + next(r for r in v.reasons if r.startswith("fell")).split(": ", 1)[1]
            return {"max_size": best, "first_failing_size": s, "limit": limit, "reasons": list(v.reasons)}
        best = s
    return {"max_size": best, "first_failing_size": None, "limit": "none", "reasons": []}


def format_text(report: dict) -> str:
    """A short human-readable rendering of ``validate``'s result."""
    lines = []
    for name, s in report["summary"].items():
        st = s["static"]
        lines.append(
            f"{name} ({s['pushes']}): statically +-{st['ankle_torque_limit_nm']:g} N.m puts the CoP "
            f"{1000 * st['cop_at_limit_m']:.1f} mm from the ankle; margins toe {1000 * st['static_toe_margin_m']:.1f}"
            f" mm, heel {1000 * st['static_heel_margin_m']:.1f} mm"
        )
        lines.append(f"  {s['answer']}")
    lines.append(f"{len(report['rows'])} rows in {report['wall_s']:.1f} s")
    return "\n".join(lines)
