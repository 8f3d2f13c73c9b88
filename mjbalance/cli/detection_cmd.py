"""``mjbalance detection``: how late an ideal detector sees a push, and what braking only then leaves (one_link)."""

from __future__ import annotations

import argparse
import math

from mjbalance.analysis.detection import (
    DETECTION,
    FALSE_ALARM,
    detection_limited_max,
    detection_time_s,
    site_confusion_time_s,
)
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_model_args, direction, model_from_args
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "detection",
        help="one_link: the largest push recovered when braking starts at its ideal detection time; any model, with "
        "--versus: how early an ideal test tells a push's site from others",
    )
    add_model_args(p, default_foot="pinned")
    p.add_argument("--kind", required=True, help="impulse (0.1 s, N.s) or constant (N)")
    p.add_argument("--site", default="head", help="push site (head, chest, hip) or BODY+HEIGHT")
    p.add_argument("--direction", type=direction, default=1, help="+ (toward +x, default) or -")
    p.add_argument("--noise-deg", type=float, default=0.1, help="encoder noise (standard deviation), degrees")
    p.add_argument(
        "--false-alarm", type=float, default=FALSE_ALARM, help="the ideal detector's false-alarm probability per "
        "decision (default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--target", type=float, default=None, help="the push whose braking deadline is reported (default: 0.9 x the "
        "exact bound)",
    )  # fmt: skip
    p.add_argument(
        "--detection", type=float, default=DETECTION, help="the detection probability it must reach (default "
        "%(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--versus", default=None, help="comma-separated other sites (or 'all'): instead of the braking bound, when an "
        "ideal test tells a push of --size at --site from the best-matching push at each of them",
    )  # fmt: skip
    p.add_argument("--size", type=float, default=None, help="with --versus: the push size (N.s or N)")
    add_json_flag(p)
    p.set_defaults(run=run)


def _run_versus(args: argparse.Namespace) -> tuple[dict, str]:
    bm = model_from_args(args)
    if args.size is None or not (math.isfinite(args.size) and args.size > 0):
        raise MjBalanceError(f"--versus needs --size, a finite push size > 0 (got {args.size!r})")
    bm.site_height_m(args.site)
    others = [s for s in bm.site_names if s != args.site] if args.versus == "all" else args.versus.split(",")
    push = Push(args.kind, args.size, args.direction, args.site)
    seen = detection_time_s(bm, push, args.noise_deg, args.false_alarm, args.detection)
    told = {o: site_confusion_time_s(bm, push, o, args.noise_deg, args.false_alarm, args.detection) for o in others}
    r = {
        "model": bm.name,
        "foot": bm.foot_variant,
        "kind": args.kind,
        "size": args.size,
        "site": args.site,
        "direction": args.direction,
        "noise_deg": args.noise_deg,
        "false_alarm": args.false_alarm,
        "detection": args.detection,
        "seen_s": seen if math.isfinite(seen) else None,
        "told_from_s": {o: (t if math.isfinite(t) else None) for o, t in told.items()},
    }
    sign = "+" if args.direction > 0 else "-"
    lines = [
        f"{bm.name} ({bm.foot_variant}) {args.kind} {args.size:g} at {args.site} toward {sign}x, {args.noise_deg} deg "
        f"encoder noise, ideal tests at false alarm {args.false_alarm:g}, detection {args.detection:g}: seen after "
        + (f"{seen:.2f} s" if math.isfinite(seen) else "never (within the horizon)")
    ]
    for o, t in told.items():
        lines.append(f"  told from any push at {o}: " + (f"after {t:.2f} s" if math.isfinite(t) else "never"))
    return r, "\n".join(lines)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    if args.versus is not None:
        return _run_versus(args)
    bm = model_from_args(args)
    r = detection_limited_max(bm, args.kind, args.site, args.direction, args.noise_deg, args.false_alarm,
                              args.detection, target=args.target)  # fmt: skip
    d = r["target"]
    sign = "+" if r["direction"] > 0 else "-"
    text = (
        f"{r['model']} ({r['foot']}) {r['kind']} push at {r['site']} toward {sign}x, {r['noise_deg']} deg encoder "
        f"noise: exact bound {r['exact_bound']:.4g} {r['unit']}; braking at the ideal detection time "
        f"(false alarm {r['false_alarm']:g}, detection {r['detection']:g}): max {r['max']:.4g} {r['unit']} "
        f"({r['ratio']:.3f} of the bound, seen after {r['detection_time_s']:.2f} s)\n"
        + (
            f"A push of {d['size']:.4g} {r['unit']} ({d['size'] / r['exact_bound']:.2f} x the bound) needs braking by "
            f"{d['brake_by_s']:.4f} s, when an ideal detector has d' = {d['snr']:.3f}: to see it then with "
            f"probability {r['detection']:g} it must accept false alarms {d['false_alarm_needed']:.3f} per decision, "
            f"or the encoders need noise of at most {d['noise_deg_needed']:.4g} deg at false alarm "
            f"{r['false_alarm']:g}"
            if math.isfinite(d["brake_by_s"])
            else f"A push of {d['size']:.4g} {r['unit']} is beyond the exact bound: no brake recovers it"
        )
    )
    return r, text
