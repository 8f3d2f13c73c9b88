"""The one recipe (``mjbalance tables build``): the same inputs give the same files but for timing fields, a rerun
resumes instead of redoing, and a folder of another recipe is refused."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from mjbalance.cli import main as cli_main
from mjbalance.errors import MjBalanceError
from mjbalance.recipe.build import STATE_FILE, build, output_digests
from mjbalance.recipe.config import SHIPPED_RECIPE, ChainGroup, RecipeConfig

TINY = RecipeConfig(
    models=("one_link",),
    kinds=("impulse",),
    directions=(1,),
    chains=(ChainGroup(("pinned",), ("head",), 0.2),),
    optimize=(("maxiter", 2),),
    trajectory_fractions=(("impulse", (0.6,)),),
    late_directions=(),
    stages=("paper", "bounds", "trajectory", "late", "contact", "table1"),
    workers=1,
)
"""A recipe of seconds: one one_link chain to 20 %, two SLSQP iterations per entry, one trajectory entry at 0.6 of
the exact bound, its contact verdicts and its Table 1 rows (one_link has no bound rows or late entries: those
stages have nothing to do)."""


@pytest.mark.slow
def test_tiny_recipe_is_deterministic_and_resumes(tmp_path) -> None:
    a = build(TINY, tmp_path / "a", progress=False)
    b = build(replace(TINY, workers=2), tmp_path / "b", progress=False)
    assert a["output_digests"] == b["output_digests"]
    assert {"tables/one_link.json", "tables/one_link-trajectories.json", "contact_validity.json",
            "table1.json"} <= set(a["output_digests"])  # fmt: skip
    assert a["stages"]["trajectory"]["summary"]["one_link:impulse:+1"]["balanced"]
    assert all(s["done"] and s["wall_s"] >= 0 for s in a["stages"].values())
    table = json.loads((tmp_path / "a" / "tables" / "one_link.json").read_text())
    assert table["entries"] and "timing" in table
    # the two tables differ in their timing only, and their checksums agree
    other = json.loads((tmp_path / "b" / "tables" / "one_link.json").read_text())
    assert table["checksum"] == other["checksum"]
    # a rerun finds every stage done and writes nothing
    before = {p: (tmp_path / "a" / p).stat().st_mtime_ns for p in a["output_digests"]}
    again = build(TINY, tmp_path / "a", progress=False)
    assert again["stages"] == a["stages"]
    assert {p: (tmp_path / "a" / p).stat().st_mtime_ns for p in a["output_digests"]} == before
    assert output_digests(tmp_path / "a") == a["output_digests"]


def test_refuses_another_recipe_and_foreign_folders(tmp_path) -> None:
    out = tmp_path / "built"
    out.mkdir()
    (out / STATE_FILE).write_text(json.dumps({"recipe_digest": "other", "mujoco_version": "0"}))
    with pytest.raises(MjBalanceError, match="other recipe settings"):
        build(TINY, out, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x.json").write_text("{}")
    with pytest.raises(MjBalanceError, match="not a recipe folder"):
        build(TINY, foreign, progress=False)


def test_recipe_settings_are_checked() -> None:
    with pytest.raises(MjBalanceError, match="unknown stage"):
        replace(SHIPPED_RECIPE, stages=("paper", "bake"))
    with pytest.raises(MjBalanceError, match="optimizer"):
        replace(SHIPPED_RECIPE, optimize=(("optimizer", "guess"),))
    with pytest.raises(MjBalanceError, match="videos stage"):
        replace(SHIPPED_RECIPE, models=("one_link",))
    with pytest.raises(MjBalanceError, match="resolution"):
        ChainGroup(("pinned",), ("head",), 1.5)
    # workers and backend do not change what is built
    assert replace(SHIPPED_RECIPE, workers=7).digest() == SHIPPED_RECIPE.digest()
    assert replace(SHIPPED_RECIPE, models=("two_link",), stages=("paper",)).digest() != SHIPPED_RECIPE.digest()


def test_cli_bad_input_is_one_line(tmp_path, capsys) -> None:
    for argv in (["tables", "build", "--out", str(tmp_path / "no" / "x")],
                 ["tables", "build", "--out", str(tmp_path / "x"), "--models", "five_link"],
                 ["tables", "build", "--out", str(tmp_path / "x"), "--stages", "bake"],
                 ["tables"]):  # fmt: skip
        assert cli_main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error" in err[0], err
