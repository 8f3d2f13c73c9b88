"""Headless pictures and videos of simulated push recoveries.

Rendering is offscreen OpenGL without a display: EGL by default (a GPU, or Mesa's llvmpipe software rasterizer on a
CPU), falling back to OSMesa. ``MUJOCO_GL`` is set to ``egl`` here when the user has not set it
(``default_mujoco_gl``), so that a process which imports this module before dm_control renders through EGL
everywhere. Whatever was imported first,
this module makes its own GL context from the backend that works (``gl_backend``), so it never needs a display.

Each frame shows:

- the push as a red arrow that ends at the point it acts on, its length proportional to the force, drawn only while
  the push acts;
- the centre of pressure (``mjbalance.contact.readouts.floor_contacts``) as a green marker on the sole's near face
  (only while the foot touches the floor);
- a text overlay: time, push, ankle torque, and the case's verdict (balanced, or when and why it fell);
- the model's ``track`` camera (a side view that follows the centre of mass) or its fixed ``side`` camera.

A case is drawn either from a ``SimResult`` recorded with ``record=True`` (``replay_frames``: the joint angles and the
foot's pose are written into an ``MjData`` step by step, nothing is re-simulated) or from a live ``MjData`` such as a
dm_control episode's physics (``render_data``, ``episode_frames``), where the push is read back from ``xfrc_applied``.
"""

from __future__ import annotations

import os

DEFAULT_MUJOCO_GL = "egl"
"""The headless backend ``MUJOCO_GL`` is set to when the user has not chosen one."""
_USER_MUJOCO_GL: list[str | None] = []


def default_mujoco_gl() -> str | None:
    """Set ``MUJOCO_GL`` to ``DEFAULT_MUJOCO_GL`` unless the user set it; return the user's value (None if unset).

    The package's one place for this default (the renderer, ``mjbalance.tasks`` and the command line call it). It
    must run before dm_control is imported, which picks its OpenGL backend then (GLFW, the library's own default,
    needs a display). The user's value is the one seen at the first call, so that a later call, after this default
    was set, still knows that the user chose nothing (and the renderer may fall back to OSMesa).
    """
    if not _USER_MUJOCO_GL:
        _USER_MUJOCO_GL.append(os.environ.get("MUJOCO_GL") or None)
        if _USER_MUJOCO_GL[0] is None:
            os.environ["MUJOCO_GL"] = DEFAULT_MUJOCO_GL
    return _USER_MUJOCO_GL[0]


default_mujoco_gl()

import copy  # noqa: E402
import importlib  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterable, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mjbalance import constants as C  # noqa: E402
from mjbalance.contact.readouts import floor_contacts, replay_contacts  # noqa: E402
from mjbalance.core.models import BalanceModel  # noqa: E402
from mjbalance.core.pushes import PushLike  # noqa: E402
from mjbalance.core.sim import SimResult  # noqa: E402
from mjbalance.errors import MjBalanceError  # noqa: E402
from mjbalance.io import atomic_write_bytes  # noqa: E402

GL_PACKAGES: dict[str, str] = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libgl1",
    "osmesa": "libosmesa6",
}
"""Debian packages each headless backend needs (EGL on a CPU fails without ``libgl1-mesa-dri``)."""

ARROW_M_PER_N = 0.004
"""Arrow length per newton of push: a 10 N.s impulse (100 N over 0.1 s) draws 0.4 m, a 40 N push 0.16 m."""
ARROW_MAX_M = 1.0
"""Longest arrow drawn (a 250 N push), so a large impulse stays inside the frame."""
ARROW_WIDTH_M = 0.025
PUSH_RGBA = np.array([0.95, 0.1, 0.1, 1.0], dtype=np.float32)
"""Pure-ish red: nothing else in the scene is red, so tests can find the arrow by colour."""
COP_RGBA = np.array([0.1, 0.95, 0.2, 1.0], dtype=np.float32)
COP_RADIUS_M = 0.018
COP_FACE_OFFSET_M = 0.005
"""The CoP lies under the sole's middle; the marker sits just in front of the sole's camera-side face to be seen."""
SHADOW_SIZE_PX = 1024
"""Shadow map size for videos. MuJoCo's default 4096 makes Mesa's software rasterizer spend ~50 ms a frame on the
shadow alone (measured at 320x240 on 2 CPUs: 58 ms with 4096, 19 ms with 1024, no visible difference at 640x480)."""
MULTISAMPLES = 0
"""Offscreen multisampling; the model's 4 samples cost another ~50 ms a frame on llvmpipe."""
MARKER_EMISSION = 0.7
"""The arrow and the CoP marker glow, so their colour reads the same whatever the light (and tests can find it)."""
FORCE_EPS_N = 1e-6
"""Forces below this are treated as no push (the arrow is hidden): the per-period mean force of an impulse leaves
rounding residues of about 1e-13 N in the period where it ends."""


