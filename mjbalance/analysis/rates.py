"""Recovery rates: how often a controller holds one push size over many encoder-noise draws.

A max push found by search with one noise draw per size sits where the first rare miss falls. The rate measurement
instead fixes one size per row (the judged size, ``mjbalance.analysis.judged_sizes``) and runs ``draws``
encoder-noise draws of it:

- **Rows**: model, foot, site, push kind and direction (``RateRow``).
- **Draws**: draw i of a measurement uses seed ``seed_base + i``; the encoder noise of a draw is seeded by
  ``noise_seed(seed, row)`` alone, so a draw is reproducible by itself, whatever else ran beside it, and every
  controller compared sees the same noise. Development seeds are ``DEVELOPMENT_SEEDS`` (0-99), held-out seeds start
  at ``HELD_OUT_SEED_BASE`` (1000); a measurement uses one set or the other, never both.
- **Recovered**: ``maxpush``'s rule (no failure, at rest over the last 0.5 s of the 6 s horizon).
- **Rate** recovered / draws with its 95% Wilson score interval (``wilson_interval``).

Draws run one per worker process (``ProcessPoolExecutor``) or one per Ray task (``backend="ray"``). With ``output``
every finished draw is appended to that JSON file (written atomically), and a run given a file that already holds
draws of the same measurement runs only the missing ones: a killed run continues where it stopped.
"""

from __future__ import annotations

import math
import os
import subprocess
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mjbalance import constants as C
from mjbalance.analysis.judged_sizes import (
    JUDGED_SIZES_PATH,
    compute_judged_row,
    judged_size,
    load_judged_sizes,
    row_key,
)
from mjbalance.core.pushes import PUSH_KINDS, PUSH_UNITS, Push
from mjbalance.core.recovery import VERIFY_HORIZON_S
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_json

DEVELOPMENT_SEEDS = range(0, 100)
"""Seeds for tuning and probes."""
HELD_OUT_SEED_BASE = 1000
"""Held-out seeds start here: the measurement that judges a controller uses none it was tuned on."""
WILSON_Z = 1.959963984540054
"""Normal quantile of the 95% two-sided interval, Phi^-1(0.975)."""
BACKENDS = ("local", "ray")
CONTROLLERS = ("online", "online-score", "table", "lqr")
"""The controllers a rate measurement can run: the online one (sees only the noisy encoders; ``online-score`` with
the expected-score policy of ``control.decide`` at its default ``DecisionConfig``), the table told the true push (the
oracle) and LQR; the last two ignore the encoder noise."""
SCHEMA = 1


@dataclass(frozen=True)
class RateRow:
    """One row of a rate measurement: pushes of ``kind`` toward ``direction`` (+1: +x) at ``site``."""

    model: str
    kind: str
    direction: int
    site: str = "head"
    foot: str = "pinned"

    def __post_init__(self) -> None:
        if self.model not in C.MODEL_NAMES:
            raise MjBalanceError(f"unknown model {self.model!r}; valid: {', '.join(C.MODEL_NAMES)}")
        if self.kind not in PUSH_KINDS:
            raise MjBalanceError(f"unknown push kind {self.kind!r}; valid: {', '.join(PUSH_KINDS)}")
        if self.direction not in (1, -1):
            raise MjBalanceError(f"push direction must be +1 or -1, got {self.direction!r}")
        if self.foot not in ("pinned", "contact"):
            raise MjBalanceError(f"foot must be pinned or contact, got {self.foot!r}")

    @property
    def key(self) -> str:
        """``model|foot|site|kind|+1``, as in the judged-sizes file."""
        return row_key(self.model, self.foot, self.site, self.kind, self.direction)


