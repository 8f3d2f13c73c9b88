"""``mjbalance family``: how large a push the paper's controller family holds, found with exact gradients from
several starts, beside the bound and the shipped table's frontier (``analysis.family``)."""

from __future__ import annotations

import argparse

from mjbalance import constants as C
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import csv_list, direction, positive_float
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("family", help="the paper's controller family's largest push with exact gradients (pinned)")
    p.add_argument("--model", required=True, help=f"one of {', '.join(C.MODEL_NAMES)}")
    p.add_argument("--foot", default="pinned", help="pinned (default; the NLP holds the foot still)")
    p.add_argument("--kind", required=True, help="impulse (0.1 s, N.s) or constant (N)")
    p.add_argument("--site", default="head", help="push site (default head)")
    p.add_argument("--direction", type=direction, default=1, help="+ (toward +x, default) or -")
    p.add_argument("--starts", default="lqr,previous,bound_fit", help="start gains, comma-separated")
    p.add_argument("--horizon", type=positive_float, default=3.0, help="NLP horizon, s (default 3)")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.analysis.family import ReachConfig, family_reach
    from mjbalance.core.models import load_model

    if args.model not in C.MODEL_NAMES:
        raise MjBalanceError(f"unknown model {args.model!r}; valid: {', '.join(C.MODEL_NAMES)}")
    if args.foot != "pinned":
        raise MjBalanceError(f"--foot must be pinned (the chain holds the foot still), got {args.foot!r}")
    cfg = ReachConfig(starts=tuple(csv_list(args.starts)), horizon_s=args.horizon)
    bm = load_model(args.model, foot=args.foot)
    bm.push_point(args.site)
    doc = family_reach(bm, args.kind, args.site, args.direction, cfg)
    u = doc["unit"]
    lines = [f"{doc['model']} {doc['kind']} at {doc['site']} toward {'+' if doc['direction'] > 0 else '-'}x: bound "
             f"{doc['bound']:.4g} {u}, shipped frontier {doc['shipped_frontier']} {u}"]  # fmt: skip
    for r in doc["starts"]:
        nlp = "-" if r["nlp_size"] is None else f"{r['nlp_size']:.4g}"
        ver = "-" if r["verified_size"] is None else f"{r['verified_size']:.4g}"
        lines.append(f"  {r['start']}: feasible at {r['start_feasible_size']:.4g}, NLP {nlp}, verified {ver} {u} "
                     f"({r['status']})")  # fmt: skip
    if doc["fit"] is not None:
        lines.append(f"  one K fitted to the certified recovery ({doc['fit']['certified']:.4g} {u}): residual "
                     f"{doc['fit']['residual']:.3f} (linear {doc['fit']['linear_residual']:.3f})")  # fmt: skip
    return doc, "\n".join(lines)
