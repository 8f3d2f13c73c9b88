"""``mjbalance validate``: do the pinned-foot controllers keep a real foot flat? Verdict per push, summary per model."""

from __future__ import annotations

import argparse

from mjbalance import constants as C
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import check_threads, output_file, positive_float
from mjbalance.contact.validate import ALL_CONTROLLERS, CONTROLLERS, ValidateConfig, format_text, validate
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "validate", help="contact validity: CoP, tilt and slip of the real foot under the table's pushes"
    )
    p.add_argument("--models", nargs="+", default=list(C.MODEL_NAMES), help=f"default: {' '.join(C.MODEL_NAMES)}")
    p.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), help=f"default: {' '.join(CONTROLLERS)}")
    p.add_argument("--horizon", type=positive_float, default=ValidateConfig.horizon_s, help="s per push (default 3)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, type=output_file, help="also write the JSON report to this file")
    p.add_argument(
        "--table1",
        action="store_true",
        help="also Table 1 with the real foot: largest push keeping the foot flat, and what limits it",
    )
    p.add_argument(
        "--foot-aware",
        action="store_true",
        help="also re-optimize each table's frontier entry on the real foot, with and without the CoP penalty",
    )
    p.add_argument(
        "--foot-sweep",
        action="store_true",
        help="also find the shortest sole and heel that keep the foot flat (about 30 s per model)",
    )
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    for c in args.controllers:
        if c not in ALL_CONTROLLERS:
            raise MjBalanceError(f"unknown controller {c!r} for validate; valid: {', '.join(ALL_CONTROLLERS)}")
    config = ValidateConfig(horizon_s=args.horizon, nthread=check_threads(args.threads))
    report = validate(args.models, args.controllers, config)
    text = format_text(report)
    if args.table1:
        from mjbalance.contact.real_foot import format_table1, real_foot_table1

        report["table1_real_foot"] = real_foot_table1(args.models, controllers=args.controllers, config=config)
        text += "\n" + format_table1(report["table1_real_foot"])
    if args.foot_aware:
        from mjbalance.contact.real_foot import foot_aware_comparison

        rows = []
        for m in args.models:
            for kind in ("impulse", "constant"):
                try:
                    rows.append(foot_aware_comparison(m, kind, 1, config=config))
                except MjBalanceError as e:
                    rows.append({"model": m, "kind": kind, "error": str(e)})
        report["foot_aware"] = rows
        text += "\n" + "\n".join(str(r) for r in rows)
    if args.foot_sweep:
        from mjbalance.contact.footsweep import foot_sweep, format_sweep, static_checks

        report["foot_sweep"] = {m: foot_sweep(m, config=config) for m in args.models}
        report["static_checks"] = static_checks()
        text += "\n" + format_sweep(report["foot_sweep"], report["static_checks"])
    if args.out:
        atomic_write_json(args.out, report)
    return report, text
