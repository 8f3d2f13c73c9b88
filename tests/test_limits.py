"""Viability bounds held to independent computations: the one-link pendulum integrated here from MuJoCo's own mass
matrix and gravity forces, the closed forms and the project's simulator; the NLP bounds' cache (keys, refresh, the
command line). The shipped NLP bounds themselves are checked in ``test_bounds_shipped``."""

from __future__ import annotations

import dataclasses
import json
import math

import mujoco
import numpy as np
import pytest
import scipy.integrate

from mjbalance import constants as C
from mjbalance.analysis.bounds import cache, exact
from mjbalance.analysis.bounds.cache import viability_bound
from mjbalance.analysis.bounds.exact import Bound
from mjbalance.cli import main as cli_main
from mjbalance.core.models import BalanceModel, build_spec, load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError


@pytest.fixture(scope="module")
def one_pinned() -> BalanceModel:
    return load_model("one_link", "pinned")


def _with_torque_limit(bm: BalanceModel, limit_nm: float) -> BalanceModel:
    spec = build_spec(bm.name, bm.foot_variant, bm.foot)
    spec.actuator("ankle").ctrlrange = [-limit_nm, limit_nm]
    return BalanceModel(bm.name, bm.foot_variant, bm.foot, spec.compile(), bm.joint_names)


def _mujoco_pendulum(bm: BalanceModel) -> tuple[float, float]:
    """(I about the ankle, m g l) from MuJoCo itself: the joint-space mass matrix and the gravity torque's slope."""
    m, d = bm.model, mujoco.MjData(bm.model)
    mujoco.mj_resetDataKeyframe(m, d, m.key(C.STAND_KEY).id)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    inertia = float(full[0, 0])
    d.qpos[0] = -0.3  # lean forward: the gravity torque is m g l sin(0.3) forward (negative ankle)
    mujoco.mj_forward(m, d)
    mgl = float(d.qfrc_bias[0] / math.sin(0.3))
    return inertia, mgl


def test_pendulum_parameters_are_the_compiled_models(one_pinned: BalanceModel) -> None:
    p = exact.pendulum_params(one_pinned, "head")
    inertia, mgl = _mujoco_pendulum(one_pinned)
    assert p.inertia_ankle_kgm2 == pytest.approx(inertia, rel=1e-9)
    assert p.mass_kg * p.gravity_m_s2 * p.com_m[1] == pytest.approx(mgl, rel=1e-6)
    assert p.point_m[1] == pytest.approx(one_pinned.site_height_m("head"), abs=1e-12)


@pytest.mark.parametrize("site", ["head", "chest", "hip"])
def test_one_link_constant_bound_is_tau_over_h(one_pinned: BalanceModel, site: str) -> None:
    b = viability_bound(one_pinned, "constant", site)
    assert b.method == "exact" and b.unit == "N"
    assert b.bound == pytest.approx(one_pinned.torque_limit_nm[0] / one_pinned.site_height_m(site), rel=1e-12)
    if site == "head":
        assert b.bound == pytest.approx(38.05, abs=0.01)  # the paper's 38 N


def _lean_stops_before_theta_star(bm: BalanceModel, impulse_ns: float) -> bool:
    """Independent integration: full opposing torque from t = 0, I thetaddot = mgl sin + F h cos - tau_max."""
    inertia, mgl = _mujoco_pendulum(bm)
    h = bm.site_height_m("head")
    tau = bm.torque_limit_nm[0]
    theta_star = math.asin(tau / mgl)
    force = impulse_ns / C.IMPULSE_DURATION_S

    def rhs(t: float, y: np.ndarray) -> list[float]:
        f = force if t < C.IMPULSE_DURATION_S else 0.0
        return [y[1], (mgl * math.sin(y[0]) + f * h * math.cos(y[0]) - tau) / inertia]

    def stop(t: float, y: np.ndarray) -> float:
        return y[1]

    def past(t: float, y: np.ndarray) -> float:
        return y[0] - theta_star

    stop.terminal, stop.direction = True, -1
    past.terminal = True
    sol = scipy.integrate.solve_ivp(rhs, (0, 20), [0.0, 0.0], events=[stop, past], rtol=1e-11, atol=1e-13,
                                    max_step=1e-3, first_step=1e-5)  # fmt: skip
    return sol.t_events[0].size > 0


