"""Argument helpers shared by subcommands (parsing only)."""

from __future__ import annotations

import argparse
import math

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError
from mjbalance.models import BalanceModel, load_model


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


def check_threads(n: int) -> int:
    if n < 0:
        raise MjBalanceError(f"--threads must be >= 0 (0: one per CPU), got {n}")
    return n
