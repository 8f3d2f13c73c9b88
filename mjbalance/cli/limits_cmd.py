"""``mjbalance limits``: the largest push any controller could recover (viability bound) for one model and push."""

from __future__ import annotations

import argparse

from mjbalance.analysis.bounds.cache import viability_bound
from mjbalance.analysis.bounds.exact import KINDS
from mjbalance.analysis.bounds.shooting import OTHER_CERTIFICATES
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_model_args, direction, model_from_args
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("limits", help="physical bound: the largest push any controller could recover")
    add_model_args(p, default_foot="pinned")
    p.add_argument("--kind", required=True, help="impulse (0.1 s, N.s) or constant (N)")
    p.add_argument("--site", default="head", help="push site (head, chest, hip, knee) or BODY+HEIGHT")
    p.add_argument("--direction", type=direction, default=1, help="+ (toward +x, default) or -")
    p.add_argument("--method", default="auto", help="auto (exact for one_link, trajopt otherwise), exact, trajopt")
    p.add_argument("--no-cache", action="store_true", help="recompute a trajectory-optimization bound (minutes)")
    p.add_argument(
        "--refresh",
        action="store_true",
        help="compute a cached trajectory-optimization bound again (after the tables changed); keeps the larger",
    )
    p.add_argument(
        "--knot-lqr",
        action="store_true",
        help="compute (or read) the knot-LQR certificate (several starts, 2 s; limits.OTHER_CERTIFICATES) instead of "
        "the default bound; the default bound then counts it if its optimum replays balanced",
    )
    p.add_argument("--details", action="store_true", help="include the convergence details (and torques) in --json")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    if args.kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {args.kind!r}; valid: {', '.join(KINDS)}")
    bm = model_from_args(args)
    if args.knot_lqr and bm.n_joints == 1:
        raise MjBalanceError("--knot-lqr is for two_link to four_link (one_link's bound is exact)")
    b = viability_bound(
        bm,
        args.kind,
        args.site,
        args.direction,
        method="trajopt" if args.knot_lqr else args.method,
        config=OTHER_CERTIFICATES[0] if args.knot_lqr else None,
        use_cache=not args.no_cache,
        allow_compute=True,
        refresh=args.refresh,
    )
    out = b.to_json()
    if not args.details:
        out["details"] = {k: v for k, v in out["details"].items() if k not in ("feedforward_nm", "starts", "config")}
    sign = "+" if b.direction > 0 else "-"
    text = (
        f"{b.model} ({b.foot}) {b.kind} push at {b.site} toward {sign}x: bound {b.bound:.4g} {b.unit} "
        f"[{b.method}, limited by {b.limited_by}]"
    )
    return out, text
