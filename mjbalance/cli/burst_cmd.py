"""``mjbalance burst``: optimize burst entries (``mjbalance.synthesis.burst``) into a push table, resumable."""

from __future__ import annotations

import argparse
import sys

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_chain_table_args, chain_table_model, positive_float
from mjbalance.cli.common import directions as parse_directions
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("burst", help="optimize burst entries (a push whose kind is not known yet), resumable")
    p.add_argument("--step", type=positive_float, default=None, help="force step between entries, N (default 5)")
    p.add_argument("--maxiter", type=int, default=None, help="SLSQP iterations per entry (default 30)")
    add_chain_table_args(p)
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.synthesis.burst import BurstConfig, burst_chain

    bm = chain_table_model(args)
    model = bm.name
    if args.maxiter is not None and args.maxiter < 1:
        raise MjBalanceError(f"--maxiter must be >= 1, got {args.maxiter}")
    kw = {k: v for k, v in (("step_n", args.step), ("maxiter", args.maxiter)) if v is not None}
    config = BurstConfig(**kw)

    def progress(rec: dict) -> None:
        if not args.no_progress:
            ok = "balanced" if rec["all_balanced"] else "not balanced"
            sys.stderr.write(f"{model} burst {rec['size']:g} N: {ok}, cost {rec['cost']:.4g}\n")

    chains = [burst_chain(bm, args.out, d, args.site, config, progress) for d in parse_directions(args.directions)]
    text = "\n".join(
        f"{c['model']} {c['foot']} {c['site']} {c['direction']:+d}: {c['entries']} balanced entries up to "
        f"{c['largest_balanced_n']} N ({c['stop_reason']})"
        for c in chains
    )
    return {"chains": chains, "config": config.describe()}, text
