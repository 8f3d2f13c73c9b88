"""Many optimizations: independent continuation chains on a local process pool or a Ray cluster.

A chain is one (model, foot, kind, site, direction). With explicit ``sizes`` it optimizes them in increasing order,
each from the previous optimum (continuation). Without, it finds the table's frontier:

1. the LQR max push L of the chain (``maxpush.bisect_max``, 1%; LQR gains with the paper's desired state), or,
   with ``stiff_joints``, the larger of it and the stiff-joint LQR's max (``optimize.stiff_lqr_gains``);
2. sizes ``START_FRACTIONS`` x L, then growing by ``GROWTH`` until an optimization can no longer keep all five
   cases balanced (or no equilibrium lies within the joint limits), at most ``MAX_GROWTH_STEPS`` times;
3. bisection between the last balanced and the first failed size, each step warm-started from the last balanced
   optimum, until the gap is below ``resolution`` of the size.

Chains run in worker processes (``ProcessPoolExecutor``, default) or Ray tasks (``backend="ray"``). Each finished
entry is sent back through a queue; the driver alone merges it into the table and saves the file atomically, so a
killed run keeps every finished entry (and, under a lock, re-reads the file first, so two drivers extending different
chains of one file do not overwrite each other). A rerun replays each chain: an attempt whose size is already in the
file is read back instead of optimized again (the chain's steps are deterministic), so it resumes where it stopped.
"""

from __future__ import annotations

import queue as queue_mod
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mjbalance.core.equilibrium import NoEquilibriumError
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.errors import MjBalanceError, TableError

START_FRACTIONS = (0.5, 1.0)
"""Entry sizes below the LQR max (fractions of it): the low end of the table and the continuation's start."""
GROWTH = 1.15
"""Ratio between successive sizes above the LQR max while every case still balances."""
MAX_GROWTH_STEPS = 10
"""At most this many growth steps (1.15^10 = 4 x the LQR max)."""
DEFAULT_RESOLUTION = 0.02
"""Frontier bisection stops when the gap is below this fraction of the size."""
MIN_START = {"impulse": 1.0, "constant": 5.0}
"""Smallest first size when LQR balances almost nothing (N.s, N)."""


@dataclass(frozen=True)
class ChainSpec:
    """One continuation chain."""

    model: str
    foot: str
    kind: str
    site: str
    direction: int
    sizes: tuple[float, ...] | None = None
    resolution: float = DEFAULT_RESOLUTION
    lift_from: str | None = None
    """A smaller model whose shipped table entry for the same push, lifted by ``optimize.lift_gains``, joins each
    optimization's starts (four_link from three_link: the shoulder held stiff is three_link's body)."""

    @property
    def key(self) -> str:
        from mjbalance.control.table import chain_key

        return chain_key(self.foot, self.kind, self.site, self.direction)


def _load(model: str, foot: str):
    from mjbalance.core.models import load_model

    return load_model(model, foot=foot)


def _lifted_starts(spec: ChainSpec, bm) -> Callable[[float], dict]:
    """Per size, ``{"lift:<model>": gains}`` from the smaller model's shipped table: its balanced entry at or above
    the size, else its largest (a start only; the optimization decides)."""
    from mjbalance.control.table import foot_key, load_table
    from mjbalance.synthesis.optimize import lift_gains

    assert spec.lift_from is not None  # called only for a spec that lifts
    small = _load(spec.lift_from, spec.foot)
    table = load_table(spec.lift_from)
    entries = table.balanced_entries(foot_key(small), spec.kind, spec.site, spec.direction)
    if not entries:
        raise MjBalanceError(
            f"--lift-from {spec.lift_from}: its table has no balanced {spec.kind} entries at {spec.site} "
            f"(direction {spec.direction:+d}, {spec.foot})"
        )

    def f(size: float) -> dict:
        e = next((e for e in entries if e["size"] >= size - 1e-9), entries[-1])
        return {f"lift:{spec.lift_from}": lift_gains(np.asarray(e["gains"], float), small.joint_names, bm)}

    return f


