"""``mjbalance optimize``: optimize push-table entries (continuation chains) and write them to a table file."""

from __future__ import annotations

import argparse
import sys

from mjbalance import constants as C
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import csv_choices, csv_list, output_file, positive_float, positive_sizes
from mjbalance.cli.common import directions as parse_directions
from mjbalance.core.pushes import PUSH_KINDS
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("optimize", help="optimize gains for pushes (the push table), resumable")
    p.add_argument("--model", required=True, help=f"one of {', '.join(C.MODEL_NAMES)}")
    p.add_argument("--foot", default="pinned,contact", help="pinned, contact or both (comma-separated)")
    p.add_argument("--kind", default="impulse,constant", help="impulse, constant or both")
    p.add_argument("--sites", default="head", help="push sites, comma-separated (e.g. head,chest)")
    p.add_argument("--directions", default="+1,-1", help="+1, -1 or both")
    p.add_argument("--sizes", default=None, help="sizes to optimize (comma-separated); default: up to the frontier")
    p.add_argument("--resolution", type=positive_float, default=None, help="frontier bisection resolution (0.02)")
    p.add_argument("--horizon", type=positive_float, default=None, help="optimization horizon, s (default 3)")
    p.add_argument("--maxiter", type=int, default=None, help="SLSQP iterations per entry (default 12)")
    p.add_argument("--ftol", type=positive_float, default=None, help="SLSQP tolerance on the scaled cost (1e-4)")
    p.add_argument(
        "--lqr-starts",
        type=int,
        default=None,
        help="weighted-LQR starts per stage before SLSQP (default 0: LQR and the previous entry only)",
    )
    p.add_argument(
        "--start-seed", type=int, default=None, help="seed of the weighted-LQR and evolution starts (default 0)"
    )
    p.add_argument(
        "--de-generations",
        type=int,
        default=None,
        help="most generations of a differential-evolution start around the best start, before SLSQP (default 0: none)",
    )
    p.add_argument("--de-population", type=int, default=None, help="gain sets per evolution generation (default 100)")
    p.add_argument(
        "--lift-from",
        default=None,
        help="a smaller model whose shipped table entries, lifted (missing joints held by LQR), join the starts",
    )
    p.add_argument(
        "--stiff-joints",
        default=None,
        help="joints (comma-separated, e.g. knee) that one more LQR start holds stiff (and the chain starts at the "
        "larger LQR max)",
    )
    p.add_argument(
        "--max-radius",
        type=float,
        default=None,
        help="largest closed-loop spectral radius at the desired state (default 0.999; 0: no stability term)",
    )
    p.add_argument(
        "--optimizer",
        default=None,
        help="slsqp (default: finite differences of the simulated cost), exact (IPOPT on the closed loop's exact "
        "derivatives, from the LQR, the previous entry and the bound's recovery) or shooting (SLSQP on the exact "
        "gradient of the rolled-out closed loop, same starts)",
    )
    p.add_argument(
        "--recheck",
        action="store_true",
        help="verify the chains' existing entries again under the current check (to rest over 6 s, radius within "
        "--max-radius) instead of optimizing; updates their all_balanced flags",
    )
    p.add_argument(
        "--rerun-done",
        action="store_true",
        help="run frontier chains the file marks done again under these settings (e.g. with --stiff-joints); "
        "sizes already in the file are read back",
    )
    p.add_argument("--workers", type=int, default=1, help="parallel chains (processes or Ray tasks)")
    p.add_argument("--backend", default="local", help="local (process pool) or ray")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--out", required=True, type=output_file, help="table file to write (resumed if it exists)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.synthesis.sweep import DEFAULT_RESOLUTION, plan_chains, sweep

    if args.model not in C.MODEL_NAMES:
        raise MjBalanceError(f"unknown model {args.model!r}; valid: {', '.join(C.MODEL_NAMES)}")
    feet = csv_choices(args.foot, C.FOOT_VARIANTS, "foot")
    kinds = csv_choices(args.kind, PUSH_KINDS, "push kind")
    directions = parse_directions(args.directions)
    from mjbalance.core.models import load_model

    bm = load_model(args.model, foot="pinned")
    sites = csv_list(args.sites)
    for s in sites:
        bm.site_id(s)
    sizes = positive_sizes(args.sizes) if args.sizes else None
    cfg = {}
    if args.horizon:
        cfg["horizon_s"] = args.horizon
    if args.maxiter is not None:
        cfg["maxiter"] = args.maxiter
    if args.ftol is not None:
        cfg["ftol"] = args.ftol
    if args.lqr_starts is not None:
        cfg["lqr_starts"] = args.lqr_starts  # OptimizeConfig refuses a negative count
    if args.start_seed is not None:
        cfg["start_seed"] = args.start_seed
    if args.de_generations is not None:
        cfg["de_generations"] = args.de_generations  # OptimizeConfig refuses a negative count
    if args.de_population is not None:
        cfg["de_population"] = args.de_population
    if args.stiff_joints is not None:
        from mjbalance.synthesis.optimize import stiff_lqr_gains

        stiff = tuple(csv_list(args.stiff_joints))
        try:
            if not stiff:
                raise MjBalanceError(f"no joint given; valid: {', '.join(bm.joint_names)}")
            stiff_lqr_gains(bm, stiff)  # refused here, before a table file is written
        except MjBalanceError as e:
            raise MjBalanceError(f"--stiff-joints: {e}") from None
        cfg["stiff_joints"] = stiff
    if args.max_radius is not None:
        cfg["max_radius"] = args.max_radius  # OptimizeConfig refuses a negative one
    if args.optimizer is not None:
        cfg["optimizer"] = args.optimizer  # OptimizeConfig refuses an unknown one
    from mjbalance.synthesis.optimize import OptimizeConfig

    OptimizeConfig(**cfg)  # bad settings refused here, before a progress bar or a table file
    if args.lift_from is not None:
        if args.lift_from not in C.MODEL_NAMES or C.MODEL_NAMES.index(args.lift_from) >= C.MODEL_NAMES.index(
            args.model
        ):
            smaller = C.MODEL_NAMES[: C.MODEL_NAMES.index(args.model)]
            raise MjBalanceError(
                f"--lift-from must be a smaller model than {args.model}; valid: {', '.join(smaller) or 'none'}"
            )
    specs = plan_chains(args.model, feet, kinds, sites, directions, sizes, args.resolution or DEFAULT_RESOLUTION,
                        args.lift_from)  # fmt: skip
    if args.recheck:
        from mjbalance.synthesis.sweep import recheck

        doc = recheck(specs, args.out, cfg)
        lines = [f"{args.out}: {doc['checked']} entries verified again, {len(doc['changed'])} changed"]
        lines += [f"  {c['chain']} {c['size']}: balanced {c['all_balanced']} ({', '.join(c['fail_reasons']) or 'ok'})"
                  for c in doc["changed"]]  # fmt: skip
        return doc, "\n".join(lines)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), unit="chain", file=sys.stderr, desc=f"optimize {args.model}")

    def progress(info: dict) -> None:
        if bar is None:
            return
        if info["kind"] == "done":
            bar.update(1)
        cost = info.get("cost")
        bar.set_postfix_str(
            f"entries {info['entries_written']}, {info['chain']} size {info.get('size')}"
            + (f" cost {cost:.4g}" if cost is not None else "")
        )

    try:
        summary = sweep(specs, args.out, workers=args.workers, backend=args.backend, address=args.address,
                        config_kwargs=cfg, progress=progress, rerun_done=args.rerun_done)  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
    from mjbalance.control.table import load_table
    from mjbalance.synthesis.sweep import frontier_summary

    table = load_table(args.model, args.out)
    summary["frontiers"] = frontier_summary(table)
    lines = [f"{args.out}: {len(table.entries)} entries ({summary['entries_written']} new)"]
    for r in summary["frontiers"]:
        lines.append(f"  {r['chain']}: frontier {r['largest_balanced']} {r['unit']} (LQR {r['lqr_max']}, "
                     f"failed at {r['smallest_failed']}; {r['stop_reason']})")  # fmt: skip
    return summary, "\n".join(lines)
