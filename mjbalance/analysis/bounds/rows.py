"""One shipped bound row computed end to end: the NLP optimum at the full limits, its reserve twin and the replay.

A row is a model, foot, push kind, site and direction. ``compute_row``:

1. solves the full-limit NLP (``nlp.BoundNlp``) from the zero and the LQR-rollout starts (``ROW_NLP.starts``);
   the best feasible optimum of these two is ``bound_zero_lqr``, the figure that no controller may exceed;
2. solves it again from the rollout of the best verified controller (the push table's largest balanced entry at
   that size, simulated in ``core.sim``), reported as the ``controller`` start; the ``bound`` is the best feasible
   optimum over all three starts;
3. solves the NLP with the reserve (``ROW_CERT``: a fraction of every torque limit, a margin inside every joint
   range) from the start that won step 1, and replays that trajectory in ``core.sim`` on the shipped model with
   the tracking controller (``certificate.tracking_controller``): ``replayed`` is the suite's own verdict,
   balanced and at rest.

The certified trajectory is written as an npz (``certificate.save_certificate``) next to the cache, so that it can
be replayed and rendered later (``replay_certificate``) without building the NLP again.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from mjbalance import constants as C
from mjbalance.analysis.bounds.certificate import (
    Certificate,
    CertificateConfig,
    TrackingController,
    load_certificate,
    replay,
    save_certificate,
    tracking_controller,
)
from mjbalance.analysis.bounds.chain import PlanarChain, build_chain
from mjbalance.analysis.bounds.nlp import UNITS, BoundNlp, BoundNlpConfig
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import SimConfig, push_schedule, simulate
from mjbalance.errors import MjBalanceError

METHOD = "nlp"
"""The ``Bound.method`` of an NLP row."""
METHOD_VERSION = 2
"""Bumped when the row's recipe changes (it enters the cache key). 2: the NLP's substep accelerations as velocity
increments, the push moment's posture from the node state."""
ROW_NLP = BoundNlpConfig(
    horizon_s=3.0,
    torque_reserve=0.0,
    range_reserve_rad=0.0,
    torque_weight=1e-6,
    cop_margin_m=0.005,
    friction_margin=0.05,
    starts=("zero", "lqr"),
    max_iter=3000,
    tol=1e-8,
    feasibility_tol=1e-6,
    ipopt_options=(
        ("linear_solver", "mumps"),
        ("hessian_approximation", "exact"),
        ("mu_strategy", "adaptive"),
        ("mumps_mem_percent", 20),
    ),
)
"""The shipped rows' NLP, every setting spelled out (the rows keep these settings, and their cache keys, whatever
the defaults become): 3 s horizon, zero and LQR starts, full limits (``compute_row`` sets the reserves)."""
ROW_CERT = CertificateConfig(torque_reserve=0.05, range_reserve_rad=0.02, settle_s=2.0, rest_window_s=1.0,
                             state_weight=1.0, torque_weight=C.TORQUE_COST_WEIGHT)  # fmt: skip
"""The shipped rows' reserve (5 % of torque, 0.02 rad of range) and replay (2 s more, at rest over the last 1 s;
the tracker's LQR weights), every setting spelled out."""
RESERVE_LADDER: tuple[CertificateConfig, ...] = (ROW_CERT, replace(ROW_CERT, torque_reserve=0.10,
                                                                    range_reserve_rad=0.05))  # fmt: skip
"""The reserves tried in turn until the replay keeps balance (the tracker needs more room on some rows)."""
BOUNDS_DIR = C.DATA_DIR / "bounds"
"""Where the certificates (one npz per row) ship."""
MULTI_LINK = tuple(m for m in C.MODEL_NAMES if m != "one_link")


@dataclass(frozen=True)
class RowKey:
    """What one bound is of."""

    model: str
    foot: str
    kind: str
    site: str
    direction: int

    @property
    def name(self) -> str:
        """File-name form, e.g. ``two_link-pinned-impulse-head-p``."""
        return f"{self.model}-{self.foot}-{self.kind}-{self.site}-{'p' if self.direction > 0 else 'm'}"


def config_key(nlp_config: BoundNlpConfig = ROW_NLP, cert_config: CertificateConfig = ROW_CERT) -> str:
    """A short hash of everything that decides a row's numbers besides the model and MuJoCo: the recipe's version
    and every NLP and certificate setting."""
    doc = {"method": METHOD, "version": METHOD_VERSION, "nlp": asdict(nlp_config), "cert": asdict(cert_config)}
    return hashlib.sha1(json.dumps(doc, sort_keys=True, default=list).encode()).hexdigest()[:12]


