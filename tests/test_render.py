"""Headless rendering: frames show the robot, the push arrow appears only while the push acts and scales with its
force, videos decode back to the frames written, and a missing backend gives one message naming the packages."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from mjbalance.control.registry import make_controller
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.media import gl, render, video

pytestmark = pytest.mark.render

SMALL = render.VideoConfig(width_px=160, height_px=120, fps=30.0, show_text=False)
"""Small frames without the text overlay, whose translucent box would cover most of a 160x120 frame."""
PUSH_START_S = 0.2
"""The push starts after a few frames, so frames before, during and after it can be compared."""


def red_mask(frame: np.ndarray) -> np.ndarray:
    """Pixels of the push arrow's colour (nothing else in the scene is strongly red)."""
    f = frame.astype(int)
    return (f[..., 0] > 150) & (f[..., 1] < 80) & (f[..., 2] < 80)


@pytest.fixture(scope="module")
def one_link():
    return load_model("one_link", foot="contact")


@pytest.fixture(scope="module")
def recorded(one_link):
    push = Push("impulse", 8.0, start_s=PUSH_START_S)
    ctrl = make_controller("lqr", one_link, push)
    result = simulate(one_link, ctrl, [push], config=SimConfig(horizon_s=0.5, nthread=1))
    return push, result


def test_frames_are_not_blank(one_link, recorded):
    push, result = recorded
    frames = list(render.replay_frames(one_link, result, 0, push, SMALL))
    assert len(frames) == len(render.frame_times_s(0.5, SMALL.fps))
    for f in frames:
        assert f.shape == (120, 160, 3) and f.dtype == np.uint8
        assert f.std() > 10.0, "a frame is (nearly) one flat colour"
    # the body moves after the push: the last frame differs from the first
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).sum() > 0


def test_arrow_only_while_push_acts(one_link, recorded):
    push, result = recorded
    cfg = dataclasses.replace(SMALL, width_px=320, height_px=240)
    with_arrow = list(render.replay_frames(one_link, result, 0, push, cfg))
    no_arrow = list(render.replay_frames(one_link, result, 0, push, dataclasses.replace(cfg, show_push=False)))
    times = render.frame_times_s(0.5, SMALL.fps)
    acting = (times >= PUSH_START_S - 1e-9) & (times < push.end_s - 1e-9)
    assert acting.sum() == 3  # 0.2, 0.233, 0.267 s
    for t, a, b, on in zip(times, with_arrow, no_arrow, acting, strict=True):
        if on:
            assert red_mask(a).sum() > 20, f"no arrow at t={t:.3f} s while the push acts"
            assert red_mask(b).sum() == 0
            assert not np.array_equal(a, b)
        else:
            assert red_mask(a).sum() == 0, f"an arrow at t={t:.3f} s when no push acts"


def test_arrow_length_scales_with_force(one_link):
    m = one_link.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    point = d.site_xpos[m.site("head").id]
    cfg = render.VideoConfig(width_px=320, height_px=240, show_text=False, camera="side")
    widths = {}
    with render.FrameRenderer(m, cfg) as r:
        for force in (50.0, 100.0):
            cols = np.nonzero(red_mask(r.render(d, force, point)).any(axis=0))[0]
            widths[force] = cols.max() - cols.min() + 1
    # both arrows end at the head; twice the force draws twice the length (within the arrow head's pixels)
    assert widths[100.0] / widths[50.0] == pytest.approx(2.0, rel=0.12)


def test_cop_marker_only_with_contact(one_link):
    m = one_link.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    cfg = render.VideoConfig(width_px=320, height_px=240, show_text=False, camera="side")

    def green(frame):
        f = frame.astype(int)
        return ((f[..., 1] > 150) & (f[..., 0] < 80) & (f[..., 2] < 100)).sum()

    with render.FrameRenderer(m, cfg) as r:
        assert green(r.render(d, cop=np.zeros(3))) > 5
        assert green(r.render(d, cop=None)) == 0


def test_video_decodes_back(tmp_path, one_link, recorded):
    push, result = recorded
    path = tmp_path / "case.mp4"
    info = video.write_video(path, render.replay_frames(one_link, result, 0, push, SMALL), SMALL)
    frames = video.read_video(path)
    n = len(render.frame_times_s(0.5, SMALL.fps))
    assert info["frames"] == n
    assert frames.shape == (n, 120, 160, 3)
    assert info["bytes"] == path.stat().st_size > 0


