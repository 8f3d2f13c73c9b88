"""Viability bounds held to independent computations: the one-link pendulum integrated here from MuJoCo's own mass
matrix and gravity forces, the closed forms, the project's simulator, and the trajectory optimization against the
exact bound."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
import scipy.integrate

from mjbalance import constants as C
from mjbalance.analysis.bounds import cache, exact, shooting
from mjbalance.analysis.bounds.cache import viability_bound
from mjbalance.analysis.bounds.exact import Bound
from mjbalance.analysis.bounds.shooting import TrajoptConfig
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


def test_foot_sensor_cop_matches_the_contact_model() -> None:
    """The CoP the trajectory optimization constrains (a force/torque sensor on the welded foot) is the CoP of the
    real contact: torques held for 50 ms on the robot standing on its foot, then the same state and torques on the
    pinned model give the floor contact sensor's force and centre of pressure (to the soft contact's compliance)."""
    for name in ("one_link", "two_link", "four_link"):
        contact = load_model(name, "contact")
        m = contact.model
        tau = np.linspace(-30, 40, contact.n_joints) if contact.n_joints > 1 else np.array([30.0])
        dc = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, dc, m.key(C.STAND_KEY).id)
        dc.ctrl[contact.actuator_ids] = tau
        for _ in range(25):
            mujoco.mj_step(m, dc)
        mujoco.mj_forward(m, dc)
        sl = contact.sensor_slice(C.FOOT_FLOOR_SENSOR)
        grf, cop = dc.sensordata[sl][1:4], dc.sensordata[sl][7] - dc.xanchor[m.joint("ankle").id][0]
        traj = shooting._trajopt_model(contact, "head")
        d = mujoco.MjData(traj)
        d.qpos[:] = dc.qpos[contact.qpos_adr]
        d.qvel[:] = dc.qvel[contact.dof_adr]
        d.ctrl[contact.actuator_ids] = tau
        mujoco.mj_forward(traj, d)
        adr = traj.sensor("limits_grf").adr[0]
        fx, fz, my = d.sensordata[adr], d.sensordata[adr + 2], d.sensordata[adr + 4]
        assert abs(cop) > 0.05  # a CoP well off the ankle, so the comparison means something
        assert -my / fz == pytest.approx(cop, abs=6e-3)
        assert fz == pytest.approx(grf[2], rel=2e-2)
        assert fx == pytest.approx(grf[0], abs=0.01 * fz)


def test_ground_wrench_removes_the_push() -> None:
    """The push is an actuator in the optimization's model; the foot sensor would count it as carried by the ground.
    The corrected wrench equals the sensor's reading with the same push applied as ``xfrc_applied`` instead."""
    bm = load_model("two_link", "human")
    m = shooting._trajopt_model(bm, "head")
    prob = shooting._Problem(bm, m, "impulse", -1, True, TrajoptConfig(), 0.05, 0.2, 1.0, 490.0)
    force = -80.0
    sid = m.site("limits_push").id
    d1, d2 = mujoco.MjData(m), mujoco.MjData(m)
    for d in (d1, d2):
        d.qpos[:] = [0.2, -0.4]
        d.ctrl[bm.actuator_ids] = [-50.0, 30.0]
    d1.ctrl[m.actuator("limits_push").id] = force
    mujoco.mj_forward(m, d1)
    mujoco.mj_kinematics(m, d2)
    mujoco.mj_comPos(m, d2)
    body = m.site_bodyid[sid]
    r = d2.site_xpos[sid] - d2.xipos[body]
    d2.xfrc_applied[body, 0] = force
    d2.xfrc_applied[body, 3:] = np.cross(r, [force, 0.0, 0.0])
    mujoco.mj_forward(m, d2)
    np.testing.assert_allclose(d1.qacc, d2.qacc, rtol=1e-9)
    adr = prob.sens
    corrected = prob.ground_wrench(d1.sensordata[adr : adr + 6], d1.site_xpos, np.asarray(force))
    np.testing.assert_allclose(corrected, d2.sensordata[adr : adr + 6], atol=1e-8)


