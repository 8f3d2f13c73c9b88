"""The push table (paper 1.3): optimized gains and desired states keyed by push, in one JSON file per model.

File layout (``SCHEMA_VERSION`` 1)::

    {"schema_version": 1, "mujoco_version": "4.0.1", "model": "two_link",
     "fingerprints": {"pinned": "...", "contact": "..."},      # BalanceModel.fingerprint per foot key
     "weights": {...}, "horizon_s": 2.0, "optimize": {...},    # the cost and optimizer settings used
     "choices": {...},                                         # the paper's open choices, in words
     "entries": [{"foot", "kind", "site", "direction", "size", "unit", "gains", "desired_state", "cost", ...}],
     "chains": {"pinned/impulse/head/+1": {"done", "lqr_max", "stiff_lqr_max", "largest_balanced",
                                           "smallest_failed", "stop_reason", "attempts", "settings",
                                           "extensions"}},
     "late": {"pinned/head/+1": {"entries": [...], "settings"}},    # optional: mjbalance.synthesis.late
     "trajectories": {"pinned/impulse/head/+1": {"entries": [...], "settings"}},  # optional: control.trajectory
     "timing": {"entries": {"pinned/impulse/head/1/12.5": {"wall_time_s": ...}}, "late": {...}},  # not checked
     "checksum": "<sha256 of everything else>"}

A foot key is ``pinned``, ``contact`` (the default 0.24 m sole), ``human`` or ``contact:toe=..:heel=..``.
Loading refuses a truncated or edited file (JSON or checksum), another schema or MuJoCo version, and a fingerprint
that does not match the model compiled now, each with one line saying how to re-optimize.

**Lookup rule.** Only entries whose cases all kept balance are used. For a push of size s the gains come from the
*nearest entry at or above s* (an impulse entry of size P was optimized over P/5 ... P, so it has seen pushes below
P; gains designed for a larger push saturate earlier but stay safe), and the desired state is interpolated linearly
in size between the bracketing entries (and toward upright below the smallest entry): the equilibrium is a smooth
function of the force, so this is exact to second order, while gains, which do not vary smoothly between
separately optimized entries, are not interpolated. A push above the largest entry raises ``TableError`` naming
the table's frontier; no silent extrapolation. A push height instead of a site picks the site with entries whose
height above the ankle is nearest.

**Another site** (``PushTable.at_nearest_site``): a push at a site without entries is looked up at the site with
entries nearest in height, its size scaled to the same moment about the ankle (s h / h_near), the quantity the lean
depends on (exact for a rigid link).

Sections that this version no longer reads (the three_link table's ``bursts``) are kept as they are: the checksum
covers them.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.control.belief import KindPrior
from mjbalance.core.models import FOOT_PRESETS, BalanceModel, load_model
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.core.sim import Controller, LinearFeedback
from mjbalance.errors import TableError
from mjbalance.io import TIMING_KEYS, atomic_write_json

SCHEMA_VERSION = 1
SIZE_DECIMALS = 4
"""Entry sizes are stored rounded to this many decimals (0.1 mN or 0.1 mN.s): the key's size."""


def foot_key(bm: BalanceModel) -> str:
    """The table's name for the foot of ``bm``."""
    if bm.foot_variant == "pinned":
        return "pinned"
    if bm.foot == FOOT_PRESETS["default"]:
        return "contact"
    if bm.foot == FOOT_PRESETS["human"]:
        return "human"
    return f"contact:toe={bm.foot.toe_m:g}:heel={bm.foot.heel_m:g}"


@functools.lru_cache(maxsize=32)
def standard_fingerprint(model: str, foot: str) -> str:
    """Fingerprint of a standard variant (``pinned``, ``contact``, ``human``) compiled now."""
    return load_model(model, foot=foot).fingerprint


def default_path(model: str) -> Path:
    """The shipped table of a model."""
    return C.TABLES_DIR / f"{model}.json"


def chain_key(foot: str, kind: str, site: str, direction: int) -> str:
    return f"{foot}/{kind}/{site}/{direction:+d}"