def run_chain(
    spec: ChainSpec,
    known: dict[float, dict],
    state: dict,
    sink: Callable[[tuple], None],
    config_kwargs: dict,
    extra_penalty=None,
) -> None:
    """Run one chain; every finished attempt goes to ``sink(("entry", key, record))``.

    ``known`` maps rounded sizes to records already in the file (replayed, not recomputed).
    """
    from mjbalance.control.table import SIZE_DECIMALS, foot_key
    from mjbalance.core.recovery import bisect_max, lqr_gains_for
    from mjbalance.synthesis.optimize import OptimizeConfig, OptimizeResult, optimize_gains, stiff_lqr_gains

    bm = _load(spec.model, spec.foot)
    cfg = OptimizeConfig(**config_kwargs)
    fk = foot_key(bm)
    optimize: Callable[..., OptimizeResult] = optimize_gains
    if cfg.optimizer in ("exact", "shooting"):
        from mjbalance.synthesis.exact import optimize_exact

        optimize = optimize_exact
    best: dict = {"gains": None}

    lifted = _lifted_starts(spec, bm) if spec.lift_from else None

    def attempt(size: float) -> dict | None:
        size = round(float(size), SIZE_DECIMALS)
        if size in known:
            rec = known[size]
        else:
            push = Push(spec.kind, size, spec.direction, spec.site)
            extra = lifted(size) if lifted else None
            try:
                r = optimize(bm, push, start_gains=best["gains"], config=cfg, extra_penalty=extra_penalty,
                             extra_starts=extra)  # fmt: skip
            except NoEquilibriumError as e:
                sink(("note", spec.key, {"stop_reason": str(e), "size": size}))
                return None
            rec = {
                "foot": fk, "kind": spec.kind, "site": spec.site, "direction": spec.direction, "size": size,
                "unit": PUSH_UNITS[spec.kind], **r.record(),
            }  # fmt: skip
            sink(("entry", spec.key, rec))
        if rec.get("all_balanced"):
            best["gains"] = np.asarray(rec["gains"], float)
        return rec

    if spec.sizes is not None:
        # continuation from the file: start from the largest balanced entry below the first size, if any
        below = [r for sz, r in known.items() if r.get("all_balanced") and sz < min(spec.sizes)]
        if below:
            best["gains"] = np.asarray(max(below, key=lambda r: r["size"])["gains"], float)
        for s in sorted(spec.sizes):
            attempt(s)
        sink(("done", spec.key, {"stop_reason": "explicit sizes"}))
        return

    lqr_max = state.get("lqr_max")
    if lqr_max is None:
        gains_for = lqr_gains_for(bm, spec.kind, spec.site, spec.direction)
        lqr_max, _, _ = bisect_max(bm, spec.kind, spec.site, spec.direction, gains_for, 0.01,
                                   horizon_s=cfg.verify_horizon_s)  # fmt: skip
        sink(("note", spec.key, {"lqr_max": lqr_max}))
    base = max(float(lqr_max), MIN_START[spec.kind])
    if cfg.stiff_joints:
        # the chain starts at the better LQR's max: with a stiff knee, LQR may keep 25x more (three_link, -x)
        stiff_max = state.get("stiff_lqr_max")
        if stiff_max is None:
            gains_for = lqr_gains_for(bm, spec.kind, spec.site, spec.direction,
                                      gains=stiff_lqr_gains(bm, cfg.stiff_joints))  # fmt: skip
            stiff_max, _, _ = bisect_max(bm, spec.kind, spec.site, spec.direction, gains_for, 0.01,
                                         horizon_s=cfg.verify_horizon_s)  # fmt: skip
            sink(("note", spec.key, {"stiff_lqr_max": stiff_max}))
        base = max(base, float(stiff_max))
    last_ok, first_bad, reason = None, None, None
    for f in START_FRACTIONS:
        rec = attempt(base * f)
        if rec is None:
            reason = "no equilibrium within the joint limits"
            first_bad = base * f
            break
        if rec["all_balanced"]:
            last_ok = rec["size"]
        else:
            first_bad = rec["size"]
            break
    size = base
    steps = 0
    while first_bad is None and steps < MAX_GROWTH_STEPS:
        size *= GROWTH
        steps += 1
        rec = attempt(size)
        if rec is None:
            first_bad, reason = round(size, 4), "no equilibrium within the joint limits"
        elif rec["all_balanced"]:
            last_ok = rec["size"]
        else:
            first_bad = rec["size"]
    if first_bad is None:
        reason = f"still balanced after {MAX_GROWTH_STEPS} growth steps"
    elif reason is None:
        reason = "optimization could not keep all cases balanced"
    lo = last_ok or 0.0
    hi = first_bad
    while hi is not None and lo > 0 and hi - lo > spec.resolution * lo:
        mid = 0.5 * (lo + hi)
        rec = attempt(mid)
        if rec is not None and rec["all_balanced"]:
            lo = rec["size"]
        else:
            hi = round(mid, 4)
    sink(("done", spec.key, {"largest_balanced": lo or None, "smallest_failed": hi, "stop_reason": reason}))


