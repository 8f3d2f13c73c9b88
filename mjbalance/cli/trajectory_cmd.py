"""``mjbalance trajectory``: trajectory entries (``mjbalance.synthesis.trajectory``) into a push table, resumable."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_chain_table_args, chain_table_model, positive_float, positive_sizes
from mjbalance.cli.common import directions as parse_directions
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trajectory", help="trajectory entries: the least-cost recovery from a push and its TVLQR")
    p.add_argument("--kind", required=True, help="impulse or constant")
    size = p.add_mutually_exclusive_group(required=True)
    size.add_argument("--report", action="store_true",
                      help="compute nothing: each entry's basin in the table at --out under every tracking mode, and "
                      "the trajectory controller's max push against the bound")  # fmt: skip
    size.add_argument("--rebasin", action="store_true",
                      help="make no entry: verify every entry in the table at --out again and measure its basin "
                      "again under today's controller (after a change to it)")  # fmt: skip
    size.add_argument("--sizes", default=None, help="push sizes (N.s or N, comma-separated)")
    size.add_argument("--fractions", default=None,
                      help="push sizes as fractions of the shipped bound of each row (comma-separated)")  # fmt: skip
    p.add_argument("--horizon", type=positive_float, default=None, help="the recovery's horizon, s (default 3)")
    p.add_argument("--torque-reserve", type=float, default=None, help="fraction of the torque limits left (0.05)")
    p.add_argument("--range-reserve", type=float, default=None, help="margin inside the joint ranges, rad (0.02)")
    add_chain_table_args(p)
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.analysis.bounds.cache import viability_bound
    from mjbalance.core.pushes import PUSH_KINDS
    from mjbalance.synthesis.trajectory import TrajectoryConfig, rebasin_chain, trajectory_chain

    if args.kind not in PUSH_KINDS:
        raise MjBalanceError(f"unknown push kind {args.kind!r}; valid: {', '.join(PUSH_KINDS)}")
    bm = chain_table_model(args)
    kw = {k: v for k, v in (("horizon_s", args.horizon), ("torque_reserve", args.torque_reserve),
                            ("range_reserve_rad", args.range_reserve)) if v is not None}  # fmt: skip
    config = TrajectoryConfig(**kw)

    def progress(e: dict) -> None:
        if not args.no_progress:
            ok = "balanced" if e["all_balanced"] else f"not balanced ({e['fail_reason'] or e['nlp']['status']})"
            b = e["basin"]
            cpu = f", {e['cpu_s']:.0f} CPU s" if "cpu_s" in e else ""  # a stored entry keeps it in ``timing``
            sys.stderr.write(f"{bm.name} {e['kind']} {e['direction']:+d} {e['size']:g} {e['unit']}: {ok}, "
                             f"cost {e['cost']:.4g}, basin -{b['below']:g}/+{b['above']:g}{cpu}\n")  # fmt: skip

    if args.report:
        return _report(bm, args)
    rows: list[dict[str, Any]] = []
    for d in parse_directions(args.directions):
        if args.rebasin:
            table = rebasin_chain(bm, args.kind, args.site, d, args.out, config, progress)
            bound = None
        elif args.sizes is not None:
            sizes = positive_sizes(args.sizes)
            bound = None
        else:
            bound = viability_bound(bm, args.kind, args.site, d).bound
            sizes = [f * bound for f in positive_sizes(args.fractions, "--fractions")]
        if not args.rebasin:
            table = trajectory_chain(bm, args.kind, args.site, d, sizes, args.out, config, progress)
        from mjbalance.control.table import foot_key

        es = table.trajectory_entries(foot_key(bm), args.kind, args.site, d, balanced_only=False)
        rows.append({"direction": d, "bound": bound, "entries": [
            {k: e[k] for k in ("size", "unit", "all_balanced", "fail_reason", "cost", "basin", "n_knots", "nlp")}
            for e in es]})  # fmt: skip
    text = "\n".join(
        f"{bm.name} {args.kind} {r['direction']:+d}: "
        + ", ".join(
            f"{e['size']:g} {e['unit']} {'ok' if e['all_balanced'] else 'FAILED'} "
            f"(basin -{e['basin']['below']:g}/+{e['basin']['above']:g})"
            for e in r["entries"]
        )  # fmt: skip
        for r in rows
    )
    return {"model": bm.name, "foot": args.foot, "kind": args.kind, "site": args.site, "rows": rows,
            "config": config.settings(), "out": str(args.out)}, text  # fmt: skip


def _report(bm: Any, args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.analysis.trajectory_reach import trajectory_report

    rows = [trajectory_report(bm, args.kind, args.site, d, args.out) for d in parse_directions(args.directions)]
    lines = []
    for r in rows:
        lines.append(f"{r['model']} {r['kind']} {r['direction']:+d}: max {r['max']:.4g} {r['unit']} = "
                     f"{r['max_over_bound']:.3f} of the bound {r['bound']:.4g}")  # fmt: skip
        for e in r["entries"]:
            basins = ", ".join(f"{m} -{b['below']:g}/+{b['above']:g}" for m, b in e["basin"].items())
            lines.append(f"  {e['size']:g} {r['unit']} ({e['fraction']:.2f}): {basins}")
    return {"rows": rows}, "\n".join(lines)
