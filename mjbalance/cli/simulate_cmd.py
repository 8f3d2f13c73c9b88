"""``mjbalance simulate``: one push, one controller, one model; outcome, cost and (optionally) the trajectory."""

from __future__ import annotations

import argparse

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_model_args, check_threads, model_from_args, output_file, positive_float
from mjbalance.control.decide import POLICIES
from mjbalance.control.registry import controller_names, make_controller
from mjbalance.core.pushes import parse_any_push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_npz


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate one push under one controller")
    add_model_args(p)
    p.add_argument("--push", required=True, help="e.g. impulse:10@head, constant:-20@chest,t=0.5, step:20>35@head,t=1")
    p.add_argument("--controller", default="lqr", help="lqr, table, online or trajectory (where available)")
    p.add_argument(
        "--policy",
        default=None,
        choices=POLICIES,
        help="online: rules (default) or score (one expected-score rule, control.decide)",
    )
    p.add_argument("--table", default=None, help="push table JSON (default: the shipped table of the model)")
    p.add_argument("--horizon", type=positive_float, default=3.0, help="simulated time, s (default 3)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, type=output_file, help="write the trajectory to this .npz file")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    bm = model_from_args(args)
    push = parse_any_push(args.push)
    for location in push.locations():  # validate the locations before building anything
        bm.push_point(location)
    options: dict = {"table": args.table} if args.table else {}
    if args.policy is not None:
        if args.controller != "online":
            raise MjBalanceError(f"--policy is for --controller online, not {args.controller}")
        options["policy"] = args.policy
    if args.controller not in controller_names():
        make_controller(args.controller, bm, push)  # raises with the valid names
    controller = make_controller(args.controller, bm, push, **options)
    result = simulate(
        bm, controller, [push], config=SimConfig(horizon_s=args.horizon, nthread=check_threads(args.threads))
    )
    assert result.q is not None and result.tau is not None  # SimConfig records by default
    out = {
        "model": bm.name,
        "foot": bm.foot_variant,
        "push": push.text(),
        "controller": args.controller,
        "horizon_s": args.horizon,
        **result.case_summary(0),
        "max_abs_angle_rad": dict(zip(bm.joint_names, abs(result.q[0]).max(axis=0).round(6).tolist(), strict=True)),
        "max_abs_torque_nm": dict(zip(bm.joint_names, abs(result.tau[0]).max(axis=0).round(4).tolist(), strict=True)),
        "mujoco_warnings": result.case_warnings(0),
    }
    online = getattr(controller, "online", None)
    if args.controller == "online" and online is not None:
        out["policy"] = online.policy
        if online.policy == "score":
            out["decision"] = online.decision.to_json()
    if args.out:
        # recorded together with q
        assert result.qd is not None and result.push_force_n is not None and result.foot_pose is not None
        assert result.cop is not None and result.ground_force_n is not None
        atomic_write_npz(
            args.out,
            time_s=result.time_s,
            q=result.q[0],
            qd=result.qd[0],
            tau=result.tau[0],
            push_force_n=result.push_force_n[0],
            foot_pose=result.foot_pose[0],
            cop=result.cop[0],
            ground_force_n=result.ground_force_n[0],
            joint_names=list(bm.joint_names),
        )
        out["out"] = args.out
    verdict = "balanced" if out["balanced"] else f"FELL at {out['fail_time_s']:.2f} s ({out['fail_reason']})"
    text = f"{bm.name} ({bm.foot_variant}) under {push.text()} with {args.controller}: {verdict}"
    text += f"; cost {out['cost']:.4f}"
    return out, text