def late_key(foot: str, site: str, direction: int) -> str:
    """Key of a late chain in the table's ``late`` section, e.g. ``pinned/head/+1``."""
    return f"{foot}/{site}/{int(direction):+d}"


def reoptimize_hint(model: str, foot: str = "pinned,contact") -> str:
    return f"re-optimize with: mjbalance optimize --model {model} --foot {foot} --out FILE (then pass --table FILE)"


def _checksum(doc: dict) -> str:
    """sha256 of the document without its checksum and its ``timing`` section (how long each entry took)."""
    body = {k: v for k, v in doc.items() if k not in ("checksum", "timing")}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


@dataclass(frozen=True)
class TableEntry:
    """What a lookup returns: the gains and desired state to use, and which entry they came from."""

    gains: np.ndarray
    desired_state: np.ndarray
    entry_size: float
    size: float
    kind: str
    site: str
    direction: int
    foot: str


def spread_by_size(entries: list[dict], n: int) -> list[dict]:
    """At most ``n`` of ``entries`` (sorted by size), spread evenly in size from the first to the last (a chain is
    denser near its frontier, so not by order)."""
    if len(entries) <= n:
        return entries
    sizes = np.array([e["size"] for e in entries])
    targets = np.linspace(sizes[0], sizes[-1], n)
    return [entries[i] for i in np.unique(np.abs(sizes[None] - targets[:, None]).argmin(axis=1))]