# --- the driver ---------------------------------------------------------------------------------------------------


def plan_chains(
    model: str,
    feet: Sequence[str] = ("pinned", "contact"),
    kinds: Sequence[str] = ("impulse", "constant"),
    sites: Sequence[str] = ("head", "chest"),
    directions: Sequence[int] = (1, -1),
    sizes: Sequence[float] | None = None,
    resolution: float = DEFAULT_RESOLUTION,
    lift_from: str | None = None,
) -> list[ChainSpec]:
    """Chains in the order they should run: sites, then feet, kinds and directions (head chains first)."""
    out = []
    for site in sites:
        for foot in feet:
            for kind in kinds:
                for d in directions:
                    out.append(ChainSpec(model, foot, kind, site, int(d), None if sizes is None else
                                         tuple(float(s) for s in sizes), resolution, lift_from))  # fmt: skip
    return out


def _open_table(model: str, out: Path, config_kwargs: dict):
    from mjbalance.control.table import PushTable, load_table
    from mjbalance.synthesis.optimize import OptimizeConfig

    settings = {
        "horizon_s": OptimizeConfig(**config_kwargs).horizon_s,
        "optimize": OptimizeConfig(**config_kwargs).describe(),
        "choices": choices_text(),
    }
    if out.exists():
        t = load_table(model, out)
        if abs(t.doc.get("horizon_s", -1) - settings["horizon_s"]) > 1e-12:
            raise TableError(
                f"{out} was made with horizon {t.doc.get('horizon_s')} s, not {settings['horizon_s']} s; "
                "use another --out or the same --horizon"
            )
        return t
    t = PushTable.new(model, settings)
    t.path = out
    return t


def choices_text() -> dict:
    """The paper's open choices, in words, stored in every table."""
    from mjbalance.control import table
    from mjbalance.core import equilibrium
    from mjbalance.synthesis import optimize

    def first_para(doc: str | None, marker: str) -> str:
        doc = doc or ""
        i = doc.find(marker)
        return " ".join(doc[i:].split("\n\n")[0].split()) if i >= 0 else ""

    return {
        "cases_cost_penalty_optimizer": " ".join((optimize.__doc__ or "").split()),
        "multi_link_equilibrium": first_para(equilibrium.__doc__, "- Constant push, more links"),
        "lookup": first_para(table.__doc__, "**Lookup rule.**"),
        "sweep": " ".join((__doc__ or "").split("\n\n")[1].split()),
    }


