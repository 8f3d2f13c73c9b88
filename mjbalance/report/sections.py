"""The report's sections: each calls the public function of the module that computes it and writes its markdown.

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
                       (``mjbalance.report.videos``)
=====================  =====================================================================  ====================

A section is a function ``(cfg, ctx, progress) -> Section``: ``ctx`` carries what earlier sections leave for later
ones (Table 1's rows for the videos), ``progress(done, total)`` counts its work units.
"""

from __future__ import annotations

from mjbalance.report.config import RATE_NOISE_DEG, TITLES, Progress, ReportConfig, Section, SectionFn
from mjbalance.report.markdown import fmt, md_table, rel
from mjbalance.report.videos import section_videos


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
            paper = f"{fmt(lqr_p['paper'])} / {fmt(paper)}"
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
        md_table(header, table),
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
    md.append(md_table(header, table))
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
        f"{fmt(s['noise_degs'][0])} degree noise, recovers each push at its judged size "
        "(`mjbalance.analysis.judged_sizes`: 90% of the known-push max, or less where an ideal detector could not see "
        f"the push in time), out of {s['draws']} encoder-noise draws ({s['seed_set']} seeds {seeds}); "
        "recovered means no failure within 6 s and at rest over its last 0.5 s (`mjbalance.analysis.rates`). "
        f"{s['draws']} draws give a rate, not a tight one: the interval is the 95% Wilson score interval. The max "
        "pushes of LQR, the known-push table and the online controller: `mjbalance report --full`.",
        "",
        md_table(header, table),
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
        md_table(header, table),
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
    return Section("compare", TITLES["compare"], data=result, markdown="\n".join(md))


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
        md.append(f"![{r.name}]({rel(r.path, cfg.out_dir)})")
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


SECTIONS: tuple[tuple[str, SectionFn], ...] = (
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
