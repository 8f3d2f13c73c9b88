"""The shipped NLP bounds (``data/limits_cache.json`` and ``data/bounds/*.npz``): every shipped row is there, its
certificate replays balanced and at rest in ``core.sim`` on the shipped model, and no verified controller recovers
more than the zero/LQR-start optimum (else the optimizer missed something)."""

from __future__ import annotations

import json

import pytest

from mjbalance.analysis.bounds import cache
from mjbalance.analysis.bounds.rows import (
    METHOD,
    RESERVE_LADDER,
    ROW_CERT,
    ROW_NLP,
    best_controller_size,
    replay_certificate,
    shipped_rows,
)
from mjbalance.cli import main as cli_main
from mjbalance.core.models import load_model

_MODELS: dict[tuple[str, str], object] = {}


def _bm(model: str, foot: str):
    if (model, foot) not in _MODELS:
        _MODELS[model, foot] = load_model(model, foot=foot)
    return _MODELS[model, foot]


def _shipped() -> list[tuple]:
    """(row, cached entry) of every shipped row that the cache holds under the current settings."""
    entries = cache.read_entries()
    out = []
    for r in shipped_rows():
        key = cache.cache_key(_bm(r.model, r.foot), r.kind, r.site, r.direction)
        if key in entries:
            out.append((r, entries[key]))
    return out


SHIPPED = _shipped()
IDS = [r.name for r, _ in SHIPPED]


def test_every_shipped_row_has_a_bound() -> None:
    have = {r for r, _ in SHIPPED}
    missing = [r.name for r in shipped_rows() if r not in have]
    assert not missing, f"rows without an NLP bound (mjbalance limits --all computes them): {missing}"


def test_the_cache_holds_only_the_current_recipe() -> None:
    """An entry of another recipe is found by no row: ``mjbalance limits --prune`` drops it before shipping."""
    from mjbalance.analysis.bounds.rows import config_key

    settings = config_key(ROW_NLP, ROW_CERT)
    stale = [k for k in cache.read_entries() if k.rsplit("|", 1)[-1] != settings]
    assert not stale, f"entries of another recipe (mjbalance limits --prune drops them): {stale}"


@pytest.mark.parametrize(("row", "entry"), SHIPPED, ids=IDS)
def test_entry_is_consistent(row, entry) -> None:
    d = entry["details"]
    assert entry["method"] == METHOD and entry["unit"] == ("N.s" if row.kind == "impulse" else "N")
    assert d["replayed"], d["fail_reason"]
    assert d["horizon_s"] == ROW_NLP.horizon_s
    ladder = [{"torque_fraction": c.torque_reserve, "range_rad": c.range_reserve_rad} for c in RESERVE_LADDER]
    assert d["reserve"] in ladder
    # the bound is the best feasible optimum over the starts, and the zero/LQR figure is one of them
    sizes = {k: s["size"] for k, s in d["per_start"].items() if s["converged"] and s["violation"] <= 1e-6}
    assert entry["bound"] == pytest.approx(max(sizes.values()), rel=1e-6)
    assert d["bound_zero_lqr"] == pytest.approx(max(v for k, v in sizes.items() if k != "controller"), rel=1e-12)
    assert 0 < d["certified"] <= entry["bound"] * (1 + 1e-6)
    assert (cache.bounds_dir_for(None) / d["certificate"]).is_file()


@pytest.mark.parametrize(("row", "entry"), SHIPPED, ids=IDS)
def test_no_table_entry_above_the_zero_lqr_optimum(row, entry) -> None:
    """The push table's largest balanced entry of the row is a recovery verified in the simulator, so it bounds the
    controller's max from below; it must not exceed the zero/LQR-start optimum (a local optimum that missed it)."""
    bm = _bm(row.model, row.foot)
    size = best_controller_size(bm, row.kind, row.site, row.direction)
    assert size is not None
    assert size <= entry["details"]["bound_zero_lqr"] * (1 + 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize(("row", "entry"), SHIPPED, ids=IDS)
def test_certificate_replays_balanced(row, entry) -> None:
    """The stored (float32) certified trajectory, tracked by its time-varying LQR on the shipped model, keeps
    balance and comes to rest (``SimConfig.rest_window_s``)."""
    ok, reason = replay_certificate(cache.bounds_dir_for(None) / entry["details"]["certificate"],
                                    _bm(row.model, row.foot))  # fmt: skip
    assert ok, reason


def test_one_certificate_replays_and_more_push_fails() -> None:
    """Fast form of the replay check on one shipped row; and the same tracker under a push 30 % larger than its
    trajectory was made for fails (the replay verdict can fail)."""
    import dataclasses

    from mjbalance.analysis.bounds.certificate import load_certificate, replay
    from mjbalance.analysis.bounds.rows import _replayable

    rows = [(r, e) for r, e in SHIPPED if r.model == "two_link" and r.foot == "pinned" and r.kind == "impulse"]
    if not rows:
        pytest.fail("the two_link pinned impulse rows are not shipped")
    row, entry = rows[0]
    path = cache.bounds_dir_for(None) / entry["details"]["certificate"]
    assert replay_certificate(path) == (True, "")
    nlp, traj = _replayable(load_certificate(path))
    bigger = dataclasses.replace(traj, size=1.3 * traj.size)
    ok, reason = replay(nlp, bigger, ROW_CERT)
    assert not ok and reason


@pytest.mark.slow
def test_no_verified_controller_exceeds_the_two_link_optimum() -> None:
    """The push table's and the LQR's max pushes, found again by bisection in the simulator, stay at or below the
    zero/LQR-start optimum of every shipped two_link pinned head row."""
    from mjbalance.analysis.maxpush import max_push

    rows = [(r, e) for r, e in SHIPPED if r.model == "two_link" and r.foot == "pinned" and r.site == "head"]
    assert rows
    for row, entry in rows:
        bm = _bm(row.model, row.foot)
        for controller in ("lqr", "table"):
            reached = max_push(bm, row.kind, row.site, row.direction, controller=controller).max
            assert reached <= entry["details"]["bound_zero_lqr"] * (1 + 1e-6), (row, controller, reached)


def test_cli_reads_the_shipped_row(capsys) -> None:
    args = ["limits", "--model", "two_link", "--foot", "pinned", "--kind", "impulse", "--site", "head", "--json"]
    assert cli_main(args) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("bound", "unit", "method", "certified", "reserve", "replayed", "start", "horizon_s", "solve_s"):
        assert key in out
    assert out["method"] == METHOD and out["replayed"] is True and out["horizon_s"] == 3.0
    assert out["reserve"] == {"torque_fraction": 0.05, "range_rad": 0.02}
    assert out["certified"] < out["bound"]


@pytest.mark.slow
def test_video_of_a_bound(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", "egl")
    from mjbalance.media.video import read_video, render_bound

    bm = _bm("two_link", "pinned")
    out = render_bound(bm, "impulse", "head", 1, tmp_path / "bound.mp4", _small_video())
    assert out["balanced"] and out["certified"] < out["bound"]
    assert len(read_video(tmp_path / "bound.mp4")) == out["video"]["frames"] > 10


def _small_video():
    from mjbalance.media.render import VideoConfig

    return VideoConfig(width_px=96, height_px=64, fps=5.0)
