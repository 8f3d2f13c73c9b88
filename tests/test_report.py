"""``mjbalance report --quick``: a README with Table 1 beside the paper, whose every link points to a written file."""

from __future__ import annotations

import json
import os
import re

import pytest

from mjbalance.cli import main

pytestmark = pytest.mark.render  # the report renders videos

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert main(["report", "--quick", "--out", str(out), "--no-progress"]) == 0
    return out


def test_readme_holds_table1(report):
    text = (report / "README.md").read_text()
    assert "## Table 1" in text
    header = next(line for line in text.splitlines() if line.startswith("| model | push | dir | paper |"))
    assert "LQR pinned" in header and "optimized pinned" in header
    rows = [line for line in text.splitlines() if line.startswith("| one_link | impulse")]
    assert rows, "no one_link impulse row in Table 1"
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[3] == "10"  # the paper's Table 1: 10 N.s for one_link
    # our figures are simulated numbers, and the JSON next to the README holds the same rows
    t1 = json.loads((report / "table1.json").read_text())
    lqr = next(r for r in t1 if (r["model"], r["foot"], r["controller"], r["kind"]) == ("one_link", "pinned", "lqr",
                                                                                          "impulse"))  # fmt: skip
    assert cells[4] == f"{lqr['max']:.4g}"


def test_links_point_to_existing_files(report):
    text = (report / "README.md").read_text()
    links = [m for m in LINK.findall(text) if not m.startswith(("#", "http://", "https://"))]
    assert any(link.endswith(".png") for link in links)
    assert any(link.endswith(".mp4") for link in links)
    missing = [link for link in links if not (report / link).is_file()]
    assert not missing, f"README links to missing files: {missing}"


def test_versions_and_command_recorded(report):
    import mujoco

    text = (report / "README.md").read_text()
    assert f"MuJoCo {mujoco.__version__}" in text
    assert "mjbalance 0.1" in text
    assert f"`mjbalance report --out {report} --quick`" in text
    meta = json.loads((report / "report.json").read_text())
    assert meta["quick"] is True
    assert set(meta["sections"]) == {"table1", "contact", "compare", "figures", "videos"}


def test_compare_is_the_rate_measurement(report):
    """The default comparison is ``rates.report_rates``: every one_link row with its draws, and a row's count of
    recovered draws is what the draws give when run again one by one."""
    from mjbalance.analysis.rates import RateRow, run_draw
    from mjbalance.report.config import QUICK_RATE_DRAWS, RATE_NOISE_DEG

    doc = json.loads((report / "compare.json").read_text())
    rows = doc["rows"]
    assert {(r["kind"], r["direction"]) for r in rows} == {(k, d) for k in ("impulse", "constant") for d in (1, -1)}
    assert all(r["draws"] == QUICK_RATE_DRAWS and r["noise_deg"] == RATE_NOISE_DEG for r in rows)
    row = next(r for r in rows if r["kind"] == "impulse" and r["direction"] == 1)
    again = [run_draw(RateRow("one_link", "impulse", 1), row["size"], seed, RATE_NOISE_DEG) for seed in row["seeds"]]
    assert row["recovered"] == sum(d["recovered"] for d in again)
    lines = (report / "README.md").read_text().splitlines()
    assert any(x.startswith("| one_link | impulse (N.s) | +1 |") and f"| {row['recovered']} / {row['draws']} |" in x
               for x in lines)  # fmt: skip


class _RecordingBars:
    log: list = []

    def __init__(self, keys, enabled):
        self.keys = keys

    def start(self, key):
        self.log.append(("start", key))

    def update(self, key, done, total):
        self.log.append(("update", key, done, total))

    def finish(self, key, sec):
        self.log.append(("finish", key, sec.status))

    def close(self):
        pass


