"""``mjbalance detection``: how late an ideal detector sees a push, and what braking only then leaves (one_link)."""

from __future__ import annotations

import argparse
import math

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_model_args, direction, model_from_args
from mjbalance.detection import DETECTION, FALSE_ALARM, detection_limited_max


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "detection", help="one_link: the largest push recovered when braking starts at its ideal detection time"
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
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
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