@dataclass(frozen=True)
class RateConfig:
    """What a rate measurement runs.

    Attributes:
        draws: encoder-noise draws per row and noise level (seeds ``seed_base`` .. ``seed_base + draws - 1``).
        noise_degs: encoder noise levels (standard deviation, degrees); every row is measured at each.
        seed_base: the first seed (``HELD_OUT_SEED_BASE`` for held-out, 0 for development seeds).
        controller: the controller measured (``CONTROLLERS``; ``online`` by default).
        horizon_s: simulated time per draw (the rest test is over its last 0.5 s).
    """

    draws: int = 32
    noise_degs: tuple[float, ...] = (0.1,)
    seed_base: int = HELD_OUT_SEED_BASE
    controller: str = "online"
    horizon_s: float = VERIFY_HORIZON_S

    def __post_init__(self) -> None:
        if isinstance(self.draws, bool) or not isinstance(self.draws, int) or self.draws < 1:
            raise MjBalanceError(f"rate draws must be a whole number >= 1, got {self.draws!r}")
        if not self.noise_degs or any(not (math.isfinite(n) and n >= 0) for n in self.noise_degs):
            raise MjBalanceError(f"encoder noise levels must be finite numbers >= 0 degrees, got {self.noise_degs!r}")
        if isinstance(self.seed_base, bool) or not isinstance(self.seed_base, int) or self.seed_base < 0:
            raise MjBalanceError(f"seed base must be a whole number >= 0, got {self.seed_base!r}")
        seed_set(self.seed_base, self.draws)  # refuses a mix of development and held-out seeds
        if not (math.isfinite(self.horizon_s) and self.horizon_s > 0):
            raise MjBalanceError(f"horizon must be a finite number of seconds > 0, got {self.horizon_s!r}")
        if self.controller not in CONTROLLERS:
            raise MjBalanceError(f"unknown controller {self.controller!r}; valid: {', '.join(CONTROLLERS)}")

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed_base, self.seed_base + self.draws))


def seed_set(seed_base: int, draws: int) -> str:
    """``development`` or ``held_out``: which set seeds ``seed_base`` .. ``seed_base + draws - 1`` belong to;
    ``MjBalanceError`` if they straddle the two or fall between them (100-999)."""
    last = seed_base + draws - 1
    if last < DEVELOPMENT_SEEDS.stop:
        return "development"
    if seed_base >= HELD_OUT_SEED_BASE:
        return "held_out"
    raise MjBalanceError(
        f"seeds {seed_base}-{last} are neither all development seeds ({DEVELOPMENT_SEEDS.start}-"
        f"{DEVELOPMENT_SEEDS.stop - 1}) nor all held-out seeds ({HELD_OUT_SEED_BASE} and up)"
    )


def wilson_interval(recovered: int, draws: int, z: float = WILSON_Z) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion recovered / draws (95% with the default z):
    (p + z^2/2n -/+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)."""
    if draws < 1 or not 0 <= recovered <= draws:
        raise MjBalanceError(f"a Wilson interval needs 0 <= recovered <= draws and draws >= 1, got {recovered}/{draws}")
    p = recovered / draws
    z2 = z * z
    centre = p + z2 / (2 * draws)
    half = z * math.sqrt(p * (1 - p) / draws + z2 / (4 * draws * draws))
    den = 1 + z2 / draws
    return max(0.0, (centre - half) / den), min(1.0, (centre + half) / den)


def noise_seed(seed: int, row: RateRow) -> int:
    """The encoder-noise seed of one draw: a function of the draw's seed and the row alone (64 bits)."""
    state = np.random.SeedSequence([int(seed), zlib.crc32(row.key.encode())]).generate_state(2, np.uint32)
    return int(state[0]) << 32 | int(state[1])


def run_draw(row: RateRow, size: float, seed: int, noise_deg: float, controller: str = "online",
             horizon_s: float = VERIFY_HORIZON_S) -> dict:  # fmt: skip
    """One draw: the push ``size`` on ``row`` under ``controller`` with the encoder noise of ``(seed, row)``; a
    JSON-ready record (``recovered``, ``fail_reason``, ``wall_s``, ``cpu_s``: this process's CPU time)."""
    from mjbalance.core.models import load_model
    from mjbalance.core.recovery import verify_config
    from mjbalance.core.sim import simulate

    t0, c0 = time.perf_counter(), time.process_time()
    bm = load_model(row.model, foot=row.foot)
    push = Push(row.kind, float(size), row.direction, row.site)
    ctl = build_controller(controller, bm, push, noise_deg, noise_seed(seed, row))
    r = simulate(bm, ctl, [push], config=verify_config(horizon_s))
    return {
        "row": row.key,
        "noise_deg": float(noise_deg),
        "seed": int(seed),
        "recovered": bool(r.balanced[0]),
        "fail_reason": r.fail_reason[0] or None,
        "wall_s": round(time.perf_counter() - t0, 3),
        "cpu_s": round(time.process_time() - c0, 3),
    }


