"""The paper's Table 1 side by side with ours, every figure verified by simulation.

For each model, impulsive and constant pushes at the head, to the right (+x, the paper's Table 1) and to the left,
for the pinned foot (the paper's idealization) and the contact foot: the largest push kept balanced by LQR and by
the optimized push table (``maxpush.max_push``, 1%). The table's entries come from the table file, but each max is
found again by simulating pushes with the looked-up gains, not read back from the file.

With ``trajectory=True`` the model's trajectory entries (``control.trajectory``, beyond the paper) add a row
``controller: "trajectory"`` wherever they exist for that foot, kind and direction: the trajectory controller's max
push (``analysis.trajectory_reach``), searched every time (it has no stored answers).

Unless ``bounds=False``, each row also carries the physical bound (``analysis.bounds``) and the fraction of it reached.
Bounds are only read: exact for one_link, from the shipped cache of certificates above
(``bounds.cache.viability_bound``); a bound that is not cached is left out (``compute_bounds=True`` runs the
bound NLP for it instead, minutes per bound).

Each row's search is about a hundred 6 s simulations; the answers are stored (``table1_store``, shipped for the
shipped tables) and, by default, each stored answer is replayed in MuJoCo (the cases that decide it, in one batch)
instead of searched again; a row with no stored answer, or whose replay disagrees, is searched. ``search="full"``
searches every row.

All rows of one model and foot are searched together (``maxpush.max_pushes``): each round of their bisections is one
``mujoco.batch`` call on ``nthread`` threads (0: one per CPU), with the same answers as one row at a time. With
``workers`` > 1, models and feet run in that many processes at once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mjbalance import constants as C
from mjbalance import paper
from mjbalance.analysis import table1_store
from mjbalance.analysis.bounds.cache import viability_bound
from mjbalance.analysis.maxpush import MaxPushQuery, max_pushes
from mjbalance.core.models import load_model
from mjbalance.core.recovery import RESOLUTION, VERIFY_HORIZON_S
from mjbalance.errors import MjBalanceError

CONTROLLERS = ("lqr", "optimized")
"""Per push, the paper's LQR and the optimized push table (``maxpush``'s ``table`` controller)."""
TRAJECTORY = "trajectory"
"""The controller of the optional rows of the trajectory entries (``table1(trajectory=True)``)."""
SEARCHES = ("stored", "full")
"""``stored``: replay each stored answer, search the rest; ``full``: search every row."""


def table1(
    models: Sequence[str] = C.MODEL_NAMES,
    feet: Sequence[str] = ("pinned", "contact"),
    kinds: Sequence[str] = ("impulse", "constant"),
    directions: Sequence[int] = (1, -1),
    site: str = "head",
    table_dir: str | Path | None = None,
    nthread: int = 0,
    bounds: bool = True,
    compute_bounds: bool = False,
    bound_cache: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
    workers: int = 1,
    search: str = "stored",
    store_path: Path | None = None,
    write_store: bool = False,
    trajectory: bool = False,
) -> list[dict]:
    """Rows: model, foot, controller (lqr|optimized), kind, site, direction, max, unit, paper (+ bound, fraction).

    Args:
        nthread: MuJoCo threads per batch (0: one per CPU).
        bounds: add each row's physical bound; read from the cache only unless ``compute_bounds``.
        bound_cache: another bounds cache file (tests).
        progress: ``progress(rows done, rows in all)``, called as rows finish.
        workers: processes, each searching one model and foot at a time (1: all here, one after another); the
            rows and their order are the same either way.
        search: ``stored`` (replay stored answers, search the rest) or ``full`` (search every row); each row says
            which it got (``verified``: ``replay`` or ``search``).
        store_path: another store file (default: the shipped ``data/table1.json``).
        write_store: merge the rows searched here into the store.
        trajectory: add the trajectory entries' rows where the model has them (module docstring).
    """
    if workers < 1:
        raise MjBalanceError(f"workers must be >= 1, got {workers}")
    if search not in SEARCHES:
        raise MjBalanceError(f"unknown search {search!r}; valid: {', '.join(SEARCHES)}")
    groups = [(model, foot) for model in models for foot in feet]
    per_group = len(kinds) * len(directions) * len(CONTROLLERS)
    total = len(groups) * per_group
    args = (tuple(kinds), tuple(directions), site, table_dir, nthread, bounds, compute_bounds, bound_cache, search,
            store_path, trajectory)  # fmt: skip
    out: list[list[dict] | None] = [None] * len(groups)
    if workers == 1 or len(groups) == 1:
        for g, (model, foot) in enumerate(groups):

            def on_round(done: int, sims: int, base: int = g * per_group) -> None:
                if progress is not None:
                    progress(base + done, total)

            out[g] = _group_rows(model, foot, *args, on_round=on_round)
            if progress is not None:
                progress((g + 1) * per_group, total)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # the largest models first, so that no large one is left running alone at the end
        order = sorted(range(len(groups)), key=lambda g: (-C.MODEL_NAMES.index(groups[g][0]), groups[g][1]))
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_group_rows, *(groups[g] + args)): g for g in order}
            for n, fut in enumerate(as_completed(futures)):
                out[futures[fut]] = fut.result()
                if progress is not None:
                    progress((n + 1) * per_group, total)
    rows = [row for rows in out for row in rows or ()]
    searched = {row["store_key"]: row for row in rows
                if row["verified"] == "search" and row.get("error") is None and row["store_key"]}  # fmt: skip
    if write_store and searched:
        table1_store.write_store(searched, store_path)
    for row in rows:
        del row["store_key"]
    return rows


def _group_rows(
    model: str,
    foot: str,
    kinds: Sequence[str],
    directions: Sequence[int],
    site: str,
    table_dir: str | Path | None,
    nthread: int,
    bounds: bool,
    compute_bounds: bool,
    bound_cache: Path | None,
    search: str = "stored",
    store_path: Path | None = None,
    trajectory: bool = False,
    on_round: Callable[[int, int], None] | None = None,
) -> list[dict]:
    """The rows of one model and foot: stored answers replayed (``table1_store``), every other search in the same
    batches (``maxpush.max_pushes``)."""
    table = None if table_dir is None else Path(table_dir) / f"{model}.json"
    bm = load_model(model, foot=foot)
    row_keys = [(kind, d, controller) for kind in kinds for d in directions for controller in CONTROLLERS]
    queries = [MaxPushQuery(kind, site, d, "lqr" if controller == "lqr" else "table", table)
               for kind, d, controller in row_keys]  # fmt: skip
    keys = [_store_key(bm, q) for q in queries]
    store = table1_store.read_store(store_path) if search == "stored" else {}
    stored = [None if k is None else store.get(k) for k in keys]
    replayed = table1_store.replay_rows(bm, queries, stored, RESOLUTION, VERIFY_HORIZON_S, nthread)
    todo = [i for i, r in enumerate(replayed) if r is None]
    searched = max_pushes(bm, [queries[i] for i in todo], nthread=nthread, on_round=on_round) if todo else []
    found: list[Any] = list(replayed)
    for i, r in zip(todo, searched, strict=True):
        found[i] = r
    bound_of = {}
    for kind in kinds:
        for d in directions:
            bound_of[kind, d] = _bound(bm, kind, site, d, compute_bounds, bound_cache) if bounds else None
    rows = []
    for i, ((kind, d, controller), r) in enumerate(zip(row_keys, found, strict=True)):
        row: dict[str, Any] = {"model": model, "foot": foot, "controller": controller, "kind": kind, "site": site,
                               "direction": d}  # fmt: skip
        unit = "N.s" if kind == "impulse" else "N"
        if isinstance(r, MjBalanceError):
            row.update(max=None, unit=unit, smallest_failed=None, error=str(r), verified="search")
        else:
            got = r if isinstance(r, dict) else {**r.as_dict(), "verified": "search"}
            row.update({f: got.get(f) for f in table1_store.STORED_FIELDS}, unit=unit, error=None,
                       verified=got["verified"])  # fmt: skip
            if "replay_simulations" in got:
                row["replay_simulations"] = got["replay_simulations"]
        if stored[i] is not None and row["verified"] == "search":
            row["stored_disagreed"] = True
        row["store_key"] = keys[i]
        row["paper"] = paper.table1_value(model, controller, kind, d)
        bound = bound_of[kind, d]
        if bound is not None and bound.bound is not None:
            row["bound"] = float(bound.bound)
            row["bound_method"] = bound.method
            row["fraction_of_bound"] = (
                row["max"] / float(bound.bound) if row["max"] is not None and bound.bound > 0 else None
            )
        rows.append(row)
    if trajectory:
        rows += _trajectory_rows(bm, kinds, directions, site, table_dir, bound_of)
    return rows


def _trajectory_rows(bm, kinds: Sequence[str], directions: Sequence[int], site: str, table_dir: str | Path | None,
                     bound_of: dict) -> list[dict]:  # fmt: skip
    """The trajectory controller's rows of one model and foot, where its trajectory entries have that push."""
    from mjbalance.analysis.trajectory_reach import trajectory_max_push
    from mjbalance.control.trajectory import default_path, trajectory_table

    path = default_path(bm.name) if table_dir is None else Path(table_dir) / default_path(bm.name).name
    if not path.is_file():
        return []
    t = trajectory_table(bm.name, path)
    try:
        foot = t.check_model(bm)
    except MjBalanceError:
        return []
    rows = []
    for kind in kinds:
        for d in directions:
            if not t.trajectory_entries(foot, kind, site, d):
                continue
            row: dict[str, Any] = {"model": bm.name, "foot": bm.foot_variant, "controller": TRAJECTORY,
                                   "kind": kind, "site": site, "direction": d, "unit": "N.s" if kind == "impulse"
                                   else "N", "error": None, "verified": "search", "paper": None}  # fmt: skip
            try:
                r = trajectory_max_push(bm, kind, site, d, t).as_dict()
            except MjBalanceError as e:
                row.update(max=None, smallest_failed=None, error=str(e))
            else:
                row.update({f: r.get(f) for f in ("max", "smallest_failed", "grid_top", "simulations")})
            bound = bound_of[kind, d]
            if bound is not None and bound.bound is not None:
                row.update(
                    bound=float(bound.bound),
                    bound_method=bound.method,
                    fraction_of_bound=row["max"] / float(bound.bound) if row["max"] is not None else None,
                )
            row["store_key"] = None
            rows.append(row)
    return rows


