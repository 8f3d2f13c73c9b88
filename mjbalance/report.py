"""``mjbalance report``: the whole validation in one folder, ``report/README.md`` with its images, videos and JSON.

The report is a set of sections, each calling the public function of the module that computes it:

=====================  =====================================================================  ====================
section                what                                                                   computed by
=====================  =====================================================================  ====================
Table 1                largest pushes at the head: paper / LQR / optimized, pinned and        ``table1.table1``
                       contact foot, right and left, with the physical bound where known      (``maxpush``, ``limits``)
Contact validity       does +-50 N.m keep the real foot flat, per model                       ``validate.validate``
LQR, oracle, online    the online EKF's recovery rates at 90% of the known-push max           ``rates``
                       (``--full``: max push of LQR, the table with the push known, online)   (``compare``)
Figures                the paper's Fig. 3, 4, 6, 7, 8, 10, 12 redrawn                         ``figures``
Videos                 per model, a recovery near its max impulse and the fall just above     ``render``
=====================  =====================================================================  ====================

``quick=True`` (for the test suite) runs fewer models, directions and sizes, short horizons and small videos; the
README says which. Every file the README links to is written before the README itself, and the README links only
to files that exist.

Independent sections run at once in ``workers`` processes (the videos wait for Table 1, whose max impulses they
show), and each section's simulations use every CPU (``nthread=0``). Each section has its own progress bar on
stderr, counting its work units (Table 1 rows, models, figures, comparison rows); its time left is the rate of the
units done so far, not a guess.
"""

from __future__ import annotations

import datetime as _dt
import functools
import math
import multiprocessing
import os
import platform
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_json, atomic_write_text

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
        unknown = sorted(set(self.sections or ()) - set(_TITLES))
        if unknown:
            raise MjBalanceError(f"unknown report section(s) {', '.join(unknown)}; valid: {', '.join(_TITLES)}")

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


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if math.isnan(x):
            return "-"
        return f"{x:.{digits}g}"
    return str(x)


def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _rel(path: Path, base: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), Path(base).resolve())).as_posix()


# --- sections ------------------------------------------------------------------------------------------------------
def section_table1(cfg: ReportConfig, ctx: dict, progress: Progress) -> Section:
    """Table 1 side by side with the paper (``mjbalance.analysis.table1``); progress in rows."""
    from mjbalance.analysis.table1 import table1

    rows = table1(models=cfg.models, feet=cfg.feet, directions=cfg.directions, nthread=cfg.nthread,
                  progress=progress)  # fmt: skip
    ctx["table1_rows"] = rows
    by: dict[tuple, dict] = {}
    for r in rows:
        by.setdefault((r["model"], r["kind"], r["direction"]), {})[(r["foot"], r["controller"])] = r
    header = ["model", "push", "dir", "paper", "LQR pinned", "optimized pinned"]
    if "contact" in cfg.feet:
        header += ["LQR contact", "optimized contact"]
    has_bound = any("bound" in r for r in rows)
    if has_bound:
        header += ["bound pinned", "optimized / bound"]
        if "contact" in cfg.feet:
            header += ["bound contact"]
    table = []
    for (model, kind, d), cell in by.items():
        any_row = next(iter(cell.values()))
        unit = any_row["unit"]
        opt_p = cell.get(("pinned", "optimized"), {})
        lqr_p = cell.get(("pinned", "lqr"), {})
        paper = opt_p.get("paper")
        if lqr_p.get("paper") is not None:
            paper = f"{_fmt(lqr_p['paper'])} / {_fmt(paper)}"
        line = [model, f"{kind} ({unit})", f"{d:+d}", paper, lqr_p.get("max"), opt_p.get("max")]
        if "contact" in cfg.feet:
            line += [cell.get(("contact", "lqr"), {}).get("max"), cell.get(("contact", "optimized"), {}).get("max")]
        if has_bound:
            line += [opt_p.get("bound"), opt_p.get("fraction_of_bound")]
            if "contact" in cfg.feet:
                line += [cell.get(("contact", "optimized"), cell.get(("contact", "lqr"), {})).get("bound")]
        table.append(line)
    errors = sorted({f"{r['model']} {r['foot']} {r['controller']}: {r['error']}" for r in rows if r.get("error")})
    md = [
        "The largest push recovered at the head, found by simulation (`mjbalance.analysis.maxpush`: no failure within 6"
        " s "
        "and at rest over its last 0.5 s, for every size on a 1% grid up to the max, refined to 1%), "
        "beside the paper's Table 1 (optimized controller, pushes to the right; for two_link constant pushes also "
        "section 2.2's LQR / optimized range). `-` means not computed (see the notes below).",
        "",
        _md_table(header, table),
    ]
    if has_bound:
        md += [
            "",
            "bound: the largest push any controller could recover with the same torque and joint limits "
            "(`mjbalance.analysis.bounds`: exact for one_link, the bound NLP's optimum above; on the contact"
            " foot with the "
            "CoP kept on the sole and the friction cone).",
        ]
    if errors:
        md += ["", "Not computed:", ""] + [f"- {e}" for e in errors]
    return Section("table1", "Table 1: maximum pushes, paper vs mjbalance", data=rows, markdown="\n".join(md))


