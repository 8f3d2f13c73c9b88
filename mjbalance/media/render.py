"""Headless pictures of simulated push recoveries: one frame at a time, from a recorded result or a live MjData.

Each frame shows:

- the push as a red arrow that ends at the point it acts on, its length proportional to the force, drawn only while
  the push acts;
- the centre of pressure (``mjbalance.contact.readouts.floor_contacts``) as a green marker on the sole's near face
  (only while the foot touches the floor);
- a text overlay: time, push, ankle torque, and the case's verdict (balanced, or when and why it fell);
- the model's ``track`` camera (a side view that follows the centre of mass) or its fixed ``side`` camera.

A case is drawn either from a ``SimResult`` recorded with ``record=True`` (``replay_frames``: the joint angles and the
foot's pose are written into an ``MjData`` step by step, nothing is re-simulated) or from a live ``MjData`` such as a
dm_control episode's physics (``render_data``), where the push is read back from ``xfrc_applied``. The OpenGL
context comes from ``mjbalance.media.gl``; videos, simulated cases and episodes are ``mjbalance.media.video``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable
from dataclasses import dataclass

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.contact.readouts import floor_contacts, replay_contacts
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PushLike
from mjbalance.core.sim import SimResult
from mjbalance.errors import MjBalanceError
from mjbalance.media.gl import context_class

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
        context_cls = context_class()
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