def test_trajopt_recovers_the_exact_one_link_bound(one_pinned: BalanceModel) -> None:
    """Direct shooting, one start, 1.2 s horizon (the exact lean stops by 0.94 s at 99.5% of the bound), on one_link:
    within 1% of the exact bound."""
    exact = viability_bound(one_pinned, "impulse", "head").bound
    config = TrajoptConfig(horizon_s=1.2, n_starts=1)
    b = viability_bound(one_pinned, "impulse", "head", method="trajopt", config=config, use_cache=False)
    assert b.method == "trajopt"
    assert b.bound == pytest.approx(exact, rel=0.01)
    assert b.details["verification"]["pinned"]["balanced"]


@pytest.mark.slow
def test_trajopt_recovers_the_exact_bound_with_a_foot() -> None:
    """The CoP constraint in the optimization gives the exact heel-limited bound of the human foot within 1%."""
    bm = load_model("one_link", "human")
    exact = viability_bound(bm, "impulse", "head", -1).bound
    config = TrajoptConfig(horizon_s=1.2, n_starts=1)
    b = viability_bound(bm, "impulse", "head", -1, method="trajopt", config=config, use_cache=False)
    assert b.bound == pytest.approx(exact, rel=0.01)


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


@pytest.mark.slow
@pytest.mark.parametrize("kind", exact.KINDS)
def test_lqr_stays_below_the_two_link_trajopt_bound(kind: str) -> None:
    """The trajectory optimization must find at least what the LQR recovers (else the optimizer missed it)."""
    from mjbalance.analysis.maxpush import max_push

    bm = load_model("two_link", "pinned")
    b = viability_bound(bm, kind, "head", allow_compute=True)  # the shipped cache, or minutes of optimization
    assert b.method == "trajopt"
    assert max_push(bm, kind, "head", 1, controller="lqr").max <= b.bound


def test_cache_is_keyed_by_version_and_fingerprint(tmp_path, monkeypatch) -> None:
    calls = []

    def fake(bm, kind, site, direction, config):
        calls.append(bm.fingerprint)
        return Bound(1.0 + len(calls), "N", "trajopt", bm.name, bm.foot_variant, kind, site, direction, "trajopt")

    monkeypatch.setattr(cache, "trajopt_bound", fake)
    path = tmp_path / "cache.json"
    bm = load_model("two_link", "pinned")
    with pytest.raises(MjBalanceError, match="no cached constant bound"):
        viability_bound(bm, "constant", "head", cache_path=path)
    first = viability_bound(bm, "constant", "head", cache_path=path, allow_compute=True)
    assert viability_bound(bm, "constant", "head", cache_path=path) == first and len(calls) == 1
    doc = json.loads(path.read_text())
    doc["mujoco_version"] = "0.0.0"
    path.write_text(json.dumps(doc))
    with pytest.raises(MjBalanceError):  # another MuJoCo version's entries are not used
        viability_bound(bm, "constant", "head", cache_path=path)
    assert viability_bound(bm, "constant", "head", cache_path=path, allow_compute=True).bound != first.bound
    other = _with_torque_limit(bm, 60.0)
    viability_bound(other, "constant", "head", cache_path=path, allow_compute=True)
    assert len(calls) == 3 and calls[-1] == other.fingerprint != bm.fingerprint


def test_refresh_recomputes_and_keeps_the_larger_certificate(tmp_path, monkeypatch) -> None:
    values = iter([20.0, 15.0, 25.0])

    def fake(bm, kind, site, direction, config):
        return Bound(next(values), "N", "trajopt", bm.name, bm.foot_variant, kind, site, direction, "trajopt")

    monkeypatch.setattr(cache, "trajopt_bound", fake)
    path = tmp_path / "cache.json"
    bm = load_model("two_link", "pinned")
    assert viability_bound(bm, "constant", "head", cache_path=path, allow_compute=True).bound == 20.0
    assert viability_bound(bm, "constant", "head", cache_path=path, refresh=True).bound == 20.0  # 15 computed
    assert viability_bound(bm, "constant", "head", cache_path=path).bound == 20.0
    assert viability_bound(bm, "constant", "head", cache_path=path, refresh=True).bound == 25.0
    assert viability_bound(bm, "constant", "head", cache_path=path).bound == 25.0


def test_bad_input_raises(one_pinned: BalanceModel) -> None:
    with pytest.raises(MjBalanceError, match="valid: impulse, constant"):
        viability_bound(one_pinned, "kick", "head")
    with pytest.raises(MjBalanceError, match="site"):
        viability_bound(one_pinned, "impulse", "elbow")
    with pytest.raises(MjBalanceError, match="direction"):
        viability_bound(one_pinned, "impulse", "head", 2)


