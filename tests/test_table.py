"""The push table: save/load round trip, refusals (truncated, corrupted, other MuJoCo, other body), the lookup
rule, and the ``table`` controller."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mjbalance.constants import MODEL_NAMES
from mjbalance.control.registry import make_controller
from mjbalance.control.table import PushTable, _checksum, default_path, foot_key, load_table
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback
from mjbalance.errors import TableError


def _entry(size, state, gain, balanced=True, kind="constant", site="head", direction=1):
    return {"foot": "pinned", "kind": kind, "site": site, "direction": direction, "size": size, "unit": "N",
            "gains": [[gain, 1.0]], "desired_state": [state, 0.0], "all_balanced": balanced}  # fmt: skip


@pytest.fixture
def small_table(tmp_path, model_cache):
    bm = model_cache("one_link", "pinned")
    t = PushTable.new("one_link", {"horizon_s": 2.0})
    t.add_fingerprint(bm)
    for size, state, gain in [(10.0, 0.1, 100.0), (20.0, 0.2, 200.0), (30.0, 0.3, 300.0)]:
        t.put_entry(_entry(size, state, gain))
    t.put_entry(_entry(40.0, 0.4, 400.0, balanced=False))
    path = t.save(tmp_path / "one_link.json")
    return path, bm


def test_round_trip_and_lookup_rule(small_table):
    path, bm = small_table
    t = load_table("one_link", path)
    # gains: nearest entry at or above; desired state: interpolated between the bracketing entries
    e = t.lookup(bm, "constant", 15.0, 1, site="head")
    assert e.entry_size == 20.0 and e.gains[0, 0] == 200.0
    assert e.desired_state[0] == pytest.approx(0.15)
    e = t.lookup(bm, "constant", 20.0, 1, site="head")
    assert e.entry_size == 20.0 and e.desired_state[0] == pytest.approx(0.2)
    e = t.lookup(bm, "constant", 4.0, 1, site="head")  # below the smallest entry: state toward upright
    assert e.entry_size == 10.0 and e.desired_state[0] == pytest.approx(0.04)
    # a push height picks the nearest site with entries
    assert t.lookup(bm, "constant", 15.0, 1, height_m=1.2).site == "head"
    assert t.frontier("pinned", "constant", "head", 1)["largest_balanced"] == 30.0
    assert t.frontier("pinned", "constant", "head", 1)["smallest_failed"] == 40.0


def test_lookup_beyond_largest_entry_says_so(small_table):
    path, bm = small_table
    t = load_table("one_link", path)
    # 35 N lies below the unbalanced 40 N entry, but above the largest balanced one: refused, not extrapolated
    with pytest.raises(TableError, match="beyond the table's largest entry 30 N.*failed at 40"):
        t.lookup(bm, "constant", 35.0, 1, site="head")


def test_lookup_unknown_site_and_missing_chain(small_table):
    path, bm = small_table
    t = load_table("one_link", path)
    with pytest.raises(Exception, match="unknown site"):
        t.lookup(bm, "constant", 5.0, 1, site="elbow")
    with pytest.raises(TableError, match="no constant entries at 'chest'"):
        t.lookup(bm, "constant", 5.0, 1, site="chest")
    with pytest.raises(TableError, match="no balanced constant entries"):
        t.lookup(bm, "constant", 5.0, -1, site="head")


def test_truncated_file_refused(small_table):
    path, _ = small_table
    path.write_text(path.read_text()[:200])
    with pytest.raises(TableError, match="truncated or corrupted.*mjbalance optimize"):
        load_table("one_link", path)


def test_edited_file_refused(small_table):
    path, _ = small_table
    doc = json.loads(path.read_text())
    doc["entries"][0]["gains"][0][0] = 1e6
    path.write_text(json.dumps(doc))
    with pytest.raises(TableError, match="checksum mismatch"):
        load_table("one_link", path)


def _rewrite(path, **changes):
    doc = json.loads(path.read_text())
    doc.update(changes)
    doc["checksum"] = _checksum(doc)
    path.write_text(json.dumps(doc))


def test_mujoco_version_mismatch_refused(small_table):
    path, _ = small_table
    _rewrite(path, mujoco_version="3.0.0")
    with pytest.raises(TableError, match="made with MuJoCo 3.0.0.*re-optimize with: mjbalance optimize"):
        load_table("one_link", path)


def test_fingerprint_mismatch_refused(small_table):
    path, _ = small_table
    _rewrite(path, fingerprints={"pinned": "0123456789abcdef"})
    with pytest.raises(TableError, match="another one_link body or foot.*mjbalance optimize --model one_link"):
        load_table("one_link", path)


def test_other_foot_geometry_refused(small_table):
    path, _ = small_table
    t = load_table("one_link", path)
    human = load_model("one_link", foot="human")
    assert foot_key(human) == "human"
    with pytest.raises(TableError, match="no entries for the human foot"):
        t.lookup(human, "constant", 5.0, 1, site="head")


def test_table_controller_from_a_file(small_table):
    path, bm = small_table
    c = make_controller("table", bm, Push("constant", 25.0, 1, "head"), table=path)
    assert isinstance(c, LinearFeedback)
    assert c.gains[0, 0] == 300.0 and c.desired_state[0] == pytest.approx(0.25)
    with pytest.raises(TableError, match="needs the push"):
        make_controller("table", bm, None, table=path)


def test_shipped_tables_load_and_hold_both_feet_of_the_head_chains():
    """Every shipped table loads (schema, checksum, MuJoCo version, fingerprints of this build's models)."""
    for model in MODEL_NAMES:
        assert default_path(model).exists(), f"the shipped table of {model} is missing"
        t = load_table(model)
        bm = load_model(model, foot="pinned")
        e = t.lookup(bm, "impulse", 5.0, 1, site="head")
        assert e.gains.shape == (bm.n_joints, 2 * bm.n_joints)
        assert np.all(e.desired_state == 0)
        c = make_controller("table", bm, Push("impulse", 5.0))  # default table: the shipped one
        assert np.array_equal(c.gains, e.gains)


def test_cli_corrupted_table_is_one_line_exit_2(small_table):
    path, _ = small_table
    path.write_text("{not json")
    r = subprocess.run(
        [sys.executable, "-m", "mjbalance", "maxpush", "--model", "one_link", "--foot", "pinned", "--kind",
         "constant", "--controller", "table", "--table", str(path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "truncated or corrupted" in r.stderr


def test_a_site_without_entries_is_looked_up_at_the_nearest_site_at_the_same_ankle_moment(model_cache):
    """``at_nearest_site``: the site with entries nearest in height, the size scaled so that F h stays the same; the
    late section's sites are those with balanced late entries that way; None where no site has entries."""
    bm = model_cache("one_link", "pinned")
    t = PushTable.new("one_link")
    t.add_fingerprint(bm)
    t.put_entry(_entry(10.0, 0.1, 100.0, site="head"))
    t.put_entry(_entry(10.0, 0.1, 100.0, site="hip"))
    h = {s: bm.site_height_m(s) for s in ("head", "chest", "hip")}
    near = "head" if abs(h["chest"] - h["head"]) < abs(h["chest"] - h["hip"]) else "hip"  # chest: 1.05 m
    site, size = t.at_nearest_site(bm, "constant", 20.0, "chest")
    assert site == near == "head" and size * h["head"] == pytest.approx(20.0 * h["chest"], rel=1e-15)
    assert t.at_nearest_site(bm, "constant", 20.0, "hip") == ("hip", 20.0)
    assert t.nearest_site(bm, "constant", 0.7) == "hip" and t.nearest_site(bm, "constant", 1.2) == "head"
    assert t.at_nearest_site(bm, "impulse", 5.0, "chest") is None  # no impulse entries at all
    assert t.at_nearest_site(bm, "late", 20.0, "chest", 1) is None
    t.put_late("pinned", "hip", 1, {"size": 30.0, "gains": [[1.0, 1.0]], "all_balanced": True}, {})
    t.put_late("pinned", "head", -1, {"size": 30.0, "gains": [[1.0, 1.0]], "all_balanced": True}, {})
    assert t.at_nearest_site(bm, "late", 20.0, "chest", 1) == ("hip", pytest.approx(20.0 * h["chest"] / h["hip"]))
    assert t.at_nearest_site(bm, "late", 20.0, "chest", -1)[0] == "head"


def test_timing_stays_out_of_the_checksum(tmp_path, model_cache):
    """Two tables that differ only in how long their entries took have one checksum; the time is kept (``timing``)
    and a changed gain still changes the checksum."""
    bm = model_cache("one_link", "pinned")
    sums = []
    for wall, gain in ((1.5, 100.0), (9.25, 100.0), (1.5, 101.0)):
        t = PushTable.new("one_link", {"horizon_s": 2.0})
        t.add_fingerprint(bm)
        t.put_entry({**_entry(10.0, 0.1, gain), "wall_time_s": wall})
        t.put_late("pinned", "head", 1, {"size": 5.0, "gains": [[gain, 1.0]], "wall_time_s": wall}, {"s": 1})
        path = t.save(tmp_path / f"t{len(sums)}.json")
        doc = json.loads(path.read_text())
        assert "wall_time_s" not in doc["entries"][0]
        assert doc["timing"]["entries"]["pinned/constant/head/1/10.0"] == {"wall_time_s": wall}
        assert doc["timing"]["late"]["pinned/head/+1/5.0"] == {"wall_time_s": wall}
        load_table("one_link", path)
        sums.append(doc["checksum"])
    assert sums[0] == sums[1] != sums[2]
