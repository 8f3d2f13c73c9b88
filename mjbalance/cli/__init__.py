"""The ``mjbalance`` command: argument parsing and error formatting only.

Each subcommand lives in its own module of this package with ``add_parser(subparsers)``; the parser it adds sets
``run`` to a function of the parsed arguments that returns a JSON-ready result and a text rendering of it.
Every subcommand that reports takes ``--json`` and then prints one JSON document on stdout.
Bad input prints one line on stderr and exits with code 2, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from mjbalance.errors import MjBalanceError
from mjbalance.io import to_json

SUBCOMMANDS: tuple[str, ...] = (
    "models",
    "simulate",
    "bench",
    "optimize",
    "late",
    "tables",
    "trajectory",
    "maxpush",
    "table1",
    "validate",
    "estimate",
    "compare",
    "limits",
    "family",
    "detection",
    "jitter",
    "video",
    "figures",
    "report",
)
"""Subcommand modules, in the order ``mjbalance --help`` lists them; missing modules are skipped."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mjbalance", description="Physics-checked humanoid balance control (Xing & Liu, 2011).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"mjbalance.cli.{name}_cmd")
        except ModuleNotFoundError as e:
            if e.name == f"mjbalance.cli.{name}_cmd":
                continue
            raise
        module.add_parser(sub)
    return parser


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON document on stdout")


def main(argv: Sequence[str] | None = None) -> int:
    from mjbalance.media.gl import default_mujoco_gl

    default_mujoco_gl()  # headless by default, before a subcommand imports dm_control (the tasks) or renders
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result, text = args.run(args)
    except MjBalanceError as e:
        sys.stderr.write(f"mjbalance {args.command}: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"mjbalance {args.command}: interrupted\n")
        return 130
    if getattr(args, "json", False):
        sys.stdout.write(to_json(result) + "\n")
    elif text:
        sys.stdout.write(text.rstrip("\n") + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