def test_cli_json(capsys) -> None:
    assert cli_main(["limits", "--model", "one_link", "--kind", "constant", "--site", "head", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["bound"] == pytest.approx(38.0518, abs=1e-3)
    assert out["unit"] == "N" and out["method"] == "exact"
    assert cli_main(["limits", "--model", "one_link", "--kind", "kick"]) == 2
    assert cli_main(["limits", "--model", "one_link", "--kind", "impulse", "--knot-lqr"]) == 2
    capsys.readouterr()
    # the shipped knot-LQR certificate of two_link (cached), which the default bound also counts
    assert cli_main(["limits", "--model", "two_link", "--kind", "impulse", "--knot-lqr", "--details", "--json"]) == 0
    knot = json.loads(capsys.readouterr().out)
    assert cli_main(["limits", "--model", "two_link", "--kind", "impulse", "--json"]) == 0
    default = json.loads(capsys.readouterr().out)
    assert not knot["details"]["config"].get("controller_start", False)
    counted = [c["bound"] for c in default["details"]["certificates"] if c["start"] == "knot_lqr"]
    assert counted == [pytest.approx(knot["bound"])] and default["bound"] >= knot["bound"] > 0


@pytest.mark.slow
def test_controller_start_recovers_the_exact_one_link_bound(one_pinned: BalanceModel) -> None:
    """The default multi-link method (feed-forward on top of the best verified controller, here one_link's table at
    13.1 N.s) climbs to the exact impulse bound within 1%, and never ends below the controller it started from."""
    exact = viability_bound(one_pinned, "impulse", "head").bound
    b = shooting.trajopt_bound(one_pinned, "impulse", "head", 1, shooting.CONTROLLER_CONFIG)
    start = b.details["controller"]
    assert start["controller"] == "table" and start["push"] < 0.99 * exact  # the climb is the optimizer's
    assert b.bound == pytest.approx(exact, rel=0.01) and b.bound >= start["push"]
    assert b.details["verification"]["pinned"]["balanced"]


def test_bounds_cached_before_later_settings_keep_their_keys(monkeypatch) -> None:
    """The knot-LQR bounds in the shipped cache are found under the settings they were made with (settings added
    later enter the key only when changed), and the default bound counts them as certificates."""

    def refuse(*args, **kwargs):
        raise AssertionError("recomputed a cached bound")

    monkeypatch.setattr(cache, "trajopt_bound", refuse)
    bm = load_model("two_link", "pinned")
    knot = viability_bound(bm, "impulse", "head", 1, config=TrajoptConfig())
    assert knot.method == "trajopt" and knot.bound > 0
    assert TrajoptConfig(max_rounds=6).key() != TrajoptConfig().key() != shooting.CONTROLLER_CONFIG.key()
    best = viability_bound(bm, "impulse", "head", 1)
    starts = {c["start"]: c for c in best.details["certificates"]}
    assert set(starts) == {"controller", "knot_lqr"}
    assert starts["knot_lqr"]["replay_balanced"] == knot.details["verification"]["pinned"]["balanced"]
    counted = [c["bound"] for c in starts.values() if c.get("replay_balanced", True)]
    assert best.bound == max(counted)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("model", "foot", "kind", "direction"),
    [("two_link", "pinned", "impulse", 1), ("three_link", "pinned", "impulse", -1),
     ("four_link", "pinned", "constant", 1), ("three_link", "contact", "impulse", 1)],
)  # fmt: skip
def test_no_verified_controller_exceeds_a_shipped_multi_link_bound(model, foot, kind, direction) -> None:
    """The push table's and the LQR's max pushes, found again here by bisection in the simulator, stay at or below
    the shipped bound, and the bound's certificate replays balanced on the same foot."""
    from mjbalance.analysis.maxpush import max_push

    bm = load_model(model, foot)
    b = viability_bound(bm, kind, "head", direction)
    assert b.method == "trajopt" and b.bound > 0
    for controller in ("lqr", "table"):
        assert max_push(bm, kind, "head", direction, controller=controller).max <= b.bound * (1 + 1e-9)
    assert b.details["verification"][foot]["balanced"]