class PushTable:
    """A loaded (or new) push table of one model. ``doc`` is the JSON document."""

    def __init__(self, doc: dict, path: Path | None = None) -> None:
        self.doc = doc
        self.path = path

    # --- construction ------------------------------------------------------------------------------------------
    @classmethod
    def new(cls, model: str, settings: dict | None = None) -> PushTable:
        doc = {
            "schema_version": SCHEMA_VERSION,
            "mujoco_version": mujoco.__version__,
            "model": model,
            "fingerprints": {},
            "weights": {
                "state": 1.0,
                "torque": C.TORQUE_COST_WEIGHT,
                "control_period_s": C.CONTROL_PERIOD_S,
            },
            "entries": [],
            "chains": {},
        }
        doc.update(settings or {})
        return cls(doc)

    @property
    def model(self) -> str:
        return self.doc["model"]

    @property
    def entries(self) -> list[dict]:
        return self.doc["entries"]

    @property
    def chains(self) -> dict[str, dict]:
        return self.doc["chains"]

    def add_fingerprint(self, bm: BalanceModel) -> None:
        key = foot_key(bm)
        have = self.doc["fingerprints"].get(key)
        if have is not None and have != bm.fingerprint:
            raise TableError(f"table holds {self.model} {key} fingerprint {have}, the model now is {bm.fingerprint}")
        self.doc["fingerprints"][key] = bm.fingerprint

    def put_entry(self, entry: dict) -> None:
        """Add or replace the entry with the same key (foot, kind, site, direction, size)."""
        entry = self._split_timing(dict(entry), "entries", "/".join(str(x) for x in _entry_key(entry)))
        entry["size"] = round(float(entry["size"]), SIZE_DECIMALS)
        key = _entry_key(entry)
        self.doc["entries"] = [e for e in self.entries if _entry_key(e) != key] + [entry]
        self.doc["entries"].sort(key=_entry_key)

    def _split_timing(self, record: dict, section: str, key: str) -> dict:
        """``record`` without its ``TIMING_KEYS``; those go to the ``timing`` section (outside the checksum)."""
        timing = {k: record.pop(k) for k in sorted(TIMING_KEYS) if k in record}
        if timing:
            self.doc.setdefault("timing", {}).setdefault(section, {})[key] = timing
        return record

    def save(self, path: str | Path | None = None) -> Path:
        """Write atomically (a reader sees the old file or the new one)."""
        path = Path(path or self.path or default_path(self.model))
        self.doc["checksum"] = _checksum(self.doc)
        atomic_write_json(path, self.doc)
        self.path = path
        return path

    def _put_chain_entry(self, section: str, foot: str, site: str, direction: int, record: dict, settings: dict):
        chain = self.doc.setdefault(section, {}).setdefault(late_key(foot, site, direction), {"entries": []})
        if chain.get("settings") not in (None, settings):
            record = dict(record, settings=settings)  # made otherwise than the chain: its own settings
        else:
            chain["settings"] = settings
        size = round(float(record["size"]), SIZE_DECIMALS)
        record = self._split_timing(dict(record), section, f"{late_key(foot, site, direction)}/{size}")
        chain["entries"] = sorted([e for e in chain["entries"] if e["size"] != size] + [dict(record, size=size)],
                                  key=lambda e: e["size"])  # fmt: skip

    def _chain_entries(self, section: str, foot: str, site: str, direction: int, balanced_only: bool) -> list[dict]:
        chain = self.doc.get(section, {}).get(late_key(foot, site, direction), {})
        return [e for e in chain.get("entries", []) if e.get("all_balanced") or not balanced_only]

    # --- late entries (``mjbalance.synthesis.late``) ------------------------------------------------------------
    def put_late(self, foot: str, site: str, direction: int, record: dict, settings: dict) -> None:
        """Add or replace the late entry of the same force in the chain (foot, site, direction). The chain records the
        settings of its first entries; an entry made with other settings carries its own (``settings``)."""
        self._put_chain_entry("late", foot, site, direction, record, settings)

    def late_settings(self, foot: str, site: str, direction: int, size: float) -> dict:
        """The settings the late entry of ``size`` was made with: its own where it carries them, else its chain's."""
        chain = self.doc.get("late", {}).get(late_key(foot, site, direction), {})
        rounded = round(float(size), SIZE_DECIMALS)
        entry = next((e for e in chain.get("entries", []) if e["size"] == rounded), None)
        if entry is None:
            raise TableError(f"no late entry of {size:g} N in {late_key(foot, site, direction)}")
        return entry.get("settings") or chain["settings"]

    def late_entries(self, foot: str, site: str, direction: int, balanced_only: bool = True) -> list[dict]:
        """The late entries of one chain by increasing force (only those whose cases all kept balance)."""
        return self._chain_entries("late", foot, site, direction, balanced_only)

    # --- trajectory entries (``mjbalance.control.trajectory``, made by ``mjbalance.synthesis.trajectory``) ------
    def put_trajectory(self, entry: dict, settings: dict) -> None:
        """Add or replace the trajectory entry of the same size in its chain (foot, kind, site, direction) of the
        ``trajectories`` section; as for ``put_late``, an entry made with other settings than its chain's carries
        its own, and its timing fields go to the ``timing`` section."""
        key = chain_key(entry["foot"], entry["kind"], entry["site"], int(entry["direction"]))
        chain = self.doc.setdefault("trajectories", {}).setdefault(key, {"entries": []})
        if chain.get("settings") not in (None, settings):
            entry = dict(entry, settings=settings)
        else:
            chain["settings"] = settings
        size = round(float(entry["size"]), SIZE_DECIMALS)
        entry = self._split_timing(dict(entry), "trajectories", f"{key}/{size}")
        chain["entries"] = sorted([e for e in chain["entries"] if e["size"] != size] + [dict(entry, size=size)],
                                  key=lambda e: e["size"])  # fmt: skip

    def trajectory_entries(self, foot: str, kind: str, site: str, direction: int,
                           balanced_only: bool = True) -> list[dict]:  # fmt: skip
        """The trajectory entries of one chain by increasing size (by default only those verified balanced)."""
        chain = self.doc.get("trajectories", {}).get(chain_key(foot, kind, site, direction), {})
        return [e for e in chain.get("entries", []) if e.get("all_balanced") or not balanced_only]

    def lookup_trajectory(self, bm: BalanceModel, push: Push) -> dict:
        """The stored trajectory entry for a known push: the balanced one of the same foot, kind, site and direction
        nearest at or above its size (the lookup rule of the other entries); ``TableError`` beyond the largest."""
        foot = self.check_model(bm)
        es = self.trajectory_entries(foot, push.kind, push.location, push.direction)
        where = f"{push.kind} at {push.location} direction {push.direction:+d} ({foot})"
        if not es:
            raise TableError(f"table {self.path} has no balanced trajectory entries for {bm.name} {where}")
        for e in es:
            if e["size"] >= push.size * (1 - 1e-9):
                return e
        unit = PUSH_UNITS[push.kind]
        raise TableError(f"{push.kind} push {push.size:g} {unit} is beyond the largest trajectory entry "
                         f"{es[-1]['size']:g} {unit} for {bm.name} {where}; no extrapolation")  # fmt: skip

    # --- queries -----------------------------------------------------------------------------------------------
    def check_model(self, bm: BalanceModel) -> str:
        """The foot key of ``bm``; raises when the table was not made for this body and foot."""
        if bm.name != self.model:
            raise TableError(f"table {self.path} is for {self.model}, not {bm.name}")
        key = foot_key(bm)
        have = self.doc["fingerprints"].get(key)
        if have is None:
            raise TableError(
                f"table {self.path} has no entries for the {key} foot of {bm.name}; "
                + reoptimize_hint(bm.name, "human" if key == "human" else bm.foot_variant)
            )
        if have != bm.fingerprint:
            raise TableError(
                f"table {self.path} was made for another {bm.name} body or foot ({key}: fingerprint {have}, "
                f"now {bm.fingerprint}); " + reoptimize_hint(bm.name, bm.foot_variant)
            )
        return key

    def balanced_entries(self, foot: str, kind: str, site: str, direction: int) -> list[dict]:
        """Entries of one chain whose cases all kept balance, by increasing size."""
        es = [
            e for e in self.entries
            if e["foot"] == foot and e["kind"] == kind and e["site"] == site and int(e["direction"]) == direction
            and e.get("all_balanced")
        ]  # fmt: skip
        return sorted(es, key=lambda e: e["size"])

    def sites(self, foot: str, kind: str) -> list[str]:
        """The sites with ``kind`` entries for ``foot`` (balanced or not), sorted by name."""
        return sorted({e["site"] for e in self.entries if e["foot"] == foot and e["kind"] == kind})

    def nearest_site(self, bm: BalanceModel, kind: str, height_m: float, direction: int | None = None) -> str | None:
        """The site with entries whose height above the ankle is nearest ``height_m`` (m); None if no site has any.

        ``kind``: ``impulse`` or ``constant`` (the sites of ``sites``), or ``late`` (the model's sites with balanced
        late entries toward ``direction``). Ties go to the first site in that order."""
        foot = self.check_model(bm)
        if kind == "late":
            have = [s for s in bm.site_names if self.late_entries(foot, s, int(direction or 0))]
        else:
            have = self.sites(foot, kind)
        return min(have, key=lambda s: abs(bm.site_height_m(s) - height_m)) if have else None

    def at_nearest_site(
        self, bm: BalanceModel, kind: str, size: float, site: str, direction: int | None = None
    ) -> tuple[str, float] | None:
        """Where a ``kind`` push of ``size`` at ``site`` is looked up (module docstring, *Another site*): the
        nearest site with entries (``nearest_site``) and the size there with the same ankle moment, size h / h_near
        (N or N.s, whatever ``size`` is in); None if no site has entries."""
        height = bm.site_height_m(site)
        near = self.nearest_site(bm, kind, height, direction)
        return None if near is None else (near, size * height / bm.site_height_m(near))

    def largest_force_n(self, bm: BalanceModel, kind: str, site: str) -> float | None:
        """The largest force (N) of the balanced ``kind`` entries toward either direction at ``site``, or at the
        nearest site with entries at the same ankle moment (``at_nearest_site``); an impulse's force is its size
        over the paper's ``IMPULSE_DURATION_S``. None where no site has any."""
        foot = self.check_model(bm)
        near = self.nearest_site(bm, kind, bm.site_height_m(site))
        if near is None:
            return None
        sizes = [e["size"] for d in (1, -1) for e in self.balanced_entries(foot, kind, near, d)]
        if not sizes:
            return None
        largest = max(sizes) * bm.site_height_m(near) / bm.site_height_m(site)
        return largest / C.IMPULSE_DURATION_S if kind == "impulse" else largest

    def kind_prior(self, bm: BalanceModel) -> KindPrior:
        """The push belief's prior over each kind's force at each of ``bm``'s sites (``control.belief.KindPrior``):
        the largest this table holds of each kind there (``largest_force_n``)."""
        limits: dict[str, dict[str, float]] = {"impulse": {}, "constant": {}}
        for kind, out in limits.items():
            for site in bm.site_names:
                f = self.largest_force_n(bm, kind, site)
                if f is not None:
                    out[site] = f
        return KindPrior(impulse_force_max_n=limits["impulse"], constant_force_max_n=limits["constant"])

    def frontier(self, foot: str, kind: str, site: str, direction: int) -> dict:
        """The largest size whose optimization kept every case balanced, and the smallest that did not (or None)."""
        chain = self.chains.get(chain_key(foot, kind, site, direction), {})
        ok = self.balanced_entries(foot, kind, site, direction)
        failed = [
            e["size"] for e in self.entries
            if e["foot"] == foot and e["kind"] == kind and e["site"] == site and int(e["direction"]) == direction
            and not e.get("all_balanced")
        ]  # fmt: skip
        largest = ok[-1]["size"] if ok else None
        above = [s for s in failed if largest is None or s > largest]
        stored = chain.get("smallest_failed")
        if stored is not None and largest is not None and stored <= largest:
            stored = None  # superseded by a later extension of the chain
        return {
            "largest_balanced": largest,
            "smallest_failed": min(above) if above else stored,
            "unit": PUSH_UNITS[kind],
            "done": bool(chain.get("done", False)),
            "stop_reason": chain.get("stop_reason"),
            "lqr_max": chain.get("lqr_max"),
        }

    def lookup(
        self,
        bm: BalanceModel,
        kind: str,
        size: float,
        direction: int = 1,
        site: str | None = None,
        height_m: float | None = None,
    ) -> TableEntry:
        """Gains and desired state for a push (module docstring: nearest entry at or above; state interpolated)."""
        foot = self.check_model(bm)
        if kind not in PUSH_UNITS:
            raise TableError(f"unknown push kind {kind!r}; valid: {', '.join(PUSH_UNITS)}")
        if direction not in (1, -1):
            raise TableError(f"push direction must be +1 or -1, got {direction!r}")
        if not math.isfinite(size) or size < 0:
            raise TableError(f"push size must be a finite number >= 0, got {size!r}")
        have_sites = self.sites(foot, kind)
        if site is None:
            if height_m is None:
                raise TableError("lookup needs a site or a push height")
            site = self.nearest_site(bm, kind, height_m)
            if site is None:
                raise TableError(f"table has no {kind} entries for {bm.name} ({foot})")
        if site not in have_sites:
            bm.push_point(site)  # unknown site: the model's message
            raise TableError(
                f"table has no {kind} entries at {site!r} for {bm.name} ({foot}); sites with entries: "
                + (", ".join(have_sites) or "none")
            )
        es = self.balanced_entries(foot, kind, site, direction)
        unit = PUSH_UNITS[kind]
        if not es:
            raise TableError(f"table has no balanced {kind} entries at {site} direction {direction:+d} ({foot})")
        sizes = np.array([e["size"] for e in es])
        if size > sizes[-1] * (1 + 1e-9):
            f = self.frontier(foot, kind, site, direction)
            beyond = f" (optimization failed at {f['smallest_failed']} {unit})" if f["smallest_failed"] else ""
            raise TableError(
                f"{kind} push {size:g} {unit} at {site} (direction {direction:+d}) is beyond the table's largest "
                f"entry {sizes[-1]:g} {unit} for {bm.name} ({foot}){beyond}; the table does not extrapolate"
            )
        i = int(np.searchsorted(sizes, size - 1e-9 * max(1.0, size)))
        e = es[i]
        xd_hi = np.asarray(e["desired_state"], float)
        s_lo, xd_lo = (
            (0.0, np.zeros_like(xd_hi)) if i == 0 else (es[i - 1]["size"], np.asarray(es[i - 1]["desired_state"]))
        )
        w = 1.0 if e["size"] == s_lo else (size - s_lo) / (e["size"] - s_lo)
        xd = xd_lo + w * (xd_hi - xd_lo)
        return TableEntry(
            gains=np.asarray(e["gains"], float),
            desired_state=xd,
            entry_size=float(e["size"]),
            size=float(size),
            kind=kind,
            site=site,
            direction=direction,
            foot=foot,
        )

    def lookup_push(self, bm: BalanceModel, push: Push) -> TableEntry:
        return self.lookup(bm, push.kind, push.size, push.direction, site=push.location)


