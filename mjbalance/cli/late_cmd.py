"""``mjbalance late``: optimize late entries (``mjbalance.late``) into a push table, resumable."""

from __future__ import annotations

import argparse
import sys

from mjbalance import constants as C
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import csv_choices, positive_sizes
from mjbalance.cli.common import directions as parse_directions
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("late", help="optimize late entries (constant pushes seen up to 0.1 s late), resumable")
    p.add_argument("--model", required=True, help=f"one of {', '.join(C.MODEL_NAMES)}")
    p.add_argument("--foot", default="pinned", help="pinned (default) or contact")
    p.add_argument("--site", default="head")
    p.add_argument("--directions", default="+1", help="+1 (default), -1 or both")
    p.add_argument("--sizes", default=None, help="forces, N (comma-separated); default: from 0.6 x the table's "
                   "constant frontier up to it, every 2 N")  # fmt: skip
    p.add_argument("--generations", type=int, default=None, help="most evolution generations per entry (100)")
    p.add_argument("--population", type=int, default=None, help="gain sets per generation (100)")
    p.add_argument("--seed", type=int, default=None, help="seed of the evolution (0)")
    p.add_argument("--no-limit-guard", action="store_true",
                   help="cases without the online controller's joint-limit guard (controllers.LimitGuard)")  # fmt: skip
    p.add_argument("--retry-failed", action="store_true",
                   help="search again the forces whose entry in the file is not balanced (e.g. with another --seed "
                   "or more --generations); the new one is kept if balanced or cheaper")  # fmt: skip
    p.add_argument("--out", required=True, help="the push table to extend (the model's table; written atomically)")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.late import LateConfig, late_chain
    from mjbalance.models import load_model

    (model,) = csv_choices(args.model, C.MODEL_NAMES, "model")
    if args.foot not in ("pinned", "contact"):
        raise MjBalanceError(f"unknown foot {args.foot!r}; valid: pinned, contact")
    forces = None if args.sizes is None else positive_sizes(args.sizes)
    kw = {k: v for k, v in (("generations", args.generations), ("population", args.population),
                            ("seed", args.seed)) if v is not None}  # fmt: skip
    if args.no_limit_guard:
        kw["limit_guard"] = None
    config = LateConfig(**kw)
    bm = load_model(model, foot=args.foot)
    bm.push_point(args.site)  # an unknown site: the model's message

    def progress(rec: dict) -> None:
        if not args.no_progress:
            ok = "balanced" if rec["all_balanced"] else "not balanced"
            sys.stderr.write(f"{model} late {rec['size']:g} N: {ok}, cost {rec['cost']:.4g}, "
                             f"{rec['generations']} generations\n")  # fmt: skip

    chains = [late_chain(bm, args.out, d, args.site, forces, config, progress, args.retry_failed)
              for d in parse_directions(args.directions)]  # fmt: skip
    text = "\n".join(
        f"{c['model']} {c['foot']} {c['site']} {c['direction']:+d}: {len(c['balanced'])} of {len(c['forces'])} forces "
        f"balanced: {', '.join(f'{f:g}' for f in c['balanced']) or 'none'} N"
        for c in chains
    )
    return {"chains": chains, "config": config.describe()}, text
