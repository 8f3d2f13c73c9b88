"""``mjbalance maxpush``: the largest push a controller keeps balanced, by batched bisection in simulation."""

from __future__ import annotations

import argparse

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_model_args, check_threads, direction, model_from_args, positive_float
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("maxpush", help="largest push a controller keeps balanced (1%% resolution)")
    add_model_args(p)
    p.add_argument("--kind", required=True, help="impulse or constant")
    p.add_argument("--site", default="head", help="push site (default head)")
    p.add_argument("--direction", type=direction, default=1, help="+ (toward +x, default) or -")
    p.add_argument(
        "--controller",
        default="lqr",
        help="lqr (equilibrium target for constant pushes), lqr_upright, table or trajectory",
    )
    p.add_argument("--table", default=None, help="push table JSON (default: the shipped table of the model)")
    p.add_argument("--resolution", type=positive_float, default=0.01, help="relative resolution (default 0.01)")
    p.add_argument(
        "--horizon",
        type=positive_float,
        default=None,
        help="simulated time per candidate, s (default 6; the robot must be at rest over its last 0.5 s)",
    )
    p.add_argument("--threads", type=int, default=1)
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.analysis.maxpush import max_push
    from mjbalance.core.pushes import PUSH_KINDS
    from mjbalance.core.recovery import VERIFY_HORIZON_S

    if args.kind not in PUSH_KINDS:
        raise MjBalanceError(f"unknown push kind {args.kind!r}; valid: {', '.join(PUSH_KINDS)}")
    bm = model_from_args(args)
    bm.push_point(args.site)
    if args.controller == "trajectory":
        from mjbalance.analysis.trajectory_reach import trajectory_max_push

        r = trajectory_max_push(bm, args.kind, args.site, args.direction, args.table, args.resolution,
                                args.horizon or VERIFY_HORIZON_S)  # fmt: skip
    else:
        r = max_push(bm, args.kind, args.site, args.direction, args.controller, args.table, args.resolution,
                     args.horizon or VERIFY_HORIZON_S, check_threads(args.threads))  # fmt: skip
    out = r.as_dict()
    failed = "no size failed" if r.smallest_failed is None else f"fails at {r.smallest_failed:.4g} {r.unit}"
    text = (f"{r.model} ({r.foot}) {r.controller}: largest {r.kind} push at {r.site} toward "
            f"{'+x' if r.direction > 0 else '-x'} kept balanced: {r.max:.4g} {r.unit} "
            f"({failed}; {r.simulations} simulations)")  # fmt: skip
    return out, text
