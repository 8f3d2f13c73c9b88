"""``mjbalance bench --report``: wall time of the README's commands (a benchmark, not a test).

Times ``table1()`` (``mjbalance table1 --json``), ``make_report(quick=True)`` (``mjbalance report --quick``) and
``make_report()`` (``mjbalance report``), one after another in this process, into a temporary folder. Wall times
mean something only on an otherwise idle machine, so the document also holds the load average before and after
and the CPU time used (this process and its workers): on a shared machine, CPU time over wall time says how much of
the machine the run got.
"""

from __future__ import annotations

import os
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from mjbalance.report import ReportConfig, make_report
from mjbalance.report.config import cpu_count


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of ``fn()``."""
    wall, cpu = time.perf_counter(), _cpu_s()
    fn()
    return time.perf_counter() - wall, _cpu_s() - cpu


def bench_report(
    full: bool = True,
    quick: bool = True,
    table1: bool = True,
    table1_full: bool = False,
    out_dir: Path | None = None,
) -> dict:
    """Wall and CPU seconds of Table 1, the quick report and the full report (those asked for), with the load
    average (1 min) before and after each: ``table1_s``, ``report_quick_s``, ``report_s``, ``cores``.

    ``table1_s`` is ``mjbalance table1`` as shipped (stored answers replayed, ``analysis.table1_store``);
    ``table1_full`` also times every row searched again (``table1_full_s``, ``mjbalance table1 --full``)."""
    from mjbalance.analysis.table1 import table1 as make_table1

    doc: dict = {"cores": cpu_count()}
    with tempfile.TemporaryDirectory(prefix="mjbalance-bench-") as tmp:
        base = Path(out_dir or tmp)
        runs: list[tuple[str, Callable[[], object]]] = []
        if table1:
            runs.append(("table1", make_table1))
        if table1_full:
            runs.append(("table1_full", lambda: make_table1(search="full")))
        if quick:
            runs.append(("report_quick", lambda: make_report(ReportConfig(out_dir=base / "quick", quick=True),
                                                             progress=False)))  # fmt: skip
        if full:
            runs.append(("report", lambda: make_report(ReportConfig(out_dir=base / "full"), progress=False)))
        for name, fn in runs:
            load = os.getloadavg()[0]
            wall, cpu = _timed(fn)
            doc[f"{name}_s"] = round(wall, 1)
            doc[f"{name}_cpu_s"] = round(cpu, 1)
            doc[f"{name}_load"] = [round(load, 2), round(os.getloadavg()[0], 2)]
    return doc
