"""Videos: a case simulated and drawn (``render_case``), a shipped bound's certificate (``render_bound``), a
dm_control episode (``episode_frames``), and the files (``write_video``, ``read_video``: mp4 or animated GIF)."""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PushLike
from mjbalance.core.sim import SimResult
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_bytes
from mjbalance.media.gl import gl_backend
from mjbalance.media.render import FrameRenderer, VideoConfig, frame_times_s, push_label, render_data, replay_frames


def episode_frames(
    env: Any, policy: Callable[[Any], np.ndarray], config: VideoConfig = VideoConfig(), title: str | None = None
) -> tuple[list[np.ndarray], dict]:
    """Run one dm_control episode under ``policy`` (TimeStep -> action), then draw it at ``config.fps``.

    The episode runs first, keeping each control step's ``qpos``, ``qvel``, ``xfrc_applied`` and ``ctrl``,
    so that every frame can show the episode's outcome. The push arrow is read back from ``xfrc_applied``: any task
    that pushes through it is drawn. Returns the frames and a summary (steps, final time, fell, fail reason, return).
    """
    physics = env.physics
    model, data = physics.model.ptr, physics.data.ptr
    timestep = env.reset()
    task = getattr(env, "task", None)
    label = title if title is not None else push_label(getattr(task, "push", None))
    states = []
    steps, ret = 0, 0.0

    def keep() -> None:
        states.append((float(data.time), data.qpos.copy(), data.xfrc_applied.copy(), data.ctrl.copy(),
                       data.qvel.copy()))  # fmt: skip

    keep()
    while not timestep.last():
        action = policy(timestep)
        timestep = env.step(action)
        ret += float(timestep.reward or 0.0)
        steps += 1
        keep()  # the state reached, and the push and torques that acted over the step to it
    fell = bool(timestep.discount is not None and timestep.discount == 0)
    reason = getattr(task, "fail_reason", None)
    times = np.array([st[0] for st in states]) - states[0][0]
    end_s = float(times[-1])
    verdict = f"fell at {end_s:.2f} s ({reason or 'discount 0'})" if fell else f"stood {end_s:.1f} s"
    frames: list[np.ndarray] = []
    d = mujoco.MjData(model)
    with FrameRenderer(model, config) as renderer:
        for t in frame_times_s(end_s, config.fps):
            i = min(int(np.searchsorted(times, t - 1e-9)), len(states) - 1)
            d.qpos[:], d.qvel[:] = states[i][1], states[i][4]
            # what acts from this state on: the push and torques recorded with the next state
            nxt = states[i + 1] if i + 1 < len(states) else None
            d.xfrc_applied[:] = 0.0 if nxt is None else nxt[2]
            d.ctrl[:] = 0.0 if nxt is None else nxt[3]
            mujoco.mj_forward(model, d)
            frames.append(render_data(renderer, d, time_s=float(t), push=label, verdict=verdict))
    summary = {"steps": steps, "time_s": end_s, "fell": fell, "fail_reason": reason, "return": ret, "push": label}
    return frames, summary


# --- files ---------------------------------------------------------------------------------------------------------
def _set_ffmpeg() -> None:
    import imageio_ffmpeg
    import mediapy

    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], config: VideoConfig = VideoConfig()) -> dict:
    """Encode frames to an mp4 (h264, or an animated GIF for a ``.gif`` path), atomically; returns a summary.

    Frames are streamed to the encoder (a long video never sits in memory). The summary holds the frame count,
    size, bytes and the wall time, including rendering when ``frames`` is a generator.
    """
    import mediapy

    _set_ffmpeg()
    path = Path(path)
    shape = (config.height_px, config.width_px)
    gif = path.suffix.lower() == ".gif"
    start = time.perf_counter()
    n = 0
    with tempfile.TemporaryDirectory(prefix=".mjbalance-video-") as tmp:
        tmp_path = Path(tmp) / ("video" + (".gif" if gif else ".mp4"))
        kwargs: dict[str, Any] = {"fps": config.fps}
        if gif:
            kwargs["codec"] = "gif"
        else:
            kwargs["crf"] = config.crf
        with mediapy.VideoWriter(tmp_path, shape, **kwargs) as writer:
            for frame in frames:
                if frame.shape[:2] != shape:
                    raise MjBalanceError(f"frame of shape {frame.shape} does not match the video's {shape}")
                writer.add_image(frame)
                n += 1
        if n == 0:
            raise MjBalanceError("no frames to write")
        data = tmp_path.read_bytes()
    atomic_write_bytes(path, data)
    wall = time.perf_counter() - start
    return {
        "path": str(path),
        "frames": n,
        "width_px": config.width_px,
        "height_px": config.height_px,
        "fps": config.fps,
        "bytes": len(data),
        "wall_s": round(wall, 3),
        "frames_per_s": round(n / wall, 2) if wall > 0 else None,
        "backend": gl_backend(),
    }