def sweep(
    specs: Sequence[ChainSpec],
    out: str | Path,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    config_kwargs: dict | None = None,
    progress: Callable[[dict], None] | None = None,
    extra_penalty=None,
    rerun_done: bool = False,
) -> dict:
    """Run the chains (all of one model), merge every entry into ``out`` as it arrives; returns a summary.

    A frontier chain the file marks done is skipped, unless ``rerun_done``: then it runs again under the current
    settings (recorded in its ``extensions``; sizes already in the file are read back), its frontier replaced by
    the new run's. Use it when a new kind of start can move a finished chain's frontier."""
    from mjbalance.control.table import SIZE_DECIMALS
    from mjbalance.synthesis.optimize import OptimizeConfig

    if not specs:
        raise MjBalanceError("nothing to optimize (no chains)")
    models = {s.model for s in specs}
    if len(models) != 1:
        raise MjBalanceError("one sweep writes one model's table; run one per model")
    model = models.pop()
    if backend not in ("local", "ray"):
        raise MjBalanceError(f"unknown backend {backend!r}; valid: local, ray")
    if workers < 1:
        raise MjBalanceError(f"--workers must be >= 1, got {workers}")
    config_kwargs = dict(config_kwargs or {})
    out = Path(out)
    if not out.parent.is_dir():  # the lock file and the table go there; refused before any work
        raise MjBalanceError(f"cannot write {out}: the folder {str(out.parent)!r} does not exist")
    table = _open_table(model, out, config_kwargs)
    for foot in sorted({s.foot for s in specs}):
        table.add_fingerprint(_load(model, foot))

    todo = []
    for s in specs:
        st = table.chains.setdefault(s.key, {})
        lift = {"lift_from": s.lift_from} if s.lift_from else {}
        rerun = rerun_done and s.sizes is None and "settings" in st
        if rerun or (s.sizes is not None and "settings" in st):
            sizes = None if s.sizes is None else list(s.sizes)
            ext: dict[str, Any] = {"optimize": OptimizeConfig(**config_kwargs).describe(), "sizes": sizes, **lift}
            if rerun:
                ext["rerun"] = True
            if ext not in st.setdefault("extensions", []):
                st["extensions"].append(ext)
        if rerun and st.get("done"):
            st["done"] = False  # an interrupted rerun is resumed by a plain rerun
            for k in ("largest_balanced", "smallest_failed", "stop_reason"):
                st.pop(k, None)
        st.setdefault("settings", {"optimize": OptimizeConfig(**config_kwargs).describe(), "resolution": s.resolution,
                                   "sizes": None if s.sizes is None else list(s.sizes), **lift})  # fmt: skip
        if st.get("done") and s.sizes is None:
            continue
        known = {
            round(float(e["size"]), SIZE_DECIMALS): e
            for e in table.entries
            if e["foot"] == s.foot and e["kind"] == s.kind and e["site"] == s.site
            and int(e["direction"]) == s.direction
        }  # fmt: skip
        todo.append((s, known, st))
    _save_merged(table, out, [], {s.key for s in specs})
    counts = {"entries_written": 0, "chains": len(todo), "chains_done": 0, "skipped_done": len(specs) - len(todo)}
    t0 = time.perf_counter()

    mine_entries: list[dict] = []
    mine_chains: set[str] = {s.key for s, _, _ in todo}

    def handle(msg: tuple) -> None:
        kind, key, payload = msg
        st = table.chains.setdefault(key, {})
        if kind == "entry":
            table.put_entry(payload)
            counts["entries_written"] += 1
            st.setdefault("attempts", [])
            if payload["size"] not in st["attempts"]:
                st["attempts"].append(payload["size"])
        elif kind == "note":
            st.update({k: v for k, v in payload.items() if k != "size"})
        elif kind == "done":
            st.update(payload)
            st["done"] = True
            counts["chains_done"] += 1
        if kind == "entry":
            mine_entries.append(payload)
        mine_chains.add(key)
        _save_merged(table, out, mine_entries, mine_chains)
        if progress:
            progress({"kind": kind, "chain": key, **counts, "cost": payload.get("cost"),
                      "size": payload.get("size"), "all_balanced": payload.get("all_balanced")})  # fmt: skip

    if not todo:
        return {"out": str(out), **counts, "wall_time_s": 0.0}
    if backend == "local":
        _run_local(todo, workers, config_kwargs, handle, extra_penalty)
    else:
        _run_ray(todo, workers, address, config_kwargs, handle, extra_penalty)
    return {"out": str(out), **counts, "wall_time_s": round(time.perf_counter() - t0, 2)}


def _save_merged(table, out: Path, mine_entries: list[dict], mine_chains: set[str]) -> None:
    """Save ``table`` so that another driver writing the same file meanwhile loses nothing: under a lock, the file
    is read again, this driver's entries and chains are put on top of it, and the result replaces it atomically."""
    import fcntl

    from mjbalance.control.table import load_table

    lock = out.with_name(f".{out.name}.lock")
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            if out.exists():
                disk = load_table(table.model, out, check_fingerprints=False)
                for e in mine_entries:
                    disk.put_entry(e)
                for key in mine_chains:
                    disk.chains[key] = table.chains.get(key, {})
                for foot, fp in table.doc["fingerprints"].items():
                    disk.doc["fingerprints"].setdefault(foot, fp)
                table.doc["entries"] = disk.entries
                table.doc["chains"] = disk.chains
                table.doc["fingerprints"] = disk.doc["fingerprints"]
            table.save(out)
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


class _QueueSink:
    def __init__(self, q) -> None:
        self.q = q

    def __call__(self, msg: tuple) -> None:
        self.q.put(msg)


def _chain_task(spec, known, state, q, config_kwargs, extra_penalty) -> str:
    run_chain(spec, known, state, _QueueSink(q), config_kwargs, extra_penalty)
    return spec.key