def section_contact(cfg: ReportConfig, ctx: dict, progress: Progress) -> Section:
    """The +-50 N.m verdict per model on the real foot (``mjbalance.contact.validate``); progress in models."""
    from mjbalance.contact.validate import ValidateConfig, validate

    config = ValidateConfig(nthread=cfg.nthread)
    result: dict = {}
    progress(0, len(cfg.models))
    for i, model in enumerate(cfg.models):  # one model at a time, merged: the same document as all at once
        one = validate(models=[model], config=config)
        if not result:
            result = one
        else:
            result["rows"] += one["rows"]
            result["summary"].update(one["summary"])
            result["table_checksums"].update(one["table_checksums"])
            result["wall_s"] = round(result["wall_s"] + one["wall_s"], 2)
        progress(i + 1, len(cfg.models))
    md = [
        'The paper pins the ankle and bounds its torque by +-50 N.m "to prevent the foot from tilting". Here the '
        "pinned-foot controllers run on a real 0.24 m foot in contact with the floor (`mjbalance validate`).",
        "",
    ]
    header = ["model", "controller", "pushes", "foot stays flat", "max ankle torque (N.m)", "min CoP margin (mm)",
              "max pitch (rad)", "max slip (mm)", "worst push"]  # fmt: skip
    table = []
    for model, s in result["summary"].items():
        for ctrl, c in s.get("controllers", {}).items():
            margin, slip = c.get("min_cop_margin_m"), c.get("max_slip_m")
            flat = c.get("foot_flat")
            table.append([model, ctrl, c.get("pinned_balanced_rows", c.get("rows")),
                          "-" if flat is None else "yes" if flat else "no", c.get("max_ankle_torque"),
                          None if margin is None else 1000 * margin, c.get("max_pitch_rad"),
                          None if slip is None else 1000 * slip, c.get("worst_push")])  # fmt: skip
    md.append(_md_table(header, table))
    md += ["", "Verdict per model:", ""]
    for model, s in result["summary"].items():
        src = s.get("pushes", "")
        md.append(f"- **{model}** ({src}): {s.get('answer', '-')}")
    return Section(
        "contact", "Contact validity: does +-50 N.m keep the foot flat?", data=result, markdown="\n".join(md)
    )


def section_compare(cfg: ReportConfig, ctx: dict, progress: Progress) -> Section:
    """The online controller against the push known: recovery rates (``online_rates``), or with ``cfg.full`` the
    max pushes of LQR, the oracle and the online controller (``full_comparison``)."""
    return full_comparison(cfg, progress) if cfg.full else online_rates(cfg, progress)