def test_one_link_impulse_bound_matches_independent_integration(one_pinned: BalanceModel) -> None:
    b = viability_bound(one_pinned, "impulse", "head")
    assert b.method == "exact" and b.unit == "N.s"
    assert 12.0 < b.bound < 15.0
    assert _lean_stops_before_theta_star(one_pinned, 0.999 * b.bound)
    assert not _lean_stops_before_theta_star(one_pinned, 1.001 * b.bound)


def test_one_link_bound_is_symmetric_when_pinned(one_pinned: BalanceModel) -> None:
    fwd = viability_bound(one_pinned, "impulse", "head", 1)
    back = viability_bound(one_pinned, "impulse", "head", -1)
    assert back.bound == pytest.approx(fwd.bound, rel=1e-9)


class _BangThenLqr:
    """Full backward ankle torque while the body still leans forward faster than it can stop, then LQR."""

    def __init__(self, bm: BalanceModel) -> None:
        from mjbalance.core.lqr import solve_lqr

        self.k = solve_lqr(bm).gains
        self.tau = bm.torque_limit_nm[0]

    def reset(self, n_cases: int) -> None:
        self.braking = np.ones(n_cases, dtype=bool)

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        self.braking &= qd[:, 0] < 0 if time_s > 0 else True
        lqr = -np.concatenate([q, qd], axis=1) @ self.k.T
        return np.where(self.braking[:, None], self.tau, lqr)


def test_bound_holds_in_the_simulator(one_pinned: BalanceModel) -> None:
    """The project's MuJoCo simulator agrees: braking recovers just below the bound, nothing recovers above it."""
    b = viability_bound(one_pinned, "impulse", "head").bound
    pushes = [Push("impulse", s * b) for s in (0.97, 1.03)]
    res = simulate(one_pinned, _BangThenLqr(one_pinned), pushes, config=SimConfig(horizon_s=4.0, nthread=1))
    assert list(res.failed) == [False, True]


def test_bounds_grow_with_the_torque_limit(one_pinned: BalanceModel) -> None:
    stronger = _with_torque_limit(one_pinned, 60.0)
    for kind in exact.KINDS:
        assert viability_bound(stronger, kind, "head").bound > viability_bound(one_pinned, kind, "head").bound
    assert viability_bound(stronger, "constant", "head").bound == pytest.approx(60.0 / 1.314, rel=1e-9)


def test_bounds_fall_with_push_height(one_pinned: BalanceModel) -> None:
    for kind in exact.KINDS:
        values = [viability_bound(one_pinned, kind, s).bound for s in ("hip", "chest", "head")]
        assert values[0] > values[1] > values[2]


def test_contact_constant_bound_closed_forms() -> None:
    """With a foot: min(tau_max / h, (M g d - m_f g x_f) / (h + h_ankle), mu M g), derived in limits.py."""
    bm = load_model("one_link", "human")  # heel 0.05 m: a backward push tips it onto the heel first
    g = -bm.model.opt.gravity[2]
    h, ha = bm.site_height_m("head"), bm.foot.ankle_height_m
    foot_x = bm.model.body_ipos[bm.foot_body_id][0]  # +0.075 m: the foot's CoM toward the toe
    back = viability_bound(bm, "constant", "head", -1)
    expect = (bm.foot.heel_m * bm.total_mass_kg * g + foot_x * bm.foot.mass_kg * g) / (h + ha)
    assert back.limited_by == "cop_toe"
    assert back.bound == pytest.approx(expect, rel=1e-9)
    fwd = viability_bound(bm, "constant", "head", 1)
    assert fwd.limited_by == "ankle_torque"
    slippery = load_model("one_link", "contact")
    assert viability_bound(slippery, "constant", "head").details["pieces_n"]["friction"] == pytest.approx(
        bm.foot.friction * slippery.total_mass_kg * g
    )


