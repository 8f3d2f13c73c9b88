"""``mjbalance estimate``: the EKF push estimate over time against the true push; time to 5%, the site chosen."""

from __future__ import annotations

import argparse
import dataclasses

from mjbalance.analysis.estimation import run_estimate
from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_model_args, model_from_args, positive_float
from mjbalance.control.estimator import EstimatorConfig
from mjbalance.core.pushes import parse_any_push
from mjbalance.errors import MjBalanceError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("estimate", help="estimate a push online (EKF) and compare with the true push")
    add_model_args(p)
    p.add_argument("--push", required=True, help="e.g. constant:30@head, impulse:8@head, step:20>35@head,t=1")
    p.add_argument("--noise-deg", type=float, default=0.1, help="encoder noise, degrees (default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the encoder noise")
    p.add_argument("--horizon", type=positive_float, default=2.0, help="simulated time, s (default 2)")
    p.add_argument(
        "--controller",
        default="compensate",
        help="compensate (LQR + estimated push cancelled; no table), lqr (LQR on the estimate) or online",
    )
    p.add_argument("--table", default=None, help="push table for --controller online")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    if args.noise_deg < 0:
        raise MjBalanceError(f"--noise-deg must be >= 0, got {args.noise_deg}")
    bm = model_from_args(args)
    push = parse_any_push(args.push)
    config = dataclasses.replace(EstimatorConfig(), noise_deg=args.noise_deg)
    out = run_estimate(bm, push, config, seed=args.seed, horizon_s=args.horizon, controller=args.controller,
                       table=args.table)  # fmt: skip
    t5 = out["time_to_5pct_s"]
    lines = [
        f"{bm.name} ({bm.foot_variant}) {out['push']} with {args.controller}, noise {args.noise_deg} deg, "
        f"seed {args.seed}: {'balanced' if out['balanced'] else 'FELL (' + str(out['fail_reason']) + ')'}",
        f"time to stay within 5% of the true size: {'never' if t5 is None else f'{t5:.2f} s'}; "
        f"site chosen {out['site_chosen']} (true {out['site_true']})",
    ]
    if out["note"]:
        lines.append(out["note"])
    lines.append("   t_s   true_N    est_N   std_N  site    phase")
    step = max(1, len(out["time_s"]) // 20)
    for i in range(0, len(out["time_s"]), step):
        lines.append(
            f"{out['time_s'][i]:6.2f} {out['true_force_n'][i]:8.2f} {out['estimated_force_n'][i]:8.2f} "
            f"{out['estimated_std_n'][i]:7.2f}  {out['site'][i]:<7} {out['phase'][i]}"
        )
    return out, "\n".join(lines)
