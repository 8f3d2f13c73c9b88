"""The headless OpenGL backend: ``MUJOCO_GL``'s default and the backend that opens a context on this machine.

Rendering is offscreen OpenGL without a display: EGL by default (a GPU, or Mesa's llvmpipe software rasterizer on a
CPU), falling back to OSMesa. ``MUJOCO_GL`` is set to ``egl`` here when the user has not set it
(``default_mujoco_gl``), so that a process which imports this module before dm_control renders through EGL
everywhere. Whatever was imported first, the renderer makes its own GL context from the backend that works
(``gl_backend``), so it never needs a display.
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

import importlib  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402

import mujoco  # noqa: E402

from mjbalance.errors import MjBalanceError  # noqa: E402

GL_PACKAGES: dict[str, str] = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libgl1",
    "osmesa": "libosmesa6",
}
"""Debian packages each headless backend needs (EGL on a CPU fails without ``libgl1-mesa-dri``)."""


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


def context_class() -> type:
    """The ``GLContext`` class of the backend in use (``gl_backend``)."""
    return _gl()[1]


def _gl() -> tuple[str, type]:
    global _BACKEND
    if _BACKEND is None:
        requested = default_mujoco_gl()
        if "OpenGL" in sys.modules and os.environ.get("PYOPENGL_PLATFORM") in ("egl", "osmesa"):
            requested = os.environ["PYOPENGL_PLATFORM"]  # PyOpenGL is already bound to this one
        order = backend_order(requested)
        _BACKEND = select_backend(order, _try_with_fallback_probe if len(order) > 1 else _try_backend)
    return _BACKEND