@pytest.mark.parametrize("workers", [1, 2])
def test_sections_run_at_once_with_progress(tmp_path, monkeypatch, workers):
    """With 2 workers the sections run in spawned processes, Table 1 and the comparison at once, each one's progress
    reaches its bar in order, and the videos start after Table 1 with its rows; with 1 they run here, one after
    another, to the same README. (The stand-in sections are importable by name: ``tests/fake_report_sections.py``.)"""
    from fake_report_sections import FAKE_SECTIONS, TOGETHER

    from mjbalance import report as rep
    from mjbalance.report import build
    from mjbalance.report.config import TITLES

    monkeypatch.setattr(build, "SECTIONS", FAKE_SECTIONS)
    monkeypatch.setattr(build, "Bars", _RecordingBars)
    _RecordingBars.log = []
    meta = rep.make_report(rep.ReportConfig(out_dir=tmp_path, workers=workers))
    log = _RecordingBars.log
    for key in TITLES:
        mine = [e for e in log if e[1] == key]
        assert mine[0] == ("start", key) and mine[-1] == ("finish", key, "ok")
        assert [e[2:] for e in mine if e[0] == "update"] == [(1, 3), (2, 3), (3, 3)]
        assert meta["sections"][key]["status"] == "ok"
    assert log.index(("finish", "table1", "ok")) < log.index(("start", "videos"))
    docs = {k: json.loads((tmp_path / f"{k}.json").read_text()) for k in TITLES}
    assert docs["videos"]["rows_seen"] == [{"model": "one_link"}]
    pids = {d["pid"] for d in docs.values()}
    if workers == 1:
        assert pids == {os.getpid()}
        one_after_another = [event for key in TITLES for event in (("start", key), ("finish", key, "ok"))]
        assert [e for e in log if e[0] != "update"] == one_after_another
    else:
        assert os.getpid() not in pids and len(pids) > 1
        assert all(docs[k]["saw_other_start"] for k in TOGETHER)  # each waited for the other: they ran at once
        both_started = max(log.index(("start", k)) for k in TOGETHER)
        assert both_started < min(log.index(("finish", k, "ok")) for k in TOGETHER)
    text = (tmp_path / "README.md").read_text()
    assert [line for line in text.splitlines() if line.startswith("## ")] == [f"## {t}" for t in TITLES.values()]


def test_a_failing_section_says_so(tmp_path):
    from mjbalance import report as rep
    from mjbalance.report.runner import run_section

    def boom(cfg, ctx, progress):
        raise RuntimeError("no numbers here")

    sec = run_section("compare", boom, rep.ReportConfig(out_dir=tmp_path, quick=True), {})
    assert sec.status == "error" and "RuntimeError: no numbers here" in sec.markdown


def test_config_refuses_unknown_names(tmp_path):
    from mjbalance import report as rep
    from mjbalance.errors import MjBalanceError

    with pytest.raises(MjBalanceError, match="unknown report section"):
        rep.ReportConfig(sections=("tabel1",))
    with pytest.raises(MjBalanceError, match="valid: local, ray"):
        rep.ReportConfig(backend="dask")


@pytest.mark.slow
def test_full_compare_counts_the_draws_held_at_90_percent(tmp_path):
    """``--full``: the comparison's rows carry the success rate at 90% of the known-push max, and it is what the
    online controller gives for those draws when run again on its own."""
    from mjbalance.analysis.compare import CompareConfig, online_recovered
    from mjbalance.control.table import cached_table
    from mjbalance.core.models import load_model
    from mjbalance.core.pushes import Push
    from mjbalance.report.config import QUICK_TARGET_DRAWS

    out = tmp_path / "full"
    assert main(["report", "--quick", "--full", "--sections", "compare", "--out", str(out), "--no-progress"]) == 0
    rows = json.loads((out / "compare.json").read_text())["rows"]
    assert "Held at 90%" in (out / "README.md").read_text()
    row = next(r for r in rows if r["model"] == "one_link" and r["kind"] == "impulse")
    assert row["target_draws"] == QUICK_TARGET_DRAWS
    assert row["target_size"] == pytest.approx(0.9 * row["oracle"], rel=1e-6)
    pushes = [Push("impulse", row["target_size"], row["direction"], "head")] * QUICK_TARGET_DRAWS
    again = online_recovered(load_model("one_link", "pinned"), pushes, cached_table("one_link"), CompareConfig())
    assert row["target_held"] == int(again.sum())


def test_bar_clock_starts_with_the_first_unit_count():
    """A section's time left is the rate of its units since it first counted them: the set-up before that (e.g.
    loading sizes) is not spread over the units."""
    import time

    from mjbalance.report.config import Section
    from mjbalance.report.runner import Bars

    bars = Bars(["table1"], enabled=True)
    bars.start("table1")
    time.sleep(1.0)  # set-up, no units yet
    bars.update("table1", 0, 4)
    bars.update("table1", 1, 4)
    d = bars.bars["table1"].format_dict
    assert (d["n"], d["total"]) == (1, 4) and d["elapsed"] < 1.0
    bars.finish("table1", Section("table1", "t"))
    assert bars.bars["table1"].n == 4
    bars.close()