def _store_key(bm, q: MaxPushQuery) -> str | None:
    """The row's store key, or None where its controller cannot be built (its search then gives the error)."""
    try:
        return table1_store.row_key(bm, q, RESOLUTION, VERIFY_HORIZON_S)
    except MjBalanceError:
        return None


def _bound(bm, kind: str, site: str, direction: int, compute: bool, cache_path: Path | None):
    """The row's physical bound: exact or read from the cache (computed only with ``compute``); None where there is
    none."""
    try:
        return viability_bound(bm, kind, site, direction, cache_path=cache_path, allow_compute=compute)
    except MjBalanceError:
        return None


def render(rows: list[dict]) -> str:
    """A text table: one line per model, foot, kind and direction; LQR and optimized side by side with the paper."""
    by: dict[tuple[str, str, str, int], dict[str, dict]] = {}
    for r in rows:
        by.setdefault((r["model"], r["foot"], r["kind"], r["direction"]), {})[r["controller"]] = r
    has_bound = any("bound" in r for r in rows)
    has_traj = any(r["controller"] == TRAJECTORY for r in rows)
    head = f"{'model':<11}{'foot':<9}{'kind':<9}{'dir':>4}  {'paper':>7}  {'LQR':>8}  {'optimized':>9}  unit"
    head += "   bound  opt/bound" if has_bound else ""
    head += "  trajectory" if has_traj else ""
    lines = [head]

    def fmt(x):
        return "-" if x is None else f"{x:.4g}"

    for (model, foot, kind, d), pair in by.items():
        lqr, opt = pair.get("lqr", {}), pair.get("optimized", {})
        paper = opt.get("paper")
        if lqr.get("paper") is not None:
            paper = f"{fmt(lqr['paper'])}/{fmt(opt.get('paper'))}"
        line = (f"{model:<11}{foot:<9}{kind:<9}{d:>+4d}  {paper if isinstance(paper, str) else fmt(paper):>7}  "
                f"{fmt(lqr.get('max')):>8}  {fmt(opt.get('max')):>9}  {opt.get('unit', '')}")  # fmt: skip
        if has_bound:
            line += f"  {fmt(opt.get('bound')):>6}  {fmt(opt.get('fraction_of_bound')):>9}"
        if has_traj:
            line += f"  {fmt(pair.get(TRAJECTORY, {}).get('max')):>10}"
        if opt.get("error"):
            line += f"   ({opt['error'][:60]})"
        lines.append(line)
    lines.append("paper: Table 1 (optimized, pushes to the right); two_link constant: section 2.2 LQR/optimized.")
    return "\n".join(lines)


