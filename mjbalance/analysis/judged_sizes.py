"""The push size at which a row's recovery rate is judged, and the shipped file that freezes it.

A row (model, foot, site, kind, direction) is judged at

    size = min(TARGET_RATIO x oracle max, detection-limited size)

- **oracle max**: ``mjbalance.analysis.maxpush.max_push`` of the ``table`` controller (the optimized gains told the
  true push), at maxpush's 1% resolution.
- **detection-limited size**: the largest push recovered when the reaction starts only once an *ideal* detector
  (push known but for the encoder noise) sees it in time with probability ``DETECTION`` (0.95) at ``FALSE_ALARM``
  (1%) false alarms per decision. A controller that looks up its gains only once it has seen the push (the paper's
  Fig. 2) cannot be asked to hold more.

  - one_link: ``mjbalance.analysis.detection.detection_limited_max`` (exact: the hardest brake from the detection
    time; the push's site needs no finding, every site gives the same signal up to its size).
  - two to four links (no exact brake): the push must also be told from a push of any size at every other site of
    the estimator's bank (``site_confusion_snr``), so the detection time is the first control instant at which the
    plain test (``matched_filter_snr``) and every site-confusion test reach z_alpha + Phi^-1(detection) (each is a
    cumulative statistic, so this is the latest of their first instants). The reaction (``late_reaction_recovered``)
    is the table's zero-push entry with the online controller's joint-limit guard (``LimitGuard()``) until that
    instant, as the online controller runs at rest, and from it on any one table entry (the one for the push, every
    balanced entry of its kind, site and direction, and for a constant push every late entry), with or without the
    guard: the push counts as recovered if any of them recovers it. The detection-limited size is the max push of
    that reaction (a grid of ``GRID_POINTS`` sizes up to ``TARGET_RATIO`` x the oracle's max, then bisection to 1%:
    above the cap the judged size is the cap whatever the limit). The signals are the unreacting robot's over
    ``CONFUSION_HORIZON_S`` (unstopped at a joint range, as ``site_confusion_snr`` runs them); a push not told apart
    within it is never switched to. This is no physical bound (a controller that switches more than once, or brakes
    on weaker evidence and pays in false alarms, may hold more): it is what a detect-then-look-up controller with
    this table holds with the push known from the ideal detection time on.

``limit`` names the smaller one (``oracle`` or ``detection``). The sizes depend on the encoder noise, so every
noise level has its own. The file ``mjbalance/data/judged_sizes.json`` records them with the MuJoCo version and
the push tables' checksums; ``judged_size`` refuses it when those do not match the running ones, so a later table
change cannot move a judged size silently (write it again with ``mjbalance compare --rates --write-judged``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from scipy.stats import norm

from mjbalance import constants as C
from mjbalance.analysis.detection import (
    CONFUSION_HORIZON_S,
    detection_limited_max,
    encoder_signal,
    matched_filter_snr,
    site_confusion_snr,
)
from mjbalance.analysis.maxpush import max_push
from mjbalance.control.feedback import LimitGuard
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import PUSH_KINDS, PUSH_UNITS, Push
from mjbalance.core.recovery import RESOLUTION, grid_max, verify_config
from mjbalance.core.sim import simulate
from mjbalance.errors import MjBalanceError, TableError
from mjbalance.io import atomic_write_json

TARGET_RATIO = 0.9
"""A row is judged at no more than this fraction of the oracle's max push."""
FALSE_ALARM = 0.01
"""False-alarm probability per decision of the ideal detector that sets the detection-limited size."""
DETECTION = 0.95
"""Probability with which the ideal detector must have seen the push by its detection time."""
GRID_POINTS = 20
"""Sizes of the first grid of the multi-link detection-limited search (one batch)."""
JUDGED_SIZES_PATH = C.DATA_DIR / "judged_sizes.json"
"""The shipped judged sizes."""
SCHEMA = 1


def row_key(model: str, foot: str, site: str, kind: str, direction: int) -> str:
    """The text key of a row, e.g. ``two_link|pinned|head|impulse|+1``."""
    return f"{model}|{foot}|{site}|{kind}|{direction:+d}"


