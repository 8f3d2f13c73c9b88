"""Running the report's sections: at once in spawned worker processes (those whose ``NEEDS`` are done), or one
after another in this process, with one progress bar per section on stderr."""

from __future__ import annotations

import functools
import multiprocessing
import sys
import time
import traceback
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from mjbalance.report.config import TITLES, Progress, ReportConfig, Section, SectionFn
from mjbalance.report.sections import NEEDS, START_ORDER


def run_section(
    key: str, fn: SectionFn, cfg: ReportConfig, ctx: dict,
    progress: Progress | None = None,
) -> Section:  # fmt: skip
    start = time.perf_counter()
    try:
        sec = fn(cfg, ctx, progress or (lambda done, total: None))
    except Exception as e:  # noqa: BLE001 - one failing section must not lose the others; the README says so
        sec = Section(key, TITLES[key], status="error",
                      markdown=f"This section failed: `{type(e).__name__}: {e}`.",
                      data={"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()})  # fmt: skip
    sec.wall_s = time.perf_counter() - start
    return sec


_QUEUE: Any = None
"""In a worker process, the queue its sections' progress goes to (``_init_worker``)."""


def _init_worker(queue: Any) -> None:
    global _QUEUE
    _QUEUE = queue


def _section_in_worker(key: str, fn: SectionFn, cfg: ReportConfig, ctx: dict) -> tuple[Section, dict]:
    """Run one section in a worker process, its progress sent to the parent as (key, done, total); the section and
    what it left in ``ctx`` for later sections."""
    _QUEUE.put((key, 0, None))
    sec = run_section(key, fn, cfg, ctx, lambda done, total: _QUEUE.put((key, done, total)))
    return sec, ctx


class Bars:
    """One tqdm bar per section on stderr: what runs, its units done, and the time left at the rate of the units
    done since it started (``smoothing=0``: the mean rate, not a guess)."""

    def __init__(self, keys: Sequence[str], enabled: bool) -> None:
        from tqdm import tqdm

        self.bars = {
            k: tqdm(
                desc=f"{k:<8}",
                total=None,
                position=i,
                file=sys.stderr,
                disable=not enabled,
                smoothing=0,
                leave=True,
                dynamic_ncols=True,
                bar_format="{desc} {percentage:3.0f}%|{bar:20}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}",
            )  # fmt: skip
            for i, k in enumerate(keys)
        }
        for b in self.bars.values():
            b.set_postfix_str("waiting", refresh=True)

    def start(self, key: str) -> None:
        self.bars[key].reset(total=None)
        self.bars[key].set_postfix_str("running")

    def update(self, key: str, done: int, total: int | None) -> None:
        b = self.bars[key]
        if total is not None and b.total is None:
            b.reset(total=total)  # the clock starts with the first unit count, after the section's set-up
        elif total is not None and b.total != total:
            b.total = total
        b.n = done
        b.refresh()

    def finish(self, key: str, sec: Section) -> None:
        b = self.bars[key]
        if b.total is None:
            b.total = max(b.n, 1)
        b.n = b.total if sec.status == "ok" else b.n
        b.set_postfix_str(f"{sec.status} in {sec.wall_s:.0f} s")
        b.close()

    def close(self) -> None:
        for b in self.bars.values():
            b.close()


def run_sections(chosen: Mapping[str, SectionFn], cfg: ReportConfig, bars: Bars) -> dict[str, Section]:
    """Every chosen section (key -> function), those whose ``NEEDS`` are done at once in ``cfg.n_workers`` + 1
    processes (one more than CPUs: the comparison's own process mostly waits for its row workers), or one after
    another here."""
    done: dict[str, Section] = {}
    ctx: dict = {}
    if cfg.n_workers == 1 or len(chosen) == 1:
        for key, fn in chosen.items():
            bars.start(key)
            done[key] = sec = run_section(key, fn, cfg, ctx, functools.partial(bars.update, key))
            bars.finish(key, sec)
        return done
    # spawn, never fork: the parent holds MuJoCo thread pools and locks, and a forked child can deadlock on them
    mp = multiprocessing.get_context("spawn")
    queue = mp.SimpleQueue()
    waiting = sorted(chosen, key=START_ORDER.index)
    running: dict[Future, str] = {}
    with ProcessPoolExecutor(max_workers=min(len(chosen), cfg.n_workers + 1), mp_context=mp,
                             initializer=_init_worker, initargs=(queue,)) as pool:  # fmt: skip
        while waiting or running:
            for key in [k for k in waiting if all(n in done or n not in chosen for n in NEEDS.get(k, ()))]:
                waiting.remove(key)
                running[pool.submit(_section_in_worker, key, chosen[key], cfg, dict(ctx))] = key
            finished, _ = wait(running, timeout=0.2, return_when=FIRST_COMPLETED)
            while not queue.empty():
                key, n, total = queue.get()
                if total is None and n == 0:
                    bars.start(key)
                else:
                    bars.update(key, n, total)
            for fut in finished:
                key = running.pop(fut)
                try:
                    sec, left = fut.result()
                    ctx.update(left)
                except Exception as e:  # noqa: BLE001 - a worker that died loses its section only
                    sec = Section(key, TITLES[key], status="error", markdown=f"This section failed: `{e!r}`.",
                                  data={"error": repr(e)})  # fmt: skip
                done[key] = sec
                bars.finish(key, sec)
    return done