def test_heel_limits_the_backward_impulse() -> None:
    bm = load_model("one_link", "human")
    back = viability_bound(bm, "impulse", "head", -1)
    fwd = viability_bound(bm, "impulse", "head", 1)
    assert back.limited_by == "foot"
    assert back.bound < 0.6 * fwd.bound
    # it stops where the CoM is just over the heel edge (the static CoP limit)
    p = exact.pendulum_params(bm, "head", -1)
    g = p.gravity_m_s2
    edge = math.asin(
        (p.toe_m * (p.mass_kg + p.foot_mass_kg) - p.foot_com_x_m * p.foot_mass_kg) / (p.mass_kg * p.com_m[1])
    )
    assert back.details["theta_stop_rad"] == pytest.approx(edge, abs=2e-3)
    assert g > 0


@pytest.mark.parametrize(
    ("foot", "direction"), [("pinned", 1), ("human", 1), ("human", -1)], ids=["pinned", "human+", "human-"]
)
def test_no_controller_exceeds_its_bound(foot: str, direction: int) -> None:
    """The LQR's verified max push (the bisection in the simulator) stays below the one-link bound; a push
    recovered above it would reveal a bug in the pushes, the simulator or the bound. The human foot's backward bound
    is set by the heel (CoP), so this also holds the CoP derivation to MuJoCo's soft contact."""
    from mjbalance.analysis.maxpush import max_push

    bm = load_model("one_link", foot)
    for kind in exact.KINDS:
        bound = viability_bound(bm, kind, "head", direction).bound
        reached = max_push(bm, kind, "head", direction, controller="lqr").max
        assert 0 < reached <= bound


@pytest.mark.skipif(not (C.TABLES_DIR / "one_link.json").is_file(), reason="no shipped one_link push table")
def test_table_controller_stays_below_the_bound(one_pinned: BalanceModel) -> None:
    from mjbalance.analysis.maxpush import max_push

    for kind in exact.KINDS:
        bound = viability_bound(one_pinned, kind, "head").bound
        reached = max_push(one_pinned, kind, "head", 1, controller="table").max
        assert 0.5 * bound < reached <= bound


def test_bad_input_raises(one_pinned: BalanceModel) -> None:
    with pytest.raises(MjBalanceError, match="valid: impulse, constant"):
        viability_bound(one_pinned, "kick", "head")
    with pytest.raises(MjBalanceError, match="site"):
        viability_bound(one_pinned, "impulse", "elbow")
    with pytest.raises(MjBalanceError, match="direction"):
        viability_bound(one_pinned, "impulse", "head", 2)


def _fake_row(values):
    """A stand-in for ``rows.compute_row`` returning the next of ``values`` as the bound (no NLP)."""
    calls = []

    def fake(row, nlp_config, cert_config, bounds_dir):
        calls.append((row, nlp_config.horizon_s, bounds_dir))
        return Bound(next(values), "N", "nlp", row.model, row.foot, row.kind, row.site, row.direction, "nlp_optimum",
                     {"certified": 1.0, "replayed": True}).to_json()  # fmt: skip

    return fake, calls


def test_cache_is_keyed_by_version_fingerprint_and_settings(tmp_path, monkeypatch) -> None:
    fake, calls = _fake_row(iter([2.0, 3.0, 4.0, 5.0]))
    monkeypatch.setattr(cache, "compute_row", fake)
    path = tmp_path / "cache.json"
    bm = load_model("two_link", "pinned")
    with pytest.raises(MjBalanceError, match="no cached constant bound for two_link .* mjbalance limits --model"):
        viability_bound(bm, "constant", "head", cache_path=path)
    first = viability_bound(bm, "constant", "head", cache_path=path, allow_compute=True)
    assert first.bound == 2.0 and calls[0][2] == tmp_path / "bounds"  # certificates beside the cache
    assert viability_bound(bm, "constant", "head", cache_path=path) == first and len(calls) == 1
    doc = json.loads(path.read_text())
    doc["mujoco_version"] = "0.0.0"
    path.write_text(json.dumps(doc))
    with pytest.raises(MjBalanceError):  # another MuJoCo version's entries are not used
        viability_bound(bm, "constant", "head", cache_path=path)
    assert viability_bound(bm, "constant", "head", cache_path=path, allow_compute=True).bound == 3.0
    other = _with_torque_limit(bm, 60.0)
    assert other.fingerprint != bm.fingerprint
    assert viability_bound(other, "constant", "head", cache_path=path, allow_compute=True).bound == 4.0
    longer = dataclasses.replace(cache.ROW_NLP, horizon_s=4.5)
    assert viability_bound(bm, "constant", "head", nlp_config=longer, cache_path=path, allow_compute=True).bound == 5.0
    assert calls[-1][1] == 4.5 and len(calls) == 4
    assert viability_bound(bm, "constant", "head", cache_path=path).bound == 3.0  # the 3 s entry is still there