def multi_link_detection_time_s(
    bm: BalanceModel,
    push: Push,
    noise_deg: float,
    false_alarm: float = FALSE_ALARM,
    detection: float = DETECTION,
    horizon_s: float = CONFUSION_HORIZON_S,
) -> float:
    """The first control instant (s after the onset) at which an ideal detector has seen ``push`` and told it from
    a push at every other site (module docstring) with probability ``detection`` at ``false_alarm``; inf if not
    within ``horizon_s``."""
    noise_rad = math.radians(noise_deg)
    need = norm.isf(false_alarm) + norm.ppf(detection)
    tests = [matched_filter_snr(encoder_signal(bm, push, horizon_s, to_failure=False), noise_rad)]
    tests += [site_confusion_snr(bm, push, s, noise_rad, horizon_s) for s in bm.site_names if s != push.location]
    t = 0.0
    for snr in tests:
        hit = np.flatnonzero(snr >= need)
        if not hit.size:
            return math.inf
        t = max(t, float((hit[0] + 1) * C.CONTROL_PERIOD_S))
    return t


class LateReaction:
    """tau = -K (x - x_d) with the gains and desired state ``(k0, x0)`` before ``switch_s`` and ``(k1, x1)`` from it
    on, per case (gains (cases, n, 2n), states (cases, 2n), times (cases,) in s; inf: never switches), plus
    ``guard``'s torques before the switch and, where ``guard_after`` (cases,) is true, after it."""

    def __init__(self, k0: np.ndarray, x0: np.ndarray, k1: np.ndarray, x1: np.ndarray, switch_s: np.ndarray,
                 guard: LimitGuard, guard_after: np.ndarray, joint_range_rad: np.ndarray) -> None:  # fmt: skip
        self.k0, self.x0, self.k1, self.x1 = k0, x0, k1, x1
        self.switch_s = np.asarray(switch_s, float)
        self.guard, self.guard_after, self.joint_range_rad = guard, np.asarray(guard_after, bool), joint_range_rad

    def reset(self, n_cases: int) -> None:
        if len(self.switch_s) != n_cases:
            raise MjBalanceError(f"LateReaction has {len(self.switch_s)} cases, the batch {n_cases}")

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        after = time_s >= self.switch_s - 1e-9
        k = np.where(after[:, None, None], self.k1, self.k0)
        xd = np.where(after[:, None], self.x1, self.x0)
        tau = -np.einsum("cij,cj->ci", k, np.concatenate([q, qd], axis=1) - xd)
        guarded = ~after | self.guard_after
        return tau + guarded[:, None] * self.guard.torques(q, qd, self.joint_range_rad)


def reaction_candidates(bm: BalanceModel, table, kind: str, site: str, direction: int, size: float) -> list[tuple]:
    """(gains, desired state) a reaction to a push of ``size`` may switch to: the table's entry for it (if within
    the table) and every balanced entry of the same kind, site and direction, and for a constant push every
    balanced late entry (``mjbalance.synthesis.late``) of that site and direction, each at its own desired state."""
    foot = table.check_model(bm)
    out = []
    try:
        e = table.lookup(bm, kind, float(size), direction, site=site)
        out.append((np.asarray(e.gains, float), np.asarray(e.desired_state, float)))
    except TableError as err:
        if "beyond the table's largest entry" not in str(err):
            raise
    entries = list(table.balanced_entries(foot, kind, site, direction))
    if kind == "constant":
        entries += table.late_entries(foot, site, direction)
    for e in entries:
        out.append((np.asarray(e["gains"], float), np.asarray(e["desired_state"], float)))
    return out


def late_reaction_recovered(
    bm: BalanceModel, table, kind: str, site: str, direction: int, sizes: np.ndarray, switch_s: np.ndarray
) -> np.ndarray:
    """Per size, whether any reaction recovers it (maxpush's rule): the table's zero-push entry with the online
    controller's ``LimitGuard()`` until ``switch_s``, then any of ``reaction_candidates`` with or without the guard;
    one batch of every size x candidate x guard."""
    n = bm.n_joints
    zero = table.lookup(bm, "impulse", 0.0, 1, site="head")
    cases, k1, x1, gafter, sw, pushes = [], [], [], [], [], []
    for i, s in enumerate(sizes):
        for k, x in reaction_candidates(bm, table, kind, site, direction, float(s)):
            for g in (True, False):
                cases.append(i)
                k1.append(k)
                x1.append(x)
                gafter.append(g)
                sw.append(switch_s[i])
                pushes.append(Push(kind, float(s), direction, site))
    ok = np.zeros(len(sizes), bool)
    if not cases:
        return ok
    m = len(cases)
    ctl = LateReaction(np.broadcast_to(zero.gains, (m, n, 2 * n)).copy(), np.zeros((m, 2 * n)), np.array(k1),
                       np.array(x1), np.array(sw), LimitGuard(), np.array(gafter), bm.joint_range_rad)  # fmt: skip
    balanced = np.asarray(simulate(bm, ctl, pushes, config=verify_config()).balanced, bool)
    np.logical_or.at(ok, np.array(cases), balanced)
    return ok


