"""Contact validity of the paper's +-50 N.m assumption: the pinned-foot controllers run on the real foot.

For every model with the contact foot and every controller (the shipped push table's, and the LQR), each push of
the table (both kinds, both directions, each site, every size up to the table's frontier, i.e. the sizes the table
balances on the pinned model) is simulated on the contact foot over ``ValidateConfig.horizon_s``, and the contact
checks (``mjbalance.contact.checks``) give a verdict per row. The per-model summary answers the question: does +-50 N.m
keep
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
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance import paper
from mjbalance.contact.checks import CONTACT_REASONS, COP_MARGIN_MIN_M, Thresholds, Verdict, check_result
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError

if TYPE_CHECKING:
    from mjbalance.control.table import PushTable

PAPER_TABLE1_HEAD: dict[str, dict[str, float]] = {
    m: {k: v for (mm, k), v in paper.TABLE1_HEAD.items() if mm == m} for m in C.MODEL_NAMES
}
"""The paper's Table 1: the largest pushes to the right at the head (N.s, N), used only by the fallback grid."""

GRID_FRACTIONS: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
"""Sizes of the fallback grid, as fractions of the paper's maxima."""

CONTROLLERS: tuple[str, ...] = ("table", "lqr", "table_contact")
"""The controllers validated: the shipped table's pinned-foot gains (the paper's optimized controller), the LQR
baseline, and the table's contact-foot chains where it has them (the foot-aware table)."""
ALL_CONTROLLERS = CONTROLLERS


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


GainsFor = Callable[[Push], "tuple[np.ndarray, np.ndarray] | None"]
"""Per push: (gains (n, 2n), desired state (2n,)), or None where the controller has nothing for it."""


def shipped_table(name: str) -> PushTable | None:
    """The shipped table of ``name`` (``mjbalance.control.table``), or None when either is missing."""
    try:
        from mjbalance.control import table as table_mod
    except ModuleNotFoundError:
        return None
    if not table_mod.default_path(name).is_file():
        return None
    return table_mod.cached_table(name)


def _has_chains(name: str, foot: str) -> bool:
    t = shipped_table(name)
    return t is not None and any(e["foot"] == foot and e.get("all_balanced") for e in t.entries)


def table_pushes(name: str, foot: str = "pinned") -> PushSet | None:
    """Every balanced entry of the shipped table's ``foot`` chains (each kind, site, direction; sizes up to the
    frontier), or None when there is no table."""
    t = shipped_table(name)
    if t is None:
        return None
    chains = sorted({(e["kind"], e["site"], int(e["direction"])) for e in t.entries if e["foot"] == foot})
    pushes = [
        Push(kind, float(e["size"]), direction, site)
        for kind, site, direction in chains
        for e in t.balanced_entries(foot, kind, site, direction)
    ]
    if not pushes:
        return None
    assert t.path is not None  # a shipped table is loaded from its file
    return PushSet(tuple(pushes), f"table:{t.path.name}")


def gains_for(controller: str, name: str) -> GainsFor:
    """Gains and desired state per push.

    - ``lqr``: LQR gains with the paper's desired state (upright for an impulse, the leaning equilibrium for a
      constant push, ``equilibrium.desired_state``; None where no equilibrium lies within the joint limits), as
      ``analysis.maxpush`` uses them;
    - ``table``: the shipped table's *pinned-foot* lookup (the paper's gains, used unchanged on the real foot: the
      assumption under test);
    - ``table_contact``: the same table's contact-foot chains (optimized on the real foot), where it has them.
    """
    from mjbalance.errors import TableError

    if controller == "lqr":
        from mjbalance.core.equilibrium import NoEquilibriumError, desired_state

        pinned = load_model(name, foot="pinned")
        k = solve_lqr(pinned).gains

        def f_lqr(push: Push):
            try:
                return k, desired_state(pinned, push)
            except NoEquilibriumError:
                return None

        return f_lqr
    if controller in ("table", "table_contact"):
        t = shipped_table(name)
        if t is None:
            raise MjBalanceError(f"no shipped push table for {name}; the {controller} controller needs one")
        bm = load_model(name, foot="pinned" if controller == "table" else "contact")

        def f(push: Push):
            try:
                e = t.lookup(bm, push.kind, push.size, push.direction, site=push.location)
            except TableError as err:
                text = str(err)
                if "beyond the table's largest entry" in text or "has no " in text:
                    return None
                raise
            return e.gains, e.desired_state

        return f
    raise MjBalanceError(f"unknown controller {controller!r} for validate; valid: {', '.join(ALL_CONTROLLERS)}")


