"""``mjbalance table1``: the paper's Table 1 side by side with ours (LQR and optimized, pinned and contact foot)."""

from __future__ import annotations

import argparse

from mjbalance import constants as C
from mjbalance.cli import add_json_flag
from mjbalance.errors import MjBalanceError


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("table1", help="the paper's Table 1 reproduced, every figure verified by simulation")
    p.add_argument("--models", default=",".join(C.MODEL_NAMES), help="models, comma-separated (default all)")
    p.add_argument("--feet", default="pinned,contact", help="foot variants (default pinned,contact)")
    p.add_argument("--kinds", default="impulse,constant", help="push kinds (default both)")
    p.add_argument("--directions", default="+1,-1", help="+1 (the paper's), -1, or both (default)")
    p.add_argument("--table-dir", default=None, help="folder of <model>.json tables (default: the shipped ones)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-bounds", action="store_true", help="leave out the physical bounds (mjbalance.limits)")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[list, str]:
    from mjbalance.table1 import render, table1

    models = _csv(args.models)
    for m in models:
        if m not in C.MODEL_NAMES:
            raise MjBalanceError(f"unknown model {m!r}; valid: {', '.join(C.MODEL_NAMES)}")
    feet = _csv(args.feet)
    for f in feet:
        if f not in C.FOOT_VARIANTS:
            raise MjBalanceError(f"unknown foot {f!r}; valid: {', '.join(C.FOOT_VARIANTS)}")
    try:
        directions = [int(float(d)) for d in _csv(args.directions)]
    except ValueError:
        raise MjBalanceError(f"--directions must be +1, -1 or both, got {args.directions!r}") from None
    if any(d not in (1, -1) for d in directions):
        raise MjBalanceError(f"--directions must be +1, -1 or both, got {args.directions!r}")
    rows = table1(
        models,
        feet,
        _csv(args.kinds),
        directions,
        table_dir=args.table_dir,
        nthread=args.threads,
        bounds=not args.no_bounds,
    )
    return rows, render(rows)
