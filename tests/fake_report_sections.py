"""Stand-in report sections for ``tests/test_report.py``, in a module of their own so that the report's spawned
workers can import them by name (the test's process passes its ``sys.path``, which holds ``tests/``, to them).

Each counts three units of progress and records its process; Table 1 leaves rows for the videos, which record what
they saw. With more than one worker, Table 1 and the comparison (the first two to start) each wait until the other
has started, so that they can only both finish if they ran at once.
"""

from __future__ import annotations

import functools
import os
import time

from mjbalance.report.config import TITLES, Progress, ReportConfig, Section

TOGETHER = ("table1", "compare")
"""The sections that wait for each other when run at once."""
WAIT_S = 60.0
"""How long one waits for the other before it gives up (and records that it ran alone)."""


def _mark(cfg: ReportConfig, key: str) -> None:
    (cfg.out_dir / f".started-{key}").write_text(str(os.getpid()))


def _started(cfg: ReportConfig, key: str) -> bool:
    return (cfg.out_dir / f".started-{key}").is_file()


def fake_section(key: str, cfg: ReportConfig, ctx: dict, progress: Progress) -> Section:
    """One section: progress 1/3, 2/3, 3/3, and what it saw in its data."""
    _mark(cfg, key)
    data: dict = {"key": key, "ctx": sorted(ctx), "pid": os.getpid()}
    if key in TOGETHER and cfg.n_workers > 1:
        other = TOGETHER[1 - TOGETHER.index(key)]
        deadline = time.monotonic() + WAIT_S
        while not _started(cfg, other) and time.monotonic() < deadline:
            time.sleep(0.01)
        data["saw_other_start"] = _started(cfg, other)
    for i in range(3):
        progress(i + 1, 3)
    if key == "table1":
        ctx["table1_rows"] = [{"model": "one_link"}]
        data["rows"] = ctx["table1_rows"]
    if key == "videos":
        data["rows_seen"] = ctx.get("table1_rows")
    return Section(key, TITLES[key], data=data, markdown=f"{key} body")


FAKE_SECTIONS = tuple((key, functools.partial(fake_section, key)) for key in TITLES)
"""The report's sections, each replaced by ``fake_section``."""