def pinned_balanced(
    name: str, gains: GainsFor, pushes: Sequence[Push], config: ValidateConfig = ValidateConfig()
) -> list[bool | None]:
    """Whether each push is balanced on the paper's pinned foot under the same gains (None: no gains)."""
    bm = load_model(name, foot="pinned")
    per = [gains(p) for p in pushes]
    have = [(i, g) for i, g in enumerate(per) if g is not None]
    idx = [i for i, _ in have]
    out: list[bool | None] = [None] * len(pushes)
    if not have:
        return out
    ctrl = LinearFeedback(np.stack([g[0] for _, g in have]), np.stack([g[1] for _, g in have]))
    cfg = SimConfig(horizon_s=config.horizon_s, nthread=config.nthread, record=False)
    result = simulate(bm, ctrl, [pushes[i] for i in idx], config=cfg)
    for j, i in enumerate(idx):
        out[i] = bool(not result.failed[j])
    return out


def run_pushes(
    bm: BalanceModel, gains: GainsFor, pushes: Sequence[Push], config: ValidateConfig = ValidateConfig()
) -> list[Verdict | None]:
    """Simulate ``pushes`` on ``bm`` in one batch (per-case gains) and check each; None where ``gains`` has none."""
    per = [gains(p) for p in pushes]
    have = [(i, g) for i, g in enumerate(per) if g is not None]
    idx = [i for i, _ in have]
    out: list[Verdict | None] = [None] * len(pushes)
    if not have:
        return out
    k = np.stack([g[0] for _, g in have])
    xd = np.stack([g[1] for _, g in have])
    run = [pushes[i] for i in idx]
    sim_cfg = SimConfig(horizon_s=config.horizon_s, nthread=config.nthread, record=True)
    result = simulate(bm, LinearFeedback(k, xd), run, config=sim_cfg)
    for i, v in zip(idx, check_result(bm, result, run, config.thresholds), strict=True):
        out[i] = v
    return out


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


def static_cop_m(bm: BalanceModel, ankle_torque_nm: float) -> float:
    """CoP at rest under a held ankle torque, from the point under the ankle (toward the toe positive).

    Moment balance of the whole robot at rest: M g x_cop = tau + m_foot g x_foot, with x_foot the foot's CoM
    (the sole's centre, ``(toe - heel) / 2``; zero for a centred ankle).
    """
    m_g = bm.total_mass_kg * C.GRAVITY_M_S2
    x_foot = (bm.foot.toe_m - bm.foot.heel_m) / 2
    return (ankle_torque_nm + bm.foot.mass_kg * C.GRAVITY_M_S2 * x_foot) / m_g


def static_envelope(bm: BalanceModel) -> dict:
    """Where +-tau_max puts the CoP at rest (``static_cop_m``) and its margin to each sole edge."""
    m_g = bm.total_mass_kg * C.GRAVITY_M_S2
    tau = float(bm.torque_limit_nm[0])
    toe_margin = bm.foot.toe_m - static_cop_m(bm, tau)
    heel_margin = bm.foot.heel_m + static_cop_m(bm, -tau)
    return {
        "ankle_torque_limit_nm": tau,
        "total_mass_kg": round(bm.total_mass_kg, 4),
        "cop_at_limit_m": round(tau / m_g, 5),
        "toe_m": bm.foot.toe_m,
        "heel_m": bm.foot.heel_m,
        "static_toe_margin_m": round(toe_margin, 5),
        "static_heel_margin_m": round(heel_margin, 5),
        "tilt_torque_toe_nm": round(m_g * bm.foot.toe_m, 3),
        "tilt_torque_heel_nm": round(m_g * bm.foot.heel_m, 3),
        "static_holds": bool(min(toe_margin, heel_margin) >= COP_MARGIN_MIN_M),
    }


def contact_reasons(row: dict) -> list[str]:
    return [r for r in row["reasons"] if r.split(":")[0] in CONTACT_REASONS]


def _push_text(row: dict) -> str:
    return f"{row['kind']}:{row['direction'] * row['size']:g}@{row['site']}"