# --- the OpenGL backend --------------------------------------------------------------------------------------------
_BACKEND: tuple[str, type] | None = None


_PROBE = """
import sys, mujoco
from mujoco.{name} import GLContext
ctx = GLContext(8, 8)
ctx.make_current()
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
con.free()
ctx.free()
print("ok")
"""
PROBE_TIMEOUT_S = 60.0


def _try_backend(name: str) -> type:
    """Import a backend's ``GLContext``, open a tiny context and a MuJoCo render context on it; raise what fails."""
    module = importlib.import_module(f"mujoco.{name}")
    ctx = module.GLContext(8, 8)
    try:
        ctx.make_current()
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
        mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100).free()
    finally:
        ctx.free()
    return module.GLContext


def _probe_in_subprocess(name: str) -> None:
    """Open the backend in a child process; raise with its last error line if it fails.

    A backend that fails in this process cannot be swapped for another: its GL library stays loaded, and MuJoCo's
    GL loader then resolves functions through it (OSMesa after a failed EGL dies with ``gladLoadGL error``).
    So EGL, tried first, is tried where a failure costs nothing.
    """
    import subprocess

    env = dict(os.environ, MUJOCO_GL=name, PYOPENGL_PLATFORM=name)
    try:
        out = subprocess.run(
            [sys.executable, "-c", _PROBE.format(name=name)],
            env=env,
            capture_output=True,
            text=True,
            timeout=PROBE_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"opening a {name} context took over {PROBE_TIMEOUT_S:g} s") from None
    if out.returncode != 0 or out.stdout.strip() != "ok":
        lines = [ln for ln in out.stderr.strip().splitlines() if ln.strip()]
        raise RuntimeError(lines[-1] if lines else f"exit code {out.returncode}")


def _try_with_fallback_probe(name: str) -> type:
    if name == "egl":
        _probe_in_subprocess(name)
    return _try_backend(name)


def backend_order(requested: str | None) -> tuple[str, ...]:
    """Backends to try for a ``MUJOCO_GL`` value: EGL then OSMesa unless the user asked for another one."""
    value = (requested or "").lower().strip()
    if value == "":
        return ("egl", "osmesa")
    if value in ("egl", "osmesa", "glfw", "glx"):
        return (value,)
    raise MjBalanceError(
        f"MUJOCO_GL={requested!r} is not a headless backend; use egl or osmesa (or glfw with a display)"
    )


def select_backend(order: Sequence[str], try_backend: Callable[[str], type] = _try_backend) -> tuple[str, type]:
    """The first backend of ``order`` that opens a context, or one ``MjBalanceError`` naming the missing packages."""
    failures = []
    for name in order:
        try:
            return name, try_backend(name)
        except Exception as e:  # noqa: BLE001 - any failure here means "this backend does not work"
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            failures.append((name, f"{type(e).__name__}: {first}" if first else type(e).__name__))
    parts = []
    for name, why in failures:
        pkgs = GL_PACKAGES.get(name)
        parts.append(f"{name.upper()} failed ({why})" + (f"; it needs the Debian packages: {pkgs}" if pkgs else ""))
    raise MjBalanceError(
        "no headless OpenGL backend works: " + "; ".join(parts) + ". Install them (apt-get install ...) "
        "or set MUJOCO_GL to a backend that works"
    )


def gl_backend() -> str:
    """The headless backend in use (``egl`` or ``osmesa``), found once per process.

    With ``MUJOCO_GL`` set by the user, exactly that backend; otherwise EGL (checked in a child process first, about
    a second) and then OSMesa.
    """
    return _gl()[0]


