"""The bound of a row: exact for one_link, otherwise the bound NLP's optimum read from the shipped cache.

Multi-link bounds (``rows.compute_row``: the NLP at the full limits, its reserve twin replayed in ``core.sim``) are
cached in ``data/limits_cache.json``, keyed by model, foot, model fingerprint, push, and ``rows.config_key`` (the
NLP and certificate settings), for one MuJoCo version; their certificates ship as ``data/bounds/<row>.npz``. A
row that is missing is computed on request (``allow_compute``); ``compute_rows`` fills many, resumably.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import mujoco

from mjbalance import constants as C
from mjbalance.analysis.bounds.exact import KINDS, Bound, exact_one_link
from mjbalance.analysis.bounds.nlp import BoundNlpConfig
from mjbalance.analysis.bounds.rows import (
    BOUNDS_DIR,
    ROW_CERT,
    ROW_NLP,
    RowKey,
    compute_row,
    config_key,
    needs_recertify,
    recertify,
)
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_json

CACHE_PATH = C.DATA_DIR / "limits_cache.json"
"""The shipped NLP bounds (ignored under another MuJoCo version; an entry whose model fingerprint or settings
differ is not found); it ships with the package (``data/*.json``)."""
METHODS = ("auto", "exact", "nlp")


def cache_key(bm: BalanceModel, kind: str, site: str, direction: int, nlp_config: BoundNlpConfig = ROW_NLP) -> str:
    """The cache key of one row: model, foot, fingerprint, push and settings."""
    return (f"{bm.name}|{bm.foot_variant}|{bm.fingerprint}|{kind}|{site}|{direction:+d}|"
            f"{config_key(nlp_config, ROW_CERT)}")  # fmt: skip


def read_entries(path: Path | None = None) -> dict[str, Any]:
    """The cache's entries (``{}`` when the file is missing, unreadable or from another MuJoCo version)."""
    try:
        data = json.loads(Path(path or CACHE_PATH).read_text())
    except (OSError, ValueError):
        return {}
    if data.get("mujoco_version") != mujoco.__version__:
        return {}
    return data.get("entries", {})


def bounds_dir_for(cache_path: Path | None) -> Path:
    """Where the certificates of a cache file live: ``bounds/`` beside it."""
    return BOUNDS_DIR if cache_path is None else Path(cache_path).parent / "bounds"


def certificate_path(bound: Bound, cache_path: Path | None = None) -> Path | None:
    """The npz of an NLP bound's certificate, or None (exact bounds have none)."""
    name = bound.details.get("certificate")
    return None if name is None else bounds_dir_for(cache_path) / name


def _check(bm: BalanceModel, kind: str, site: str, direction: int, method: str) -> None:
    if kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
    if direction not in (1, -1):
        raise MjBalanceError(f"direction must be +1 or -1, got {direction!r}")
    if method not in METHODS:
        raise MjBalanceError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    bm.push_point(site)  # validates the site for this model


def viability_bound(
    bm: BalanceModel,
    kind: str,
    site: str,
    direction: int = 1,
    *,
    method: str = "auto",
    nlp_config: BoundNlpConfig = ROW_NLP,
    use_cache: bool = True,
    cache_path: Path | None = None,
    allow_compute: bool = False,
    refresh: bool = False,
) -> Bound:
    """The best estimate of the largest push of ``kind`` at ``site`` toward ``direction`` that physics lets ``bm``
    recover (exact for one_link; the NLP's optimum, a recovery found, for the others).

    Args:
        bm: the model; its foot variant decides whether the CoP and friction constraints apply.
        kind: ``impulse`` (0.1 s, N.s) or ``constant`` (from t = 0 on, N).
        site: a push site (``head``, ``chest``...) or ``BODY+HEIGHT``.
        direction: +1 (toward +x) or -1.
        method: ``auto`` (exact for one_link, nlp otherwise), ``exact`` or ``nlp`` (one_link too, as a check).
        nlp_config: the NLP's settings (another horizon is another cache key).
        use_cache: read and write the cache (``limits_cache.json``).
        cache_path: another cache file (tests); its certificates go to ``bounds/`` beside it.
        allow_compute: compute a missing row (seconds to minutes on one core); by default a missing row raises
            ``MjBalanceError``, so that a table of many bounds stays fast.
        refresh: compute the row again even if cached, and replace it.
    """
    _check(bm, kind, site, direction, method)
    if method == "exact" or (method == "auto" and bm.n_joints == 1):
        return exact_one_link(bm, kind, site, direction)
    key = cache_key(bm, kind, site, direction, nlp_config)
    entry = read_entries(cache_path).get(key) if use_cache and not refresh else None
    if entry is not None:
        return Bound(**entry)
    if not (allow_compute or refresh):
        raise MjBalanceError(
            f"no cached {kind} bound for {bm.name} ({bm.foot_variant}, fingerprint {bm.fingerprint}) at {site} "
            f"toward {'+' if direction > 0 else '-'}x; compute it with: mjbalance limits --model {bm.name} "
            f"--foot {bm.foot_variant} --kind {kind} --site {site} --direction {'+' if direction > 0 else '-'}"
        )
    row = RowKey(bm.name, bm.foot_variant, kind, site, direction)
    entry = compute_row(row, nlp_config, ROW_CERT, bounds_dir_for(cache_path) if use_cache else None)
    if use_cache:
        try:
            store_entry(cache_path, key, entry)
        except OSError:
            pass  # a read-only install still computes; it just does not remember
    return Bound(**entry)


def store_entry(path: Path | None, key: str, entry: dict[str, Any]) -> None:
    """Add one row to the cache: under a lock, re-read the file and replace it atomically, so that processes
    computing different rows at once lose none."""
    import fcntl

    path = Path(path or CACHE_PATH)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.with_name(f".{path.name}.lock")
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            entries = read_entries(path)
            entries[key] = entry
            atomic_write_json(path, {"mujoco_version": mujoco.__version__, "entries": dict(sorted(entries.items()))})
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def prune_stale(path: Path | None = None, nlp_config: BoundNlpConfig = ROW_NLP) -> list[str]:
    """Drop the entries of another recipe (their settings hash is not ``config_key``'s: no row can find them).
    Under the same lock as ``store_entry``; returns the keys dropped."""
    import fcntl

    path = Path(path or CACHE_PATH)
    if not path.exists():
        return []
    lock = path.with_name(f".{path.name}.lock")
    settings = config_key(nlp_config, ROW_CERT)
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            entries = read_entries(path)
            stale = [k for k in entries if k.rsplit("|", 1)[-1] != settings]
            if stale:
                kept = {k: v for k, v in entries.items() if k not in stale}
                atomic_write_json(path, {"mujoco_version": mujoco.__version__, "entries": dict(sorted(kept.items()))})
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
    return stale


def _compute_one(row: RowKey, nlp_config: BoundNlpConfig, bounds_dir: Path) -> dict[str, Any]:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return compute_row(row, nlp_config, ROW_CERT, bounds_dir)


def compute_rows(
    rows: Sequence[RowKey],
    *,
    workers: int = 2,
    refresh: bool = False,
    nlp_config: BoundNlpConfig = ROW_NLP,
    cache_path: Path | None = None,
    progress: Callable[[RowKey, dict[str, Any] | None, str | None], None] | None = None,
    recertify_all: bool = False,
) -> dict[RowKey, dict[str, Any]]:
    """Compute the rows not yet cached (all of them with ``refresh``) in ``workers`` processes, storing each in
    the cache as it finishes (a killed run resumes where it stopped); then certify again, with the larger reserves
    of ``rows.RESERVE_LADDER``, every row whose certificate did not replay (``recertify_all``: also every row that
    needed a larger reserve than the ladder's first, from the first again). Returns every row's entry (cached or
    new); a row that failed is reported to ``progress(row, None, error)`` and left out."""
    if workers < 1:
        raise MjBalanceError(f"workers must be >= 1, got {workers}")
    models = {r.model: load_model(r.model, foot=r.foot) for r in rows if r.foot == "pinned"}
    keys = {}
    for r in rows:
        bm = models.get(r.model) if r.foot == "pinned" else None
        bm = bm or load_model(r.model, foot=r.foot)
        _check(bm, r.kind, r.site, r.direction, "nlp")
        keys[r] = cache_key(bm, r.kind, r.site, r.direction, nlp_config)
    have = read_entries(cache_path)
    out = {r: have[k] for r, k in keys.items() if k in have and not refresh}
    # pinned before contact, head rows (Table 1 reads them) before chest rows, the smaller models (faster) first
    todo = sorted((r for r in rows if r not in out),
                  key=lambda r: (r.foot != "pinned", r.site != "head", C.MODEL_NAMES.index(r.model)))  # fmt: skip
    bounds_dir = bounds_dir_for(cache_path)

    def done(r: RowKey, entry: dict[str, Any] | None, err: str | None) -> None:
        if entry is not None:
            store_entry(cache_path, keys[r], entry)
            out[r] = entry
        if progress is not None:
            progress(r, entry, err)

    if workers == 1 or len(todo) <= 1:
        for r in todo:
            try:
                entry = _compute_one(r, nlp_config, bounds_dir)
            except Exception as e:  # one failed row (a solver error too) must not stop the others
                done(r, None, f"{type(e).__name__}: {e}")
            else:
                done(r, entry, None)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_compute_one, r, nlp_config, bounds_dir): r for r in todo}
            for fut in as_completed(futures):
                r = futures[fut]
                try:
                    entry = fut.result()
                except Exception as e:  # one failed row (a solver error too) must not stop the others
                    done(r, None, f"{type(e).__name__}: {e}")
                else:
                    done(r, entry, None)
    # a cached row whose certificate did not replay: certified again with the larger reserves (full solves kept)
    for r in [r for r in rows if r in out and needs_recertify(out[r], recertify_all)]:
        try:
            entry = recertify(out[r], bounds_dir, nlp_config, from_smallest=recertify_all)
        except Exception as e:  # noqa: BLE001 - reported, the row keeps its entry
            if progress is not None:
                progress(r, None, f"recertify: {type(e).__name__}: {e}")
            continue
        if entry is not out[r]:
            done(r, entry, None)
    return {r: out[r] for r in rows if r in out}


__all__ = ["CACHE_PATH", "METHODS", "bounds_dir_for", "cache_key", "certificate_path", "compute_rows",
           "prune_stale", "read_entries", "store_entry", "viability_bound"]  # fmt: skip
