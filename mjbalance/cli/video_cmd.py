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
    from mjbalance.media import render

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
    if not args.push:
        raise MjBalanceError("give --push (e.g. impulse:15@head) or --task")
    from mjbalance.core.pushes import parse_push

    bm = model_from_args(args)
    push = parse_push(args.push)
    bm.push_point(push.location)
    options = {"table": args.table} if args.table else {}
    out = render.render_case(bm, args.controller, push, args.out, args.horizon, config, **options)
    v = out["video"]
    verdict = "balanced" if out["balanced"] else f"FELL at {out['fail_time_s']:.2f} s ({out['fail_reason']})"
    text = (
        f"{bm.name} ({bm.foot_variant}) under {push.text()} with {args.controller}: {verdict}\n"
        f"wrote {v['path']}: {v['frames']} frames {v['width_px']}x{v['height_px']} at {v['fps']:g} fps, "
        f"{v['bytes'] / 1024:.0f} kB, {v['wall_s']:.1f} s ({v['frames_per_s']} frames/s, {v['backend']})"
    )
    return out, text


def _task_video(args: argparse.Namespace, config: VideoConfig) -> dict:
    """One episode of an ``mjbalance.tasks`` environment under a controller policy."""
    from mjbalance.media import render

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
    frames, summary = render.episode_frames(env, policy, config, title=None)
    info = render.write_video(args.out, frames, config)
    return {"model": args.model, "task": task, "seed": args.seed, "controller": args.controller, **summary,
            "video": info}  # fmt: skip
