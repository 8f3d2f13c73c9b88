"""``mjbalance figures``: the paper's trajectory figures (Fig. 3, 4, 6, 7, 8, 10, 12) redrawn from simulations."""

from __future__ import annotations

import argparse

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import output_folder


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("figures", help="redraw the paper's Fig. 3, 4, 6, 7, 8, 10 and 12 from simulations (PNG)")
    p.add_argument("--out", required=True, type=output_folder, help="output folder (PNG per figure and figures.json)")
    p.add_argument("--only", default=None, help="comma-separated figure names, e.g. fig3,fig8 (default: all)")
    p.add_argument("--foot", default="pinned", help="pinned (the paper's, default) or contact")
    p.add_argument("--quick", action="store_true", help="short horizon, low resolution")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.media.figures import make_figures

    names = [n.strip() for n in args.only.split(",") if n.strip()] if args.only else None
    results = make_figures(args.out, names, foot=args.foot, quick=args.quick)
    out = {"out": args.out, "foot": args.foot, "quick": args.quick, "figures": [r.summary() for r in results]}
    lines = []
    for r in results:
        parts = []
        for cases in r.cases.values():
            fell = [f"{c['size']:g}" for c in cases if not c["balanced"]]
            used = "/".join(sorted({c["controller_used"] for c in cases}))
            parts.append(f"{used}: " + (f"fell at {', '.join(fell)} {r.spec.unit}" if fell else "all balanced"))
        lines.append(
            f"{r.path}: {r.spec.paper}; {len(r.spec.sizes)} pushes; {'; '.join(parts)}"
            + (f" ({'; '.join(r.notes)})" if r.notes else "")
        )
    return out, "\n".join(lines)
