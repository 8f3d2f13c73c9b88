"""The contact verdicts the shipped report states stay true.

Every scenario of ``mjbalance/data/contact_validity.json`` (written by
``mjbalance validate --foot-sweep --out mjbalance/data/contact_validity.json``) is simulated again and must give
the same verdict, the stated shortest feet must still hold (and the next shorter evaluated ones still tilt), and the
out-of-envelope scenarios must stay violated for the stated reason.

A report made with other push tables or another MuJoCo than the ones installed is stale: the suite fails and says
how to write it again (the verdicts it states are then unproven).
"""

import json
from collections import defaultdict

import mujoco
import pytest

from mjbalance import constants as C
from mjbalance.contact.footsweep import static_hold
from mjbalance.contact.validate import ValidateConfig, gains_for, run_pushes, shipped_table
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push

pytestmark = pytest.mark.contact

REPORT = C.DATA_DIR / "contact_validity.json"
REGENERATE = "write it again with: mjbalance validate --foot-sweep --out mjbalance/data/contact_validity.json"


@pytest.fixture(scope="module")
def report():
    if not REPORT.is_file():
        pytest.fail(f"no shipped contact-validity report at {REPORT}; {REGENERATE}")
    doc = json.loads(REPORT.read_text())
    if doc["mujoco_version"] != mujoco.__version__:
        pytest.fail(
            f"the report was made with MuJoCo {doc['mujoco_version']}, this is {mujoco.__version__}; {REGENERATE}"
        )
    return doc


def _require_same_table(doc, model):
    """A model's rows were made with its table then; fail (stale report) if the shipped table is another one."""
    checksum = doc["table_checksums"].get(model)
    t = shipped_table(model)
    now = None if t is None else t.doc.get("checksum")
    if now != checksum:
        pytest.fail(f"the report's {model} table ({checksum}) is not the shipped one ({now}); {REGENERATE}")


def _groups(doc):
    groups = defaultdict(list)
    for row in doc["rows"]:
        groups[row["model"], row["controller"]].append(row)
    return groups


@pytest.mark.parametrize("model", C.MODEL_NAMES)
def test_stated_verdicts_still_hold(report, model):
    groups = {k: v for k, v in _groups(report).items() if k[0] == model}
    assert groups, f"the shipped report has no rows for {model} (write it with mjbalance validate --foot-sweep)"
    _require_same_table(report, model)
    config = ValidateConfig(horizon_s=report["config"]["horizon_s"], nthread=1)
    bm = load_model(model, foot="contact")
    for (_, controller), rows in groups.items():
        pushes = [Push(r["kind"], r["size"], r["direction"], r["site"]) for r in rows]
        verdicts = run_pushes(bm, gains_for(controller, model), pushes, config)
        changed = [
            f"{p.text()} ({controller}): report says {r['verdict']}, now {v.verdict} {list(v.reasons)}"
            for p, r, v in zip(pushes, rows, verdicts, strict=True)
            if v.verdict != r["verdict"]
        ]
        assert not changed, "\n".join(changed)
        assert sum(r["verdict"] == "holds" for r in rows) > 0 or controller == "lqr"


def test_summary_answers_every_model(report):
    for s in report["summary"].values():
        assert s["answer"].startswith(tuple(s["controllers"]))
        for c in s["controllers"].values():
            assert c["holds"] + c["contact_violated"] + c["fell_with_flat_foot"] == c["pinned_balanced_rows"]


def test_human_foot_tilts_at_the_heel_statically():
    human = load_model("one_link", foot="human")
    v = static_hold(human, -0.95 * 50.0)
    assert v.verdict == "violated" and "foot_tilt" in {r.split(":")[0] for r in v.reasons}
    assert v.tilt_side(human.foot.toe_m, human.foot.heel_m) == "heel"
    assert static_hold(human, 0.95 * 50.0).holds  # the long toe carries the forward torque


def test_default_foot_holds_the_limit_statically():
    bm = load_model("one_link")
    for tq in (47.5, -47.5):
        v = static_hold(bm, tq)
        assert v.holds, v.reasons
        assert 0.015 < v.min_cop_margin_m < bm.foot.toe_m - 47.5 / (bm.total_mass_kg * 9.81) + 0.001


def _sweep_cases(doc):
    """Per model and sweep: the stated shortest foot (holds) and the longest evaluated one below it (fails)."""
    cases = []
    for model, r in doc.get("foot_sweep", {}).items():
        for sweep, key in (("sole", "shortest_sole_m"), ("heel", "shortest_heel_m")):
            answer = r["under_pushes"][key]
            evals = r["evaluations"][sweep]
            if answer is None:
                continue
            length = (lambda e: e["toe_m"] + e["heel_m"]) if sweep == "sole" else (lambda e: e["heel_m"])
            at = next(e for e in evals if abs(length(e) - answer) < 1e-9)
            below = [e for e in evals if length(e) < answer - 1e-9]
            cases.append((model, sweep, at, max(below, key=length) if below else None))
    return cases


def test_stated_shortest_feet_still_hold_and_shorter_ones_still_tilt(report):
    from mjbalance.contact.footsweep import pushes_hold, sweep_pushes

    cases = _sweep_cases(report)
    assert cases, "the shipped report has no foot sweep (write it with mjbalance validate --foot-sweep --out ...)"
    config = ValidateConfig(horizon_s=report["config"]["horizon_s"], nthread=1)
    for model, sweep, at, below in cases:
        _require_same_table(report, model)
        sp = sweep_pushes(model, report["foot_sweep"][model]["controller"], config)
        key = "holds" if sweep == "sole" else "heel_violated"
        now = pushes_hold(model, at["toe_m"], at["heel_m"], sp, config)
        assert now[key] == at[key], f"{model} {sweep} at {at['toe_m']}/{at['heel_m']}: {now}"
        if below is not None:
            now = pushes_hold(model, below["toe_m"], below["heel_m"], sp, config)
            assert now[key] == below[key], f"{model} {sweep} at {below['toe_m']}/{below['heel_m']}: {now}"
