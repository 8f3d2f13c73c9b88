"""``mjbalance tables build``: every shipped table and the data made from them, from scratch, in one command."""

from __future__ import annotations

import argparse
from dataclasses import replace

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import csv_list
from mjbalance.errors import MjBalanceError
from mjbalance.recipe.config import SHIPPED_RECIPE, STAGES


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tables", help="build the push tables, bounds and the data made from them (one recipe)")
    tsub = p.add_subparsers(dest="tables_command", metavar="{build}")
    b = tsub.add_parser("build", help="run the recipe into a data folder (resumable)")
    b.add_argument("--out", required=True, help="data folder to build (created; a rerun resumes it)")
    b.add_argument("--models", default=None, help="models, comma-separated (default: all four)")
    b.add_argument("--stages", default=None, help=f"stages, comma-separated (default: {','.join(STAGES)})")
    b.add_argument("--workers", type=int, default=SHIPPED_RECIPE.workers, help="processes or Ray tasks (default 2)")
    b.add_argument("--backend", default="local", help="local (process pool) or ray")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_json_flag(b)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.recipe.build import build

    if args.tables_command != "build":
        raise MjBalanceError("tables needs a command: build")
    cfg = SHIPPED_RECIPE
    if args.models:
        cfg = replace(cfg, models=tuple(csv_list(args.models)))
    if args.stages:
        cfg = replace(cfg, stages=tuple(csv_list(args.stages)))
    cfg = replace(cfg, workers=args.workers, backend=args.backend)
    state = build(cfg, args.out, progress=not args.no_progress)
    lines = [f"{name}: {s['wall_s']} s ({s['cpu_s']} CPU s), wrote {len(s['wrote'])} files"
             for name, s in state["stages"].items()]  # fmt: skip
    lines.append(f"{args.out}: {len(state['output_digests'])} files, {state['wall_s']} s in all")
    return state, "\n".join(lines)
