"""``mjbalance report --quick``: a README with Table 1 beside the paper, whose every link points to a written file."""

from __future__ import annotations

import json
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


def test_missing_module_says_not_available(tmp_path, monkeypatch):
    """A section whose module is absent says so, with no numbers."""
    from mjbalance import report as rep

    def absent(cfg, ctx):
        raise rep.ModuleMissing("mjbalance.analysis.compare")

    sec = rep._run_section("compare", absent, rep.ReportConfig(out_dir=tmp_path, quick=True), {})
    assert sec.status == "not available"
    assert "mjbalance.analysis.compare" in sec.markdown and not re.search(r"\d", sec.markdown.replace("mjbalance", ""))


def test_compare_counts_the_draws_held_at_90_percent(report):
    """The comparison's rows carry the success rate at 90% of the known-push max, and it is what the online
    controller gives for those draws when run again on its own."""
    from mjbalance.analysis.compare import CompareConfig, online_recovered
    from mjbalance.control.table import cached_table
    from mjbalance.core.models import load_model
    from mjbalance.core.pushes import Push
    from mjbalance.report import QUICK_TARGET_DRAWS

    rows = json.loads((report / "compare.json").read_text())["rows"]
    assert "Held at 90%" in (report / "README.md").read_text()
    row = next(r for r in rows if r["model"] == "one_link" and r["kind"] == "impulse")
    assert row["target_draws"] == QUICK_TARGET_DRAWS
    assert row["target_size"] == pytest.approx(0.9 * row["oracle"], rel=1e-6)
    pushes = [Push("impulse", row["target_size"], row["direction"], "head")] * QUICK_TARGET_DRAWS
    again = online_recovered(load_model("one_link", "pinned"), pushes, cached_table("one_link"), CompareConfig())
    assert row["target_held"] == int(again.sum())