def online_rates(cfg: ReportConfig, progress: Progress) -> Section:
    """The default comparison: per row, how many of ``cfg.rate_draws`` encoder-noise draws the online controller
    recovers (``mjbalance.analysis.rates.report_rates``), rows in parallel over ``cfg.n_workers``."""
    from mjbalance.analysis import rates

    result = rates.report_rates(cfg.models, draws=cfg.rate_draws, noise_deg=RATE_NOISE_DEG, workers=cfg.n_workers,
                                backend=cfg.backend, progress=progress)  # fmt: skip
    return _rates_section(result, cfg)


def _rates_section(result: dict, cfg: ReportConfig) -> Section:
    """The rate measurement as the comparison section's table."""
    s = result["settings"]
    header = ["model", "push", "dir", "size", "size from", "recovered", "rate", "95% interval"]
    table = []
    for r in result["rows"]:
        ci = "-" if r["ci_low"] is None else f"{r['ci_low']:.2f} - {r['ci_high']:.2f}"
        held = f"{r['recovered']} / {r['draws']}"
        table.append([r["model"], f"{r['kind']} ({r['unit']})", f"{r['direction']:+d}", r["size"],
                      r.get("limit") or r["size_chosen"], held, r["rate"], ci])  # fmt: skip
    seeds = f"{s['seed_base']}-{s['seed_base'] + s['draws'] - 1}"
    md = [
        f"How often the online controller, which estimates the push with the EKF from encoders with "
        f"{_fmt(s['noise_degs'][0])} degree noise, recovers each push at its judged size "
        "(`mjbalance.analysis.judged_sizes`: 90% of the known-push max, or less where an ideal detector could not see "
        f"the push in time), out of {s['draws']} encoder-noise draws ({s['seed_set']} seeds {seeds}); "
        "recovered means no failure within 6 s and at rest over its last 0.5 s (`mjbalance.analysis.rates`). "
        f"{s['draws']} draws give a rate, not a tight one: the interval is the 95% Wilson score interval. The max "
        "pushes of LQR, the known-push table and the online controller: `mjbalance report --full`.",
        "",
        _md_table(header, table),
    ]
    return Section("compare", RATES_TITLE, data=result, markdown="\n".join(md))


RATES_TITLE = "Online (push estimated): recovery rates at the judged sizes"
"""The comparison's heading without ``--full``."""


def full_comparison(cfg: ReportConfig, progress: Progress) -> Section:
    """LQR vs the table with the push known (oracle) vs the online estimator (``mjbalance.analysis.compare``), one
    model at a time (progress in models)."""
    from mjbalance.analysis.compare import CompareConfig, compare

    config = CompareConfig(directions=cfg.directions, target_draws=cfg.target_draws)
    result: dict = {}
    progress(0, len(cfg.models))
    for i, model in enumerate(cfg.models):  # rows are per model: merged, the same document as all at once
        one = compare([model], config)
        if result:
            result["rows"] += one["rows"]
        else:
            result = one
        progress(i + 1, len(cfg.models))
    header = ["model", "push", "dir", "LQR", "optimized, push known", "online (EKF)", "online / known", "target met",
              f"held at 90% (of {cfg.target_draws})", "braked on ideal detection"]  # fmt: skip
    table, notes = [], []
    for r in result["rows"]:
        if "error" in r:
            notes.append(f"{r['model']}: {r['error']}")
            continue
        met = {True: "yes", False: "no", None: "-"}[r.get("target_met")]
        table.append([r["model"], f"{r['kind']} ({r['unit']})", f"{r['direction']:+d}", r.get("lqr"),
                      r.get("oracle"), r.get("online"), r.get("ratio"), met, r.get("target_held", "-"),
                      r.get("detection_limited", "-")])  # fmt: skip
        if r.get("note"):
            notes.append(f"{r['model']} {r['kind']} {r['direction']:+d}: {r['note']}")
    md = [
        f"Largest push at the {result['site']} ({result['foot']} foot) kept balanced by the LQR, by the push table "
        "told the true push (the paper's lookup with a known push), and by the online controller that estimates the "
        f"push with the EKF from encoders with {result['noise_deg']} degree noise (seed {result['seed']}); "
        f"target: online at least {result['target_ratio']:.0%} of the known-push controller (`mjbalance compare`).",
        "",
        _md_table(header, table),
        "",
        f"*Held at 90%*: of {cfg.target_draws} encoder-noise draws of the push at 90% of the known-push max, those the "
        "online controller recovers (`mjbalance compare --target-draws`): the target as a success rate, where the "
        "online max rests on one draw per size.",
    ]
    det = [r for r in result["rows"] if "detection_limited" in r]
    if det:
        md += ["", "*Braked on ideal detection* (one_link, exact; `mjbalance detection`): the largest push that the "
               "hardest ankle brake recovers when it starts only once an ideal detector, told everything about the "
               f"push but the noise, sees it at false alarm {result['false_alarm']:g} per decision. To see "
               f"{result['target_ratio']:.0%} of the known-push max in time, that detector would have to accept "
               "false alarms of " + ", ".join(f"{r['false_alarm_needed']:.2f} ({r['kind']} {r['direction']:+d})"
                                              for r in det) + " per decision, or encoders with noise of at most "
               + ", ".join("-" if r.get("noise_deg_needed") is None else f"{r['noise_deg_needed']:.3g} deg"
                           for r in det) + " at that false alarm."]  # fmt: skip
    if notes:
        md += ["", "Not computed:", ""] + [f"- {n}" for n in notes]
    return Section("compare", _TITLES["compare"], data=result, markdown="\n".join(md))


