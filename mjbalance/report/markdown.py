"""Markdown of the report: number cells, tables, relative links and the README around the sections."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mjbalance.report.config import ReportConfig, Section


def fmt(x: Any, digits: int = 4) -> str:
    """A table cell: ``-`` for None or NaN, floats to ``digits`` significant digits."""
    if x is None:
        return "-"
    if isinstance(x, float):
        if math.isnan(x):
            return "-"
        return f"{x:.{digits}g}"
    return str(x)


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table, each cell by ``fmt``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def rel(path: Path, base: Path) -> str:
    """``path`` relative to ``base``, with forward slashes (a link in a README in ``base``)."""
    return Path(os.path.relpath(Path(path).resolve(), Path(base).resolve())).as_posix()


def readme(cfg: ReportConfig, sections: list[Section], meta: dict) -> str:
    """The report's README: what made it, versions, a table of contents, each section and its data files."""
    v = meta["versions"]
    lines = [
        "# mjbalance validation report",
        "",
        "Xing & Liu (2011), *Multiple Balance Strategies for Humanoid Standing Control*, checked in MuJoCo.",
        "",
        f"Made by `{meta['command']}` on {meta['created_utc']} UTC in {meta['wall_s']:.0f} s"
        + (" (**quick**: fewer models, directions, sizes and draws, short horizons)" if cfg.quick else "")
        + ".",
        "",
        f"mjbalance {v['mjbalance']}, MuJoCo {v['mujoco']}, dm_control {v.get('dm_control')}, numpy {v['numpy']}, "
        f"scipy {v['scipy']}, Python {v['python']}, {v['platform']}, {v['cpus']} CPUs.",
        "",
        "| section | status | wall time (s) |",
        "|---|---|---|",
    ]
    lines += [f"| [{s.title}](#{anchor(s.title)}) | {s.status} | {s.wall_s:.1f} |" for s in sections]
    lines.append("")
    for s in sections:
        lines += [f"## {s.title}", "", s.markdown.strip(), ""]
        data_files = [f for f in s.files if f.suffix == ".json" and f.parent == Path(cfg.out_dir)]
        if data_files:
            lines += ["Data: " + ", ".join(f"[{f.name}]({rel(f, cfg.out_dir)})" for f in data_files), ""]
    lines += ["---", f"Everything above was computed by `{meta['command']}`; nothing is typed in but the paper's "
              "numbers."]  # fmt: skip
    return "\n".join(lines) + "\n"


def anchor(title: str) -> str:
    """The link anchor a markdown viewer gives a heading."""
    keep = "".join(ch for ch in title.lower() if ch.isalnum() or ch in " -_")
    return keep.replace(" ", "-")