def shipped_rows(models: tuple[str, ...] = MULTI_LINK, table_dir: Path | None = None) -> list[RowKey]:
    """Every row the suite ships a bound for: each model x pinned/contact x impulse/constant x +x/-x at the head,
    and at the chest where the model's push table has entries for that foot, kind and direction."""
    from mjbalance.control.table import load_table

    rows = []
    for model in models:
        table = load_table(model, None if table_dir is None else Path(table_dir) / f"{model}.json")
        have = {(e["foot"], e["kind"], e["site"], int(e["direction"])) for e in table.entries}
        for foot in ("pinned", "contact"):
            for kind in ("impulse", "constant"):
                for d in (1, -1):
                    rows.append(RowKey(model, foot, kind, "head", d))
                    if (foot, kind, "chest", d) in have:
                        rows.append(RowKey(model, foot, kind, "chest", d))
    return rows


def best_controller_size(bm: BalanceModel, kind: str, site: str, direction: int,
                         table_path: Path | None = None) -> float | None:  # fmt: skip
    """The push table's largest balanced entry size for this row (a verified recovery, so <= the controller's max
    and <= any true bound); None without entries."""
    from mjbalance.control.table import cached_table

    t = cached_table(bm.name, table_path)
    try:
        key = t.check_model(bm)
    except MjBalanceError:
        return None
    es = t.balanced_entries(key, kind, site, direction)
    return float(es[-1]["size"]) if es else None


def controller_start(nlp: BoundNlp, table_path: Path | None = None) -> tuple[float, np.ndarray, np.ndarray] | None:
    """(size, states (N+1, 2n), torques (N, n)) of the push table's controller under its largest balanced entry,
    simulated in ``core.sim`` over the NLP's horizon; None where the table has no entry."""
    from mjbalance.control.table import table_controller

    bm = nlp.bm
    size = best_controller_size(bm, nlp.kind, nlp.site, nlp.direction, table_path)
    if size is None:
        return None
    push = Push(nlp.kind, size, nlp.direction, nlp.site)
    ctrl = table_controller(bm, push, table_path)
    res = simulate(bm, ctrl, [push], config=SimConfig(horizon_s=nlp.N * C.CONTROL_PERIOD_S, nthread=1))
    assert res.q is not None and res.qd is not None and res.tau is not None  # recorded (SimConfig default)
    states = np.concatenate([res.q[0], res.qd[0]], axis=1)[: nlp.N + 1]
    torques = np.clip(res.tau[0][: nlp.N], -nlp.chain.torque_limit_nm, nlp.chain.torque_limit_nm)
    return size, states, torques


def _run_summary(run: dict[str, Any]) -> dict[str, Any]:
    return {k: run[k] for k in ("size", "status", "converged", "iterations", "solve_s", "cpu_s", "violation")}


def _certify(bm: BalanceModel, key: RowKey, start: str, nlp_config: BoundNlpConfig, cert_config: CertificateConfig,
             bound: float) -> tuple[Certificate, Any, CertificateConfig, list[dict[str, Any]]]:  # fmt: skip
    """The reserve solve from ``start`` and its replay, with ``cert_config``'s reserve and then, while the replay
    fails, each larger one of ``RESERVE_LADDER``: (certificate, reserve result, reserve used, every attempt)."""
    ladder = [cert_config] + [c for c in RESERVE_LADDER[1:] if c.torque_reserve > cert_config.torque_reserve]
    attempts: list[dict[str, Any]] = []
    for cfg in ladder:
        reserve_cfg = replace(nlp_config, torque_reserve=cfg.torque_reserve, range_reserve_rad=cfg.range_reserve_rad,
                              starts=(start,))  # fmt: skip
        rnlp = BoundNlp(bm, key.kind, key.site, key.direction, reserve_cfg)
        rres = rnlp.solve()
        replayed, reason = replay(rnlp, rres, cfg) if rres.success else (False, f"nlp:{rres.status}")
        attempts.append({"torque_fraction": cfg.torque_reserve, "range_rad": cfg.range_reserve_rad,
                         "certified": float(rres.size), "replayed": bool(replayed), "fail_reason": reason})  # fmt: skip
        if replayed:
            break
    cert = Certificate(
        model=key.model, foot=key.foot, kind=key.kind, site=key.site, direction=key.direction, unit=rres.unit,
        bound=bound, certified=float(rres.size), replayed=bool(replayed), fail_reason=reason,
        times_s=rres.times_s, states=rres.states, torques=rres.torques,
        details={"certified": rres.summary(), "certificate_config": asdict(cfg)},
    )  # fmt: skip
    return cert, rres, cfg, attempts