def section_figures(cfg: ReportConfig, ctx: dict, progress: Progress) -> Section:
    """The paper's figures (``mjbalance.media.figures``); progress in figures."""
    from mjbalance.media import figures

    out = cfg.out_dir / "figures"
    done: list[str] = []
    progress(0, len(figures.FIGURES))

    def one_done(name: str) -> None:
        done.append(name)
        progress(len(done), len(figures.FIGURES))

    results = figures.make_figures(out, quick=cfg.quick, progress=one_done)
    md = [
        "Redrawn from our simulations on the pinned foot (the paper's), with the shipped push table's gains where "
        "the table has the push (LQR where the model has no table yet, as each title says). A push our model "
        "cannot hold is drawn up to its fall, marked `x`.",
        "",
    ]
    files = [out / "figures.json"]
    for r in results:
        used = sorted({c["controller_used"] for cs in r.cases.values() for c in cs})
        md.append(f"### {r.spec.paper}")
        md.append("")
        md.append(f"![{r.name}]({_rel(r.path, cfg.out_dir)})")
        md.append("")
        outcomes = []
        for cases in r.cases.values():
            fell = [f"{c['size']:g}" for c in cases if not c["balanced"]]
            who = "/".join(sorted({c["controller_used"] for c in cases}))
            outcomes.append(
                f"{who}: " + (f"fell at {', '.join(fell)} {r.spec.unit}" if fell else "every push balanced")
            )
        line = f"Controllers: {', '.join(used)}. " + "; ".join(outcomes) + "."
        if r.notes:
            line += " Notes: " + "; ".join(r.notes)
        md += [line, ""]
        files.append(r.path)
    data = [r.summary() for r in results]
    return Section("figures", "The paper's figures, redrawn", data=data, markdown="\n".join(md), files=files)


def _video_sizes(model: str, ctx: dict) -> tuple[float, float | None, str, str]:
    """(largest balanced impulse, smallest that fell, controller, where the numbers came from) at the head."""
    rows = ctx.get("table1_rows") or []
    for controller, row_ctrl in (("table", "optimized"), ("lqr", "lqr")):
        for r in rows:
            if (r["model"], r["foot"], r["controller"], r["kind"], r["direction"]) == (
                model, "pinned", row_ctrl, "impulse", 1
            ) and r.get("max"):  # fmt: skip
                return float(r["max"]), r.get("smallest_failed"), controller, "Table 1 above"
    from mjbalance.analysis.maxpush import max_push
    from mjbalance.core.models import load_model

    bm = load_model(model, foot="pinned")
    for controller in ("table", "lqr"):
        try:
            r = max_push(bm, "impulse", "head", 1, controller)
        except MjBalanceError:
            continue
        return float(r.max), r.smallest_failed, controller, "mjbalance.analysis.maxpush"
    raise MjBalanceError(f"no max impulse for {model}")


