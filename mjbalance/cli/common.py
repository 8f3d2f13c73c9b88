"""Argument helpers shared by subcommands (parsing only)."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.errors import MjBalanceError


def add_model_args(parser: argparse.ArgumentParser, default_foot: str = "contact") -> None:
    parser.add_argument("--model", required=True, help=f"one of {', '.join(C.MODEL_NAMES)}")
    parser.add_argument(
        "--foot", default=default_foot, help="contact (real foot), pinned (the paper's welded ankle) or human"
    )
    parser.add_argument("--foot-length", type=float, default=None, help="sole length, m (default 0.24)")
    parser.add_argument("--heel-length", type=float, default=None, help="ankle to heel, m (default: half the sole)")


def model_from_args(args: argparse.Namespace) -> BalanceModel:
    return load_model(args.model, foot=args.foot, foot_length=args.foot_length, heel_length=args.heel_length)


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def _writable_folder(folder: Path, what: str) -> None:
    if not folder.is_dir():
        why = "is not a folder" if folder.exists() else "does not exist"
        raise argparse.ArgumentTypeError(f"{what} {str(folder)!r} {why}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{what} {str(folder)!r} is not writable")


def output_file(text: str) -> str:
    """An output file (argparse type): its folder must exist and be writable and the path must not be a folder.

    Checked when the arguments are parsed, before any work, so that a long run never ends in a failed write.
    Returns the path as given."""
    if not text.strip():
        raise argparse.ArgumentTypeError("the output path is empty")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a file")
    _writable_folder(path.parent, f"the folder of {text!r},")
    return text


def output_folder(text: str) -> str:
    """An output folder (argparse type): a writable folder, or a new one whose parent folder exists and is writable
    (only the last level is created). Returns the path as given."""
    if not text.strip():
        raise argparse.ArgumentTypeError("the output folder is empty")
    path = Path(text)
    if path.exists():
        _writable_folder(path, "the output folder")
    else:
        _writable_folder(path.parent, f"the parent folder of {text!r},")
    return text


def check_threads(n: int) -> int:
    if n < 0:
        raise MjBalanceError(f"--threads must be >= 0 (0: one per CPU), got {n}")
    return n


def csv_list(text: str) -> list[str]:
    """The non-empty items of a comma-separated option."""
    return [t.strip() for t in text.split(",") if t.strip()]


def add_chain_table_args(parser: argparse.ArgumentParser) -> None:
    """The arguments of a command that optimizes a chain of entries into a push table (``late``)."""
    parser.add_argument("--model", required=True, help=f"one of {', '.join(C.MODEL_NAMES)}")
    parser.add_argument("--foot", default="pinned", help="pinned (default) or contact")
    parser.add_argument("--site", default="head")
    parser.add_argument("--directions", default="+1", help="+1 (default), -1 or both")
    parser.add_argument(
        "--out",
        required=True,
        type=output_file,
        help="the push table to extend (the model's table; written atomically)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")


def chain_table_model(args: argparse.Namespace) -> BalanceModel:
    """The model of ``add_chain_table_args``'s arguments; raises for an unknown model, foot or site."""
    (model,) = csv_choices(args.model, C.MODEL_NAMES, "model")
    if args.foot not in ("pinned", "contact"):
        raise MjBalanceError(f"unknown foot {args.foot!r}; valid: pinned, contact")
    bm = load_model(model, foot=args.foot)
    bm.push_point(args.site)  # an unknown site: the model's message
    return bm


def positive_sizes(text: str, flag: str = "--sizes") -> list[float]:
    """The push sizes of a comma-separated option: finite numbers > 0, at least one."""
    try:
        sizes = [float(s) for s in csv_list(text)]
    except ValueError:
        raise MjBalanceError(f"{flag} must be numbers (comma-separated), got {text!r}") from None
    if not sizes or any(not (math.isfinite(s) and s > 0) for s in sizes):
        raise MjBalanceError(f"{flag} must be finite numbers > 0 (comma-separated), got {text!r}")
    return sizes


def csv_choices(text: str, valid: tuple[str, ...] | list[str], what: str) -> list[str]:
    """A comma-separated option whose items must all be ``valid``; raises naming the first that is not."""
    items = csv_list(text)
    for item in items:
        if item not in valid:
            raise MjBalanceError(f"unknown {what} {item!r}; valid: {', '.join(valid)}")
    return items


_DIRECTIONS = {"+": 1, "+1": 1, "1": 1, "right": 1, "-": -1, "-1": -1, "left": -1}


def direction(text: str) -> int:
    """One push direction (argparse type): ``+``/``+1``/``right`` is +x, ``-``/``-1``/``left`` is -x."""
    if text.strip() not in _DIRECTIONS:
        raise argparse.ArgumentTypeError(f"direction must be + or - (or +1/-1), got {text!r}")
    return _DIRECTIONS[text.strip()]


def directions(text: str) -> list[int]:
    """A comma-separated list of directions (``+1,-1`` for both)."""
    items = csv_list(text)
    if not items or any(d not in _DIRECTIONS for d in items):
        raise MjBalanceError(f"--directions must be +1, -1 or both (+1,-1), got {text!r}")
    return [_DIRECTIONS[d] for d in items]