def test_applied_push_recovers_the_point(one_link):
    """The arrow drawn for a dm_control episode comes from xfrc_applied: force at the CoM plus r x F."""
    m = one_link.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    d.qpos[one_link.qpos_adr] = [-0.2]
    mujoco.mj_forward(m, d)
    body = one_link.upper_body_id
    point = d.xipos[body] + np.array([0.03, -0.01, 0.4])
    f = np.array([-70.0, 0.0, 0.0])
    d.xfrc_applied[body, :3] = f
    d.xfrc_applied[body, 3:] = np.cross(point - d.xipos[body], f)
    force, drawn = render.applied_push(m, d)
    assert force == -70.0
    # the point is found up to a shift along the line of action (x): the same push
    assert drawn[1:] == pytest.approx(point[1:], abs=1e-12)


def test_replay_needs_a_recording(one_link):
    push = Push("impulse", 2.0)
    result = simulate(
        one_link, make_controller("lqr", one_link), [push], config=SimConfig(horizon_s=0.05, nthread=1, record=False)
    )
    with pytest.raises(MjBalanceError, match="record=True"):
        list(render.replay_frames(one_link, result, 0, push, SMALL))


def test_backend_order_and_fallback():
    assert gl.backend_order(None) == ("egl", "osmesa")
    assert gl.backend_order("osmesa") == ("osmesa",)
    with pytest.raises(MjBalanceError, match="MUJOCO_GL"):
        gl.backend_order("vulkan")

    class Ctx:
        pass

    def egl_broken(name):
        if name == "egl":
            raise ImportError("Cannot initialize a EGL device display")
        return Ctx

    assert gl.select_backend(("egl", "osmesa"), egl_broken) == ("osmesa", Ctx)


def test_no_backend_names_the_missing_packages():
    def broken(name):
        raise ImportError(f"{name} library not found")

    with pytest.raises(MjBalanceError) as e:
        gl.select_backend(("egl", "osmesa"), broken)
    msg = str(e.value)
    assert "\n" not in msg
    for pkg in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libgl1", "libosmesa6"):
        assert pkg in msg


def test_bad_sizes():
    with pytest.raises(MjBalanceError, match="even"):
        render.VideoConfig(width_px=321)
    with pytest.raises(MjBalanceError, match="WIDTHxHEIGHT"):
        render.parse_size("640by480")
    assert render.parse_size("640x480") == (640, 480)


