"""The bound NLP's cost: one solve per model (zero start, full limits, head impulse toward +x), on one core.

Each model is solved in a fresh process started with ``OMP_NUM_THREADS=1`` (so that the BLAS under IPOPT and MUMPS
stays on one core, whatever the caller has loaded). The figures: wall seconds of the solve, this process's CPU
seconds (the honest figure on a shared machine), the build (CasADi expressions and IPOPT setup) seconds, IPOPT
iterations, the size found and the machine's load average.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from mjbalance import constants as C

TARGET_S: dict[str, float] = {"two_link": 10.0, "four_link": 60.0}
"""Seconds one solve should take at most on one idle core."""


def _one(model: str, kind: str, foot: str) -> dict[str, Any]:
    from mjbalance.analysis.bounds.nlp import bench_bound_solve

    return bench_bound_solve(model, kind, foot)


def bench_bounds(models: Sequence[str] = C.MODEL_NAMES, kind: str = "impulse", foot: str = "pinned") -> dict[str, Any]:
    """Per model: seconds, cpu_seconds, build_s, iterations, size, status, load (1-minute load average after)."""
    previous = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the spawned process before it loads any BLAS
    out: dict[str, Any] = {"kind": kind, "foot": foot, "cores": os.cpu_count(), "models": {}}
    try:
        for model in models:
            with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
                row = pool.submit(_one, model, kind, foot).result()
            row["load"] = os.getloadavg()[0]
            if model in TARGET_S:
                row["target_s"] = TARGET_S[model]
            out["models"][model] = row
    finally:
        if previous is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = previous
    return out