def test_refresh_recomputes_and_replaces(tmp_path, monkeypatch) -> None:
    fake, calls = _fake_row(iter([20.0, 15.0]))
    monkeypatch.setattr(cache, "compute_row", fake)
    path = tmp_path / "cache.json"
    bm = load_model("two_link", "pinned")
    assert viability_bound(bm, "constant", "head", cache_path=path, allow_compute=True).bound == 20.0
    assert viability_bound(bm, "constant", "head", cache_path=path, refresh=True).bound == 15.0
    assert viability_bound(bm, "constant", "head", cache_path=path).bound == 15.0 and len(calls) == 2


def test_compute_rows_resumes_and_stores_each_row(tmp_path, monkeypatch) -> None:
    """Rows already cached are not computed again; a row that fails is left out and the others are stored."""
    from mjbalance.analysis.bounds.rows import RowKey

    seen = []

    def fake(row, nlp_config, bounds_dir):
        seen.append(row)
        if row.direction < 0 and row.kind == "constant":
            raise RuntimeError("solver crashed")
        return Bound(1.0, "N", "nlp", row.model, row.foot, row.kind, row.site, row.direction, "nlp_optimum").to_json()

    monkeypatch.setattr(cache, "_compute_one", fake)
    path = tmp_path / "cache.json"
    rows = [RowKey("two_link", "pinned", k, "head", d) for k in ("impulse", "constant") for d in (1, -1)]
    errors = []
    out = cache.compute_rows(rows, workers=1, cache_path=path, progress=lambda r, e, err: errors.append(err))
    assert len(seen) == 4 and len(out) == 3 and rows[3] not in out
    assert sum(e is not None for e in errors) == 1 and "solver crashed" in [e for e in errors if e][0]
    assert len(cache.read_entries(path)) == 3
    seen.clear()
    again = cache.compute_rows(rows, workers=1, cache_path=path)
    assert seen == [rows[3]] and len(again) == 3  # resumed: only the missing row ran


def test_cli_json_and_bad_input(capsys) -> None:
    assert cli_main(["limits", "--model", "one_link", "--kind", "constant", "--site", "head", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["bound"] == pytest.approx(38.0518, abs=1e-3)
    assert out["unit"] == "N" and out["method"] == "exact" and out["replayed"] is None
    for bad in (["--kind", "kick"], ["--kind", "impulse", "--site", "elbow"], ["--kind", "impulse", "--horizon", "-1"],
                ["--kind", "impulse", "--site", "knee"], ["--kind", "impulse", "--method", "shooting"]):  # fmt: skip
        assert cli_main(["limits", "--model", "one_link", *bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err
    assert cli_main(["limits", "--model", "one_link"]) == 2


def test_bench_bounds_one_link_is_the_exact_bound() -> None:
    """``bench --bounds``' solve, in its own one-core process, finds one_link's exact impulse bound."""
    from mjbalance.bench.bounds import bench_bounds

    out = bench_bounds(models=("one_link",))
    row = out["models"]["one_link"]
    assert row["iterations"] > 0 and row["cpu_seconds"] > 0 and row["status"] == "Solve_Succeeded"
    exact_bound = exact.exact_one_link(load_model("one_link", "pinned"), "impulse", "head", 1).bound
    assert row["size"] == pytest.approx(exact_bound, rel=5e-3)
