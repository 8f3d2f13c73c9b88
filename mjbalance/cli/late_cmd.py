"""``mjbalance late``: optimize late entries (``mjbalance.synthesis.late``) into a push table, resumable."""

from __future__ import annotations

import argparse
import sys

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_chain_table_args, chain_table_model, positive_sizes
from mjbalance.cli.common import directions as parse_directions
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("late", help="optimize late entries (constant pushes seen up to 0.1 s late), resumable")
    p.add_argument("--sizes", default=None, help="forces, N (comma-separated); default: from 0.6 x the table's "
                   "constant frontier up to it, every 2 N")  # fmt: skip
    p.add_argument("--generations", type=int, default=None, help="most evolution generations per entry (100)")
    p.add_argument("--population", type=int, default=None, help="gain sets per generation (100)")
    p.add_argument("--seed", type=int, default=None, help="seed of the evolution (0)")
    p.add_argument("--no-limit-guard", action="store_true",
                   help="cases without the online controller's joint-limit guard (feedback.LimitGuard)")  # fmt: skip
    p.add_argument("--retry-failed", action="store_true",
                   help="search again the forces whose entry in the file is not balanced (e.g. with another --seed "
                   "or more --generations); the new one is kept if balanced or cheaper")  # fmt: skip
    p.add_argument("--start-delays", default=None,
                   help="the delays (s, comma-separated) the zero-push entry acts before the late entry, one case each "
                   "(default 0,0.03,0.06,0.1)")  # fmt: skip
    add_chain_table_args(p)
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.synthesis.late import LateConfig, late_chain

    bm = chain_table_model(args)
    model = bm.name
    forces = None if args.sizes is None else positive_sizes(args.sizes)
    kw = {k: v for k, v in (("generations", args.generations), ("population", args.population),
                            ("seed", args.seed)) if v is not None}  # fmt: skip
    if args.no_limit_guard:
        kw["limit_guard"] = None
    if args.start_delays is not None:
        try:
            kw["start_delays_s"] = tuple(float(x) for x in args.start_delays.split(","))
        except ValueError:
            msg = f"--start-delays must be numbers (s) separated by commas, got {args.start_delays!r}"
            raise MjBalanceError(msg) from None
    config = LateConfig(**kw)

    def progress(rec: dict) -> None:
        if not args.no_progress:
            ok = "balanced" if rec["all_balanced"] else "not balanced"
            sys.stderr.write(f"{model} late {rec['size']:g} N: {ok}, cost {rec['cost']:.4g}, "
                             f"{rec['generations']} generations\n")  # fmt: skip

    chains = [late_chain(bm, args.out, d, args.site, forces, config, progress, args.retry_failed)
              for d in parse_directions(args.directions)]  # fmt: skip
    text = "\n".join(
        f"{c['model']} {c['foot']} {c['site']} {c['direction']:+d}: {len(c['balanced'])} of {len(c['forces'])} forces "
        f"balanced: {', '.join(f'{f:g}' for f in c['balanced']) or 'none'} N (the chain's balanced entries: "
        f"{', '.join(f'{f:g}' for f in c['chain_balanced']) or 'none'} N)"
        for c in chains
    )
    return {"chains": chains, "config": config.describe()}, text