BOUND_LABELS: dict[str, str] = {"exact": "exact", "trajopt": "found", "nlp": "found"}
"""How ``markdown`` labels a bound by its method: ``exact``, a closed form that no controller can beat; ``found``, the
largest push for which the bound NLP found a recovery (``bounds.nlp``), so physics allows at least
that much. Any other method is shown by its own name."""


def markdown(rows: list[dict]) -> str:
    """The README's headline table from ``table1`` rows: per direction, one line per model and foot with the paper,
    LQR, optimized and bound for each push kind. The paper's figures are for the pinned ankle, so they appear on
    pinned rows only; each bound carries its method's label (``BOUND_LABELS``)."""

    def num(x: float | None) -> str:
        return "-" if x is None else f"{x:.4g}"

    def paper_cell(lqr: dict, opt: dict) -> str:
        if opt.get("foot") != "pinned" or opt.get("paper") is None:
            return "-"
        return num(opt["paper"]) + ("" if lqr.get("paper") is None else f" (LQR {num(lqr['paper'])})")

    def bound_cell(opt: dict) -> str:
        if opt.get("bound") is None:
            return "-"
        method = str(opt.get("bound_method"))
        return f"{num(opt['bound'])} ({BOUND_LABELS.get(method, method)})"

    by: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        by.setdefault((r["direction"], r["model"], r["foot"], r["kind"]), {})[r["controller"]] = r
    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    units = {r["kind"]: r["unit"] for r in rows}
    has_traj = any(r["controller"] == TRAJECTORY for r in rows)
    blocks = []
    for d in dict.fromkeys(r["direction"] for r in rows):
        side = "to the right (+x, the paper's Table 1)" if d > 0 else "to the left (-x)"
        lines = [f"Largest push at the head {side}:", "", "| model | foot |", "|---|---|"]
        for kind in kinds:
            lines[2] += f" {kind} ({units[kind]}): paper | LQR | optimized |" + (" trajectory |" if has_traj else "")
            lines[2] += " bound |"
            lines[3] += "---:|---:|---:|---:|" + ("---:|" if has_traj else "")
        for model, foot in dict.fromkeys((m, f) for (dd, m, f, _) in by if dd == d):
            line = f"| {model} | {foot} |"
            for kind in kinds:
                pair = by.get((d, model, foot, kind), {})
                lqr, opt = pair.get("lqr", {}), pair.get("optimized", {})
                line += f" {paper_cell(lqr, opt)} | {num(lqr.get('max'))} | {num(opt.get('max'))} |"
                if has_traj:
                    line += f" {num(pair.get(TRAJECTORY, {}).get('max'))} |"
                line += f" {bound_cell(opt)} |"
            lines.append(line)
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks) + "\n"