def read_video(path: str | os.PathLike) -> np.ndarray:
    """Decode a video back to (frames, H, W, 3) uint8 (for checks)."""
    import mediapy

    _set_ffmpeg()
    return np.asarray(mediapy.read_video(str(path)))


# --- one case, simulated and drawn ---------------------------------------------------------------------------------
VIDEO_HORIZON_S = 3.0
"""Default simulated time of a video: long enough to see a recovery settle or a fall reach the floor."""
AFTER_FALL_S = 1.0
"""A fall's video goes on this long after the failure, then stops: MuJoCo does not enforce the joint ranges (the
paper's state constraints are checked, not simulated), so a body that went on longer would fold through them."""


def simulate_for_video(
    bm: BalanceModel,
    controller: str | Any,
    push: PushLike,
    horizon_s: float = VIDEO_HORIZON_S,
    **controller_options: Any,
) -> SimResult:
    """Simulate one case for a video: recorded, and the physics goes on after a failure so the fall is seen.

    ``controller`` is a registered name (built for this push) or a ready ``sim.Controller``. The verdict (``failed``,
    ``fail_time_s``, ``fail_reason``) is the simulator's first failure, as everywhere else.
    """
    from mjbalance.control.registry import make_controller
    from mjbalance.core.sim import SimConfig, simulate

    ctrl = make_controller(controller, bm, push, **controller_options) if isinstance(controller, str) else controller
    config = SimConfig(horizon_s=horizon_s, nthread=1, record=True, stop_on_failure=False)
    return simulate(bm, ctrl, [push], config=config)


def render_case(
    bm: BalanceModel,
    controller: str | Any,
    push: PushLike,
    out: str | os.PathLike,
    horizon_s: float = VIDEO_HORIZON_S,
    config: VideoConfig = VideoConfig(),
    controller_label: str | None = None,
    **controller_options: Any,
) -> dict:
    """Simulate one push under a controller (a name or a ``sim.Controller``) and write its video.

    Returns the verdict and the video's summary.
    """
    result = simulate_for_video(bm, controller, push, horizon_s, **controller_options)
    label = controller_label or (controller if isinstance(controller, str) else type(controller).__name__)
    title = f"{push_label(push)} | {label}"
    until = None if not result.failed[0] else float(result.fail_time_s[0]) + AFTER_FALL_S
    info = write_video(out, replay_frames(bm, result, 0, push, config, title=title, until_s=until), config)
    return {
        "model": bm.name,
        "foot": bm.foot_variant,
        "controller": label,
        "push": push_label(push),
        "horizon_s": horizon_s,
        **result.case_summary(0),
        "video": info,
    }


def render_bound(
    bm: BalanceModel,
    kind: str,
    site: str,
    direction: int,
    out: str | os.PathLike,
    config: VideoConfig = VideoConfig(),
    cache_path: str | os.PathLike | None = None,
) -> dict:
    """The optimal recovery of a shipped bound: its certificate (the reserve NLP trajectory, ``certified`` size)
    tracked by its time-varying LQR in the simulator, as a video. Raises where the bound has no certificate."""
    from pathlib import Path

    from mjbalance.analysis.bounds.cache import certificate_path, viability_bound
    from mjbalance.analysis.bounds.certificate import load_certificate
    from mjbalance.analysis.bounds.rows import ROW_CERT, certificate_controller

    cache = None if cache_path is None else Path(cache_path)
    bound = viability_bound(bm, kind, site, direction, cache_path=cache)
    path = certificate_path(bound, cache)
    if path is None or not path.is_file():
        raise MjBalanceError(f"the {bound.method} bound of {bm.name} ({bm.foot_variant}) {kind} at {site} has no "
                             "certificate trajectory to show")  # fmt: skip
    cert = load_certificate(path)
    ctrl, push = certificate_controller(cert, bm)
    horizon_s = float(cert.times_s[-1]) + ROW_CERT.settle_s
    info = render_case(bm, ctrl, push, out, horizon_s, config, controller_label="bound certificate (TVLQR)")
    return {**info, "bound": bound.bound, "certified": cert.certified, "unit": bound.unit, "certificate": str(path)}
