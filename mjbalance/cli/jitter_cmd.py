"""``mjbalance jitter``: how much each table entry shakes the robot at rest under encoder noise (closed form)."""

from __future__ import annotations

import argparse

import numpy as np

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import direction, positive_float
from mjbalance.constants import MODEL_NAMES
from mjbalance.control.estimator import EstimatorConfig
from mjbalance.control.noise import cost_rate, joint_speed_rms, rest_loop
from mjbalance.control.table import cached_table
from mjbalance.core.equilibrium import cached_equilibrium_posture
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.pushes import PUSH_KINDS
from mjbalance.core.sim import REST_SPEED_RAD_S
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "jitter",
        help="each table entry's stationary shaking at rest under encoder noise (plant + Kalman filter + gains)",
    )
    p.add_argument("--model", required=True, help=f"one of {', '.join(MODEL_NAMES)}")
    p.add_argument("--kind", default="impulse", help="the entries compared: impulse (default) or constant")
    p.add_argument("--direction", type=direction, default=1, help="the entries' direction: + (default) or -")
    p.add_argument(
        "--force", type=float, default=0.0, help="the constant push (signed, N) the robot rests under (default 0)"
    )
    p.add_argument("--site", default="head", help="where the entries' pushes and the rest push act (default head)")
    p.add_argument("--noise-deg", type=positive_float, default=0.1, help="encoder noise, degrees (default 0.1)")
    p.add_argument("--table", default=None, help="push table JSON (default: the shipped table of the model)")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    if args.kind not in PUSH_KINDS:
        raise MjBalanceError(f"unknown kind {args.kind!r}; valid: {', '.join(PUSH_KINDS)}")
    bm = load_model(args.model, foot="pinned")
    table = cached_table(bm.name, args.table)
    foot = table.check_model(bm)
    config = EstimatorConfig(noise_deg=args.noise_deg)
    q = cached_equilibrium_posture(bm.name, float(args.force), args.site, 0.04)
    if q is None:
        raise MjBalanceError(f"{bm.name} has no rest posture under {args.force:g} N at {args.site}")
    rest = np.concatenate([q, np.zeros(bm.n_joints)])
    loop = rest_loop(bm, rest, float(args.force), args.site, config)
    gain = loop.kalman_gain()
    if gain is None:
        raise MjBalanceError(f"the estimator's filter has no steady state at {bm.name}'s rest under {args.force:g} N")

    def row(name: str, gains) -> dict:
        rms = joint_speed_rms(loop, gains, gain)
        stable = bool(np.all(np.isfinite(rms)))
        return {
            "entry": name,
            "joint_speed_rms_rad_s": [float(v) for v in rms] if stable else None,
            "cost_per_s": cost_rate(loop, gains, gain) if stable else None,
            "stable": stable,
            "passes_rest_test": stable and bool(np.max(rms) <= REST_SPEED_RAD_S),
        }

    rows = [row("lqr", solve_lqr(bm).gains)]
    for e in table.balanced_entries(foot, args.kind, args.site, args.direction):
        rows.append(row(f"{args.kind} {e['size']:g}", np.asarray(e["gains"], float)))
    if args.kind == "constant":
        for e in table.late_entries(foot, args.site, args.direction):
            rows.append(row(f"late {e['size']:g}", np.asarray(e["gains"], float)))
    result = {
        "model": bm.name,
        "joints": list(bm.joint_names),
        "kind": args.kind,
        "direction": args.direction,
        "site": args.site,
        "rest_force_n": float(args.force),
        "rest_posture_rad": [float(v) for v in q],
        "noise_deg": args.noise_deg,
        "rest_speed_limit_rad_s": REST_SPEED_RAD_S,
        "rows": rows,
    }
    lines = [
        f"{bm.name}, at rest under {args.force:g} N at {args.site}, {args.noise_deg:g} deg encoder noise: "
        f"stationary RMS joint speed (rad/s; {', '.join(bm.joint_names)}), the rest test allows {REST_SPEED_RAD_S:g}"
    ]
    for r in rows:
        speeds = "not stable" if not r["stable"] else " ".join(f"{v:.3f}" for v in r["joint_speed_rms_rad_s"])
        flag = "" if r["passes_rest_test"] else "  <- above the rest test's limit"
        lines.append(f"  {r['entry']:>18}: {speeds}{flag}")
    return result, "\n".join(lines)
