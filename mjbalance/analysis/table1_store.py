"""Table 1's searched rows, stored, and replayed in MuJoCo before they are shown.

A row of Table 1 is the answer of a search of about a hundred 6 s simulations (``maxpush``: bisection, then every
size of a 1% grid below the answer). MuJoCo is deterministic within one version, so for the same model, controller
and search settings the search gives the same answer every time. The shipped store (``data/table1.json``) holds
each row's answer under a key of everything the search reads (MuJoCo version, model fingerprint, the table's
checksum or the LQR gains, the push, the resolution, horizon and rest test), and ``replay_rows`` checks a stored
answer by simulating the cases that decide it, in one batch:

- the max is recovered, and so are ``REPLAY_GRID`` sizes of the grid below it (evenly spread, the smallest one
  included);
- the smallest failed size is not;
- the max-size case ends where the store says (final deviation and speed, to 1e-9).

A row that passes is shown as ``verified: "replay"``; one that fails (or has no stored answer) is searched again
(``verified: "search"``; ``stored_disagreed`` says which it was). This checks the bracket and a sample of the grid,
not every grid size: ``table1(search="full")`` (``mjbalance table1 --full``) runs every search, and
``--write-store`` writes its answers back.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.analysis.maxpush import MaxPushQuery, final_deviation, grid_sizes, query_controller
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.recovery import REST_WINDOW_S, verify_config
from mjbalance.core.sim import REST_SPEED_RAD_S, LinearFeedback, check_gains, check_state, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_json

STORE_PATH = C.DATA_DIR / "table1.json"
"""The shipped answers (ignored under another MuJoCo version)."""
SCHEMA = 1
REPLAY_GRID = 8
"""Grid sizes below a stored max that the replay simulates besides the max and the smallest failed size."""
STORED_FIELDS = ("max", "smallest_failed", "grid_top", "simulations", "final_deviation_rad", "final_speed_rad_s")
"""What the store keeps of a row (the rest of the row comes from the query, the paper and the bounds)."""


def row_key(bm: BalanceModel, q: MaxPushQuery, resolution: float, horizon_s: float) -> str:
    """Everything the row's search reads: model and fingerprint, controller (the table's checksum, or a digest of
    the LQR gains), push, resolution, horizon and rest test."""
    if q.controller == "table":
        from mjbalance.control.table import cached_table

        t = q.table if hasattr(q.table, "lookup") else cached_table(bm.name, q.table)
        source = f"table:{t.doc.get('checksum')}"
    else:
        gains = np.ascontiguousarray(solve_lqr(bm).gains, dtype=np.float64)
        source = f"{q.controller}:{hashlib.sha256(gains.tobytes()).hexdigest()[:16]}"
    return (f"{bm.name}|{bm.foot_variant}|{bm.fingerprint}|{source}|{q.kind}|{q.site}|{q.direction:+d}|"
            f"res={resolution:g}|T={horizon_s:g}|rest={REST_WINDOW_S:g}s<{REST_SPEED_RAD_S:g}")  # fmt: skip


def read_store(path: Path | None = None) -> dict[str, dict]:
    """The stored rows by key (``{}`` when the file is missing, unreadable or from another MuJoCo version)."""
    try:
        data = json.loads(Path(path or STORE_PATH).read_text())
    except (OSError, ValueError):
        return {}
    if data.get("schema") != SCHEMA or data.get("mujoco_version") != mujoco.__version__:
        return {}
    rows = data.get("rows", {})
    return rows if isinstance(rows, dict) else {}


def write_store(rows: dict[str, dict], path: Path | None = None) -> Path:
    """Merge ``rows`` (key -> row) into the store, atomically."""
    p = Path(path or STORE_PATH)
    merged = {**read_store(p), **{k: {f: r.get(f) for f in STORED_FIELDS} for k, r in rows.items()}}
    doc = {"schema": SCHEMA, "mujoco_version": mujoco.__version__, "rows": dict(sorted(merged.items()))}
    return atomic_write_json(p, doc)


def _replay_sizes(stored: dict, resolution: float) -> tuple[list[float], list[float]]:
    """(sizes that must be recovered, sizes that must not) for one stored row."""
    top, best = stored.get("grid_top"), float(stored.get("max") or 0.0)
    held: list[float] = []
    if best > 0 and top:
        grid = grid_sizes(float(top), resolution)
        below = grid[grid <= best * (1 + 1e-12)]
        if len(below):
            pick = np.unique(np.linspace(0, len(below) - 1, min(REPLAY_GRID, len(below))).round().astype(int))
            held = [float(s) for s in below[pick]]
        held.append(best)
    lost = [] if stored.get("smallest_failed") is None else [float(stored["smallest_failed"])]
    return held, lost


def replay_rows(
    bm: BalanceModel,
    queries: Sequence[MaxPushQuery],
    stored: Sequence[dict | None],
    resolution: float,
    horizon_s: float,
    nthread: int = 1,
) -> list[dict[str, Any] | None]:
    """Per query, its stored row if the replay (module docstring) agrees with it, else None; all in one batch."""
    n = bm.n_joints
    cases: list[tuple[int, Push, np.ndarray, np.ndarray, bool, bool]] = []  # (query, push, K, x_d, expect, is_max)
    ok: list[bool] = [s is not None for s in stored]
    for i, (q, s) in enumerate(zip(queries, stored, strict=True)):
        if s is None:
            continue
        try:
            gains_for, _, _ = query_controller(bm, q)
            held, lost = _replay_sizes(s, resolution)
            for sizes, expect in ((held, True), (lost, False)):
                for j, size in enumerate(sizes):
                    g = gains_for(size)
                    if g is None:
                        ok[i] = ok[i] and not expect
                        continue
                    is_max = expect and j == len(sizes) - 1
                    cases.append((i, Push(q.kind, size, q.direction, q.site), check_gains(g[0], n),
                                  check_state(g[1], n, 1, "desired state")[0], expect, is_max))  # fmt: skip
        except MjBalanceError:
            ok[i] = False
    live = [c for c in cases if ok[c[0]]]
    if live:
        ctrl = LinearFeedback(gains=np.stack([c[2] for c in live]), desired_state=np.stack([c[3] for c in live]))
        res = simulate(bm, ctrl, [c[1] for c in live], config=verify_config(horizon_s, nthread))
        assert res.final_qpos is not None and res.final_qvel is not None
        for c, (i, _, _, xd, expect, is_max) in enumerate(live):
            if bool(res.balanced[c]) != expect:
                ok[i] = False
            elif is_max:
                s = stored[i]
                assert s is not None
                got = final_deviation(bm, res.final_qpos[c], res.final_qvel[c], xd)
                want = (s.get("final_deviation_rad"), s.get("final_speed_rad_s"))
                pairs = zip(got, want, strict=True)
                if any(w is None or not np.isclose(g, w, rtol=1e-9, atol=1e-12) for g, w in pairs):
                    ok[i] = False
    sims = {i: sum(1 for c in live if c[0] == i) for i in range(len(queries))}
    return [
        {**s, "verified": "replay", "replay_simulations": sims[i]} if ok[i] and s is not None else None
        for i, s in enumerate(stored)
    ]
