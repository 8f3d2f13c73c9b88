"""``mjbalance table1``: the paper's Table 1 side by side with ours (LQR and optimized, pinned and contact foot)."""

from __future__ import annotations

import argparse
import sys

from mjbalance import constants as C
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import check_threads, csv_choices
from mjbalance.cli.common import directions as parse_directions
from mjbalance.core.pushes import PUSH_KINDS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("table1", help="the paper's Table 1 reproduced, every figure verified by simulation")
    p.add_argument("--models", default=",".join(C.MODEL_NAMES), help="models, comma-separated (default all)")
    p.add_argument("--feet", default="pinned,contact", help="foot variants (default pinned,contact)")
    p.add_argument("--kinds", default="impulse,constant", help="push kinds (default both)")
    p.add_argument("--directions", default="+1,-1", help="+1 (the paper's), -1, or both (default)")
    p.add_argument("--table-dir", default=None, help="folder of <model>.json tables (default: the shipped ones)")
    p.add_argument("--threads", type=int, default=0, help="MuJoCo threads per batch (default 0: one per CPU)")
    p.add_argument("--no-bounds", action="store_true", help="leave out the physical bounds (mjbalance.analysis.bounds)")
    p.add_argument(
        "--compute-bounds",
        action="store_true",
        help="run the trajectory optimization for bounds not in the cache (minutes each; default: leave them out)",
    )
    p.add_argument(
        "--workers", type=int, default=1, help="processes, one model and foot each at a time (default 1: threads only)"
    )
    p.add_argument(
        "--full",
        action="store_true",
        help="search every row again (minutes) instead of replaying the stored answers (default: replay them, "
        "search only rows with no stored answer or whose replay disagrees)",
    )
    p.add_argument(
        "--write-store", action="store_true", help="write the rows searched here into the store (data/table1.json)"
    )
    p.add_argument(
        "--trajectory",
        action="store_true",
        help="add the trajectory entries' max push where the model has them (searched, no stored answers)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--markdown", action="store_true", help="print the README's headline table (Markdown)")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[list, str]:
    from mjbalance.analysis.table1 import markdown, render, table1

    models = csv_choices(args.models, C.MODEL_NAMES, "model")
    feet = csv_choices(args.feet, C.FOOT_VARIANTS, "foot")
    directions = parse_directions(args.directions)
    rows = table1(
        models,
        feet,
        csv_choices(args.kinds, PUSH_KINDS, "push kind"),
        directions,
        table_dir=args.table_dir,
        nthread=check_threads(args.threads),
        bounds=not args.no_bounds,
        compute_bounds=args.compute_bounds,
        progress=None if args.no_progress else _bar(),
        workers=args.workers,
        search="full" if args.full else "stored",
        write_store=args.write_store,
        trajectory=args.trajectory,
    )
    for row in rows:
        if row.get("stored_disagreed"):
            print(f"note: the stored answer of {row['model']} {row['foot']} {row['controller']} {row['kind']} "
                  f"{row['direction']:+d} disagreed with its replay; searched again", file=sys.stderr)  # fmt: skip
    return rows, markdown(rows) if args.markdown else render(rows)


def _bar():
    """A tqdm bar on stderr counting finished rows (its ETA from the rows done so far)."""
    import sys

    from tqdm import tqdm

    bar = tqdm(desc="table1", unit="row", file=sys.stderr, leave=False, disable=None)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()
        if done >= total:
            bar.close()

    return update
