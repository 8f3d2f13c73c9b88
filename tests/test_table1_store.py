"""Table 1's stored answers: replayed instead of searched, caught when wrong, and shipped for every row."""

from __future__ import annotations

import json

import mujoco
import pytest

from mjbalance import constants as C
from mjbalance.analysis import table1_store
from mjbalance.analysis.maxpush import MaxPushQuery
from mjbalance.analysis.table1 import CONTROLLERS, table1
from mjbalance.core.models import load_model
from mjbalance.core.recovery import RESOLUTION, VERIFY_HORIZON_S

ROWS = (["one_link"], ["pinned"], ["impulse"], [1])
"""Two rows (LQR and the table), about 2 x 100 six-second simulations to search: seconds."""
FIELDS = ("max", "smallest_failed", "grid_top", "final_deviation_rad", "final_speed_rad_s")


@pytest.fixture(scope="module")
def searched(tmp_path_factory) -> tuple[list[dict], object]:
    store = tmp_path_factory.mktemp("store") / "table1.json"
    rows = table1(*ROWS, bounds=False, search="full", store_path=store, write_store=True)
    return rows, store


def test_a_replayed_row_is_the_searched_row(searched) -> None:
    rows, store = searched
    assert [r["verified"] for r in rows] == ["search", "search"]
    doc = json.loads(store.read_text())
    assert doc["mujoco_version"] == mujoco.__version__ and len(doc["rows"]) == 2
    replayed = table1(*ROWS, bounds=False, store_path=store)
    for a, b in zip(rows, replayed, strict=True):
        assert b["verified"] == "replay" and not b.get("stored_disagreed")
        assert {f: a[f] for f in FIELDS} == {f: b[f] for f in FIELDS}
        assert 3 <= b["replay_simulations"] <= table1_store.REPLAY_GRID + 2 < a["simulations"]


@pytest.mark.parametrize(
    "tamper",
    [
        pytest.param(lambda r: {**r, "max": r["smallest_failed"], "smallest_failed": r["smallest_failed"] * 1.05},
                     id="max-raised"),
        pytest.param(lambda r: {**r, "smallest_failed": r["max"]}, id="failure-that-holds"),
        pytest.param(lambda r: {**r, "final_deviation_rad": r["final_deviation_rad"] + 1e-3}, id="end-state"),
    ],
)  # fmt: skip
def test_a_wrong_stored_row_is_searched_again(searched, tmp_path, tamper) -> None:
    """A stored max that fails, a stored failure that holds, or a max-size case that ends elsewhere: the replay
    disagrees, the row is searched, and the search gives the true answer."""
    rows, store = searched
    doc = json.loads(store.read_text())
    key = next(k for k in doc["rows"] if "|table:" in k)
    doc["rows"][key] = tamper(doc["rows"][key])
    bad = tmp_path / "table1.json"
    bad.write_text(json.dumps(doc))
    again = table1(*ROWS, bounds=False, store_path=bad)
    by = {r["controller"]: r for r in again}
    assert by["optimized"]["verified"] == "search" and by["optimized"]["stored_disagreed"]
    assert by["lqr"]["verified"] == "replay"
    truth = {r["controller"]: r for r in rows}["optimized"]
    assert {f: by["optimized"][f] for f in FIELDS} == {f: truth[f] for f in FIELDS}


def test_another_mujoco_version_is_not_read(searched, tmp_path) -> None:
    _, store = searched
    doc = json.loads(store.read_text())
    doc["mujoco_version"] = "0.0.0"
    other = tmp_path / "table1.json"
    other.write_text(json.dumps(doc))
    assert table1_store.read_store(other) == {}


def test_every_shipped_row_is_stored() -> None:
    """The shipped store answers every row of ``mjbalance table1`` for the shipped models and tables under this
    MuJoCo version (after a change to a model, a table or the search, ``mjbalance table1 --full --write-store``)."""
    store = table1_store.read_store()
    missing = []
    for model in C.MODEL_NAMES:
        for foot in ("pinned", "contact"):
            bm = load_model(model, foot=foot)
            for kind in ("impulse", "constant"):
                for d in (1, -1):
                    for controller in CONTROLLERS:
                        q = MaxPushQuery(kind, "head", d, "lqr" if controller == "lqr" else "table")
                        if table1_store.row_key(bm, q, RESOLUTION, VERIFY_HORIZON_S) not in store:
                            missing.append((model, foot, kind, d, controller))
    assert not missing, f"not in {table1_store.STORE_PATH.name}: {missing}"