def multi_link_detection_limited_max(
    bm: BalanceModel, table, kind: str, site: str, direction: int, noise_deg: float, upper: float,
    false_alarm: float = FALSE_ALARM, detection: float = DETECTION,
) -> dict:  # fmt: skip
    """Two to four links: the late oracle's max push (module docstring), searched up to ``upper`` (the oracle's
    max); JSON-ready (``max``, ``detection_time_s`` at it, ``smallest_failed``, ``simulations``)."""
    times: dict[float, float] = {}

    def t_det(size: float) -> float:
        if size not in times:
            times[size] = multi_link_detection_time_s(bm, Push(kind, size, direction, site), noise_deg, false_alarm,
                                                      detection)  # fmt: skip
        return times[size]

    def recovered(sizes: np.ndarray) -> np.ndarray:
        return late_reaction_recovered(
            bm, table, kind, site, direction, sizes, np.array([t_det(float(s)) for s in sizes])
        )

    grid = np.linspace(0.0, upper, GRID_POINTS + 1)[1:]
    lo, hi, sims = grid_max(recovered, grid, RESOLUTION)
    return {"max": lo, "detection_time_s": t_det(lo) if lo > 0 else 0.0, "smallest_failed": hi, "sizes_simulated": sims}


def compute_judged_row(
    model: str, kind: str, direction: int, noise_degs: Sequence[float], site: str = "head", foot: str = "pinned",
    oracle_max: float | None = None,
) -> dict:  # fmt: skip
    """One row of the judged-sizes file: the oracle's max, and per encoder noise the detection-limited size, the
    judged size and which limit applies (module docstring)."""
    from mjbalance.control.table import cached_table

    bm = load_model(model, foot=foot)
    table = cached_table(model)
    table.check_model(bm)
    if oracle_max is None:
        oracle_max = max_push(bm, kind, site, direction, "table", table=table).max
    by_noise = {}
    for noise in noise_degs:
        if bm.n_joints == 1:
            det = detection_limited_max(bm, kind, site, direction, noise, FALSE_ALARM, DETECTION)
            d = {"max": det["max"], "detection_time_s": det["detection_time_s"], "method": "exact_brake",
                 "exact_bound": det["exact_bound"]}  # fmt: skip
        else:
            # searched up to the cap only: above it the judged size is the cap whatever the limit
            d = multi_link_detection_limited_max(bm, table, kind, site, direction, noise, TARGET_RATIO * oracle_max)
            d["method"] = "late_reaction_site_confusion"
        cap = TARGET_RATIO * oracle_max
        size = min(cap, d["max"])
        by_noise[_noise_key(noise)] = {
            "size": round(size, 4),
            "limit": "oracle" if cap <= d["max"] else "detection",
            "oracle_cap": round(cap, 6),
            "detection_limited": {
                k: (round(v, 6) if isinstance(v, float) and math.isfinite(v) else v) for k, v in d.items()
            },  # fmt: skip
        }
    return {
        "key": row_key(model, foot, site, kind, direction),
        "model": model, "foot": foot, "site": site, "kind": kind, "direction": direction, "unit": PUSH_UNITS[kind],
        "oracle_max": round(oracle_max, 6),
        "by_noise": by_noise,
    }  # fmt: skip


def _noise_key(noise_deg: float) -> str:
    return f"{float(noise_deg):g}"


def table_checksums(models: Sequence[str]) -> dict[str, str]:
    """The shipped push tables' checksums, per model."""
    from mjbalance.control.table import cached_table

    return {m: cached_table(m).doc["checksum"] for m in models}


def write_judged_sizes(
    rows: Sequence[dict], path: str | Path = JUDGED_SIZES_PATH, command: str = "", merge: bool = False
) -> Path:
    """Write the judged-sizes file (atomically) with the MuJoCo version and the tables' checksums; with ``merge``
    the rows (and noise levels) of a valid file already at ``path`` that ``rows`` does not replace are kept."""
    import mujoco

    merged: dict[str, dict] = {}
    if merge and Path(path).exists():
        try:
            merged = dict(load_judged_sizes(path)["rows"])
        except MjBalanceError:
            merged = {}
    for r in rows:
        old = merged.get(r["key"])
        if old is not None and old["oracle_max"] == r["oracle_max"]:
            r = {**r, "by_noise": {**old["by_noise"], **r["by_noise"]}}
        merged[r["key"]] = r
    rows = [merged[k] for k in sorted(merged, key=_row_order)]
    models = sorted({r["model"] for r in rows})
    doc = {
        "schema": SCHEMA,
        "mujoco_version": mujoco.__version__,
        "table_checksums": table_checksums(models),
        "rule": f"size = min({TARGET_RATIO} x oracle max, detection-limited size); detection probability "
        f"{DETECTION} at false alarm {FALSE_ALARM} per decision (mjbalance.analysis.judged_sizes)",
        "target_ratio": TARGET_RATIO,
        "false_alarm": FALSE_ALARM,
        "detection": DETECTION,
        "command": command,
        "rows": {r["key"]: r for r in rows},
    }
    return atomic_write_json(path, doc)