def _entry_key(e: dict) -> tuple:
    return (e["foot"], e["kind"], e["site"], int(e["direction"]), round(float(e["size"]), SIZE_DECIMALS))


def load_table(model: str, path: str | Path | None = None, check_fingerprints: bool = True) -> PushTable:
    """Load and check a table (default: the shipped one of ``model``); raises ``TableError`` with one line."""
    path = Path(path) if path is not None else default_path(model)
    hint = reoptimize_hint(model)
    if not path.is_file():
        raise TableError(f"no push table at {path}; " + hint)
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TableError(f"push table {path} is truncated or corrupted ({e.msg if hasattr(e, 'msg') else e}); "
                         + hint) from None  # fmt: skip
    if not isinstance(doc, dict) or "checksum" not in doc or "entries" not in doc:
        raise TableError(f"push table {path} is not a push table (no checksum or entries); " + hint)
    if doc.get("schema_version") != SCHEMA_VERSION:
        raise TableError(f"push table {path} has schema {doc.get('schema_version')}, expected {SCHEMA_VERSION}; "
                         + hint)  # fmt: skip
    if _checksum(doc) != doc["checksum"]:
        raise TableError(f"push table {path} is corrupted (checksum mismatch); " + hint)
    if doc.get("model") != model:
        raise TableError(f"push table {path} is for {doc.get('model')}, not {model}")
    if doc.get("mujoco_version") != mujoco.__version__:
        raise TableError(
            f"push table {path} was made with MuJoCo {doc.get('mujoco_version')}, this is {mujoco.__version__}; " + hint
        )
    if check_fingerprints:
        for foot, fp in doc.get("fingerprints", {}).items():
            if foot in ("pinned", "contact", "human") and standard_fingerprint(model, foot) != fp:
                raise TableError(
                    f"push table {path} was made for another {model} body or foot ({foot}: fingerprint {fp}, now "
                    f"{standard_fingerprint(model, foot)}); " + reoptimize_hint(model, foot)
                )
    return PushTable(doc, path)


@functools.lru_cache(maxsize=16)
def _cached_table(model: str, path: str, mtime_ns: int) -> PushTable:
    return load_table(model, path)


def cached_table(model: str, path: str | Path | None = None) -> PushTable:
    """``load_table`` memoized on (model, path, file modification time)."""
    p = Path(path) if path is not None else default_path(model)
    try:
        mtime = p.stat().st_mtime_ns
    except OSError:
        mtime = -1
    return _cached_table(model, str(p), mtime)


def table_controller(bm: BalanceModel, push: Any = None, table: str | Path | PushTable | None = None,
                     **_: Any) -> Controller:  # fmt: skip
    """The paper's controller with the gains and desired state the push table gives for this (known) push."""
    if not isinstance(push, Push):
        raise TableError("the table controller needs the push (kind, size, direction, site) to look up")
    t = table if isinstance(table, PushTable) else cached_table(bm.name, table)
    if push.size == 0:
        return LinearFeedback(gains=t.lookup(bm, push.kind, 0.0, 1, site=push.location).gains,
                              desired_state=np.zeros(2 * bm.n_joints))  # fmt: skip
    e = t.lookup_push(bm, push)
    return LinearFeedback(gains=e.gains, desired_state=e.desired_state)