def _gl() -> tuple[str, type]:
    global _BACKEND
    if _BACKEND is None:
        requested = default_mujoco_gl()
        if "OpenGL" in sys.modules and os.environ.get("PYOPENGL_PLATFORM") in ("egl", "osmesa"):
            requested = os.environ["PYOPENGL_PLATFORM"]  # PyOpenGL is already bound to this one
        order = backend_order(requested)
        _BACKEND = select_backend(order, _try_with_fallback_probe if len(order) > 1 else _try_backend)
    return _BACKEND


# --- configuration -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VideoConfig:
    """How a case is drawn.

    Attributes:
        width_px, height_px: frame size (even numbers, for the h264 encoder; at most the model's offscreen buffer).
        fps: frames per second of the video (frames sample the 100 Hz trajectory at the nearest control step).
        camera: ``track`` (follows the centre of mass) or ``side`` (fixed).
        arrow_m_per_n: arrow length per newton of push.
        show_push, show_cop, show_text: draw the push arrow, the CoP marker, the text overlay.
        crf: h264 constant rate factor (higher: smaller file, lower quality).
        shadow_size_px, multisamples: render quality (the defaults suit a software rasterizer).
    """

    width_px: int = 640
    height_px: int = 480
    fps: float = 30.0
    camera: str = C.TRACK_CAMERA
    arrow_m_per_n: float = ARROW_M_PER_N
    show_push: bool = True
    show_cop: bool = True
    show_text: bool = True
    crf: float = 28.0
    shadow_size_px: int = SHADOW_SIZE_PX
    multisamples: int = MULTISAMPLES

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 16 or v % 2:
                raise MjBalanceError(f"video {name} must be an even integer >= 16, got {v!r}")
        if not math.isfinite(self.fps) or self.fps <= 0 or self.fps > 1 / C.CONTROL_PERIOD_S:
            raise MjBalanceError(f"fps must be in (0, {1 / C.CONTROL_PERIOD_S:g}] (the control rate), got {self.fps!r}")
        if not math.isfinite(self.arrow_m_per_n) or self.arrow_m_per_n <= 0:
            raise MjBalanceError(f"arrow scale must be > 0 m/N, got {self.arrow_m_per_n!r}")


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> (640, 480)."""
    w, sep, h = text.lower().partition("x")
    try:
        if not sep:
            raise ValueError
        return int(w), int(h)
    except ValueError:
        raise MjBalanceError(f"size {text!r} must look like WIDTHxHEIGHT, e.g. 640x480") from None


# --- one frame -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Overlay:
    """What the text overlay says (left column labels, right column values)."""

    time_s: float
    push: str
    ankle_torque_nm: float | None
    verdict: str

    def columns(self) -> tuple[str, str]:
        torque = "-" if self.ankle_torque_nm is None else f"{self.ankle_torque_nm:+.1f} N.m"
        return (
            "time\npush\nankle torque\nverdict",
            f"{self.time_s:.2f} s\n{self.push}\n{torque}\n{self.verdict}",
        )


class FrameRenderer:
    """An offscreen renderer for one model: ``render(data, ...)`` returns an (H, W, 3) uint8 frame.

    Use it as a context manager (or call ``close``): it owns a GL context.
    """

    def __init__(self, model: mujoco.MjModel, config: VideoConfig = VideoConfig()) -> None:
        self.config = config
        model = copy.copy(model)  # the render settings below must not touch the caller's model
        model.vis.quality.shadowsize = config.shadow_size_px
        model.vis.quality.offsamples = config.multisamples
        self.model = model
        w, h = config.width_px, config.height_px
        offw, offh = model.vis.global_.offwidth, model.vis.global_.offheight
        if w > offw or h > offh:
            raise MjBalanceError(f"video size {w}x{h} exceeds the model's offscreen buffer {offw}x{offh}")
        cams = [model.camera(i).name for i in range(model.ncam)]
        if config.camera not in cams:
            raise MjBalanceError(f"unknown camera {config.camera!r}; valid: {', '.join(cams)}")
        _, context_cls = _gl()
        self._gl = context_cls(w, h)
        self._gl.make_current()
        scale = mujoco.mjtFontScale.mjFONTSCALE_100 if h <= 360 else mujoco.mjtFontScale.mjFONTSCALE_150
        self._con = mujoco.MjrContext(model, scale)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=model.ngeom + 64)
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = model.camera(config.camera).id
        self._opt = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, w, h)
        self._rgb = np.empty((h, w, 3), dtype=np.uint8)
        sole = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, C.SOLE_GEOM)
        self._sole_half_width_m = float(model.geom_size[sole][1]) if sole >= 0 else 0.0

    def _add_geom(self) -> mujoco.MjvGeom:
        scn = self._scene
        if scn.ngeom >= scn.maxgeom:
            raise MjBalanceError("the scene has no room for the push arrow and CoP marker")
        g = scn.geoms[scn.ngeom]
        scn.ngeom += 1
        return g

    def render(
        self,
        data: mujoco.MjData,
        push_force_n: float = 0.0,
        push_point: np.ndarray | None = None,
        cop: np.ndarray | None = None,
        overlay: Overlay | None = None,
    ) -> np.ndarray:
        """Draw ``data`` (after ``mj_forward``) with the push arrow, the CoP marker and the text overlay."""
        cfg = self.config
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
        )
        if cfg.show_push and push_point is not None and abs(push_force_n) > FORCE_EPS_N:
            length = min(abs(push_force_n) * cfg.arrow_m_per_n, ARROW_MAX_M)
            head = np.asarray(push_point, float)
            tail = head - np.array([math.copysign(length, push_force_n), 0.0, 0.0])
            g = self._add_geom()
            mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3), np.eye(3).ravel(), PUSH_RGBA)
            mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, ARROW_WIDTH_M, tail, head)
            g.emission = MARKER_EMISSION
        if cfg.show_cop and cop is not None and np.all(np.isfinite(cop)):
            pos = np.array([cop[0], -(self._sole_half_width_m + COP_FACE_OFFSET_M), cop[2] + COP_RADIUS_M])
            g = self._add_geom()
            mujoco.mjv_initGeom(
                g, mujoco.mjtGeom.mjGEOM_SPHERE, np.full(3, COP_RADIUS_M), pos, np.eye(3).ravel(), COP_RGBA
            )
            g.emission = MARKER_EMISSION
        mujoco.mjr_render(self._rect, self._scene, self._con)
        if cfg.show_text and overlay is not None:
            left, right = overlay.columns()
            mujoco.mjr_overlay(
                mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT, self._rect, left, right, self._con
            )
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        if getattr(self, "_gl", None) is not None:
            self._gl.make_current()
            self._con.free()
            self._gl.free()
            self._gl = None

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- a recorded case -----------------------------------------------------------------------------------------------
def verdict_text(result: SimResult, case: int = 0) -> str:
    """``balanced over 3.0 s`` or ``fell at 0.82 s (joint_limit:hip)``."""
    if result.failed[case]:
        return f"fell at {result.fail_time_s[case]:.2f} s ({result.fail_reason[case]})"
    return f"balanced over {result.time_s[-1]:.1f} s"


def frame_times_s(duration_s: float, fps: float) -> np.ndarray:
    """Frame times 0, 1/fps, ... up to ``duration_s`` (inclusive within rounding)."""
    n = int(math.floor(duration_s * fps + 1e-9)) + 1
    return np.arange(n) / fps


def push_label(push: PushLike | None) -> str:
    if push is None:
        return "none"
    text = getattr(push, "text", None)
    return text() if callable(text) else type(push).__name__


def replay_frames(
    bm: BalanceModel,
    result: SimResult,
    case: int = 0,
    push: PushLike | None = None,
    config: VideoConfig = VideoConfig(),
    title: str | None = None,
    until_s: float | None = None,
) -> Iterable[np.ndarray]:
    """Frames of one recorded case (``record=True``): the trajectory is written into an MjData, not re-simulated.

    Args:
        bm: the model the result was simulated on.
        result: the batch result; ``q``, ``qd``, ``foot_pose``, ``tau``, ``push_force_n`` are read.
        case: which case of the batch.
        push: that case's push (for where the arrow points; the force itself comes from the result). The CoP comes
            from replaying the case with it (``replay_contacts``), so a pushed case without it shows no CoP.
        title: the push line of the overlay (default: the push's text form).
        until_s: last time drawn (default: the whole result).
    """
    if result.q is None or result.push_force_n is None:
        raise MjBalanceError("replay needs a SimResult recorded with SimConfig(record=True)")
    if not 0 <= case < result.n_cases:
        raise MjBalanceError(f"case {case} is outside the batch of {result.n_cases}")
    m = bm.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(C.STAND_KEY).id)
    period = C.CONTROL_PERIOD_S
    n_steps = result.push_force_n.shape[1]
    verdict = verdict_text(result, case)
    label = title if title is not None else push_label(push)
    ankle = bm.joint_names.index("ankle") if "ankle" in bm.joint_names else None
    points: dict[str, tuple[int, np.ndarray]] = {}
    cops = _replayed_cop(bm, result, case, push)
    with FrameRenderer(m, config) as renderer:
        end_s = float(result.time_s[-1]) if until_s is None else min(until_s, float(result.time_s[-1]))
        for t in frame_times_s(end_s, config.fps):
            k_state = min(int(round(t / period)), len(result.time_s) - 1)
            k_ctrl = min(int(math.floor(t / period + 1e-9)), n_steps - 1)
            d.qpos[bm.qpos_adr] = result.q[case, k_state]
            if bm.root_qpos_adr is not None and result.foot_pose is not None:
                d.qpos[bm.root_qpos_adr] = result.foot_pose[case, k_state]
            mujoco.mj_forward(m, d)
            force = float(result.push_force_n[case, k_ctrl])
            point = None
            if push is not None and abs(force) > FORCE_EPS_N:
                loc = push.location_at(k_ctrl * period)
                if loc not in points:
                    points[loc] = bm.push_point(loc)
                body, local = points[loc]
                point = d.xpos[body] + d.xmat[body].reshape(3, 3) @ local
            cop = None if cops is None else cops[k_state]
            torque = None if ankle is None or result.tau is None else float(result.tau[case, k_ctrl, ankle])
            overlay = Overlay(t, f"{label}  ({force:+.0f} N now)", torque, verdict)
            yield renderer.render(d, force, point, cop, overlay)


def _replayed_cop(bm: BalanceModel, result: SimResult, case: int, push: PushLike | None) -> np.ndarray | None:
    """(n_steps + 1, 3) world CoP of one recorded case per state sample (NaN off the floor), None where it cannot be
    replayed: a pinned foot, no recorded torques, or a push the result shows but the caller did not give."""
    if bm.foot_variant == "pinned" or result.tau is None or result.qd is None or result.q is None:
        return None
    assert result.push_force_n is not None  # recorded together with q
    if push is None and np.any(np.abs(result.push_force_n[case]) > 0):
        return None
    pushes: list[PushLike | None] = [None] * result.n_cases
    pushes[case] = push
    replay = replay_contacts(bm, result, pushes, case, past_failure=not result.stopped_on_failure)
    cop = np.zeros((len(replay.cop_world_m), 3))
    cop[:, 0], cop[:, 2] = replay.cop_world_m[:, 0], replay.cop_world_m[:, 1]
    cop[replay.n_contacts == 0] = np.nan
    return cop


# --- a live MjData (dm_control) ------------------------------------------------------------------------------------
def applied_push(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, np.ndarray | None]:
    """The horizontal push in ``xfrc_applied`` and the world point it acts at, as ``sim`` and the tasks apply it.

    A force F along x at r from a body's CoM is stored as force (F, 0, 0) and torque r x F = (0, r_z F, -r_y F),
    so the point is the CoM plus (0, -t_z / F, t_y / F). With several pushed bodies, the largest is drawn.
    """
    fx = data.xfrc_applied[:, 0]
    if not np.any(np.abs(fx) > FORCE_EPS_N):
        return 0.0, None
    b = int(np.argmax(np.abs(fx)))
    f = float(fx[b])
    torque = data.xfrc_applied[b, 3:]
    point = data.xipos[b] + np.array([0.0, -torque[2] / f, torque[1] / f])
    return f, point


def render_data(
    renderer: FrameRenderer,
    data: mujoco.MjData,
    time_s: float | None = None,
    push: str = "",
    verdict: str = "",
) -> np.ndarray:
    """One frame of a live simulation: push read from ``xfrc_applied``, CoP from the contact list
    (``floor_contacts``)."""
    m = renderer.model
    force, point = applied_push(m, data)
    floor = floor_contacts(m, data)
    cop = floor.cop_world_m if floor.n_contacts > 0 else None
    aid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "ankle")
    torque = float(data.actuator_force[aid]) if aid >= 0 else None
    t = float(data.time) if time_s is None else time_s
    overlay = Overlay(t, f"{push}  ({force:+.0f} N now)" if push else f"{force:+.0f} N", torque, verdict)
    return renderer.render(data, force, point, cop, overlay)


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
