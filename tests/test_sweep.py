"""Sweeps: chains on a process pool or Ray give the same entries; a killed run loses nothing and resumes."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mjbalance.control.table import load_table
from mjbalance.synthesis.sweep import ChainSpec, plan_chains, sweep

CFG = {"horizon_s": 0.5, "verify_horizon_s": 3.0, "maxiter": 2}  # verified to rest (3 s)


def _specs():
    return [
        ChainSpec("one_link", "pinned", "impulse", "head", 1, sizes=(3.0, 6.0)),
        ChainSpec("one_link", "pinned", "constant", "chest", -1, sizes=(10.0, 20.0)),
    ]


def _entries(path):
    return {(e["kind"], e["site"], e["direction"], e["size"]): e for e in load_table("one_link", path).entries}


def test_plan_puts_head_chains_first():
    specs = plan_chains("two_link", sites=("head", "chest"))
    assert len(specs) == 16
    assert all(s.site == "head" for s in specs[:8])


def test_local_pool_matches_in_process_and_continues_chains(tmp_path):
    one = tmp_path / "serial.json"
    two = tmp_path / "pool.json"
    s1 = sweep(_specs(), one, workers=1, config_kwargs=CFG)
    s2 = sweep(_specs(), two, workers=2, config_kwargs=CFG)
    assert s1["entries_written"] == s2["entries_written"] == 4
    a, b = _entries(one), _entries(two)
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k]["gains"], b[k]["gains"])
        assert a[k]["cost"] == b[k]["cost"]
    # continuation: the second size of a chain starts from the first's optimum unless LQR is better
    assert a[("impulse", "head", 1, 6.0)]["started_from"] in ("previous", "lqr")
    t = load_table("one_link", one)
    assert t.chains["pinned/impulse/head/+1"]["done"]
    assert t.doc["horizon_s"] == 0.5 and "lookup" in t.doc["choices"]


_RAY_SWEEP = """
import sys
from tests.test_sweep import CFG, _specs
from mjbalance.synthesis.sweep import sweep
sweep(_specs(), sys.argv[1], workers=2, backend="ray", config_kwargs=CFG)
"""


def test_ray_backend_matches_local(tmp_path):
    """The Ray run is started from a fresh process: Ray forks its servers from the process that starts it, and a
    test worker that has run other files may be too large to fork on a small machine."""
    pytest.importorskip("ray")
    local = tmp_path / "local.json"
    ray_out = tmp_path / "ray.json"
    sweep(_specs(), local, workers=1, config_kwargs=CFG)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run([sys.executable, "-c", _RAY_SWEEP, str(ray_out)], check=True, cwd=root, timeout=600)
    a, b = _entries(local), _entries(ray_out)
    assert a.keys() == b.keys() and len(a) == 4
    for k in a:
        assert np.array_equal(a[k]["gains"], b[k]["gains"])
        assert a[k]["cost"] == b[k]["cost"]


def test_killed_run_keeps_every_entry_and_resumes(tmp_path):
    out = tmp_path / "two_link.json"
    sizes = "2,4,6,8,10,12"
    cmd = [sys.executable, "-m", "mjbalance", "optimize", "--model", "two_link", "--foot", "pinned", "--kind",
           "impulse", "--sites", "head", "--directions", "+1", "--sizes", sizes, "--horizon", "1.5", "--maxiter", "8",
           "--no-progress", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        n = 0
        while time.time() < deadline and proc.poll() is None:
            if out.exists():
                try:
                    n = len(json.loads(out.read_text())["entries"])
                except (json.JSONDecodeError, KeyError):
                    pytest.fail("a reader saw a half-written table")
                if n >= 1:
                    break
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert n >= 1
    t = load_table("two_link", out)  # loads: checksum intact
    before = {e["size"]: e for e in t.entries}
    assert 1 <= len(before) < 6, "the run finished before it was killed; the test proves nothing"
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
    after = {e["size"]: e for e in load_table("two_link", out).entries}
    assert sorted(after) == [2.0, 4.0, 6.0, 8.0, 10.0, 12.0]
    for size, e in before.items():
        assert after[size] == e  # kept as written (not recomputed: the same wall time too)


def test_lift_from_a_smaller_table_joins_the_starts(tmp_path, monkeypatch):
    """``lift_from``: each entry's starts include the smaller model's shipped entry (the balanced one at or above the
    size), lifted; the chain records it."""
    import mjbalance.synthesis.optimize as opt
    from mjbalance.control.table import foot_key
    from mjbalance.core.models import load_model

    seen = []
    real = opt.optimize_gains

    def spy(*args, **kwargs):
        seen.append(kwargs.get("extra_starts"))
        return real(*args, **kwargs)

    monkeypatch.setattr(opt, "optimize_gains", spy)
    out = tmp_path / "two.json"
    spec = ChainSpec("two_link", "pinned", "impulse", "head", 1, sizes=(4.0,), lift_from="one_link")
    sweep([spec], out, workers=1, config_kwargs={**CFG, "maxiter": 1})
    one = load_model("one_link", "pinned")
    small = next(e for e in load_table("one_link").balanced_entries(foot_key(one), "impulse", "head", 1)
                 if e["size"] >= 4.0)  # fmt: skip
    (extra,) = seen
    want = opt.lift_gains(np.asarray(small["gains"]), one.joint_names, load_model("two_link", "pinned"))
    assert set(extra) == {"lift:one_link"} and np.array_equal(extra["lift:one_link"], want)
    table = load_table("two_link", out)
    (entry,) = table.entries
    assert entry["started_from"] in ("lqr", "lift:one_link")
    assert table.chains[spec.key]["settings"]["sizes"] == [4.0]
    assert table.chains[spec.key]["settings"]["lift_from"] == "one_link"
    r = subprocess.run([sys.executable, "-m", "mjbalance", "optimize", "--model", "two_link", "--lift-from",
                        "three_link", "--out", str(tmp_path / "x.json")], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2 and "smaller model than two_link; valid: one_link" in r.stderr
    assert "Traceback" not in r.stderr


def test_rerun_done_runs_a_finished_chain_again(tmp_path, monkeypatch):
    """A finished frontier chain is skipped; ``rerun_done`` runs it again under the new settings (recorded as an
    extension), with the file's entries passed to be read back, and its frontier replaced by the new run's."""
    import mjbalance.synthesis.sweep as sw

    calls = []

    def fake_chain(spec, known, state, sink, config_kwargs, extra_penalty=None):
        calls.append((dict(config_kwargs), sorted(known)))
        size = 2.0 + len(calls)
        rec = dict(foot="pinned", kind=spec.kind, site=spec.site, direction=spec.direction, size=size, unit="N.s",
                   gains=[[1.0, 1.0]], desired_state=[0.0, 0.0], cost=1.0, all_balanced=True)  # fmt: skip
        sink(("entry", spec.key, rec))
        sink(("done", spec.key, {"largest_balanced": size, "smallest_failed": size + 1, "stop_reason": "stub"}))

    monkeypatch.setattr(sw, "run_chain", fake_chain)
    out = tmp_path / "t.json"
    spec = ChainSpec("one_link", "pinned", "impulse", "head", 1)
    sweep([spec], out, config_kwargs=CFG)
    assert sweep([spec], out, config_kwargs=CFG)["skipped_done"] == 1 and len(calls) == 1
    new = {**CFG, "lqr_starts": 4}
    sweep([spec], out, config_kwargs=new, rerun_done=True)
    assert len(calls) == 2 and calls[1] == (new, [3.0])
    st = load_table("one_link", out).chains[spec.key]
    assert st["done"] and st["largest_balanced"] == 4.0
    assert st["settings"]["optimize"]["maxiter"] == 2 and "lqr_starts" not in st["settings"]["optimize"]
    (ext,) = st["extensions"]
    assert ext["rerun"] and ext["sizes"] is None and ext["optimize"]["lqr_starts"] == 4
