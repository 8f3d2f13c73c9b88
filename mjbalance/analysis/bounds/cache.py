"""The bound of a row, exact or from the cache of shooting certificates.

Multi-link results are cached in ``data/limits_cache.json``, keyed by model fingerprint, MuJoCo version and the
method's configuration and version, and recomputed (on request) when any of them differ.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import mujoco
import mujoco.batch

from mjbalance import constants as C
from mjbalance.analysis.bounds.exact import KINDS, Bound, exact_one_link
from mjbalance.analysis.bounds.shooting import (
    CONTROLLER_CONFIG,
    OTHER_CERTIFICATES,
    TrajoptConfig,
    trajopt_bound,
)
from mjbalance.core.models import BalanceModel
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_json

CACHE_PATH = C.DATA_DIR / "limits_cache.json"
"""Cached trajectory-optimization bounds (recomputed when the model fingerprint or MuJoCo version differ); it ships
with the package (``data/*.json``)."""


def _cache_key(bm: BalanceModel, kind: str, site: str, direction: int, cfg: TrajoptConfig) -> str:
    return f"{bm.name}|{bm.foot_variant}|{bm.fingerprint}|{kind}|{site}|{direction:+d}|{cfg.key()}"


def _read_cache(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if data.get("mujoco_version") != mujoco.__version__:
        return {}
    return data.get("entries", {})


def viability_bound(
    bm: BalanceModel,
    kind: str,
    site: str,
    direction: int = 1,
    *,
    method: str = "auto",
    config: TrajoptConfig | None = None,
    use_cache: bool = True,
    cache_path: Path | None = None,
    allow_compute: bool = False,
    refresh: bool = False,
) -> Bound:
    """The largest push of ``kind`` at ``site`` in ``direction`` that any controller could recover on ``bm``.

    Args:
        bm: the model; its foot variant decides whether the CoP and friction constraints apply.
        kind: ``impulse`` (0.1 s, N.s) or ``constant`` (from t = 0 on, N).
        site: a push site (``head``, ``chest``...) or ``BODY+HEIGHT``.
        direction: +1 (toward +x) or -1.
        method: ``auto`` (exact for one_link, trajopt otherwise), ``exact`` or ``trajopt``.
        config: the trajectory optimization's settings; default ``CONTROLLER_CONFIG``, and then any other
            certificate already in the cache for this push (``OTHER_CERTIFICATES``) counts too if its optimum
            replays balanced in ``mjbalance.core.sim`` on this foot: the bound is the largest push that any of them
            recovers (``details["certificates"]`` lists them all).
        use_cache: read and write the trajopt cache (``limits_cache.json``).
        cache_path: another cache file (tests).
        allow_compute: run the trajectory optimization (minutes per bound on one core) when the bound is not cached;
            by default (with ``method="auto"``) an uncached trajopt bound raises ``MjBalanceError``, so that a table
            of many bounds stays fast; ``method="trajopt"`` always computes what is not cached.
        refresh: compute the trajopt bound again even if cached (after the tables changed, the controller start
            may start higher); the cache keeps whichever of the two certificates recovers the larger push (both
            are trajectories that keep balance, so the older one stays valid).
    """
    if kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
    if direction not in (1, -1):
        raise MjBalanceError(f"direction must be +1 or -1, got {direction!r}")
    bm.push_point(site)  # validates the location
    if method not in ("auto", "exact", "trajopt"):
        raise MjBalanceError(f"unknown method {method!r}; valid: auto, exact, trajopt")
    if method == "exact" or (method == "auto" and bm.n_joints == 1):
        return exact_one_link(bm, kind, site, direction)
    path = cache_path or CACHE_PATH
    if config is None:
        bound = viability_bound(bm, kind, site, direction, method=method, config=CONTROLLER_CONFIG,
                                use_cache=use_cache, cache_path=cache_path, allow_compute=allow_compute,
                                refresh=refresh)  # fmt: skip
        certificates = [{"config_key": CONTROLLER_CONFIG.key(), "start": "controller", "bound": bound.bound}]
        if use_cache:
            cached = _read_cache(path)
            for other in OTHER_CERTIFICATES:
                entry = cached.get(_cache_key(bm, kind, site, direction, other))
                if entry is None:
                    continue
                # the same standard as replay_accept: its optimum must keep balance replayed on this foot
                replayed = entry["details"].get("verification", {}).get(bm.foot_variant, {}).get("balanced", False)
                certificates.append({"config_key": other.key(), "start": "knot_lqr", "bound": entry["bound"],
                                     "replay_balanced": bool(replayed)})  # fmt: skip
                if replayed and entry["bound"] > bound.bound:
                    bound = Bound(**entry)
        return dataclasses.replace(bound, details={**bound.details, "certificates": certificates})
    key = _cache_key(bm, kind, site, direction, config)
    entry = _read_cache(path).get(key) if use_cache else None
    if entry is not None and not refresh:
        return Bound(**entry)
    if not (allow_compute or refresh) and method == "auto":
        raise MjBalanceError(
            f"no cached {kind} bound for {bm.name} ({bm.foot_variant}, fingerprint {bm.fingerprint}) at {site}; "
            f"compute it with: mjbalance limits --model {bm.name} --kind {kind} --site {site}"
        )
    bound = trajopt_bound(bm, kind, site, direction, config)
    if entry is not None and entry["bound"] >= bound.bound:
        return Bound(**entry)  # refreshed, and the cached certificate still recovers more
    if use_cache:
        try:
            _store(path, key, bound)
        except OSError:
            pass  # a read-only install still computes; it just does not remember
    return bound


def _store(path: Path, key: str, bound: Bound) -> None:
    """Add one bound to the cache: under a lock, re-read the file and replace it atomically, so that processes
    computing different bounds at once lose none."""
    import fcntl

    lock = path.with_name(f".{path.name}.lock")
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            entries = _read_cache(path)
            entries[key] = bound.to_json()
            atomic_write_json(path, {"mujoco_version": mujoco.__version__, "entries": entries})
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
