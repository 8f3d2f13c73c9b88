"""``mjbalance report``: the whole validation (Table 1, contact, comparisons, figures, videos) in one folder."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import check_threads, output_folder


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="run the whole validation and write report/README.md with figures and videos")
    p.add_argument("--out", default="report", type=output_folder, help="report folder (default report/)")
    p.add_argument("--quick", action="store_true", help="fewer models, directions, sizes and draws; short videos")
    p.add_argument(
        "--full",
        action="store_true",
        help="the comparison as max pushes of LQR, oracle and online (most of an hour on 2 cores) instead of the "
        "online recovery rates",
    )
    p.add_argument("--showcase-dir", default=None, help="where the videos go (default OUT/videos)")
    p.add_argument("--threads", type=int, default=0, help="MuJoCo threads per batch (default 0: one per CPU)")
    p.add_argument(
        "--workers", type=int, default=0, help="processes for sections and comparison rows (default 0: one per CPU)"
    )
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="where the comparison's rows run")
    p.add_argument(
        "--sections", default=None, help="comma-separated: table1,contact,compare,figures,videos (default all)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.report import ReportConfig, make_report

    cfg = ReportConfig(
        out_dir=Path(args.out),
        quick=args.quick,
        full=args.full,
        showcase_dir=Path(args.showcase_dir) if args.showcase_dir else None,
        nthread=check_threads(args.threads),
        workers=args.workers,
        backend=args.backend,
        command=_command(args),
        sections=tuple(x.strip() for x in args.sections.split(",") if x.strip()) if args.sections else None,
    )
    meta = make_report(cfg, progress=not args.no_progress)
    lines = [f"wrote {meta['readme']} in {meta['wall_s']:.0f} s"]
    for key, s in meta["sections"].items():
        lines.append(f"  {key:<8} {s['status']:<14} {s['wall_s']:7.1f} s")
    return meta, "\n".join(lines)


def _command(args: argparse.Namespace) -> str:
    """The command that makes this report again (from the parsed options, so it holds for any caller)."""
    parts = ["mjbalance", "report", "--out", shlex.quote(args.out)]
    if args.quick:
        parts.append("--quick")
    if args.full:
        parts.append("--full")
    if args.showcase_dir:
        parts += ["--showcase-dir", shlex.quote(args.showcase_dir)]
    if args.sections:
        parts += ["--sections", shlex.quote(args.sections)]
    if args.threads != 0:
        parts += ["--threads", str(args.threads)]
    if args.workers != 0:
        parts += ["--workers", str(args.workers)]
    if args.backend != "local":
        parts += ["--backend", args.backend]
    return " ".join(parts)
