"""The paper's figures: every push size is one curve in every panel (falls included, not dropped), files written."""

from __future__ import annotations

import json

import pytest

from mjbalance.cli import main
from mjbalance.errors import MjBalanceError
from mjbalance.media import figures


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("figs")
    results = figures.make_figures(out, ["fig3", "fig8", "fig12"], quick=True)
    return out, {r.name: r for r in results}


def test_files_written(written):
    out, results = written
    for name in ("fig3", "fig8", "fig12"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((out / "figures.json").read_text())
    assert [f["name"] for f in doc["figures"]] == ["fig3", "fig8", "fig12"]


def test_one_curve_per_push_size(written):
    _, results = written
    fig3 = results["fig3"]
    # one_link: ankle angle and ankle torque panels, 4 impulse sizes each
    assert fig3.curves_per_axes == [4, 4]
    # four_link: one angle panel per joint, 6 constant pushes each (the large ones fall and are still drawn)
    assert results["fig12"].curves_per_axes == [6] * 4
    # Fig. 8: one path per push and controller (LQR dashed, optimized solid)
    assert results["fig8"].curves_per_axes == [2 * 4]
    for r in results.values():
        for cases in r.cases.values():
            assert [c["size"] for c in cases] == list(r.spec.sizes)


def test_falls_are_drawn_not_dropped(tmp_path):
    """45 N at the head of one_link exceeds tau_max / h = 50 / 1.314 = 38.05 N: no controller holds it (physics.md),
    so its curve must end in a fall marker, beside the 10 N curve that stands."""
    spec = figures.FigureSpec("falls", "test", "one_link", "constant", (10.0, 45.0), "angles_torques")
    r = figures.make_figure(spec, tmp_path, quick=True)
    assert r.curves_per_axes == [2, 2]
    small, big = r.cases["table"]
    assert small["balanced"]
    assert not big["balanced"] and big["fail_reason"]
    fig_labels = [t for t in _legend_texts(r)]
    assert any("45 N: fell at" in t for t in fig_labels)


def _legend_texts(result):
    spec, bm = result.spec, figures.load_model(result.spec.model, foot="pinned")
    curves = {"table": figures.simulate_curves(bm, "table", spec.kind, spec.sizes, horizon_s=figures.QUICK_HORIZON_S)}
    fig = figures.draw_figure(spec, curves, bm, quick=True)
    assert sum(1 for ln in fig.axes[0].get_lines() if ln.get_gid() == "fall") == 1
    return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


def test_every_spec_matches_the_paper_caption():
    assert figures.FIGURES["fig3"].sizes == (2.5, 5.0, 8.0, 10.0)
    assert figures.FIGURES["fig4"].sizes == (10.0, 20.0, 30.0, 35.0, 38.0)
    assert figures.FIGURES["fig6"].sizes == (2.5, 5.0, 8.0, 10.0, 11.0)
    assert figures.FIGURES["fig7"].sizes == (10.0, 20.0, 30.0, 35.0, 40.0)
    assert figures.FIGURES["fig8"].sizes == (10.0, 20.0, 30.0, 35.0)
    assert figures.FIGURES["fig10"].sizes == (10.0, 20.0, 30.0, 40.0, 45.0)
    assert figures.FIGURES["fig12"].sizes == (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)


def test_unknown_figure(tmp_path, capsys):
    with pytest.raises(MjBalanceError, match="valid: fig3"):
        figures.make_figures(tmp_path, ["fig99"])
    assert main(["figures", "--out", str(tmp_path), "--only", "fig99"]) == 2
    assert "unknown figure" in capsys.readouterr().err