def build_controller(name: str, bm, push: Push, noise_deg: float, seed: int):
    """One case's controller: ``online`` with today's defaults (``OnlineConfig(seed=seed)``, the estimator at
    ``noise_deg``), or ``table`` / ``lqr`` (which read no encoders)."""
    from mjbalance.control.table import cached_table

    if name in ("online", "online-score"):
        from mjbalance.control.estimator import EstimatorConfig
        from mjbalance.control.online import OnlineConfig, OnlineController

        policy = "score" if name == "online-score" else "rules"
        return OnlineController(
            bm, cached_table(bm.name), OnlineConfig(seed=seed, policy=policy), EstimatorConfig(noise_deg=noise_deg)
        )
    if name == "table":
        from mjbalance.control.table import table_controller

        return table_controller(bm, push, table=cached_table(bm.name))
    if name == "lqr":
        from mjbalance.control.feedback import lqr_controller

        return lqr_controller(bm, push)
    raise MjBalanceError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")


def _draw_task(row: dict, size: float, seed: int, noise_deg: float, controller: str, horizon_s: float) -> dict:
    return run_draw(RateRow(**row), size, seed, noise_deg, controller, horizon_s)


def row_sizes(rows: Sequence[RateRow], noise_degs: Sequence[float], sizes: dict | None = None,
              judged_path: str | Path | None = JUDGED_SIZES_PATH) -> dict[tuple[str, float], dict]:  # fmt: skip
    """Per (row key, noise): the size and how it was chosen. ``sizes`` (row key -> size) gives it (``given``);
    otherwise the judged-sizes file (``judged``, with its limit); a row or noise the file lacks is computed now by
    the same rule (``computed``, not frozen)."""
    doc = None
    out = {}
    for row in rows:
        for noise in noise_degs:
            if sizes and row.key in sizes:
                out[(row.key, noise)] = {"size": float(sizes[row.key]), "chosen": "given"}
                continue
            if doc is None and judged_path is not None and Path(judged_path).exists():
                doc = load_judged_sizes(judged_path)
            try:
                if doc is None:
                    raise MjBalanceError("no judged sizes file")
                e = judged_size(doc, row.model, row.kind, row.direction, noise, row.site, row.foot)
                out[(row.key, noise)] = {"size": e["size"], "chosen": "judged", **_limits(e)}
            except MjBalanceError:
                j = compute_judged_row(row.model, row.kind, row.direction, [noise], row.site, row.foot)
                e = next(iter(j["by_noise"].values()))
                out[(row.key, noise)] = {"size": e["size"], "chosen": "computed", **_limits(e)}
    return out


def _limits(entry: dict) -> dict:
    """A judged entry's limit and both bounds it is the smaller of."""
    return {
        "limit": entry["limit"],
        "oracle_cap": entry["oracle_cap"],
        "detection_limited": entry["detection_limited"]["max"],
    }


def default_rate_rows(
    models: Sequence[str] = C.MODEL_NAMES,
    foot: str = "pinned",
    site: str = "head",
    kinds: Sequence[str] = PUSH_KINDS,
    directions: Sequence[int] = (1, -1),
) -> list[RateRow]:
    """Every model x kind x direction at one site and foot."""
    return [RateRow(m, k, d, site, foot) for m in models for k in kinds for d in directions]


def source_digest() -> str:
    """sha256 of the package's Python sources (path and content of every ``mjbalance/**/*.py``): the code measured,
    also where the checkout has uncommitted changes."""
    import hashlib

    pkg = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in sorted(pkg.rglob("*.py")):
        h.update(str(f.relative_to(pkg)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def git_commit() -> dict:
    """The package's git commit, whether its tree had changes (None where it is not a git checkout) and
    ``source_digest``."""
    root = Path(__file__).resolve().parents[2]
    digest = source_digest()
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, timeout=10).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "mjbalance"],
                               capture_output=True, text=True, check=True, timeout=10).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None, "source_sha256": digest}
    return {"commit": head, "dirty": bool(dirty), "source_sha256": digest}