FALL_SEARCH_RATIO = 1.04
"""The fall video's push is the smallest impulse above the max that is seen to fall: first a geometric grid
max x 1.04^k (k = 1 ... FALL_SEARCH_STEPS, up to about 3x), then FALL_SEARCH_FINE sizes between the last balanced
and the first failing size of that grid. (The bisection's smallest failing size may be where the table's
*optimization* failed, which the frontier's gains can still hold.)"""
FALL_SEARCH_STEPS = 28
FALL_SEARCH_FINE = 10
FALL_SEARCH_HORIZON_S = 3.0


def _fails(bm: Any, controller: str, sizes: Sequence[float]) -> list[bool]:
    """Which impulses at the head fall within ``FALL_SEARCH_HORIZON_S`` (one batch of simulations)."""
    import numpy as np

    from mjbalance.core.pushes import Push
    from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
    from mjbalance.media.figures import choose_controller

    pushes = [Push("impulse", float(x), 1, "head") for x in sizes]
    chosen = [choose_controller(bm, controller, p) for p in pushes]
    ctrl = LinearFeedback(np.stack([c.gains for c in chosen]), np.stack([c.desired_state for c in chosen]))
    res = simulate(bm, ctrl, pushes, config=SimConfig(horizon_s=FALL_SEARCH_HORIZON_S, nthread=1, record=False))
    return [bool(f) for f in res.failed]


def _first_fall_above(bm: Any, controller: str, best: float) -> float:
    """The smallest impulse just above ``best`` that the controller is seen to fail."""
    coarse = [round(best * FALL_SEARCH_RATIO**k, 4) for k in range(1, FALL_SEARCH_STEPS + 1)]
    failed = _fails(bm, controller, coarse)
    if not any(failed):
        raise MjBalanceError(f"kept balance up to {coarse[-1]:g} N.s: no fall found above {best:g} N.s")
    i = failed.index(True)
    lo, hi = (best if i == 0 else coarse[i - 1]), coarse[i]
    fine = [round(lo + (hi - lo) * (k + 1) / FALL_SEARCH_FINE, 4) for k in range(FALL_SEARCH_FINE)]
    fine_failed = _fails(bm, controller, fine)
    return fine[fine_failed.index(True)] if any(fine_failed) else hi


def _video_controller(bm: Any, controller: str, push: Any) -> tuple[Any, str]:
    """The controller of a video: the table's entry for the push, or past the table's frontier its largest entry's
    gains (``figures.choose_controller``: the table itself refuses to extrapolate)."""
    from mjbalance.core.sim import LinearFeedback
    from mjbalance.media.figures import choose_controller

    ch = choose_controller(bm, controller, push)
    return LinearFeedback(gains=ch.gains, desired_state=ch.desired_state), ch.note


