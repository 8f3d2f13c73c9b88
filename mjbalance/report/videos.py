"""The report's videos: per model, a recovery near its max impulse and the fall just above it
(``mjbalance.media.video``), and the videos folder's own README."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_text
from mjbalance.report.config import Progress, ReportConfig, Section
from mjbalance.report.markdown import md_table, rel


def _video_sizes(model: str, ctx: dict) -> tuple[float, float | None, str, str]:
    """(largest balanced impulse, smallest that fell, controller, where the numbers came from) at the head."""
    rows = ctx.get("table1_rows") or []
    for controller, row_ctrl in (("table", "optimized"), ("lqr", "lqr")):
        for r in rows:
            if (r["model"], r["foot"], r["controller"], r["kind"], r["direction"]) == (
                model, "pinned", row_ctrl, "impulse", 1
            ) and r.get("max"):  # fmt: skip
                return float(r["max"]), r.get("smallest_failed"), controller, "Table 1 above"
    from mjbalance.analysis.maxpush import max_push
    from mjbalance.core.models import load_model

    bm = load_model(model, foot="pinned")
    for controller in ("table", "lqr"):
        try:
            r = max_push(bm, "impulse", "head", 1, controller)
        except MjBalanceError:
            continue
        return float(r.max), r.smallest_failed, controller, "mjbalance.analysis.maxpush"
    raise MjBalanceError(f"no max impulse for {model}")


FALL_SEARCH_RATIO = 1.04
"""The fall video's push is the smallest impulse above the max that is seen to fall: first a geometric grid
max x 1.04^k (k = 1 ... FALL_SEARCH_STEPS, up to about 3x), then FALL_SEARCH_FINE sizes between the last balanced
and the first failing size of that grid. (The bisection's smallest failing size may be where the table's
*optimization* failed, which the frontier's gains can still hold.)"""
FALL_SEARCH_STEPS = 28
FALL_SEARCH_FINE = 10
FALL_SEARCH_HORIZON_S = 3.0


def _fails(bm: Any, controller: str, sizes: Sequence[float]) -> list[bool]:
    """Which impulses at the head fall within ``FALL_SEARCH_HORIZON_S`` (one batch of simulations)."""
    import numpy as np

    from mjbalance.core.pushes import Push
    from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
    from mjbalance.media.figures import choose_controller

    pushes = [Push("impulse", float(x), 1, "head") for x in sizes]
    chosen = [choose_controller(bm, controller, p) for p in pushes]
    ctrl = LinearFeedback(np.stack([c.gains for c in chosen]), np.stack([c.desired_state for c in chosen]))
    res = simulate(bm, ctrl, pushes, config=SimConfig(horizon_s=FALL_SEARCH_HORIZON_S, nthread=1, record=False))
    return [bool(f) for f in res.failed]


def _first_fall_above(bm: Any, controller: str, best: float) -> float:
    """The smallest impulse just above ``best`` that the controller is seen to fail."""
    coarse = [round(best * FALL_SEARCH_RATIO**k, 4) for k in range(1, FALL_SEARCH_STEPS + 1)]
    failed = _fails(bm, controller, coarse)
    if not any(failed):
        raise MjBalanceError(f"kept balance up to {coarse[-1]:g} N.s: no fall found above {best:g} N.s")
    i = failed.index(True)
    lo, hi = (best if i == 0 else coarse[i - 1]), coarse[i]
    fine = [round(lo + (hi - lo) * (k + 1) / FALL_SEARCH_FINE, 4) for k in range(FALL_SEARCH_FINE)]
    fine_failed = _fails(bm, controller, fine)
    return fine[fine_failed.index(True)] if any(fine_failed) else hi


def _video_controller(bm: Any, controller: str, push: Any) -> tuple[Any, str]:
    """The controller of a video: the table's entry for the push, or past the table's frontier its largest entry's
    gains (``figures.choose_controller``: the table itself refuses to extrapolate)."""
    from mjbalance.core.sim import LinearFeedback
    from mjbalance.media.figures import choose_controller

    ch = choose_controller(bm, controller, push)
    return LinearFeedback(gains=ch.gains, desired_state=ch.desired_state), ch.note


def section_videos(cfg: ReportConfig, ctx: dict, progress: Progress) -> Section:
    """Per model, a recovery near its max impulse and the fall just above it (``mjbalance.media.video``); progress
    in models (and the animated image)."""
    from mjbalance.core.models import load_model
    from mjbalance.core.pushes import Push
    from mjbalance.media import gl, render, video

    out = cfg.videos_dir
    models = ("one_link",) if cfg.quick else C.MODEL_NAMES
    vc = (
        render.VideoConfig(width_px=320, height_px=240, fps=10.0)
        if cfg.quick
        else render.VideoConfig(width_px=480, height_px=360, fps=30.0)
    )
    horizon = FALL_SEARCH_HORIZON_S  # the fall found by the search must happen within the video
    rows, files, md = [], [], []
    md.append(
        "Pinned foot, push at the head to the right: the largest impulse the controller keeps balanced (Table 1, "
        "or `mjbalance.analysis.maxpush` when Table 1 is not run; the push table's controller where the model has a"
        " table, "
        "else LQR), and the smallest impulse above it seen to fall. The red arrow is the push (length 0.4 m per "
        "100 N), the green dot the centre of pressure, the overlay gives time, push, ankle torque and the "
        "simulator's verdict. "
        f"{vc.width_px}x{vc.height_px} at {vc.fps:g} frames/s, headless ({gl.gl_backend()})."
    )
    md.append("")
    header = ["model", "controller", "push", "verdict", "video", "frames", "kB", "render frames/s"]
    table = []
    progress(0, len(models) + 1)
    for m, model in enumerate(models):
        progress(m, len(models) + 1)
        try:
            best, _, controller, source = _video_sizes(model, ctx)
        except MjBalanceError as e:
            table.append([model, "-", "-", f"no max impulse: {e}", "-", "-", "-", "-"])
            continue
        bm = load_model(model, foot="pinned")
        try:
            above = _first_fall_above(bm, controller, best)
        except MjBalanceError as e:
            table.append([model, controller, f"{best:g} N.s", f"no fall video: {e}", "-", "-", "-", "-"])
            above = None
        for label, size in (("recovery", best), ("fall", above)):
            if size is None:
                continue
            push = Push("impulse", round(float(size), 4), 1, "head")
            path = out / f"{model}_{label}.mp4"
            ctrl, note = _video_controller(bm, controller, push)
            info = video.render_case(bm, ctrl, push, path, horizon, vc, controller_label=controller)
            info["controller_note"] = note
            v = info["video"]
            verdict = "balanced" if info["balanced"] else f"fell at {info['fail_time_s']:.2f} s ({info['fail_reason']})"
            rows.append({"model": model, "kind": label, "size_ns": push.size, "source": source, **info})
            table.append([model, controller, f"{push.size:g} N.s ({label})", verdict,
                          f"[{path.name}]({rel(path, cfg.out_dir)})", v["frames"], round(v["bytes"] / 1024),
                          v["frames_per_s"]])  # fmt: skip
            files.append(path)
    progress(len(models), len(models) + 1)
    if rows:
        # the animated image shows the richest strategy recovering: the last model with a recovery video
        first = [r for r in rows if r["kind"] == "recovery"][-1]
        gif = out / f"{first['model']}_{first['kind']}.gif"
        gif_cfg = render.VideoConfig(width_px=320, height_px=240, fps=10.0)
        bm = load_model(first["model"], foot="pinned")
        push = Push("impulse", first["size_ns"], 1, "head")
        ctrl, _ = _video_controller(bm, first["controller"], push)
        result = video.simulate_for_video(bm, ctrl, push, horizon)
        title = f"{push.size:.1f} N.s, head"  # short: the GIF is small
        video.write_video(gif, render.replay_frames(bm, result, 0, push, gif_cfg, title=title), gif_cfg)
        files.append(gif)
        md += [f"![{gif.stem}]({rel(gif, cfg.out_dir)})", ""]
    md.append(md_table(header, table))
    if rows:
        files.append(_write_video_index(out, rows, md[0], cfg))
    progress(len(models) + 1, len(models) + 1)
    return Section("videos", "Videos of recoveries and falls", data=rows, markdown="\n".join(md), files=files)


def _write_video_index(out: Path, rows: list[dict], intro: str, cfg: ReportConfig) -> Path:
    """``README.md`` in the videos folder: what each video shows, its verdict, and the command that made it."""
    lines = ["# mjbalance showcase videos", "", intro, ""]
    gifs = sorted(out.glob("*.gif"))
    lines += [f"![{g.stem}]({g.name})" for g in gifs] + [""]
    lines += ["| model | controller | push | verdict | video | kB |", "|---|---|---|---|---|---|"]
    for r in rows:
        verdict = "balanced" if r["balanced"] else f"fell at {r['fail_time_s']:.2f} s ({r['fail_reason']})"
        name = Path(r["video"]["path"]).name
        lines.append(f"| {r['model']} | {r['controller']} | {r['push']} ({r['kind']}) | {verdict} | [{name}]({name}) "
                     f"| {round(r['video']['bytes'] / 1024)} |")  # fmt: skip
    lines += ["", f"Made by `{cfg.command}`" + (" (quick)" if cfg.quick else "") + "."]
    return atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
