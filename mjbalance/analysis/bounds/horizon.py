"""Is the bound NLP's horizon long enough? The full-limit optimum of one row at several horizons.

The bound asks for rest at the horizon, so a horizon that is too short lowers it. The rows use
``rows.ROW_NLP.horizon_s`` (3 s); this study solves the same NLP (same starts, limits and margins) at longer horizons
and reports each optimum relative to the shortest one. A found optimum is a lower estimate at every horizon, so a
longer horizon that finds more says the shorter one is not converged.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

from mjbalance.analysis.bounds.nlp import UNITS, BoundNlpConfig, solve_bound
from mjbalance.analysis.bounds.rows import ROW_NLP
from mjbalance.core.models import BalanceModel
from mjbalance.errors import MjBalanceError

STUDY_HORIZONS_S: tuple[float, ...] = (3.0, 4.5, 6.0)
CONVERGED_REL: float = 0.01
"""The horizon counts as converged when every longer horizon's optimum is within this fraction of the first."""


def horizon_study(bm: BalanceModel, kind: str, site: str = "head", direction: int = 1,
                  horizons_s: tuple[float, ...] = STUDY_HORIZONS_S,
                  config: BoundNlpConfig = ROW_NLP) -> dict[str, Any]:  # fmt: skip
    """The full-limit optimum of one row at each of ``horizons_s`` (the first is the reference): sizes, each
    relative to the first, IPOPT's status per start, CPU seconds, and whether all are within ``CONVERGED_REL``."""
    if len(horizons_s) < 2:
        raise MjBalanceError(f"a horizon study needs at least two horizons, got {list(horizons_s)}")
    runs: list[dict[str, Any]] = []
    for h in horizons_s:
        c0 = time.process_time()
        res = solve_bound(bm, kind, site, direction, replace(config, horizon_s=float(h)))
        runs.append({"horizon_s": float(h), "size": res.size, "success": res.success, "start": res.start,
                     "per_start": {k: {"size": v["size"], "status": v["status"], "iterations": v["iterations"]}
                                   for k, v in res.per_start.items()},
                     "cpu_s": round(time.process_time() - c0, 1)})  # fmt: skip
    ref = runs[0]["size"]
    for r in runs:
        r["relative"] = r["size"] / ref - 1.0
    converged = all(r["success"] for r in runs) and all(abs(r["relative"]) <= CONVERGED_REL for r in runs)
    return {"model": bm.name, "foot": bm.foot_variant, "kind": kind, "site": site, "direction": direction,
            "unit": UNITS[kind], "runs": runs, "converged": converged, "tolerance": CONVERGED_REL}  # fmt: skip