def needs_recertify(entry: dict[str, Any], from_smallest: bool = False) -> bool:
    """Whether ``recertify`` would certify ``entry`` again: its certificate did not replay, or (``from_smallest``)
    it replayed only with a larger reserve than the ladder's first."""
    d = entry["details"]
    if not d.get("replayed", True):
        return True
    return from_smallest and d["reserve"]["torque_fraction"] > RESERVE_LADDER[0].torque_reserve


def recertify(entry: dict[str, Any], bounds_dir: Path | None = BOUNDS_DIR, nlp_config: BoundNlpConfig = ROW_NLP,
              from_smallest: bool = False) -> dict[str, Any]:  # fmt: skip
    """A cached entry whose certificate did not replay, certified again with the larger reserves of
    ``RESERVE_LADDER`` (the full-limit solves are kept): the updated entry. With ``from_smallest`` the ladder is
    climbed again from its first reserve, for every entry that needed a larger one (after the tracker changed: the
    attempts recorded are then the new ones only)."""
    d = entry["details"]
    if not needs_recertify(entry, from_smallest):
        return entry
    key = RowKey(entry["model"], entry["foot"], entry["kind"], entry["site"], int(entry["direction"]))
    bm = load_model(key.model, foot=key.foot)
    start = d["start"] if d["start"] != "controller" else max(
        (k for k in d["per_start"] if k != "controller"), key=lambda k: d["per_start"][k]["size"])  # fmt: skip
    if from_smallest:
        tried: list[dict[str, Any]] = []
        first = RESERVE_LADDER[0]
    else:
        tried = d.get("certificate_attempts") or [{"torque_fraction": d["reserve"]["torque_fraction"],
            "range_rad": d["reserve"]["range_rad"], "certified": d["certified"], "replayed": False,
            "fail_reason": d["fail_reason"]}]  # fmt: skip
        larger = [c for c in RESERVE_LADDER if c.torque_reserve > d["reserve"]["torque_fraction"]]
        if not larger:
            return entry
        first = larger[0]
    cert, rres, used, attempts = _certify(bm, key, start, nlp_config, first, float(entry["bound"]))
    details = {
        **d,
        "certified": float(rres.size),
        "certified_success": bool(rres.success),
        "reserve": {"torque_fraction": used.torque_reserve, "range_rad": used.range_reserve_rad},
        "replayed": cert.replayed,
        "fail_reason": cert.fail_reason,
        "certificate_attempts": tried + attempts,
        "certified_solve": {k: getattr(rres, k) for k in ("status", "iterations", "solve_s", "violation")},
    }
    if bounds_dir is not None:
        details["certificate"] = save_certificate(Path(bounds_dir) / f"{key.name}.npz", cert).name
    return {**entry, "details": details}