def summarize(bm: BalanceModel, rows: list[dict], source: str) -> dict:
    """Per-model answer: does +-50 N.m keep the foot flat under these pushes, and with what margin.

    The answer counts the pushes the controller balances on the paper's pinned foot (the premise under test); the
    extremes are over those pushes too. Rows the pinned foot already fails are counted apart.
    """
    m_g = bm.total_mass_kg * C.GRAVITY_M_S2
    out: dict = {"model": bm.name, "pushes": source, "static": static_envelope(bm), "controllers": {}}
    for ctrl in sorted({r["controller"] for r in rows}):
        mine = [r for r in rows if r["controller"] == ctrl]
        premise = [r for r in mine if r.get("pinned_balanced") is not False] or mine
        foot_bad = [r for r in premise if contact_reasons(r)]
        fell_flat = [r for r in premise if r["verdict"] == "violated" and not contact_reasons(r)]
        kinds = Counter(reason.split(":")[0] for r in foot_bad for reason in contact_reasons(r))
        worst = min(premise, key=lambda r: -np.inf if r["min_cop_margin_m"] is None else r["min_cop_margin_m"])
        margin = worst["min_cop_margin_m"]
        out["controllers"][ctrl] = {
            "rows": len(mine),
            "pinned_balanced_rows": len(premise),
            "holds": sum(r["verdict"] == "holds" for r in premise),
            "contact_violated": len(foot_bad),
            "fell_with_flat_foot": len(fell_flat),
            "foot_flat": not foot_bad,
            "violation_kinds": dict(kinds),
            "max_ankle_torque": max(r["max_ankle_torque"] for r in premise),
            "min_cop_margin_m": margin,
            "min_cop_margin_torque_reserve_nm": None if margin is None else round(margin * m_g, 3),
            "max_pitch_rad": max(r["max_pitch_rad"] or 0.0 for r in premise),
            "max_slip_m": max(r["max_slip_m"] or 0.0 for r in premise),
            "worst_push": _push_text(worst),
            "contact_violated_pushes": [_push_text(r) for r in foot_bad],
            "fell_with_flat_foot_pushes": [_push_text(r) for r in fell_flat],
            "pinned_fails_too": len(mine) - len(premise),
        }
    answers = []
    for ctrl, s in out["controllers"].items():
        n = s["pinned_balanced_rows"]
        which = "it has gains for" if ctrl == "table_contact" else "it balances pinned"
        fell = f", {s['fell_with_flat_foot']} fall with the foot flat" if s["fell_with_flat_foot"] else ""
        if s["min_cop_margin_m"] is None:
            tail = f"; the sole leaves the floor entirely at {s['worst_push']}"
        else:
            tail = (
                f"; smallest CoP margin {1000 * s['min_cop_margin_m']:.1f} mm "
                f"(= {s['min_cop_margin_torque_reserve_nm']:.1f} N.m of ankle torque) at {s['worst_push']}"
            )
        if s["foot_flat"]:
            answers.append(f"{ctrl}: yes, the foot stays flat under all {n} pushes {which}{fell}{tail}")
        else:
            what = ", ".join(f"{k} {c}" for k, c in s["violation_kinds"].items())
            answers.append(
                f"{ctrl}: no, the foot tilts or slides under {s['contact_violated']} of the {n} pushes {which} "
                f"({what}){fell}{tail}"
            )
    out["answer"] = "; ".join(answers)
    return out


def validate_model(
    name: str, controllers: Sequence[str] = CONTROLLERS, config: ValidateConfig = ValidateConfig()
) -> tuple[list[dict], dict]:
    """Rows and summary of one model (contact foot)."""
    bm = load_model(name, foot="contact")
    push_set = table_pushes(name) or paper_grid(bm)
    rows: list[dict] = []
    skipped = {}
    for ctrl in controllers:
        if ctrl.startswith("table") and not push_set.source.startswith("table"):
            skipped[ctrl] = "no shipped table for this model"
            continue
        if ctrl == "table_contact" and not _has_chains(name, "contact"):
            skipped[ctrl] = "the shipped table has no contact-foot chains"
            continue
        g = gains_for(ctrl, name)
        verdicts = run_pushes(bm, g, push_set.pushes, config)
        # the premise under test: the push is balanced on the paper's pinned foot (table_contact was made on the
        # contact foot, so every push it has gains for counts)
        pinned = (
            [None] * len(push_set.pushes)
            if ctrl == "table_contact"
            else pinned_balanced(name, g, push_set.pushes, config)
        )
        for p, v, ok in zip(push_set.pushes, verdicts, pinned, strict=True):
            if v is not None:
                rows.append({**_row(bm, ctrl, p, v), "pinned_balanced": ok})
    summary = summarize(bm, rows, push_set.source)
    if skipped:
        summary["skipped_controllers"] = skipped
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
    tables = {}
    for m in models:
        t = shipped_table(m)
        tables[m] = None if t is None else t.doc.get("checksum")
    return {
        "config": {"horizon_s": config.horizon_s, "thresholds": asdict(config.thresholds)},
        "mujoco_version": mujoco.__version__,
        "table_checksums": tables,
        "summary": summaries,
        "rows": rows,
        "wall_s": round(time.perf_counter() - t0, 2),
    }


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
