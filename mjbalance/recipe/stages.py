"""How each stage of the recipe is made. Each runs with ``constants.DATA_DIR`` set to the folder being built
(``build``), resumes what a killed run left (the chains, bounds and late entries store every result as it comes),
and returns a JSON-ready summary.

- ``paper``: the paper's entries, ``synthesis.sweep`` frontier chains per ``ChainGroup`` (one optimizer, its own
  starts: no per-size patch steps), into ``tables/<model>.json``.
- ``bounds``: ``analysis.bounds.cache.compute_rows`` for every multi-link row of the tables (``limits_cache.json``,
  ``bounds/*.npz``); one_link's bound is exact and needs no file.
- ``trajectory``: ``synthesis.trajectory.trajectory_chain`` at fractions of every pinned head row's bound, into
  ``tables/<model>-trajectories.json``.
- ``late``: ``synthesis.late.late_chain`` at every multi-link pinned head constant chain, in the tables.
- ``contact``: ``mjbalance validate --foot-sweep`` into ``contact_validity.json``.
- ``table1``: every Table 1 row searched (``analysis.table1``, ``search="full"``) and stored in ``table1.json``.
- ``videos``: the showcase videos (``report`` section ``videos``, every model) into ``videos/``.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError
from mjbalance.recipe.config import RecipeConfig

Say = Callable[[str], None]
MULTI_LINK = tuple(m for m in C.MODEL_NAMES if m != "one_link")


def paper_entries(cfg: RecipeConfig, out: Path, say: Say) -> dict[str, Any]:
    from mjbalance.synthesis.sweep import plan_chains, sweep

    (out / "tables").mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {}
    for model in cfg.models:
        for group in cfg.chains:
            specs = plan_chains(model, group.feet, cfg.kinds, group.sites, cfg.directions, None, group.resolution)

            def progress(msg: dict, model: str = model) -> None:
                if msg["kind"] == "entry":
                    ok = "balanced" if msg["all_balanced"] else "not balanced"
                    say(f"{model} {msg['chain']} {msg['size']:g}: {ok}")

            s = sweep(specs, out / "tables" / f"{model}.json", workers=cfg.workers, backend=cfg.backend,
                      config_kwargs=dict(cfg.optimize), progress=progress)  # fmt: skip
            key = f"{model}:{'+'.join(group.feet)}:{'+'.join(group.sites)}"
            summary[key] = {k: s[k] for k in ("entries_written", "chains", "chains_done", "skipped_done")}
    return summary


def bounds(cfg: RecipeConfig, out: Path, say: Say) -> dict[str, Any]:
    from mjbalance.analysis.bounds.cache import compute_rows
    from mjbalance.analysis.bounds.rows import shipped_rows

    models = tuple(m for m in cfg.models if m in MULTI_LINK)
    if not models:
        return {"rows": 0, "failed": []}
    rows = [r for r in shipped_rows(models, out / "tables") if r.kind in cfg.kinds and r.direction in cfg.directions]
    failed: list[str] = []

    def progress(r: Any, entry: dict | None, err: str | None) -> None:
        say(f"{r.name}: " + (f"bound {entry['bound']:.4g}" if entry else f"FAILED: {err}"))
        if entry is None:
            failed.append(f"{r.name}: {err}")

    done = compute_rows(rows, workers=cfg.workers, cache_path=out / "limits_cache.json", progress=progress)
    if failed or len(done) < len(rows):
        raise MjBalanceError(f"bounds: {len(rows) - len(done)} of {len(rows)} rows failed: {'; '.join(failed)}")
    return {"rows": len(done)}


def trajectory_entries(cfg: RecipeConfig, out: Path, say: Say) -> dict[str, Any]:
    from mjbalance.analysis.bounds.cache import viability_bound
    from mjbalance.core.models import load_model
    from mjbalance.synthesis.trajectory import trajectory_chain

    config = cfg.trajectory_config()
    summary: dict[str, Any] = {}
    for model in cfg.models:
        bm = load_model(model, foot="pinned")
        for kind, fractions in cfg.trajectory_fractions:
            if kind not in cfg.kinds or not fractions:
                continue
            for d in cfg.directions:
                bound = viability_bound(bm, kind, "head", d, cache_path=out / "limits_cache.json").bound

                def progress(e: dict, model: str = model) -> None:
                    ok = "balanced" if e["all_balanced"] else "not balanced"
                    say(f"{model} trajectory {e['kind']} {e['direction']:+d} {e['size']:g} {e['unit']}: {ok}")

                table = trajectory_chain(bm, kind, "head", d, [f * bound for f in fractions],
                                         out / "tables" / f"{model}-trajectories.json", config, progress)  # fmt: skip
                ok = [e["size"] for e in table.doc["trajectories"][f"pinned/{kind}/head/{d:+d}"]["entries"]
                      if e["all_balanced"]]  # fmt: skip
                summary[f"{model}:{kind}:{d:+d}"] = {"bound": bound, "balanced": ok}
    return summary


def late_entries(cfg: RecipeConfig, out: Path, say: Say) -> dict[str, Any]:
    from mjbalance.core.models import load_model
    from mjbalance.synthesis.late import LateConfig, late_chain

    if "constant" not in cfg.kinds:
        return {"chains": 0}
    summary: dict[str, Any] = {}
    for model in (m for m in cfg.models if m in MULTI_LINK):
        bm = load_model(model, foot="pinned")
        for d in cfg.late_directions:

            def progress(rec: dict, model: str = model) -> None:
                say(f"{model} late {rec['size']:g} N: {'balanced' if rec['all_balanced'] else 'not balanced'}")

            c = late_chain(bm, out / "tables" / f"{model}.json", d, "head", None, LateConfig(), progress)
            summary[f"{model}:{d:+d}"] = {"forces": c["forces"], "balanced": c["balanced"]}
    return summary


def contact_validity(cfg: RecipeConfig, out: Path, say: Say) -> dict[str, Any]:
    from mjbalance.contact.footsweep import foot_sweep, static_checks
    from mjbalance.contact.validate import CONTROLLERS, ValidateConfig, validate
    from mjbalance.io import atomic_write_json

    config = ValidateConfig()
    say("contact verdicts")
    report = validate(cfg.models, CONTROLLERS, config)
    say("foot sweep")
    report["foot_sweep"] = {m: foot_sweep(m, config=config) for m in cfg.models}
    report["static_checks"] = static_checks()
    atomic_write_json(out / "contact_validity.json", report)
    return {"rows": len(report["rows"])}


def table1_answers(cfg: RecipeConfig, out: Path, say: Say) -> dict[str, Any]:
    from mjbalance.analysis.table1 import table1

    rows = table1(cfg.models, kinds=cfg.kinds, directions=cfg.directions, search="full",
                  store_path=out / "table1.json", write_store=True, workers=cfg.workers,
                  progress=lambda done, total: say(f"Table 1 rows {done}/{total}"))  # fmt: skip
    return {"rows": len(rows)}


def videos(cfg: RecipeConfig, out: Path, say: Say) -> dict[str, Any]:
    from mjbalance.report import ReportConfig, make_report

    say("showcase videos")
    with tempfile.TemporaryDirectory() as tmp:
        meta = make_report(ReportConfig(out_dir=Path(tmp), showcase_dir=out / "videos", sections=("videos",),
                                        workers=1, command="mjbalance tables build"), progress=False)  # fmt: skip
    status = meta["sections"]["videos"]["status"]
    if status != "ok":
        raise MjBalanceError(f"videos: the report's videos section ended {status!r}")
    return {"folder": "videos"}


STAGE_FUNCTIONS: dict[str, Callable[[RecipeConfig, Path, Say], dict[str, Any]]] = {
    "paper": paper_entries,
    "bounds": bounds,
    "trajectory": trajectory_entries,
    "late": late_entries,
    "contact": contact_validity,
    "table1": table1_answers,
    "videos": videos,
}
