"""Run the recipe's stages in dependency order into one data folder; resumable, timed, with one progress bar.

State (``recipe_state.json`` in the folder, written atomically after every stage): the recipe's settings, the
MuJoCo version, and per finished stage its wall and CPU seconds and a digest of every file it wrote with timing
fields left out (``output_digests``). A rerun skips finished stages and continues the one a kill interrupted (the
stages resume from the files themselves). A folder built with other settings or another MuJoCo version is refused.

Each stage runs in a spawned process with ``MJBALANCE_DATA_DIR`` set to the folder, so it reads and writes there
only, and its progress lines come back through a queue to the bar.
"""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing
import os
import queue as queue_mod
import resource
import sys
import time
import traceback
import zipfile
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_json, strip_timing
from mjbalance.recipe.config import RecipeConfig

STATE_FILE = "recipe_state.json"
_SKIP_SUFFIXES = (".lock", ".tmp")


def file_digest(path: Path) -> str:
    """A digest of a file's content without its timing: JSON without ``io.TIMING_KEYS`` (and a push table's checksum,
    which covers them), npz by array names and values (the zip's timestamps left out), anything else by bytes."""
    h = hashlib.sha256()
    if path.suffix == ".json":
        doc = json.loads(path.read_text())
        if isinstance(doc, dict) and "entries" in doc and "fingerprints" in doc:
            doc = {k: v for k, v in doc.items() if k != "checksum"}
        h.update(json.dumps(strip_timing(doc), sort_keys=True).encode())
    elif path.suffix == ".npz":
        with zipfile.ZipFile(path) as z:
            for name in sorted(z.namelist()):
                arr = np.load(io.BytesIO(z.read(name)), allow_pickle=False)
                h.update(name.encode() + str(arr.dtype).encode() + str(arr.shape).encode() + arr.tobytes())
    else:
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def output_digests(folder: Path) -> dict[str, str]:
    """``file_digest`` of every file under ``folder`` but the recipe's own state, by relative path."""
    return {
        str(p.relative_to(folder)): file_digest(p)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != STATE_FILE and not p.name.endswith(_SKIP_SUFFIXES) and not p.name.startswith(".")
    }


def _stage_process(name: str, cfg: RecipeConfig, out: str, q: Any) -> None:
    """A stage in its own process (``DATA_DIR`` is ``out``: set in the environment before the spawn)."""
    from mjbalance.recipe.stages import STAGE_FUNCTIONS

    c0 = _cpu_s()
    try:
        summary = STAGE_FUNCTIONS[name](cfg, Path(out), lambda line: q.put(("say", line)))
    except MjBalanceError as e:
        q.put(("error", str(e)))
        return
    except Exception:
        q.put(("error", traceback.format_exc()))
        return
    q.put(("done", {"summary": summary, "cpu_s": _cpu_s() - c0}))


def _cpu_s() -> float:
    """CPU seconds of this process and of its finished children (a stage's worker pool)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _run_stage(name: str, cfg: RecipeConfig, out: Path, bar: Any) -> dict[str, Any]:
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    old = os.environ.get(C.DATA_DIR_ENV)
    os.environ[C.DATA_DIR_ENV] = str(out)
    try:
        proc = ctx.Process(target=_stage_process, args=(name, cfg, str(out), q), name=f"recipe-{name}")
        proc.start()
    finally:
        if old is None:
            os.environ.pop(C.DATA_DIR_ENV, None)
        else:
            os.environ[C.DATA_DIR_ENV] = old
    result: dict[str, Any] | None = None
    error: str | None = None
    while True:
        try:
            kind, payload = q.get(timeout=0.5)
        except queue_mod.Empty:
            if not proc.is_alive():
                break
            continue
        if kind == "say" and bar is not None:
            bar.set_postfix_str(str(payload)[-70:], refresh=True)
        elif kind == "done":
            result = payload
        elif kind == "error":
            error = payload
    proc.join()
    if error is not None:
        lines = error.strip().splitlines()
        if len(lines) > 1:  # a bug, not a user error: the whole traceback on stderr, its last line in the error
            print(error, file=sys.stderr)
        raise MjBalanceError(f"stage {name} failed: {lines[-1]}")
    if result is None:
        raise MjBalanceError(f"stage {name} ended without a result (exit code {proc.exitcode})")
    return result


def build(cfg: RecipeConfig, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Build ``cfg``'s stages into ``out`` (created if missing; resumed if it holds this recipe's state): the
    state document (module docstring)."""
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise MjBalanceError(f"cannot build into {out}: it is a file")
    if not out.parent.is_dir():
        raise MjBalanceError(f"cannot build into {out}: the folder {str(out.parent)!r} does not exist")
    out.mkdir(exist_ok=True)
    state_path = out / STATE_FILE
    state: dict[str, Any] = {"recipe": cfg.describe(), "recipe_digest": cfg.digest(),
                             "mujoco_version": mujoco.__version__, "stages": {}}  # fmt: skip
    if state_path.exists():
        old = json.loads(state_path.read_text())
        if old.get("recipe_digest") != cfg.digest() or old.get("mujoco_version") != mujoco.__version__:
            raise MjBalanceError(f"{out} was built with other recipe settings or another MuJoCo version "
                                 f"({old.get('mujoco_version')}); build into another folder")  # fmt: skip
        state["stages"] = old.get("stages", {})
    elif any(out.iterdir()):
        raise MjBalanceError(f"cannot build into {out}: it holds files but no {STATE_FILE} (not a recipe folder)")
    stages = cfg.ordered_stages
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(stages), desc="tables build", file=sys.stderr, unit="stage")
    try:
        for name in stages:
            if bar is not None:
                bar.set_description(f"tables build: {name}")
            if state["stages"].get(name, {}).get("done"):
                if bar is not None:
                    bar.update(1)
                continue
            before = output_digests(out)
            t0 = time.perf_counter()
            r = _run_stage(name, cfg, out, bar)
            after = output_digests(out)
            state["stages"][name] = {
                "done": True, "wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(r["cpu_s"], 1),
                "summary": r["summary"],
                "wrote": sorted(k for k, v in after.items() if before.get(k) != v),
            }  # fmt: skip
            state["output_digests"] = after
            state["wall_s"] = round(sum(s.get("wall_s", 0.0) for s in state["stages"].values()), 1)
            atomic_write_json(state_path, state)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    state["output_digests"] = output_digests(out)
    atomic_write_json(state_path, state)
    return state
