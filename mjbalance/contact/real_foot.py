"""Table 1 with the real foot: the largest push the contact foot keeps flat under the pinned-foot gains, and what
limits it (the foot tilting, slipping, the +-50 N.m torque itself, or another fall); and the capacity a foot-aware
entry wins back (``foot_aware_comparison``).

Each cell is a batched bisection of the contact checks (``mjbalance.contact.checks``) over push sizes, with the
gains of ``mjbalance.contact.validate.gains_for``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from mjbalance import constants as C
from mjbalance.contact.checks import Verdict
from mjbalance.contact.validate import CONTROLLERS, GainsFor, ValidateConfig, gains_for, run_pushes, shipped_table
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.errors import MjBalanceError

BISECT_CANDIDATES = 8
"""Sizes per bisection round of ``contact_max_push`` (one batch)."""

TORQUE_SATURATED_FRAC = 0.999
"""An ankle torque at this fraction of its limit counts as saturated (the simulator clips exactly at the limit)."""


def classify_limit(bm: BalanceModel, v: Verdict) -> str:
    """Which limit a violated verdict hit: ``foot_tilt`` (CoP at a sole edge, the foot rolled or lifted),
    ``slip``, ``torque_limit`` (fell with a flat foot and a saturated ankle: the +-50 N.m bound itself), or
    ``fall:<reason>`` (fell with a flat foot, ankle not saturated)."""
    names = {r.split(":")[0] for r in v.reasons}
    if names & {"foot_tilt", "cop_margin", "foot_lifted"}:
        return "foot_tilt"
    if "slip" in names:
        return "slip"
    if v.max_ankle_torque_nm >= TORQUE_SATURATED_FRAC * float(bm.torque_limit_nm[0]):
        return "torque_limit"
    fell = [r for r in v.reasons if r.startswith("fell")]
    return "fall:" + (fell[0].split(": ", 1)[1].split(" ")[0] if fell else "unknown")


def contact_max_push(
    bm: BalanceModel,
    gains: GainsFor,
    kind: str,
    site: str = "head",
    direction: int = 1,
    upper: float | None = None,
    resolution: float = 0.01,
    config: ValidateConfig = ValidateConfig(),
) -> dict:
    """The largest push the contact checks pass (foot flat, no fall), by batched bisection, and what bounds it.

    Rounds of ``BISECT_CANDIDATES`` sizes in one batch narrow (lo holds, hi violated) to ``resolution`` x lo.
    ``upper``: the largest size the controller has gains for (the table's frontier); None doubles from a guess.
    Returns ``max_size``, ``first_failing_size`` (None if ``upper`` itself holds), ``limit`` (``classify_limit``
    of the failing size, or ``controller_frontier`` when everything up to ``upper`` holds) and its reasons.
    """

    def check(sizes: np.ndarray) -> list[Verdict | None]:
        return run_pushes(bm, gains, [Push(kind, float(x), direction, site) for x in sizes], config)

    lo, hi, hi_verdict = 0.0, None, None
    if upper is not None:
        top = check(np.array([upper]))[0]
        if top is not None and top.holds:
            return {"max_size": upper, "first_failing_size": None, "limit": "controller_frontier", "reasons": []}
        hi, hi_verdict = upper, top
    else:
        guess = 1.0
        while hi is None and guess < 4096:
            v = check(np.array([guess]))[0]
            if v is None or not v.holds:
                hi, hi_verdict = guess, v
            else:
                lo, guess = guess, 2 * guess
        if hi is None:
            raise MjBalanceError(f"no {kind} push up to {guess} fails the contact checks")
    while hi - lo > resolution * max(lo, 1e-6):
        grid = np.linspace(lo, hi, BISECT_CANDIDATES + 2)[1:-1]
        vs = check(grid)
        bad = [i for i, v in enumerate(vs) if v is None or not v.holds]
        if bad:
            j = bad[0]
            hi, hi_verdict = float(grid[j]), vs[j]
            lo = float(grid[j - 1]) if j > 0 else lo
        else:
            lo = float(grid[-1])
    limit = "no_controller" if hi_verdict is None else classify_limit(bm, hi_verdict)
    return {
        "max_size": round(lo, 6),
        "first_failing_size": round(hi, 6),
        "limit": limit,
        "reasons": [] if hi_verdict is None else list(hi_verdict.reasons),
    }


def limiting_factor(
    name: str,
    kind: str,
    controller: str = "table",
    site: str = "head",
    direction: int = 1,
    resolution: float = 0.01,
    config: ValidateConfig = ValidateConfig(),
) -> dict:
    """Table 1 with the real foot, one cell: the largest push the contact foot keeps flat under the controller's
    (pinned-foot) gains, beside the pinned frontier, and which limit bounds it (``contact_max_push``)."""
    bm = load_model(name, foot="contact")
    upper = pinned_max = None
    if controller in ("table", "table_contact"):
        t = shipped_table(name)
        if t is None:
            raise MjBalanceError(f"no shipped push table for {name}")
        for foot in ("pinned", "contact"):
            es = t.balanced_entries(foot, kind, site, direction)
            if foot == "pinned" and es:
                pinned_max = float(es[-1]["size"])
            if foot == ("pinned" if controller == "table" else "contact"):
                if not es:
                    raise MjBalanceError(f"the {name} table has no balanced {foot} {kind} entries at {site} "
                                         f"{direction:+d}")  # fmt: skip
                upper = float(es[-1]["size"])
    out = contact_max_push(bm, gains_for(controller, name), kind, site, direction, upper, resolution, config)
    if controller == "lqr":  # the pinned foot's own LQR maximum (analysis.maxpush), for the side-by-side
        try:
            from mjbalance.analysis.maxpush import max_push

            pinned_max = max_push(load_model(name, foot="pinned"), kind, site, direction, "lqr",
                                  resolution=resolution, nthread=config.nthread).max  # fmt: skip
        except (ModuleNotFoundError, MjBalanceError):
            pinned_max = None
    return {
        "model": name,
        "controller": controller,
        "kind": kind,
        "site": site,
        "direction": direction,
        "unit": PUSH_UNITS[kind],
        "pinned_frontier": upper,
        "pinned_max": pinned_max,
        "contact_max": out["max_size"],
        **out,
    }


def real_foot_table1(
    models: Sequence[str] = C.MODEL_NAMES,
    kinds: Sequence[str] = ("impulse", "constant"),
    directions: Sequence[int] = (1, -1),
    controllers: Sequence[str] = CONTROLLERS,
    site: str = "head",
    config: ValidateConfig = ValidateConfig(),
) -> list[dict]:
    """Table 1 with the real foot: per model, kind, direction and controller, ``limiting_factor`` at ``site``.

    The ``table`` controller is skipped where a model has no shipped table (the row says so).
    """
    rows = []
    for name in models:
        for kind in kinds:
            for d in directions:
                for ctrl in controllers:
                    try:
                        rows.append(limiting_factor(name, kind, ctrl, site, d, config=config))
                    except MjBalanceError as e:
                        rows.append({"model": name, "controller": ctrl, "kind": kind, "site": site, "direction": d,
                                     "unit": PUSH_UNITS[kind], "contact_max": None, "limit": None,
                                     "error": str(e)})  # fmt: skip
    return rows


def format_table1(rows: list[dict]) -> str:
    """Text rendering of ``real_foot_table1``."""
    lines = [f"{'model':<11}{'kind':<9}{'dir':>4}  {'controller':<14}{'pinned':>8}{'contact':>9}  limit"]
    for r in rows:
        pinned = "-" if r.get("pinned_max") is None else f"{r['pinned_max']:.4g}"
        contact = "-" if r.get("contact_max") is None else f"{r['contact_max']:.4g}"
        lines.append(
            f"{r['model']:<11}{r['kind']:<9}{r['direction']:>+4d}  {r['controller']:<14}{pinned:>8}{contact:>9}  "
            f"{r.get('limit') or r.get('error', '')[:60]}"
        )
    lines.append("pinned: table: its largest balanced entry (the pinned frontier), lqr: maxpush on the pinned foot;")
    lines.append("contact: the largest push the real foot keeps flat under the same gains (table_contact: the")
    lines.append("table's contact-foot chains); limit: what stops the next size (controller_frontier: the gains end)")
    return "\n".join(lines)


FOOT_AWARE_GRID: tuple[float, ...] = tuple(round(0.5 + 0.1 * i, 1) for i in range(11))
"""Push sizes of the foot-aware comparison, as fractions of the table's frontier P (0.5 P ... 1.5 P)."""


def foot_aware_comparison(
    name: str, kind: str = "impulse", direction: int = 1, site: str = "head", config: ValidateConfig = ValidateConfig()
) -> dict:
    """How much push capacity the pinned-foot table loses on the real foot, and how much a foot-aware entry wins back.

    At the table's frontier entry (its largest balanced pinned push, size P), each variant's gains run on the contact
    foot over the sizes ``FOOT_AWARE_GRID`` x P; ``holds_up_to`` is the largest grid size up to which every size
    passes the contact checks. Variants: ``table_lookup`` (the table's gains per size, as validate uses them; None
    above P), ``frontier_entry`` (the frontier entry's gains at every size), ``reoptimized`` (that entry optimized
    again on the contact foot by ``optimize_gains``, started from it) and ``foot_aware`` (the same with
    ``contact.cop_penalty`` added). Desired states: the table's lookup (the frontier's above P).
    """
    from mjbalance.contact.readouts import cop_penalty
    from mjbalance.synthesis.optimize import OptimizeConfig, optimize_gains

    t = shipped_table(name)
    if t is None:
        raise MjBalanceError(f"no shipped push table for {name}")
    es = t.balanced_entries("pinned", kind, site, direction)
    if not es:
        raise MjBalanceError(f"the {name} table has no balanced pinned {kind} entries at {site} {direction:+d}")
    top = float(es[-1]["size"])
    bm = load_model(name, foot="contact")
    lookup = gains_for("table", name)
    top_gains = lookup(Push(kind, top, direction, site))
    if top_gains is None:
        raise MjBalanceError(f"the {name} table gives no gains at its own frontier {top}")
    sizes = [round(f * top, 4) for f in FOOT_AWARE_GRID]
    pushes = [Push(kind, x, direction, site) for x in sizes]

    def with_gains(k: np.ndarray) -> GainsFor:
        def f(p: Push):
            g = lookup(p) if p.size <= top else top_gains
            return None if g is None else (k, g[1])

        return f

    def scan(gains: GainsFor) -> dict:
        vs = run_pushes(bm, gains, pushes, config)
        ok = [v is not None and v.holds for v in vs]
        upto = None
        for x, good in zip(sizes, ok, strict=True):
            if not good:
                break
            upto = x
        at_p = vs[FOOT_AWARE_GRID.index(1.0)]
        return {
            "holds_up_to": upto,
            "holds": ok,
            "at_frontier": None if at_p is None else at_p.verdict,
            "cop_margin_at_frontier_m": None if at_p is None else round(at_p.min_cop_margin_m, 5),
        }

    t0 = time.perf_counter()
    out: dict = {"model": name, "kind": kind, "site": site, "direction": direction, "pinned_frontier": top}
    out.update(sizes=sizes, table_lookup=scan(lookup), frontier_entry=scan(with_gains(top_gains[0])))
    for label, extra in (("reoptimized", None), ("foot_aware", cop_penalty)):
        res = optimize_gains(bm, Push(kind, top, direction, site), start_gains=top_gains[0],
                             config=OptimizeConfig(nthread=config.nthread), extra_penalty=extra)  # fmt: skip
        out[label] = scan(with_gains(np.asarray(res.gains)))
        out[label]["optimizer_all_balanced"] = res.all_balanced
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out