def section_videos(cfg: ReportConfig, ctx: dict, progress: Progress) -> Section:
    """Per model, a recovery near its max impulse and the fall just above it (``mjbalance.media.render``); progress
    in models (and the animated image)."""
    from mjbalance.core.models import load_model
    from mjbalance.core.pushes import Push
    from mjbalance.media import render

    out = cfg.videos_dir
    models = ("one_link",) if cfg.quick else C.MODEL_NAMES
    vc = (
        render.VideoConfig(width_px=320, height_px=240, fps=10.0)
        if cfg.quick
        else render.VideoConfig(width_px=480, height_px=360, fps=30.0)
    )
    horizon = FALL_SEARCH_HORIZON_S  # the fall found by the search must happen within the video
    rows, files, md = [], [], []
    md.append(
        "Pinned foot, push at the head to the right: the largest impulse the controller keeps balanced (Table 1, "
        "or `mjbalance.analysis.maxpush` when Table 1 is not run; the push table's controller where the model has a"
        " table, "
        "else LQR), and the smallest impulse above it seen to fall. The red arrow is the push (length 0.4 m per "
        "100 N), the green dot the centre of pressure, the overlay gives time, push, ankle torque and the "
        "simulator's verdict. "
        f"{vc.width_px}x{vc.height_px} at {vc.fps:g} frames/s, headless ({render.gl_backend()})."
    )
    md.append("")
    header = ["model", "controller", "push", "verdict", "video", "frames", "kB", "render frames/s"]
    table = []
    progress(0, len(models) + 1)
    for m, model in enumerate(models):
        progress(m, len(models) + 1)
        try:
            best, _, controller, source = _video_sizes(model, ctx)
        except MjBalanceError as e:
            table.append([model, "-", "-", f"no max impulse: {e}", "-", "-", "-", "-"])
            continue
        bm = load_model(model, foot="pinned")
        try:
            above = _first_fall_above(bm, controller, best)
        except MjBalanceError as e:
            table.append([model, controller, f"{best:g} N.s", f"no fall video: {e}", "-", "-", "-", "-"])
            above = None
        for label, size in (("recovery", best), ("fall", above)):
            if size is None:
                continue
            push = Push("impulse", round(float(size), 4), 1, "head")
            path = out / f"{model}_{label}.mp4"
            ctrl, note = _video_controller(bm, controller, push)
            info = render.render_case(bm, ctrl, push, path, horizon, vc, controller_label=controller)
            info["controller_note"] = note
            v = info["video"]
            verdict = "balanced" if info["balanced"] else f"fell at {info['fail_time_s']:.2f} s ({info['fail_reason']})"
            rows.append({"model": model, "kind": label, "size_ns": push.size, "source": source, **info})
            table.append([model, controller, f"{push.size:g} N.s ({label})", verdict,
                          f"[{path.name}]({_rel(path, cfg.out_dir)})", v["frames"], round(v["bytes"] / 1024),
                          v["frames_per_s"]])  # fmt: skip
            files.append(path)
    progress(len(models), len(models) + 1)
    if rows:
        # the animated image shows the richest strategy recovering: the last model with a recovery video
        first = [r for r in rows if r["kind"] == "recovery"][-1]
        gif = out / f"{first['model']}_{first['kind']}.gif"
        gif_cfg = render.VideoConfig(width_px=320, height_px=240, fps=10.0)
        bm = load_model(first["model"], foot="pinned")
        push = Push("impulse", first["size_ns"], 1, "head")
        ctrl, _ = _video_controller(bm, first["controller"], push)
        result = render.simulate_for_video(bm, ctrl, push, horizon)
        title = f"{push.size:.1f} N.s, head"  # short: the GIF is small
        render.write_video(gif, render.replay_frames(bm, result, 0, push, gif_cfg, title=title), gif_cfg)
        files.append(gif)
        md += [f"![{gif.stem}]({_rel(gif, cfg.out_dir)})", ""]
    md.append(_md_table(header, table))
    if rows:
        files.append(_write_video_index(out, rows, md[0], cfg))
    progress(len(models) + 1, len(models) + 1)
    return Section("videos", "Videos of recoveries and falls", data=rows, markdown="\n".join(md), files=files)


def _write_video_index(out: Path, rows: list[dict], intro: str, cfg: ReportConfig) -> Path:
    """``README.md`` in the videos folder: what each video shows, its verdict, and the command that made it."""
    lines = ["# mjbalance showcase videos", "", intro, ""]
    gifs = sorted(out.glob("*.gif"))
    lines += [f"![{g.stem}]({g.name})" for g in gifs] + [""]
    lines += ["| model | controller | push | verdict | video | kB |", "|---|---|---|---|---|---|"]
    for r in rows:
        verdict = "balanced" if r["balanced"] else f"fell at {r['fail_time_s']:.2f} s ({r['fail_reason']})"
        name = Path(r["video"]["path"]).name
        lines.append(f"| {r['model']} | {r['controller']} | {r['push']} ({r['kind']}) | {verdict} | [{name}]({name}) "
                     f"| {round(r['video']['bytes'] / 1024)} |")  # fmt: skip
    lines += ["", f"Made by `{cfg.command}`" + (" (quick)" if cfg.quick else "") + "."]
    return atomic_write_text(out / "README.md", "\n".join(lines) + "\n")