def _drain(q, handle, block_s: float) -> bool:
    try:
        msg = q.get(timeout=block_s)
    except queue_mod.Empty:
        return False
    handle(msg)
    return True


def _run_local(todo, workers, config_kwargs, handle, extra_penalty) -> None:
    if workers == 1:
        for spec, known, st in todo:
            run_chain(spec, known, st, handle, config_kwargs, extra_penalty)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        q = manager.Queue()
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = [pool.submit(_chain_task, s, k, st, q, config_kwargs, extra_penalty) for s, k, st in todo]
            while not all(f.done() for f in futures):
                _drain(q, handle, 0.2)
            while _drain(q, handle, 0.05):
                pass
            for f in futures:
                f.result()


def _run_ray(todo, workers, address, config_kwargs, handle, extra_penalty) -> None:
    try:
        import ray
        from ray.util.queue import Queue
    except ImportError:
        raise MjBalanceError("the ray backend needs ray: pip install 'mjbalance[ray]'") from None
    started = False
    if not ray.is_initialized():
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                 log_to_driver=False)  # fmt: skip
        started = True
    try:
        q = Queue()
        task = ray.remote(num_cpus=1)(_chain_task)
        refs = [task.remote(s, k, st, q, config_kwargs, extra_penalty) for s, k, st in todo]
        pending = list(refs)
        while pending:
            _, pending = ray.wait(pending, timeout=0.2)
            while _drain(q, handle, 0.01):
                pass
        while _drain(q, handle, 0.05):
            pass
        ray.get(refs)
    finally:
        if started:
            ray.shutdown()


def frontier_summary(table) -> list[dict]:
    """One row per chain: the frontier and the LQR max."""
    rows = []
    for key in sorted(table.chains):
        foot, kind, site, d = key.split("/")
        rows.append({"chain": key, **table.frontier(foot, kind, site, int(d))})
    return rows


def recheck(specs: Sequence[ChainSpec], out: str | Path, config_kwargs: dict | None = None) -> dict:
    """Verify again every entry of the chains in ``specs`` that is in ``out``, under the current check
    (``OptimizeConfig``: its five cases over ``verify_horizon_s`` to rest, and the closed-loop radius within
    ``max_radius``), without optimizing. Each entry's ``all_balanced``, ``fail_reasons`` and ``closed_loop_radius``
    are replaced, the flag it had before is kept as ``optimized_balanced`` and the check's settings as ``rechecked``.
    The table is saved once, under the same lock as ``sweep``. Returns counts and the entries whose flag changed."""
    from mjbalance.control.table import foot_key, load_table
    from mjbalance.synthesis.optimize import OptimizeConfig, push_cases, verify_gains

    cfg = OptimizeConfig(**(config_kwargs or {}))
    out = Path(out)
    if not specs:
        raise MjBalanceError("recheck needs at least one chain")
    table = load_table(specs[0].model, out)
    settings = {"verify_horizon_s": cfg.verify_horizon_s, "rest_window_s": cfg.rest_window_s,
                "max_radius": cfg.max_radius}  # fmt: skip
    updated: list[dict] = []
    changed: list[dict] = []
    for s in specs:
        bm = _load(s.model, s.foot)
        fk = foot_key(bm)
        for e in table.entries:
            if (e["foot"], e["kind"], e["site"], int(e["direction"])) != (fk, s.kind, s.site, s.direction):
                continue
            push = Push(s.kind, float(e["size"]), s.direction, s.site)
            try:
                cases = push_cases(bm, push)
            except NoEquilibriumError:
                continue
            balanced, reasons, radius = verify_gains(bm, np.asarray(e["gains"], float), cases, cfg)
            new = dict(e)
            new.setdefault("optimized_balanced", bool(e.get("all_balanced")))
            new.update(all_balanced=balanced, fail_reasons=reasons, closed_loop_radius=radius,
                       rechecked=settings)  # fmt: skip
            updated.append(new)
            if new["all_balanced"] != bool(e.get("all_balanced")):
                changed.append({"chain": s.key, "size": e["size"], "all_balanced": new["all_balanced"],
                                "fail_reasons": reasons, "closed_loop_radius": radius})  # fmt: skip
    _save_merged(table, out, updated, set())
    return {"checked": len(updated), "changed": changed, "settings": settings}
