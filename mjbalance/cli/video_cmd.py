"""``mjbalance video``: simulate one push (or run one dm_control task episode) and write a headless mp4."""

from __future__ import annotations

import argparse
import importlib
from typing import TYPE_CHECKING

from mjbalance.cli import add_json_flag
from mjbalance.cli.common import add_model_args, model_from_args, output_file, positive_float
from mjbalance.errors import MjBalanceError

if TYPE_CHECKING:
    from mjbalance.media.render import VideoConfig


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("video", help="render one push recovery (or a dm_control task episode) to mp4, headless")
    add_model_args(p)
    p.add_argument("--push", default=None, help="e.g. impulse:15@head, constant:40@chest (not with --task)")
    p.add_argument("--controller", default="lqr", help="lqr, table or online (where available); default lqr")
    p.add_argument("--table", default=None, help="push table JSON (default: the shipped table of the model)")
    p.add_argument(
        "--bound",
        default=None,
        help="show a shipped bound's optimal recovery instead: KIND@SITE[:+|-], e.g. impulse@head:- (the certificate "
        "tracked by its time-varying LQR)",
    )
    p.add_argument("--task", default=None, help="render a dm_control task episode of mjbalance.tasks instead")
    p.add_argument("--seed", type=int, default=0, help="episode seed for --task (default 0)")
    p.add_argument("--horizon", type=positive_float, default=3.0, help="simulated time, s (default 3)")
    p.add_argument("--fps", type=positive_float, default=30.0, help="frames per second (default 30)")
    p.add_argument("--size", default="640x480", help="WIDTHxHEIGHT, even numbers (default 640x480)")
    p.add_argument("--camera", default="track", help="track (follows the CoM, default) or side (fixed)")
    p.add_argument("--out", required=True, type=output_file, help="output file (.mp4, or .gif for an animated image)")
    add_json_flag(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> tuple[dict, str]:
    from mjbalance.media import render, video

    width, height = render.parse_size(args.size)
    config = render.VideoConfig(width_px=width, height_px=height, fps=args.fps, camera=args.camera)
    if args.task:
        if args.push:
            raise MjBalanceError("--push and --task exclude each other: a task draws its own push")
        out = _task_video(args, config)
        verdict = f"FELL ({out['fail_reason']})" if out["fell"] else "stood"
        text = (
            f"{out['model']} task {out['task']} (seed {out['seed']}, push {out['push']}) with {out['controller']}: "
            f"{verdict} after {out['time_s']:.2f} s -> {out['video']['path']} ({out['video']['frames']} frames)"
        )
        return out, text
    if args.bound:
        if args.push or args.task:
            raise MjBalanceError("--bound excludes --push and --task: the bound sets the push")
        out = _bound_video(args, config)
        v = out["video"]
        text = (
            f"{out['model']} ({out['foot']}) bound {out['bound']:.4g} {out['unit']}: certificate {out['push']} "
            f"tracked: {'balanced' if out['balanced'] else 'FELL (' + str(out['fail_reason']) + ')'}\n"
            f"wrote {v['path']}: {v['frames']} frames"
        )
        return out, text
    if not args.push:
        raise MjBalanceError("give --push (e.g. impulse:15@head), --bound or --task")
    from mjbalance.core.pushes import parse_push

    bm = model_from_args(args)
    push = parse_push(args.push)
    bm.push_point(push.location)
    options = {"table": args.table} if args.table else {}
    out = video.render_case(bm, args.controller, push, args.out, args.horizon, config, **options)
    v = out["video"]
    verdict = "balanced" if out["balanced"] else f"FELL at {out['fail_time_s']:.2f} s ({out['fail_reason']})"
    text = (
        f"{bm.name} ({bm.foot_variant}) under {push.text()} with {args.controller}: {verdict}\n"
        f"wrote {v['path']}: {v['frames']} frames {v['width_px']}x{v['height_px']} at {v['fps']:g} fps, "
        f"{v['bytes'] / 1024:.0f} kB, {v['wall_s']:.1f} s ({v['frames_per_s']} frames/s, {v['backend']})"
    )
    return out, text


def _bound_video(args: argparse.Namespace, config: VideoConfig) -> dict:
    """The certificate of a shipped bound, ``KIND@SITE[:+|-]``, rendered."""
    from mjbalance.media import video

    spec, _, sign = args.bound.partition(":")
    kind, _, site = spec.partition("@")
    if sign not in ("", "+", "-") or not kind:
        raise MjBalanceError(f"--bound wants KIND@SITE[:+|-] (e.g. impulse@head:-), got {args.bound!r}")
    bm = model_from_args(args)
    return video.render_bound(bm, kind, site or "head", -1 if sign == "-" else 1, args.out, config)


def _task_video(args: argparse.Namespace, config: VideoConfig) -> dict:
    """One episode of an ``mjbalance.tasks`` environment under a controller policy."""
    from mjbalance.media import video

    try:
        tasks = importlib.import_module("mjbalance.tasks")
        from mjbalance.tasks.policies import ControllerPolicy
    except ModuleNotFoundError as e:
        raise MjBalanceError(f"--task needs mjbalance.tasks (the dm_control suite), which is not available: {e}") from e
    task = args.task
    if args.foot == "pinned" and not task.endswith("_pinned"):
        task = f"{task}_pinned"
    elif args.foot not in ("contact", "pinned"):
        raise MjBalanceError(f"--task runs the contact or pinned foot, not {args.foot!r}")
    env = tasks.load(args.model, task, task_kwargs={"random": args.seed, "time_limit": args.horizon})
    options = {"table": args.table} if args.table else {}
    policy = ControllerPolicy(env, args.controller, **options)
    frames, summary = video.episode_frames(env, policy, config, title=None)
    info = video.write_video(args.out, frames, config)
    return {"model": args.model, "task": task, "seed": args.seed, "controller": args.controller, **summary,
            "video": info}  # fmt: skip