SECTIONS: tuple[tuple[str, Callable[[ReportConfig, dict, Progress], Section]], ...] = (
    ("table1", section_table1),
    ("contact", section_contact),
    ("compare", section_compare),
    ("figures", section_figures),
    ("videos", section_videos),
)
"""The report's sections in the README's order."""

START_ORDER = ("table1", "compare", "contact", "figures", "videos")
"""The order sections start in when run at once: the longest first, so that none is left running alone at the end."""

NEEDS: dict[str, tuple[str, ...]] = {"videos": ("table1",)}
"""Sections that start only once others are done: the videos show Table 1's max impulses."""

_TITLES = {
    "table1": "Table 1: maximum pushes, paper vs mjbalance",
    "contact": "Contact validity: does +-50 N.m keep the foot flat?",
    "compare": "LQR vs optimized (push known) vs online (push estimated)",
    "figures": "The paper's figures, redrawn",
    "videos": "Videos of recoveries and falls",
}


def _run_section(
    key: str, fn: Callable[[ReportConfig, dict, Progress], Section], cfg: ReportConfig, ctx: dict,
    progress: Progress | None = None,
) -> Section:  # fmt: skip
    start = time.perf_counter()
    try:
        sec = fn(cfg, ctx, progress or (lambda done, total: None))
    except Exception as e:  # noqa: BLE001 - one failing section must not lose the others; the README says so
        sec = Section(key, _TITLES[key], status="error",
                      markdown=f"This section failed: `{type(e).__name__}: {e}`.",
                      data={"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()})  # fmt: skip
    sec.wall_s = time.perf_counter() - start
    return sec


_QUEUE: Any = None
"""In a worker process, the queue its sections' progress goes to (``_init_worker``)."""


def _init_worker(queue: Any) -> None:
    global _QUEUE
    _QUEUE = queue


def _section_in_worker(key: str, cfg: ReportConfig, ctx: dict) -> tuple[Section, dict]:
    """Run one section in a worker process, its progress sent to the parent as (key, done, total); the section and
    what it left in ``ctx`` for later sections."""
    fn = dict(SECTIONS)[key]
    _QUEUE.put((key, 0, None))
    sec = _run_section(key, fn, cfg, ctx, lambda done, total: _QUEUE.put((key, done, total)))
    return sec, ctx


class _Bars:
    """One tqdm bar per section on stderr: what runs, its units done, and the time left at the rate of the units
    done since it started (``smoothing=0``: the mean rate, not a guess)."""

    def __init__(self, keys: Sequence[str], enabled: bool) -> None:
        from tqdm import tqdm

        self.bars = {
            k: tqdm(
                desc=f"{k:<8}",
                total=None,
                position=i,
                file=sys.stderr,
                disable=not enabled,
                smoothing=0,
                leave=True,
                dynamic_ncols=True,
                bar_format="{desc} {percentage:3.0f}%|{bar:20}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}",
            )  # fmt: skip
            for i, k in enumerate(keys)
        }
        for b in self.bars.values():
            b.set_postfix_str("waiting", refresh=True)

    def start(self, key: str) -> None:
        self.bars[key].reset(total=None)
        self.bars[key].set_postfix_str("running")

    def update(self, key: str, done: int, total: int | None) -> None:
        b = self.bars[key]
        if total is not None and b.total is None:
            b.reset(total=total)  # the clock starts with the first unit count, after the section's set-up
        elif total is not None and b.total != total:
            b.total = total
        b.n = done
        b.refresh()

    def finish(self, key: str, sec: Section) -> None:
        b = self.bars[key]
        if b.total is None:
            b.total = max(b.n, 1)
        b.n = b.total if sec.status == "ok" else b.n
        b.set_postfix_str(f"{sec.status} in {sec.wall_s:.0f} s")
        b.close()

    def close(self) -> None:
        for b in self.bars.values():
            b.close()


def _run_sections(chosen: Sequence[str], cfg: ReportConfig, bars: _Bars) -> dict[str, Section]:
    """Every chosen section, those whose ``NEEDS`` are done at once in ``cfg.n_workers`` + 1 processes (one more
    than CPUs: the comparison's own process mostly waits for its row workers), or one after another here."""
    done: dict[str, Section] = {}
    ctx: dict = {}
    if cfg.n_workers == 1 or len(chosen) == 1:
        fns = dict(SECTIONS)
        for key in chosen:
            bars.start(key)
            done[key] = sec = _run_section(key, fns[key], cfg, ctx, functools.partial(bars.update, key))
            bars.finish(key, sec)
        return done
    # spawn, never fork: the parent holds MuJoCo thread pools and locks, and a forked child can deadlock on them
    mp = multiprocessing.get_context("spawn")
    queue = mp.SimpleQueue()
    waiting = sorted(chosen, key=START_ORDER.index)
    running: dict[Future, str] = {}
    with ProcessPoolExecutor(max_workers=min(len(chosen), cfg.n_workers + 1), mp_context=mp,
                             initializer=_init_worker, initargs=(queue,)) as pool:  # fmt: skip
        while waiting or running:
            for key in [k for k in waiting if all(n in done or n not in chosen for n in NEEDS.get(k, ()))]:
                waiting.remove(key)
                running[pool.submit(_section_in_worker, key, cfg, dict(ctx))] = key
            finished, _ = wait(running, timeout=0.2, return_when=FIRST_COMPLETED)
            while not queue.empty():
                key, n, total = queue.get()
                if total is None and n == 0:
                    bars.start(key)
                else:
                    bars.update(key, n, total)
            for fut in finished:
                key = running.pop(fut)
                try:
                    sec, left = fut.result()
                    ctx.update(left)
                except Exception as e:  # noqa: BLE001 - a worker that died loses its section only
                    sec = Section(key, _TITLES[key], status="error", markdown=f"This section failed: `{e!r}`.",
                                  data={"error": repr(e)})  # fmt: skip
                done[key] = sec
                bars.finish(key, sec)
    return done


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
    """Run every section (``_run_sections``) and write ``README.md``, ``report.json`` and one JSON file per
    section; ``progress``: a bar per section on stderr."""
    start = time.perf_counter()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chosen = [k for k, _ in SECTIONS if cfg.sections is None or k in cfg.sections]
    bars = _Bars(chosen, progress)
    try:
        done = _run_sections(chosen, cfg, bars)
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
    readme = _readme(cfg, sections, meta)
    atomic_write_json(out / "report.json", meta)
    atomic_write_text(out / "README.md", readme)
    return {**meta, "out": str(out), "readme": str(out / "README.md")}


def _readme(cfg: ReportConfig, sections: list[Section], meta: dict) -> str:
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
    lines += [f"| [{s.title}](#{_anchor(s.title)}) | {s.status} | {s.wall_s:.1f} |" for s in sections]
    lines.append("")
    for s in sections:
        lines += [f"## {s.title}", "", s.markdown.strip(), ""]
        data_files = [f for f in s.files if f.suffix == ".json" and f.parent == Path(cfg.out_dir)]
        if data_files:
            lines += ["Data: " + ", ".join(f"[{f.name}]({_rel(f, cfg.out_dir)})" for f in data_files), ""]
    lines += ["---", f"Everything above was computed by `{meta['command']}`; nothing is typed in but the paper's "
              "numbers."]  # fmt: skip
    return "\n".join(lines) + "\n"


def _anchor(title: str) -> str:
    keep = "".join(ch for ch in title.lower() if ch.isalnum() or ch in " -_")
    return keep.replace(" ", "-")


__all__ = ["SECTIONS", "ReportConfig", "Section", "make_report", "versions"]