def _summary(rows: Sequence[RateRow], config: RateConfig, chosen: dict, records: dict) -> list[dict]:
    out = []
    for noise in config.noise_degs:
        for row in rows:
            done = [records[(row.key, float(noise), s)] for s in config.seeds if (row.key, float(noise), s) in records]
            k, n = sum(d["recovered"] for d in done), len(done)
            lo, hi = wilson_interval(k, n) if n else (None, None)
            c = chosen[(row.key, noise)]
            out.append({
                **asdict(row), "key": row.key, "size": c["size"], "unit": PUSH_UNITS[row.kind],
                "size_chosen": c["chosen"], "limit": c.get("limit"), "oracle_cap": c.get("oracle_cap"),
                "detection_limited": c.get("detection_limited"), "noise_deg": float(noise),
                "draws": n, "recovered": k, "rate": round(k / n, 4) if n else None,
                "ci_low": None if lo is None else round(lo, 4), "ci_high": None if hi is None else round(hi, 4),
                "seeds": [d["seed"] for d in done], "failed_seeds": [d["seed"] for d in done if not d["recovered"]],
                "complete": n == config.draws,
            })  # fmt: skip
    return out


def measure_rates(
    rows: Sequence[RateRow],
    config: RateConfig = RateConfig(),
    sizes: dict[str, float] | None = None,
    workers: int = 1,
    backend: str = "local",
    progress: Callable[[int, int], None] | None = None,
    output: str | Path | None = None,
    judged_path: str | Path | None = JUDGED_SIZES_PATH,
    ray_address: str | None = None,
    run: bool = True,
) -> dict:
    """Run ``config.draws`` draws of every row at every noise level and summarize each (module docstring).

    Args:
        rows: the rows measured.
        config: draws, noise levels, seeds, controller.
        sizes: row key -> push size (N.s or N), overriding the judged sizes.
        workers: worker processes (local) or Ray CPUs; 1 runs in this process.
        backend: ``local`` or ``ray``.
        progress: called as ``progress(done, total)`` after every draw.
        output: a JSON file that receives every finished draw (atomically); draws already in it are not run again.
        judged_path: the judged-sizes file (None: compute every size now).
        ray_address: a running Ray cluster (None: start one with ``workers`` CPUs).
        run: False runs no draw and summarizes those ``output`` holds (a partial measurement's table).

    Returns a JSON-ready dict: the settings, the commit, ``rows`` (one per row and noise level: ``size``, ``unit``,
    ``draws``, ``recovered``, ``rate``, ``ci_low``, ``ci_high``, ``noise_deg``, ``seeds``, ``size_chosen``,
    ``limit``) and ``records`` (every draw).
    """
    import mujoco

    if backend not in BACKENDS:
        raise MjBalanceError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise MjBalanceError(f"workers must be a whole number >= 1, got {workers!r}")
    if not rows:
        raise MjBalanceError("a rate measurement needs at least one row")
    chosen = row_sizes(rows, config.noise_degs, sizes, judged_path)
    settings = {
        "controller": config.controller,
        "horizon_s": config.horizon_s,
        "seed_base": config.seed_base,
        "seed_set": seed_set(config.seed_base, config.draws),
        "draws": config.draws,
        "noise_degs": [float(n) for n in config.noise_degs],
        "noise_seed": "noise_seed(seed, row): SeedSequence([seed, crc32(row key)])",
        "recovered": "maxpush's rule: no failure, at rest over the last 0.5 s",
        "interval": "Wilson score, 95%",
        "mujoco_version": mujoco.__version__,
    }
    if config.controller == "online-score":  # the decision rule's settings (control.decide)
        from mjbalance.control.decide import DecisionConfig

        settings["decision"] = DecisionConfig().to_json()
    records: dict[tuple[str, float, int], dict] = {}
    extra: list[dict] = []
    extra_sizes: list[dict] = []
    started = git_commit()
    wall_before = 0.0
    before: dict = {}
    if output is not None and Path(output).exists():
        records, extra, extra_sizes, wall_before, before = _resume(Path(output), settings, chosen)
    if not run and before:  # a summary: the run that made the file
        started = {k: before.get(k) for k in ("commit", "dirty", "source_sha256")}
        workers, backend = before.get("workers", workers), before.get("backend", backend)
    todo = [(row, float(noise), seed) for noise in config.noise_degs for row in rows for seed in config.seeds
            if run and (row.key, float(noise), seed) not in records]  # fmt: skip
    total = len(rows) * len(config.noise_degs) * config.draws
    t0 = time.perf_counter()

    def result() -> dict:
        return {
            "schema": SCHEMA,
            "settings": settings,
            **started,
            "wall_s": round(wall_before + (time.perf_counter() - t0 if run else 0.0), 1),
            "cpu_s": round(sum(d.get("cpu_s", 0.0) for d in [*records.values(), *extra]), 1),
            "workers": workers,
            "backend": backend,
            "rows": _summary(rows, config, chosen, records),
            "sizes": [{"row": k, "noise_deg": float(n), **v} for (k, n), v in chosen.items()] + extra_sizes,
            "records": sorted([*records.values(), *extra], key=lambda d: (d["noise_deg"], d["row"], d["seed"])),
        }

    def handle(rec: dict) -> None:
        rec = {**rec, "commit": started["commit"], "source_sha256": started["source_sha256"]}
        records[(rec["row"], rec["noise_deg"], rec["seed"])] = rec
        if output is not None:
            atomic_write_json(output, result())
        if progress:
            progress(len(records), total)

    if progress:
        progress(len(records), total)
    args = [(asdict(row), chosen[(row.key, noise)]["size"], seed, noise, config.controller, config.horizon_s)
            for row, noise, seed in todo]  # fmt: skip
    if not args:
        pass
    elif backend == "ray":
        _run_ray(args, workers, ray_address, handle)
    elif workers == 1 or len(args) <= 1:
        for a in args:
            handle(_draw_task(*a))
    else:
        _run_local(args, workers, handle)
    out = result()
    if output is not None and run:
        atomic_write_json(output, out)
    return out