def _row_order(key: str) -> tuple:
    model, foot, site, kind, direction = key.split("|")
    order = {m: i for i, m in enumerate(C.MODEL_NAMES)}
    return (order.get(model, 99), foot, site, PUSH_KINDS.index(kind) if kind in PUSH_KINDS else 9, -int(direction))


def load_judged_sizes(path: str | Path = JUDGED_SIZES_PATH, check: bool = True) -> dict:
    """The judged-sizes file; with ``check`` refused (``MjBalanceError``) when its MuJoCo version or a table
    checksum differs from the running ones."""
    import json

    import mujoco

    p = Path(path)
    if not p.exists():
        raise MjBalanceError(f"no judged sizes at {p}; write them with mjbalance compare --rates --write-judged")
    doc = json.loads(p.read_text())
    if check:
        if doc.get("mujoco_version") != mujoco.__version__:
            raise MjBalanceError(
                f"judged sizes {p} were made with MuJoCo {doc.get('mujoco_version')}, this is {mujoco.__version__}; "
                "write them again (mjbalance compare --rates --write-judged)"
            )
        now = table_checksums(sorted(doc.get("table_checksums", {})))
        changed = [m for m, c in doc.get("table_checksums", {}).items() if now.get(m) != c]
        if changed:
            raise MjBalanceError(f"judged sizes {p} were made for other push tables of {', '.join(changed)}; write "
                                 f"them again (mjbalance compare --rates --write-judged)")  # fmt: skip
    return doc


def judged_size(doc: dict, model: str, kind: str, direction: int, noise_deg: float, site: str = "head",
                foot: str = "pinned") -> dict:  # fmt: skip
    """The judged entry (``size``, ``limit``, ...) of a row at an encoder noise, from a loaded file."""
    key = row_key(model, foot, site, kind, direction)
    row = doc["rows"].get(key)
    if row is None:
        raise MjBalanceError(f"no judged size for {key}; rows: {', '.join(sorted(doc['rows']))}")
    entry = row["by_noise"].get(_noise_key(noise_deg))
    if entry is None:
        raise MjBalanceError(f"no judged size for {key} at {noise_deg:g} deg; noise levels: "
                             f"{', '.join(sorted(row['by_noise']))}")  # fmt: skip
    return entry


def default_rows(models: Sequence[str] = C.MODEL_NAMES) -> list[tuple[str, str, int]]:
    """(model, kind, direction) of the shipped file's rows: every model, both kinds, both directions."""
    return [(m, k, d) for m in models for k in PUSH_KINDS for d in (1, -1)]


def compute_judged_sizes(
    rows: Sequence[tuple[str, str, int]],
    noise_degs: Sequence[float],
    site: str = "head",
    foot: str = "pinned",
    progress: Callable[[int, int], None] | None = None,
) -> list[dict]:
    """``compute_judged_row`` for every (model, kind, direction), in order."""
    out = []
    for i, (m, k, d) in enumerate(rows):
        out.append(compute_judged_row(m, k, d, noise_degs, site, foot))
        if progress:
            progress(i + 1, len(rows))
    return out


def format_judged(rows: Sequence[dict]) -> str:
    """Judged sizes as a text table: per row and noise the size, the limit that applies and both limits."""
    lines = [f"{'row':<34} {'noise':>6} {'size':>8} {'unit':<4} {'limit':<9} {'0.9 oracle':>10} {'det.lim':>8}"]
    for r in rows:
        for noise, e in r["by_noise"].items():
            lines.append(f"{r['key']:<34} {noise:>6} {e['size']:8.3f} {r['unit']:<4} {e['limit']:<9} "
                         f"{e['oracle_cap']:10.3f} {e['detection_limited']['max']:8.3f}")  # fmt: skip
    return "\n".join(lines)