def test_broken_egl_falls_back_or_says_what_to_install():
    """A Mesa EGL without its DRI drivers (what a missing libgl1-mesa-dri looks like): the renderer either falls
    back to another backend that draws, or raises one line naming the packages (run in a fresh process, since the
    backend is chosen once per process)."""
    code = (
        "from mjbalance.media import gl, render\n"
        "from mjbalance.errors import MjBalanceError\n"
        "try:\n"
        "    name = gl.gl_backend()\n"
        "except MjBalanceError as e:\n"
        "    print('ERROR', e)\n"
        "else:\n"
        "    import mujoco\n"
        "    from mjbalance.core.models import load_model\n"
        "    bm = load_model('one_link')\n"
        "    d = mujoco.MjData(bm.model); mujoco.mj_forward(bm.model, d)\n"
        "    with render.FrameRenderer(bm.model, render.VideoConfig(width_px=64, height_px=48)) as r:\n"
        "        print('OK', name, float(r.render(d).std()))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["LIBGL_DRIVERS_PATH"] = "/nonexistent"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr
    if line.startswith("OK"):
        assert float(line.split()[-1]) > 5.0
    else:
        assert line.startswith("ERROR"), line
        assert "libgl1-mesa-dri" in line and "libosmesa6" in line


def test_dm_control_episode_is_drawn_with_its_push():
    """An mjbalance.tasks episode: the arrow comes from xfrc_applied, so it shows exactly while the task pushes."""
    tasks = pytest.importorskip("mjbalance.tasks")
    from mjbalance.tasks.policies import ControllerPolicy

    env = tasks.load(
        "one_link",
        "impulse_pinned",
        task_kwargs={"random": 0, "time_limit": 0.4, "size": 8.0, "direction": 1, "start_s": 0.1},
    )
    cfg = render.VideoConfig(width_px=320, height_px=240, fps=30.0, show_text=False)
    frames, summary = video.episode_frames(env, ControllerPolicy(env, "lqr"), cfg)
    times = render.frame_times_s(0.4, cfg.fps)
    assert len(frames) == len(times)
    assert summary["steps"] == 40 and not summary["fell"]
    for t, f in zip(times, frames, strict=True):
        on = 0.1 - 1e-9 <= t < 0.2 - 1e-9
        assert (red_mask(f).sum() > 20) == on, f"arrow {'missing' if on else 'shown'} at t={t:.3f} s"


def test_video_command(tmp_path, capsys):
    from mjbalance.cli import main

    out = tmp_path / "v.mp4"
    argv = ["video", "--model", "one_link", "--foot", "pinned", "--push", "impulse:5@head", "--size", "160x120",
            "--horizon", "0.3", "--fps", "30", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "balanced" in capsys.readouterr().out
    assert video.read_video(out).shape == (len(render.frame_times_s(0.3, 30.0)), 120, 160, 3)
    assert main(["video", "--model", "one_link", "--out", str(out)]) == 2
    assert "give --push" in capsys.readouterr().err
    assert main(["video", "--model", "one_link", "--push", "impulse:5@nose", "--out", str(out)]) == 2
    assert "valid: head" in capsys.readouterr().err


def test_replayed_cop_is_the_contact_list_cop(one_link, recorded):
    """The CoP a replayed frame shows is ``replay_contacts``'s (the contact list), at every state sample; none for
    the pinned foot or for a pushed case whose push is not given (it could not be replayed)."""
    from mjbalance.contact.readouts import replay_contacts

    push, result = recorded
    cop = render._replayed_cop(one_link, result, 0, push)
    replay = replay_contacts(one_link, result, [push], 0)
    assert cop.shape == (len(result.time_s), 3)
    on = replay.n_contacts > 0
    assert on.all()
    np.testing.assert_array_equal(cop[:, [0, 2]], replay.cop_world_m)
    # and within a millimetre of the CoP the simulator records (the sensor's pos corrected by its moment)
    assert np.abs(cop[:, 0] - result.cop[0, :, 0]).max() < 1e-3
    assert render._replayed_cop(one_link, result, 0, None) is None
    pinned = load_model("one_link", foot="pinned")
    res_p = simulate(pinned, make_controller("lqr", pinned, push), [push], config=SimConfig(horizon_s=0.1, nthread=1))
    assert render._replayed_cop(pinned, res_p, 0, push) is None


def test_replay_goes_past_a_failure_only_when_the_case_kept_stepping(one_link):
    """A video's simulation goes on after the fall (``stopped_on_failure`` False): its CoP is replayed to the end,
    bit for bit the batch's state; a result that stopped the case keeps the CoP of the failure."""
    from mjbalance.contact.readouts import replay_contacts

    push = Push("impulse", 30.0, 1, "head", start_s=0.05)
    going = video.simulate_for_video(one_link, "lqr", push, horizon_s=0.6)
    assert going.failed[0] and not going.stopped_on_failure
    replay = replay_contacts(one_link, going, [push], 0, past_failure=True)
    k = len(going.time_s) - 1
    np.testing.assert_array_equal(replay.qpos[k, one_link.qpos_adr], going.q[0, k])
    stopped = simulate(one_link, make_controller("lqr", one_link, push), [push], config=SimConfig(horizon_s=0.6))
    assert stopped.failed[0] and stopped.stopped_on_failure


@pytest.mark.parametrize(("user", "expected"), [(None, "egl"), ("osmesa", "osmesa")])
def test_mujoco_gl_default_is_set_once_for_renderer_and_tasks(user, expected):
    """``default_mujoco_gl`` is the one place: importing the tasks (before dm_control) sets EGL unless the user chose;
    the renderer still knows whether the user chose (its OSMesa fallback depends on it)."""
    code = (
        "import os\n"
        "import mjbalance.tasks\n"
        "import dm_control._render as r\n"
        "from mjbalance.media import gl\n"
        "print(os.environ['MUJOCO_GL'], r.BACKEND, gl.default_mujoco_gl())\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    if user:
        env["MUJOCO_GL"] = user
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [expected, expected, str(user)]


def test_command_line_sets_the_mujoco_gl_default():
    code = "import os\nfrom mjbalance.cli import main\nmain(['models'])\nprint(os.environ['MUJOCO_GL'])\n"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "egl"
