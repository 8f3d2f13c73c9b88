"""No silent failures: MuJoCo's warnings and divergence fail a case everywhere a case is run, and a bad output path
is refused with one line before any work."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mjbalance import tasks
from mjbalance.cli import main
from mjbalance.core.pushes import Push
from mjbalance.core.sim import WARNING_NAMES, LinearFeedback, SimConfig, failure_reasons, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.tasks.policies import ZeroPolicy, run_episode

HUGE = Push("impulse", 1e7, 1, "head")
"""10^7 N.s at the head: 10^8 N for 0.1 s, so large that MuJoCo's acceleration check (BADQACC) fires and resets the
data to the default pose, which then looks upright and at rest."""
ROOT = Path(__file__).resolve().parents[1]


def _lqr(bm, n):
    from mjbalance.core.lqr import solve_lqr

    k = solve_lqr(bm).gains
    return LinearFeedback(gains=np.broadcast_to(k, (n, *k.shape)).copy(), desired_state=np.zeros(2 * bm.n_joints))


@pytest.mark.parametrize(("foot", "size"), [("contact", 1e7), ("pinned", 1e11)])
def test_huge_impulse_diverges_and_its_warning_is_counted(foot, size, model_cache):
    """In one batch: the huge push fails as ``diverged`` in its first period with its BADQACC counted; the ordinary
    push and the unpushed case beside it keep balance and raise no warning. (The pinned body takes 10^7 N.s without
    a bad acceleration: it leaves the ankle's range instead.)"""
    bm = model_cache("one_link", foot)
    pushes = [Push("impulse", size, 1, "head"), Push("impulse", 2.0, 1, "head"), None]
    res = simulate(bm, _lqr(bm, 3), pushes, config=SimConfig(horizon_s=1.0, nthread=1))
    assert res.failed.tolist() == [True, False, False]
    assert res.fail_reason[0] == "diverged"
    assert res.fail_time_s[0] == pytest.approx(0.01)
    bad = WARNING_NAMES.index("BADQACC")
    assert res.warning_counts.shape == (3, len(WARNING_NAMES))
    assert res.warning_counts[0, bad] >= 1 and res.warning_counts[1:].sum() == 0
    assert res.case_warnings(0) == {"BADQACC": int(res.warning_counts[0, bad])}
    assert res.case_warnings(1) == {} and res.case_warnings(2) == {}
    assert res.warnings == res.case_warnings(0)
    assert res.case_summary(0)["balanced"] is False


def test_simulate_command_reports_the_divergence(tmp_path):
    """``python -m mjbalance simulate ... --json``: not balanced, ``diverged``, the warning counted (run in a temporary
    folder: MuJoCo logs warnings to MUJOCO_LOG.TXT in the working folder)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-m", "mjbalance", "simulate", "--model", "one_link", "--push", "impulse:1e7@head", "--json"],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["balanced"] is False and doc["fail_reason"] == "diverged"
    assert doc["fail_time_s"] == pytest.approx(0.01)
    assert doc["mujoco_warnings"] == {"BADQACC": 1}


def test_simulate_command_ordinary_push_has_no_warnings(capsys):
    assert main(["simulate", "--model", "one_link", "--push", "impulse:2@head", "--horizon", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["balanced"] is True and doc["mujoco_warnings"] == {}


def test_task_episode_ends_as_diverged():
    """A dm_control episode under the huge push: no PhysicsError; the episode ends after its first step with
    discount 0, reason ``diverged`` and the warning counted. An ordinary episode raises none."""
    env = tasks.load("one_link", "impulse", task_kwargs={"size": 1e7, "direction": 1, "start_s": 0.0})
    episode = run_episode(env, ZeroPolicy(env))
    assert episode.fail_reason == "diverged"
    assert episode.n_steps == 1 and episode.discounts[-1] == 0.0
    assert episode.mujoco_warnings == {"BADQACC": 1}
    env.reset()
    assert env.physics.warning_counts() == {} and env.physics.failure() is None

    ordinary = tasks.load("one_link", "impulse", task_kwargs={"size": 2.0, "direction": 1, "time_limit": 1.0})
    from mjbalance.tasks.policies import ControllerPolicy

    kept = run_episode(ordinary, ControllerPolicy(ordinary, "lqr"))
    assert kept.fail_reason is None and kept.mujoco_warnings == {}


def test_task_divergence_on_the_last_step_is_a_fall():
    """The step at the time limit is judged like any other: the huge push in the episode's last control period ends
    it with discount 0 and reason ``diverged`` (dm_control alone ends every episode at its time limit with discount
    1), while an episode that stands to its time limit still ends with discount 1."""
    from mjbalance.tasks.balance import CONTROL_TIMESTEP_S

    kwargs = {"direction": 1, "time_limit": 0.1}
    calm = tasks.load("one_link", "impulse", task_kwargs={**kwargs, "size": 0.5, "start_s": 0.0})
    stood = run_episode(calm, ZeroPolicy(calm))
    n = stood.n_steps
    assert n == round(0.1 / CONTROL_TIMESTEP_S) and not stood.fell and stood.discounts[-1] == 1.0
    last = (n - 1) * CONTROL_TIMESTEP_S
    env = tasks.load("one_link", "impulse", task_kwargs={**kwargs, "size": 1e7, "start_s": last})
    episode = run_episode(env, ZeroPolicy(env))
    assert episode.n_steps == n and episode.discounts[:-1].tolist() == [1.0] * (n - 1)
    assert episode.discounts[-1] == 0.0 and episode.fail_reason == "diverged"
    assert episode.mujoco_warnings == {"BADQACC": 1}


def test_failure_rules_and_their_order(model_cache):
    """One case per rule, and a case breaking several gets the first: diverged, joint limit, body on the floor,
    foot tipped, other warnings."""
    bm = model_cache("two_link", "contact")
    n = bm.n_joints
    lo, hi = bm.joint_range_rad[:, 0], bm.joint_range_rad[:, 1]
    mid = (lo + hi) / 2
    q = np.tile(mid, (8, 1))
    qd = np.zeros((8, n))
    touch = np.zeros(8, dtype=bool)
    pitch = np.zeros(8)
    warn = np.zeros((8, len(WARNING_NAMES)), dtype=int)
    q[1, 0] = np.nan  # non-finite
    warn[2, WARNING_NAMES.index("BADQACC")] = 1  # reset by MuJoCo: the state looks fine
    q[3, 1] = hi[1] + 1e-9
    touch[4] = True
    pitch[5] = -0.51
    warn[6, WARNING_NAMES.index("CONTACTFULL")] = 2
    q[7, 1], touch[7], warn[7, WARNING_NAMES.index("BADQVEL")] = hi[1] + 1.0, True, 1  # several: diverged first
    got = failure_reasons(bm, q, qd, touch, pitch, warn)
    assert got == [
        "",
        "diverged",
        "diverged",
        f"joint_limit:{bm.joint_names[1]}",
        "body_touched_floor",
        "foot_tipped",
        "mujoco_warning:CONTACTFULL",
        "diverged",
    ]
    pinned = model_cache("two_link", "pinned")
    assert failure_reasons(pinned, q[:1], qd[:1], touch[:1], None, warn[:1]) == [""]


def test_maxpush_optimize_and_report_see_the_divergence(model_cache):
    """The readers of ``simulate``: a diverged size is not recovered (max-push bisection), costs the fall penalty
    (optimization) and is a fall in the report's search and the video verdict."""
    from mjbalance.core.lqr import solve_lqr
    from mjbalance.core.recovery import balanced_sizes
    from mjbalance.media.render import verdict_text
    from mjbalance.report.videos import _fails
    from mjbalance.synthesis.optimize import fall_penalty_nm2s, penalized_case_costs

    bm = model_cache("one_link", "contact")
    k = solve_lqr(bm).gains
    ok = balanced_sizes(bm, "impulse", "head", 1, np.array([1e7, 2.0]), lambda s: (k, np.zeros(2)), horizon_s=1.0)
    assert ok.tolist() == [False, True]
    res = simulate(bm, _lqr(bm, 2), [HUGE, None], config=SimConfig(horizon_s=1.0, nthread=1))
    costs = penalized_case_costs(bm, res, 1.0, 1.0)
    assert costs[0] >= fall_penalty_nm2s(bm, 1.0, 1.0) and costs[1] < 1e-9
    assert verdict_text(res, 0) == "fell at 0.01 s (diverged)"
    assert _fails(bm, "lqr", [1e7, 2.0]) == [True, False]


# --- output paths ------------------------------------------------------------------------------------------------
BAD_OUT = [
    ["optimize", "--model", "one_link", "--foot", "pinned", "--kind", "impulse", "--sizes", "1", "--no-progress"],
    ["simulate", "--model", "one_link", "--push", "impulse:1@head"],
    ["validate", "--model", "one_link"],
    ["video", "--model", "one_link", "--push", "impulse:1@head"],
    ["late", "--model", "one_link", "--no-progress"],
]
BAD_FOLDER = [["figures"], ["report", "--quick", "--no-progress"]]


def _one_line_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("argv", BAD_OUT, ids=lambda a: a[0])
def test_output_file_in_a_missing_folder_is_refused(argv, tmp_path, capsys):
    missing = tmp_path / "no-such-dir"
    err = _one_line_exit_2([*argv, "--out", str(missing / "o.json")], capsys)
    assert "does not exist" in err and str(missing) in err
    assert not missing.exists()


@pytest.mark.parametrize("argv", BAD_OUT[:2], ids=lambda a: a[0])
def test_output_file_that_is_a_folder_is_refused(argv, tmp_path, capsys):
    err = _one_line_exit_2([*argv, "--out", str(tmp_path)], capsys)
    assert "is a folder" in err


@pytest.mark.parametrize("argv", BAD_FOLDER, ids=lambda a: a[0])
def test_output_folder_under_a_missing_folder_or_on_a_file_is_refused(argv, tmp_path, capsys):
    missing = tmp_path / "no-such-dir" / "out"
    assert "does not exist" in _one_line_exit_2([*argv, "--out", str(missing)], capsys)
    assert not missing.parent.exists()
    afile = tmp_path / "a-file"
    afile.write_text("x")
    assert "is not a folder" in _one_line_exit_2([*argv, "--out", str(afile)], capsys)


def test_optimize_to_a_missing_folder_from_the_shell(tmp_path):
    """The command as a user types it: one line on stderr, exit 2, no traceback, no lock file, nothing created."""
    target = tmp_path / "nonexistent-dir" / "o.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-m", "mjbalance", "optimize", "--model", "one_link", "--out", str(target)],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300,
    )  # fmt: skip
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    assert "nonexistent-dir" in out.stderr and not target.parent.exists()


def test_sweep_refuses_a_missing_folder_before_any_work(tmp_path):
    from mjbalance.synthesis.sweep import plan_chains, sweep

    specs = plan_chains("one_link", ["pinned"], ["impulse"], ["head"], [1], [1.0], 0.02, None)
    with pytest.raises(MjBalanceError, match="does not exist"):
        sweep(specs, tmp_path / "missing" / "t.json")
    assert list(tmp_path.iterdir()) == []