def _resume(path: Path, settings: dict, chosen: dict) -> tuple[dict, list[dict], list[dict], float, dict]:
    """The draws already in ``path``: (this measurement's by key, other rows' records, other rows' sizes, the wall
    time they took, the file itself); refuses a file of another measurement or of a row at another size."""
    import json

    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise MjBalanceError(f"cannot resume from {path}: {e}") from None
    old = doc.get("settings", {})
    for k in ("controller", "horizon_s", "mujoco_version", "noise_seed"):
        if old.get(k) != settings[k]:
            raise MjBalanceError(f"{path} holds another measurement ({k}: {old.get(k)!r}, not {settings[k]!r}); "
                                 "give another output file")  # fmt: skip
    old_sizes = {(s["row"], float(s["noise_deg"])): s for s in doc.get("sizes", [])}
    for key, s in old_sizes.items():
        if key in chosen and s["size"] != chosen[key]["size"]:
            raise MjBalanceError(f"{path} measured {key[0]} at {key[1]:g} deg at size {s['size']}, not "
                                 f"{chosen[key]['size']}; give another output file")  # fmt: skip
    records, extra = {}, []
    for rec in doc.get("records", []):
        key = (rec["row"], float(rec["noise_deg"]))
        if key in chosen:
            records[(rec["row"], float(rec["noise_deg"]), int(rec["seed"]))] = rec
        elif key in old_sizes:
            extra.append(rec)
    extra_sizes = [s for key, s in old_sizes.items() if key not in chosen]
    return records, extra, extra_sizes, float(doc.get("wall_s", 0.0)), doc


def _run_local(args: list[tuple], workers: int, handle: Callable[[dict], None]) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        pending = {pool.submit(_draw_task, *a) for a in args}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                handle(f.result())


