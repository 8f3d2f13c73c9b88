"""``make_report``: run the chosen sections and write the report folder (README, report.json, one JSON file per
section)."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import time
from pathlib import Path

from mjbalance.io import atomic_write_json, atomic_write_text
from mjbalance.report.config import ReportConfig, Section, cpu_count
from mjbalance.report.markdown import readme
from mjbalance.report.runner import Bars, run_sections
from mjbalance.report.sections import SECTIONS


def versions() -> dict:
    """Versions of everything that shapes the numbers."""
    import mujoco
    import numpy
    import scipy

    import mjbalance

    out = {
        "mjbalance": getattr(mjbalance, "__version__", "unknown"),
        "mujoco": mujoco.__version__,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
    }
    from importlib import metadata

    try:
        out["dm_control"] = metadata.version("dm-control")
    except metadata.PackageNotFoundError:
        out["dm_control"] = None
    return out


def make_report(cfg: ReportConfig = ReportConfig(), progress: bool = True) -> dict:
    """Run every section (``runner.run_sections``) and write ``README.md``, ``report.json`` and one JSON file per
    section; ``progress``: a bar per section on stderr."""
    start = time.perf_counter()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chosen = {k: fn for k, fn in SECTIONS if cfg.sections is None or k in cfg.sections}
    bars = Bars(list(chosen), progress)
    try:
        done = run_sections(chosen, cfg, bars)
    finally:
        bars.close()
    sections: list[Section] = []
    for key in chosen:
        sec = done[key]
        if sec.data is not None:
            path = atomic_write_json(out / f"{key}.json", sec.data)
            sec.files.append(path)
        sections.append(sec)
    wall = time.perf_counter() - start
    meta = {
        "command": cfg.command,
        "quick": cfg.quick,
        "full": cfg.full,
        "cpus": cpu_count(),
        "models": list(cfg.models),
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
        "versions": versions(),
        "wall_s": round(wall, 1),
        "sections": {s.key: {"status": s.status, "wall_s": round(s.wall_s, 1)} for s in sections},
    }
    text = readme(cfg, sections, meta)
    atomic_write_json(out / "report.json", meta)
    atomic_write_text(out / "README.md", text)
    return {**meta, "out": str(out), "readme": str(out / "README.md")}
