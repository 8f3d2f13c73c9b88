"""``mjbalance compare``: max push of LQR, the oracle table controller and the online controller, in one table."""

from __future__ import annotations

import argparse

from mjbalance import constants as C
from mjbalance.analysis.compare import CompareConfig, compare, format_table
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import csv_choices, csv_list, positive_float
from mjbalance.cli.common import directions as parse_directions
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="max push: LQR vs table with the true push (oracle) vs online (estimated)")
    p.add_argument("--models", default=",".join(C.MODEL_NAMES), help="comma-separated (default: all four)")
    p.add_argument("--foot", default="pinned", help="pinned (default) or contact")
    p.add_argument("--site", default="head")
    p.add_argument("--kinds", default="impulse,constant")
    p.add_argument("--directions", default="+1,-1", help="+1, -1 or both (default)")
    p.add_argument("--table", default=None, help="push table JSON (only with a single model)")
    p.add_argument("--noise-deg", type=float, default=0.1, help="encoder noise of the online runs, degrees")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--draws",
        type=int,
        default=1,
        help="online: encoder-noise draws per size; a size counts only if every draw recovers (default 1)",
    )
    p.add_argument(
        "--target-draws",
        type=int,
        default=0,
        help="online: also run this many encoder-noise draws of the push at 90%% of the oracle's max and count those "
        "recovered (default 0: not run)",
    )
    p.add_argument(
        "--burst-constant-cap",
        type=float,
        default=CompareConfig.burst_constant_cap,
        help="online: a burst's constant lookup is capped at this fraction of the constant frontier (default 0.65; "
        "1: no cap)",
    )
    p.add_argument(
        "--limit-margin",
        type=float,
        default=CompareConfig.limit_margin_rad,
        help="online: the closed loop rests at least this far inside every joint range, rad (default 0.04; 0: at "
        "most on the range)",
    )
    p.add_argument(
        "--no-limit-guard",
        action="store_true",
        help="online: no joint-limit guard (controllers.LimitGuard) on top of the feedback",
    )
    p.add_argument(
        "--predict-horizon",
        type=float,
        default=CompareConfig.predict_horizon_s,
        help="online: the table entry for a constant push or a burst is the one whose closed loop, simulated this "
        "far ahead from the estimated state, is best, s (default %(default)s; 0: the entry at the estimate)",
    )
    p.add_argument(
        "--no-late-entries",
        action="store_true",
        help="online: the predicted choice weighs the table's constant entries only, not its late entries "
        "(mjbalance.synthesis.late)",
    )
    p.add_argument(
        "--no-guard-in-prediction",
        action="store_true",
        help="online: the predicted choice simulates the candidates without the joint-limit guard that the "
        "controller adds",
    )
    p.add_argument(
        "--false-alarm",
        type=float,
        default=CompareConfig.false_alarm,
        help="one_link: the ideal detector's false-alarm probability per decision for the detection-limited max "
        "(default %(default)s)",
    )
    p.add_argument("--horizon", type=positive_float, default=CompareConfig.horizon_s)
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    models = csv_choices(args.models, C.MODEL_NAMES, "model")
    if args.table and len(models) != 1:
        raise MjBalanceError("--table needs exactly one model in --models")
    directions = tuple(parse_directions(args.directions))
    config = CompareConfig(
        foot=args.foot,
        site=args.site,
        kinds=tuple(csv_list(args.kinds)),
        directions=directions,
        horizon_s=args.horizon,
        seed=args.seed,
        noise_deg=args.noise_deg,
        burst_constant_cap=args.burst_constant_cap,
        limit_margin_rad=args.limit_margin,
        limit_guard=not args.no_limit_guard,
        predict_horizon_s=args.predict_horizon,
        late_entries=not args.no_late_entries,
        guard_in_prediction=not args.no_guard_in_prediction,
        false_alarm=args.false_alarm,
        draws=args.draws,
        target_draws=args.target_draws,
    )
    result = compare(models, config, {models[0]: args.table} if args.table else None)
    return result, format_table(result)