def _run_ray(args: list[tuple], workers: int, address: str | None, handle: Callable[[dict], None]) -> None:
    try:
        import ray
    except ImportError:
        raise MjBalanceError("the ray backend needs ray: pip install 'mjbalance[ray]'") from None
    started = False
    if not ray.is_initialized():
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                 log_to_driver=False)  # fmt: skip
        started = True
    try:
        task = ray.remote(num_cpus=1)(_draw_task)
        pending = [task.remote(*a) for a in args]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                handle(ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def report_rates(
    models: Sequence[str] = C.MODEL_NAMES,
    draws: int = 4,
    noise_deg: float = 0.1,
    seed_base: int = HELD_OUT_SEED_BASE,
    workers: int | None = None,
    backend: str = "local",
    progress: Callable[[int, int], None] | None = None,
    output: str | Path | None = None,
) -> dict:
    """The report's online section: the online controller's rate at the judged size of every pinned-foot head row
    of ``models`` (both kinds and directions), ``draws`` held-out draws each at ``noise_deg``."""
    return measure_rates(default_rate_rows(models), RateConfig(draws=draws, noise_degs=(noise_deg,),
                         seed_base=seed_base), workers=workers or os.cpu_count() or 1, backend=backend,
                         progress=progress, output=output)  # fmt: skip


def format_rates(result: dict) -> str:
    """The measurement as a text table."""
    s = result["settings"]
    lines = [
        f"recovery rate of {s['controller']} at the judged sizes, {s['draws']} draws per row ({s['seed_set']} seeds "
        f"{s['seed_base']}-{s['seed_base'] + s['draws'] - 1}), 95% Wilson interval",
        f"{'model':<11} {'foot':<7} {'site':<5} {'kind':<9} {'dir':>3} {'noise':>6} {'size':>8} {'unit':<4} "
        f"{'limit':<9} {'held':>7} {'rate':>5}  95% interval",
    ]
    for r in result["rows"]:
        rate = "-" if r["rate"] is None else f"{r['rate']:.2f}"
        ci = "-" if r["ci_low"] is None else f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}]"
        lines.append(
            f"{r['model']:<11} {r['foot']:<7} {r['site']:<5} {r['kind']:<9} {r['direction']:>+3d} "
            f"{r['noise_deg']:>6g} {r['size']:8.3f} {r['unit']:<4} {str(r['limit'] or r['size_chosen']):<9} "
            f"{r['recovered']:>3}/{r['draws']:<3} {rate:>5}  {ci}" + ("" if r["complete"] else "  (incomplete)")
        )
    lines.append(f"wall time {result['wall_s']:.0f} s on {result['workers']} worker(s), commit {result['commit']}")
    return "\n".join(lines)


def rates_markdown(result: dict) -> str:
    """The measurement as a Markdown table: a line per row, a column per encoder noise (size, held, rate and its
    95% interval; an incomplete cell says so)."""
    noises = sorted({r["noise_deg"] for r in result["rows"]}, reverse=True)
    cells: dict[tuple, dict[float, dict]] = {}
    for r in result["rows"]:
        cells.setdefault((r["model"], r["foot"], r["site"], r["kind"], r["direction"]), {})[r["noise_deg"]] = r

    def cell(r: dict | None) -> str:
        if r is None or not r["draws"]:
            return "not run"
        text = (f"{r['size']:.2f} {r['unit']}: {r['recovered']}/{r['draws']}, {r['rate']:.2f} "
                f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}]")  # fmt: skip
        return text if r["complete"] else text + " (incomplete)"

    head = "| model | foot | push | " + " | ".join(f"{n:g} deg: size, held, rate [95% CI]" for n in noises) + " |"
    lines = [head, "|" + "---|" * (3 + len(noises))]
    for (model, foot, site, kind, d), by in cells.items():
        push = f"{kind} {'+x' if d > 0 else '-x'}" + ("" if site == "head" else f" at {site}")
        lines.append(f"| {model} | {foot} | {push} | " + " | ".join(cell(by.get(n)) for n in noises) + " |")
    return "\n".join(lines)


def rate_summary(result: dict) -> dict[str, Any]:
    """Totals over the rows of a measurement: draws, recovered, and the pooled rate."""
    n = sum(r["draws"] for r in result["rows"])
    k = sum(r["recovered"] for r in result["rows"])
    return {"draws": n, "recovered": k, "rate": round(k / n, 4) if n else None}