def compute_row(key: RowKey, nlp_config: BoundNlpConfig = ROW_NLP, cert_config: CertificateConfig = ROW_CERT,
                bounds_dir: Path | None = BOUNDS_DIR, table_path: Path | None = None,
                controller: bool = True) -> dict[str, Any]:  # fmt: skip
    """The row's cache entry (``Bound`` fields, JSON-ready); writes its certificate npz into ``bounds_dir`` (None:
    not written)."""
    t0, c0 = time.perf_counter(), time.process_time()
    bm = load_model(key.model, foot=key.foot)
    full_cfg = replace(nlp_config, torque_reserve=0.0, range_reserve_rad=0.0)
    nlp = BoundNlp(bm, key.kind, key.site, key.direction, full_cfg)
    tol = full_cfg.feasibility_tol
    runs: dict[str, dict[str, Any]] = {}
    for start in full_cfg.starts:
        runs[start] = nlp.solve_from(nlp.zero_start() if start == "zero" else nlp.lqr_start())
    ok = {k: r for k, r in runs.items() if r["converged"] and r["violation"] <= tol}
    if not ok:
        raise MjBalanceError(f"bound NLP failed from every start for {key}: "
                             + ", ".join(f"{k}: {r['status']}" for k, r in runs.items()))  # fmt: skip
    base_start = max(ok, key=lambda k: ok[k]["size"])
    bound_zero_lqr = ok[base_start]["size"]
    per_start = {k: _run_summary(r) for k, r in runs.items()}
    if controller:
        rollout = controller_start(nlp, table_path)
        if rollout is not None:
            run = nlp.solve_from(nlp.pack(*rollout))
            per_start["controller"] = {**_run_summary(run), "start_size": rollout[0]}
            if run["converged"] and run["violation"] <= tol:
                ok["controller"] = run
    best_start = base_start  # the controller start counts only where it finds more (not a tie to rounding)
    if "controller" in ok and ok["controller"]["size"] > bound_zero_lqr * (1 + 1e-6):
        best_start = "controller"
    best = ok[best_start]
    cert, rres, used, attempts = _certify(bm, key, base_start, nlp_config, cert_config, float(best["size"]))
    details: dict[str, Any] = {
        "certified": float(rres.size),
        "certified_success": bool(rres.success),
        "reserve": {"torque_fraction": used.torque_reserve, "range_rad": used.range_reserve_rad},
        "replayed": cert.replayed,
        "fail_reason": cert.fail_reason,
        "certificate_attempts": attempts,
        "start": best_start,
        "bound_zero_lqr": float(bound_zero_lqr),
        "horizon_s": full_cfg.horizon_s,
        "solve_s": float(best["solve_s"]),
        "cpu_s": float(best["cpu_s"]),
        "iterations": int(best["iterations"]),
        "violation": float(best["violation"]),
        "per_start": per_start,
        "certified_solve": {k: getattr(rres, k) for k in ("status", "iterations", "solve_s", "violation")},
        "row_s": time.perf_counter() - t0,
        "row_cpu_s": time.process_time() - c0,
        "config_key": config_key(nlp_config, cert_config),
    }
    if bounds_dir is not None:
        path = save_certificate(Path(bounds_dir) / f"{key.name}.npz", cert)
        details["certificate"] = path.name
    return {
        "bound": float(best["size"]),
        "unit": UNITS[key.kind],
        "method": METHOD,
        "model": key.model,
        "foot": key.foot,
        "kind": key.kind,
        "site": key.site,
        "direction": key.direction,
        "limited_by": "nlp_optimum",
        "details": details,
    }


@dataclass(frozen=True)
class _Replayable:
    """What ``certificate.tracking_controller`` and ``replay`` read from a ``BoundNlp``, without building its solver."""

    bm: BalanceModel
    chain: PlanarChain
    kind: str
    site: str
    direction: int
    n: int
    N: int


@dataclass(frozen=True)
class _Trajectory:
    """What they read from a ``BoundNlpResult``."""

    size: float
    states: np.ndarray
    torques: np.ndarray
    push_force_n: np.ndarray


def _replayable(cert: Certificate, bm: BalanceModel | None = None) -> tuple[_Replayable, _Trajectory]:
    if len(cert.states) != len(cert.torques) + 1:
        raise MjBalanceError("the certificate is downsampled; a replay needs every control period")
    bm = bm or load_model(cert.model, foot=cert.foot)
    chain = build_chain(bm)
    N = len(cert.torques)
    unit, _, _ = push_schedule(bm, [Push(cert.kind, 1.0, cert.direction, cert.site)], N)
    nlp = _Replayable(bm, chain, cert.kind, cert.site, cert.direction, chain.n, N)
    return nlp, _Trajectory(cert.certified, cert.states, cert.torques, cert.certified * unit[0])


def certificate_controller(cert: Certificate, bm: BalanceModel | None = None) -> tuple[TrackingController, Push]:
    """The tracking controller of a stored certificate and the push it recovers (the ``certified`` size)."""
    nlp, traj = _replayable(cert, bm)
    ctrl = tracking_controller(nlp, traj, ROW_CERT)  # type: ignore[arg-type]
    return ctrl, Push(cert.kind, cert.certified, cert.direction, cert.site)


def replay_certificate(cert: Certificate | str | Path, bm: BalanceModel | None = None,
                       config: CertificateConfig = ROW_CERT) -> tuple[bool, str]:  # fmt: skip
    """Replay a stored certificate in ``core.sim`` on the shipped model: (balanced and at rest, fail reason)."""
    if not isinstance(cert, Certificate):
        cert = load_certificate(cert)
    nlp, traj = _replayable(cert, bm)
    return replay(nlp, traj, config)  # type: ignore[arg-type]


__all__ = [
    "BOUNDS_DIR",
    "METHOD",
    "MULTI_LINK",
    "RESERVE_LADDER",
    "ROW_CERT",
    "ROW_NLP",
    "RowKey",
    "best_controller_size",
    "certificate_controller",
    "compute_row",
    "config_key",
    "controller_start",
    "needs_recertify",
    "recertify",
    "replay_certificate",
    "shipped_rows",
]
