"""The report's settings (``ReportConfig``), its sections' record (``Section``) and their titles."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError

RATE_DRAWS = 4
"""Encoder-noise draws per row of the default comparison (``analysis.rates``): a recovery rate out of 4 at the push
sizes it tests, in minutes on 2 cores, where a max search with the online controller takes most of an hour."""
QUICK_RATE_DRAWS = 2
RATE_NOISE_DEG = 0.1
"""Encoder noise of the default comparison, degrees (the online controller's default)."""
TARGET_DRAWS = 8
"""``--full``: draws of the push at 90% of the known-push max per comparison row (``CompareConfig.target_draws``).
16 draws of every row took 1339 s summed over the rows (two or three processes sharing 2 cores), 69% of it
three_link's and four_link's constant rows; 8 draws take about half."""
QUICK_TARGET_DRAWS = 2
BACKENDS = ("local", "ray")
"""Where the comparison's rows run: local processes, or Ray tasks."""
QUICK_MODELS: tuple[str, ...] = ("one_link",)
"""Models of ``--quick``: one_link, whose physical bounds are exact closed forms; the other models' bounds come from
trajectory optimization (about a minute each unless cached; Table 1 only reads the cache)."""

Progress = Callable[[int, int], None]
"""``progress(units done, units in all)`` of one section."""


def cpu_count() -> int:
    """CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


TITLES = {
    "table1": "Table 1: maximum pushes, paper vs mjbalance",
    "contact": "Contact validity: does +-50 N.m keep the foot flat?",
    "compare": "LQR vs optimized (push known) vs online (push estimated)",
    "figures": "The paper's figures, redrawn",
    "videos": "Videos of recoveries and falls",
}
"""Each section's heading in the README, by key, in the README's order."""


@dataclass(frozen=True)
class ReportConfig:
    """What the report runs.

    Attributes:
        out_dir: the report folder (README.md, images, videos, JSON).
        quick: fewer models, directions, sizes and draws, shorter horizons and smaller videos.
        full: the comparison as max pushes of LQR, oracle and online (``analysis.compare``, most of an hour on
            2 cores) instead of the online recovery rates (``analysis.rates``).
        showcase_dir: where the videos go (default ``<out_dir>/videos``); the repository's ``videos/`` is made
            with ``--showcase-dir videos``.
        nthread: MuJoCo threads per batch (0: one per CPU).
        workers: processes for sections run at once and for the comparison's rows (0: one per CPU; 1: one
            section after another in this process).
        backend: where the comparison's rows run (``BACKENDS``).
        command: the command line recorded in the README.
        sections: the sections to run (default all, in ``SECTIONS`` order).
    """

    out_dir: Path = Path("report")
    quick: bool = False
    full: bool = False
    showcase_dir: Path | None = None
    nthread: int = 0
    workers: int = 0
    backend: str = "local"
    command: str = "mjbalance report"
    sections: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.nthread < 0 or self.workers < 0:
            raise MjBalanceError(f"threads and workers must be >= 0 (0: one per CPU), got {self.nthread}, "
                                 f"{self.workers}")  # fmt: skip
        if self.backend not in BACKENDS:
            raise MjBalanceError(f"unknown backend {self.backend!r}; valid: {', '.join(BACKENDS)}")
        unknown = sorted(set(self.sections or ()) - set(TITLES))
        if unknown:
            raise MjBalanceError(f"unknown report section(s) {', '.join(unknown)}; valid: {', '.join(TITLES)}")

    @property
    def models(self) -> tuple[str, ...]:
        return QUICK_MODELS if self.quick else C.MODEL_NAMES

    @property
    def feet(self) -> tuple[str, ...]:
        return ("pinned", "contact")

    @property
    def directions(self) -> tuple[int, ...]:
        return (1,) if self.quick else (1, -1)

    @property
    def target_draws(self) -> int:
        """``full``: encoder-noise draws of the push at 90% of the known-push max per comparison row."""
        return QUICK_TARGET_DRAWS if self.quick else TARGET_DRAWS

    @property
    def rate_draws(self) -> int:
        """Encoder-noise draws per row of the default comparison."""
        return QUICK_RATE_DRAWS if self.quick else RATE_DRAWS

    @property
    def n_workers(self) -> int:
        return self.workers or cpu_count()

    @property
    def videos_dir(self) -> Path:
        return self.showcase_dir if self.showcase_dir is not None else self.out_dir / "videos"


@dataclass
class Section:
    """One part of the report.

    Attributes:
        key: short name (JSON file stem).
        title: heading in the README.
        status: ``ok`` or ``error`` (it raised; the message is shown).
        markdown: the section's body.
        data: its JSON-ready result (written to ``<key>.json``).
        files: files it wrote (the README may link to them).
        wall_s: how long it took.
    """

    key: str
    title: str
    status: str = "ok"
    markdown: str = ""
    data: Any = None
    files: list[Path] = field(default_factory=list)
    wall_s: float = 0.0


SectionFn = Callable[[ReportConfig, dict, Progress], Section]
"""A section: ``(settings, what earlier sections left, progress) -> Section``. One that runs in a worker process is
sent there by name, so it must be importable: a module-level function, or a ``functools.partial`` of one."""
