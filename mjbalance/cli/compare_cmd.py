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
    _add_rates_arguments(p)
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    if args.rates:
        return _run_rates(args)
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


def _add_rates_arguments(p: argparse.ArgumentParser) -> None:
    """The rates mode (``mjbalance.analysis.rates``): its own names, apart from the max search's ``--draws``."""
    from mjbalance.analysis.rates import BACKENDS, CONTROLLERS, HELD_OUT_SEED_BASE

    g = p.add_argument_group("rates mode (--rates): recovery rate at one push size per row over encoder-noise draws")
    g.add_argument("--rates", action="store_true", help="measure recovery rates at the judged sizes instead")
    g.add_argument("--rate-draws", type=int, default=32, help="encoder-noise draws per row and noise (default 32)")
    g.add_argument(
        "--seed-base",
        type=int,
        default=HELD_OUT_SEED_BASE,
        help="first seed; 1000 and up held out (default), 0-99 development",
    )
    g.add_argument(
        "--rate-noise-deg", default=None, help="comma-separated encoder noise levels, degrees (default: --noise-deg)"
    )
    g.add_argument(
        "--rate-size",
        type=positive_float,
        default=None,
        help="one push size for every row (N.s or N) instead of the judged sizes",
    )
    g.add_argument("--rate-output", default=None, help="JSON file receiving every draw; a killed run continues from it")
    g.add_argument("--rate-summary", action="store_true", help="run no draw: summarize those --rate-output holds")
    g.add_argument("--judged", default=None, help="judged sizes file (default: the shipped one)")
    g.add_argument(
        "--write-judged",
        action="store_true",
        help="compute the judged sizes of the rows at --rate-noise-deg and write them to --judged",
    )
    g.add_argument("--controller", default="online", choices=CONTROLLERS, help="controller measured (default online)")
    g.add_argument("--workers", type=int, default=None, help="worker processes or Ray CPUs (default: all cores)")
    g.add_argument("--backend", default="local", choices=BACKENDS, help="local processes (default) or ray")
    g.add_argument("--ray-address", default=None, help="a running Ray cluster (default: start one)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def _run_rates(args: argparse.Namespace) -> tuple[dict, str]:
    import os

    from mjbalance.analysis import judged_sizes as J
    from mjbalance.analysis import rates as R

    models = csv_choices(args.models, C.MODEL_NAMES, "model")
    noises = tuple(float(x) for x in csv_list(args.rate_noise_deg)) if args.rate_noise_deg else (args.noise_deg,)
    rows = R.default_rate_rows(
        models, args.foot, args.site, tuple(csv_list(args.kinds)), tuple(parse_directions(args.directions))
    )
    path = args.judged or J.JUDGED_SIZES_PATH
    if args.write_judged:
        out = J.compute_judged_sizes(
            [(r.model, r.kind, r.direction) for r in rows],
            noises,
            site=args.site,
            foot=args.foot,
            progress=None if args.no_progress else _bar("judged sizes"),
        )
        opts = (
            ("models", args.models),
            ("foot", args.foot),
            ("site", args.site),
            ("kinds", args.kinds),
            ("directions", args.directions),
            ("rate-noise-deg", ",".join(f"{n:g}" for n in noises)),
        )
        command = "mjbalance compare --rates --write-judged " + " ".join(f"--{k} {v}" for k, v in opts)
        J.write_judged_sizes(out, path, command=command, merge=True)
        return {"path": str(path), "rows": out}, J.format_judged(out)
    config = R.RateConfig(
        draws=args.rate_draws,
        noise_degs=noises,
        seed_base=args.seed_base,
        controller=args.controller,
        horizon_s=args.horizon,
    )
    result = R.measure_rates(
        rows,
        config,
        sizes={r.key: args.rate_size for r in rows} if args.rate_size else None,
        workers=args.workers or os.cpu_count() or 1,
        backend=args.backend,
        progress=None if args.no_progress else _bar("rates"),
        output=args.rate_output,
        judged_path=path,
        ray_address=args.ray_address,
        run=not args.rate_summary,
    )
    return result, R.format_rates(result)


def _bar(desc: str):
    """A tqdm bar on stderr counting finished draws (or rows)."""
    import sys

    from tqdm import tqdm

    bar = tqdm(desc=desc, unit="draw", file=sys.stderr, leave=False, disable=None)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()
        if done >= total:
            bar.close()

    return update
