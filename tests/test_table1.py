"""Table 1: rows searched together in shared batches give the per-row answers, and bounds are only read."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mjbalance.analysis.maxpush import MaxPushQuery, max_pushes
from mjbalance.control.table import cached_table
from mjbalance.core.recovery import (
    SearchRow,
    balanced_sizes,
    bisect_max,
    grid_max,
    grid_max_steps,
    lqr_gains_for,
    run_searches,
    table_gains_for,
)
from mjbalance.errors import MjBalanceError

HORIZON_S = 1.5
"""Short horizons keep these tests fast; the rule (and so the comparison) is the same at any horizon."""


def _one_row(bm, kind: str, direction: int, controller: str) -> tuple[float, float | None, int]:
    """One row's max searched on its own, one ``balanced_sizes`` batch per round: the per-row reference."""
    if controller == "lqr":
        gains_for = lqr_gains_for(bm, kind, "head", direction)
        upper, hi, sims = bisect_max(bm, kind, "head", direction, gains_for, horizon_s=HORIZON_S)
    else:
        t = cached_table(bm.name)
        gains_for = table_gains_for(bm, t, kind, "head", direction)
        upper = t.balanced_entries(t.check_model(bm), kind, "head", direction)[-1]["size"]
        hi, sims = t.frontier(t.check_model(bm), kind, "head", direction)["smallest_failed"], 0
    n = 100
    lo, failed, s2 = grid_max(
        lambda sizes: balanced_sizes(bm, kind, "head", direction, sizes, gains_for, HORIZON_S),
        upper * np.arange(1, n + 1) / n,
        0.01,
    )
    return lo, hi if failed is None else failed, sims + s2


@pytest.mark.parametrize("model", ["one_link", "two_link"])
def test_shared_batches_give_the_per_row_answers(model_cache, model):
    """Every row of a model's Table 1 in shared batches: the same max, smallest failure and simulation count as the
    row searched on its own, to the last bit."""
    bm = model_cache(model, "pinned")
    keys = [(k, d, c) for k in ("impulse", "constant") for d in (1, -1) for c in ("lqr", "table")]
    rounds = []
    together = max_pushes(bm, [MaxPushQuery(k, "head", d, c) for k, d, c in keys], horizon_s=HORIZON_S,
                          on_round=lambda done, sims: rounds.append((done, sims)))  # fmt: skip
    for (kind, d, c), r in zip(keys, together, strict=True):
        lo, hi, sims = _one_row(bm, kind, d, c)
        assert (r.max, r.smallest_failed, r.simulations) == (lo, hi, sims), (kind, d, c)
    # progress: finished rows never decrease and end at all of them; simulations run are those the searches asked for
    # that had a controller
    assert [a for a, _ in rounds] == sorted(a for a, _ in rounds) and rounds[-1][0] == len(keys)
    assert 0 < rounds[-1][1] <= sum(r.simulations for r in together)


def test_a_row_that_raises_leaves_the_others(model_cache):
    """A controller error in one search ends that search alone, with its error; the other gets its own answer."""
    bm = model_cache("one_link", "pinned")
    good = lqr_gains_for(bm, "impulse", "head", 1)

    def bad(size: float):
        raise MjBalanceError("no gains here")

    grid = np.linspace(1.0, 20.0, 20)
    rows = [SearchRow("impulse", "head", 1, good), SearchRow("impulse", "head", 1, bad)]
    out = run_searches(bm, rows, [grid_max_steps(grid, 0.01), grid_max_steps(grid, 0.01)], HORIZON_S)
    assert isinstance(out[1], MjBalanceError) and "no gains here" in str(out[1])
    alone = grid_max(lambda s: balanced_sizes(bm, "impulse", "head", 1, s, good, HORIZON_S), grid, 0.01)
    assert out[0] == alone


def test_a_query_that_cannot_start_gives_its_error(model_cache):
    bm = model_cache("one_link", "pinned")
    out = max_pushes(bm, [MaxPushQuery("impulse", "head", 1, "nope"), MaxPushQuery("impulse", "head", 1, "lqr")],
                     horizon_s=HORIZON_S)  # fmt: skip
    assert isinstance(out[0], MjBalanceError) and "valid: lqr, lqr_upright, table" in str(out[0])
    assert out[1].max > 0


def test_table1_only_reads_bounds(tmp_path, monkeypatch):
    """With an empty bounds cache, a multi-link row has no bound and no trajectory optimization runs; one_link's
    bound is the exact closed form tau_max / h for a constant push."""
    import mjbalance.analysis.bounds.cache as cache
    from mjbalance.analysis.table1 import table1

    def forbidden(*args, **kwargs):
        raise AssertionError("table1 ran a trajectory optimization")

    monkeypatch.setattr(cache, "compute_row", forbidden)
    empty = tmp_path / "limits_cache.json"
    seen = []
    rows = table1(["one_link", "two_link"], ["pinned"], ["constant"], [1], bound_cache=empty,
                  progress=lambda done, total: seen.append((done, total)))  # fmt: skip
    assert not empty.exists()
    assert all("bound" not in r for r in rows if r["model"] == "two_link")
    from mjbalance.core.models import load_model

    bm = load_model("one_link", foot="pinned")
    one = [r for r in rows if r["model"] == "one_link"]
    assert one and all(math.isclose(r["bound"], bm.torque_limit_nm[0] / bm.site_height_m("head")) for r in one)
    assert seen[-1] == (4, 4) and [d for d, _ in seen] == sorted(d for d, _ in seen)


def test_workers_give_the_same_rows():
    """Models and feet in worker processes: the same rows, in the same order, as all in this process."""
    from mjbalance.analysis.table1 import table1

    args = (["one_link"], ["pinned", "contact"], ["impulse"], [1])
    assert table1(*args, workers=2, bounds=False) == table1(*args, workers=1, bounds=False)


def test_trajectory_rows_are_the_trajectory_max_push_and_within_the_exact_bound() -> None:
    """``table1(trajectory=True)`` adds the trajectory controller's row where the model has trajectory entries
    (one_link pinned, impulse +x): its max is ``trajectory_max_push``'s, at most the largest entry and the exact
    bound; the contact foot has no entries, so no row; the Markdown gains the column only with such rows."""
    from mjbalance.analysis.table1 import TRAJECTORY, markdown, table1
    from mjbalance.analysis.trajectory_reach import trajectory_max_push
    from mjbalance.core.models import load_model

    rows = table1(["one_link"], ["pinned", "contact"], ["impulse"], [1], nthread=1, trajectory=True)
    traj = [r for r in rows if r["controller"] == TRAJECTORY]
    assert [(r["foot"], r["kind"], r["direction"]) for r in traj] == [("pinned", "impulse", 1)]
    (row,) = traj
    direct = trajectory_max_push(load_model("one_link", foot="pinned"), "impulse", "head", 1)
    assert row["max"] == direct.max and row["smallest_failed"] == direct.smallest_failed
    assert row["max"] <= row["grid_top"] and row["bound_method"] == "exact" and row["max"] <= row["bound"]
    assert "trajectory" in markdown(rows).splitlines()[2]
    plain = [r for r in rows if r["controller"] != TRAJECTORY]
    assert "trajectory" not in markdown(plain)
