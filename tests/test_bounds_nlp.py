"""The bound NLP: its chain against MuJoCo, its one_link bound against the exact one, and its certificate."""

from __future__ import annotations

import copy
import dataclasses

import casadi as ca
import mujoco
import numpy as np
import pytest

from mjbalance import constants as C
from mjbalance.analysis.bounds.certificate import (
    Certificate,
    certify,
    load_certificate,
    save_certificate,
)
from mjbalance.analysis.bounds.chain import build_chain
from mjbalance.analysis.bounds.exact import exact_one_link
from mjbalance.analysis.bounds.nlp import BoundNlp, BoundNlpConfig, bench_bound_solve, solve_bound
from mjbalance.cli import main as cli_main
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.pushes import Push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError


def _xfrc(bm, d, site: str, force: float) -> np.ndarray:
    """What core.sim writes into xfrc_applied: the force at the CoM plus (p - xipos) x F, from d's positions."""
    body, point = bm.push_point(site)
    r = d.xpos[body] + d.xmat[body].reshape(3, 3) @ point - d.xipos[body]
    return body, np.array([force, 0.0, 0.0, 0.0, r[2] * force, -r[1] * force])


@pytest.mark.parametrize("name", C.MODEL_NAMES)
def test_qacc_matches_mj_forward(name: str) -> None:
    bm = load_model(name, foot="pinned")
    m, d = bm.model, mujoco.MjData(bm.model)
    chain = build_chain(bm)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q, qd = rng.uniform(-0.5, 0.5, chain.n), rng.uniform(-2, 2, chain.n)
        tau, force = rng.uniform(-1, 1, chain.n) * chain.torque_limit_nm, rng.uniform(-300, 300)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, qd, tau
        d.xfrc_applied[:] = 0
        mujoco.mj_forward(m, d)
        body, wrench = _xfrc(bm, d, "head", force)
        d.xfrc_applied[body] = wrench
        mujoco.mj_forward(m, d)
        qdd = np.array(chain.qacc(ca.DM(q), ca.DM(qd), ca.DM(tau), "head", force, ca.DM(q))).ravel()
        np.testing.assert_allclose(qdd, d.qacc, rtol=1e-8, atol=1e-8 * np.abs(d.qacc).max())


@pytest.mark.parametrize("name", C.MODEL_NAMES)
def test_period_step_matches_five_mj_steps(name: str) -> None:
    """Both the forward step and the NLP's implicit (inverse-dynamics) step equal 5 mj_step calls, with the push
    moment from the stale positions exactly as core.sim sets it once per period."""
    bm = load_model(name, foot="pinned")
    m, d = bm.model, mujoco.MjData(bm.model)
    chain = build_chain(bm)
    forward, implicit = chain.period_function("head"), chain.period_residual_function("head")
    rng = np.random.default_rng(4)
    q, qd = rng.uniform(-0.3, 0.3, chain.n), rng.uniform(-1, 1, chain.n)
    d.qpos[:], d.qvel[:] = q, qd
    mujoco.mj_forward(m, d)
    x, q_stale = np.concatenate([q, qd]), q.copy()
    for _ in range(20):
        tau, force = rng.uniform(-1, 1, chain.n) * chain.torque_limit_nm, rng.uniform(-200, 200)
        body, wrench = _xfrc(bm, d, "head", force)
        d.xfrc_applied[body], d.ctrl[:] = wrench, tau
        for _ in range(chain.substeps):
            mujoco.mj_step(m, d)
        x_next, _, stale_next, qdd = forward(x, tau, force, q_stale)
        x_impl, _, stale_impl, residual = implicit(x, tau, qdd, force, q_stale)
        np.testing.assert_allclose(np.array(x_next).ravel(), np.concatenate([d.qpos, d.qvel]), rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.array(x_impl).ravel(), np.array(x_next).ravel(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(stale_impl), np.array(stale_next), rtol=0, atol=1e-12)
        assert np.abs(np.array(residual)).max() < 1e-9 * chain.torque_limit_nm.max()
        x, q_stale = np.array(x_next).ravel(), np.array(stale_next).ravel()


@pytest.mark.parametrize("foot", ["pinned", "contact"])
def test_packed_rollout_satisfies_the_nlp_dynamics(foot: str) -> None:
    """A rollout of the forward period step (held to mj_step above) under the LQR and a push, packed as an NLP
    point, satisfies the NLP's multiple-shooting and equations-of-motion rows: the velocity-increment variables and
    the push moment's posture q_k - h qd_k reproduce the simulator's step. A trajectory with one torque changed
    does not."""
    bm = load_model("two_link", foot=foot)
    nlp = BoundNlp(bm, "constant", "head", 1, BoundNlpConfig(horizon_s=0.5))
    gains = solve_lqr(load_model("two_link", foot="pinned")).gains
    states, torques = nlp.rollout(gains, 20.0)
    groups = nlp.constraint_groups(nlp.pack(20.0, states, torques))
    assert set(groups) == {"dynamics", "eom", "ranges", "hold", "size"} | ({"foot"} if foot == "contact" else set())
    for name in ("dynamics", "eom", "size"):
        assert np.abs(groups[name][0]).max() < 1e-9, name
    q = states[:, : nlp.n]
    assert np.all(q > nlp.chain.joint_range_rad[:, 0]) and np.all(q < nlp.chain.joint_range_rad[:, 1])
    values, lower, upper = groups["ranges"]
    assert np.all(values >= lower) and np.all(values <= upper)  # the substeps of a rollout inside the range
    bad = torques.copy()
    bad[10, 0] += 5.0
    assert np.abs(nlp.constraint_groups(nlp.pack(20.0, states, bad))["dynamics"][0]).max() > 1e-4
    with pytest.raises(MjBalanceError, match="a start needs states"):
        nlp.pack(20.0, states[:-1], torques)


@pytest.mark.parametrize("name", ["two_link", "four_link"])
def test_hold_torques_hold_in_mujoco(name: str) -> None:
    """The final posture's holding torques under a constant push give zero acceleration in mj_forward."""
    bm = load_model(name, foot="pinned")
    m, d = bm.model, mujoco.MjData(bm.model)
    chain = build_chain(bm)
    q = np.random.default_rng(5).uniform(-0.1, 0.1, chain.n)
    hold = np.array(chain.hold_torques(q, "head", 40.0)).ravel()
    assert np.all(np.abs(hold) < chain.torque_limit_nm)  # MuJoCo would clamp the control otherwise
    d.qpos[:], d.ctrl[:] = q, hold
    mujoco.mj_forward(m, d)
    body, wrench = _xfrc(bm, d, "head", 40.0)
    d.xfrc_applied[body] = wrench
    mujoco.mj_forward(m, d)
    assert np.abs(d.qacc).max() < 1e-9


def _variant(bm, **changes):
    """A copy of ``bm`` with model fields changed (a damped joint, another integrator...)."""
    model = copy.copy(bm.model)
    for key, value in changes.items():
        if key == "integrator":
            model.opt.integrator = value
        else:
            getattr(model, key)[:] = value
    return dataclasses.replace(bm, model=model)


def test_chain_refuses_models_it_does_not_reproduce() -> None:
    bm = load_model("two_link", foot="pinned")
    with pytest.raises(MjBalanceError, match="zero damping"):
        build_chain(_variant(bm, dof_damping=0.5))
    with pytest.raises(MjBalanceError, match="integrator implicitfast; two_link uses mjINT_RK4"):
        build_chain(_variant(bm, integrator=mujoco.mjtIntegrator.mjINT_RK4))
    with pytest.raises(MjBalanceError, match="zero armature"):
        build_chain(_variant(bm, dof_armature=0.1))


def test_nlp_errors_are_one_line() -> None:
    bm = load_model("two_link", foot="pinned")
    with pytest.raises(MjBalanceError, match="unknown site 'knee' for two_link; valid: head, chest, hip"):
        BoundNlp(bm, "impulse", "knee")
    with pytest.raises(MjBalanceError, match="horizon must be a finite number of seconds > 0, got -1.0"):
        BoundNlpConfig(horizon_s=-1.0)
    with pytest.raises(MjBalanceError, match="unknown push kind 'shove'"):
        BoundNlp(bm, "shove")
    with pytest.raises(MjBalanceError, match="unknown NLP start"):
        BoundNlpConfig(starts=("controller",))


@pytest.mark.parametrize("kind", ["impulse", "constant"])
def test_one_link_pinned_equals_exact(kind: str) -> None:
    bm = load_model("one_link", foot="pinned")
    res = solve_bound(bm, kind, "head", 1, BoundNlpConfig(horizon_s=1.5, starts=("zero", "lqr")))
    exact = exact_one_link(bm, kind, "head", 1).bound
    assert res.success
    assert res.size == pytest.approx(exact, rel=5e-3)
    assert set(res.per_start) == {"zero", "lqr"}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["impulse", "constant"])
def test_one_link_contact_cop_limited_equals_exact(kind: str) -> None:
    """A short sole (toe 0.07 m ahead of the ankle) makes the centre of pressure, not the ankle torque, bind."""
    bm = load_model("one_link", foot="contact", foot_length=0.14)
    exact = exact_one_link(bm, kind, "head", 1)
    assert exact.limited_by in ("cop_toe", "foot")
    res = solve_bound(bm, kind, "head", 1, BoundNlpConfig(horizon_s=1.5, cop_margin_m=0.0, friction_margin=0.0))
    assert res.success
    assert res.size == pytest.approx(exact.bound, rel=5e-3)


def test_ground_wrench_matches_mujoco_contact_at_rest() -> None:
    """At a static leaning posture under a constant push the chain's Newton-Euler ground wrench (foot held still)
    gives MuJoCo's contact force and centre of pressure."""
    bm = load_model("two_link", foot="contact")
    chain = build_chain(bm)
    push = Push("constant", 10.0, 1, "head")
    ctrl = LinearFeedback(solve_lqr(bm).gains, np.zeros(2 * chain.n))
    res = simulate(bm, ctrl, [push], config=SimConfig(horizon_s=3.0, nthread=1))
    assert not res.failed[0]
    q = res.q[0, -1]
    assert np.abs(res.qd[0, -1]).max() < 1e-3 and abs(q[0]) > 0.01  # at rest, leaning into the push
    fx, fz, my = np.array(chain.ground_wrench(q, np.zeros(2), np.zeros(2), "head", 10.0, q)).ravel()
    grf = res.ground_force_n[0, -1]
    np.testing.assert_allclose([fx, fz], grf[[0, 2]], rtol=0, atol=0.05)
    cop = -(my + bm.ankle_pos[2] * fx) / fz
    foot_x = res.foot_pose[0, -1, 0]
    assert cop == pytest.approx(res.cop[0, -1, 0] - foot_x, abs=1e-3)
    assert abs(cop) > 0.01  # the push moves the CoP well off the ankle


def test_certificate_one_link_replays() -> None:
    bm = load_model("one_link", foot="pinned")
    cert = certify(bm, "impulse", "head", 1)
    assert cert.replayed, cert.fail_reason
    exact = exact_one_link(bm, "impulse", "head", 1).bound
    assert cert.bound == pytest.approx(exact, rel=5e-3)
    assert 0.9 * cert.bound < cert.certified < cert.bound


def test_certificate_save_load(tmp_path) -> None:
    n_steps = 300
    cert = Certificate(
        model="two_link", foot="pinned", kind="impulse", site="head", direction=1, unit="N.s", bound=20.5,
        certified=19.5, replayed=True, fail_reason="", times_s=np.arange(n_steps + 1) * 0.01,
        states=np.random.default_rng(0).normal(size=(n_steps + 1, 4)), torques=np.ones((n_steps, 2)),
        details={"bound": {"size": 20.5}},
    )  # fmt: skip
    path = save_certificate(tmp_path / "cert.npz", cert, every=7)
    back = load_certificate(path)
    assert (back.model, back.bound, back.certified, back.replayed) == ("two_link", 20.5, 19.5, True)
    assert back.details == {"bound": {"size": 20.5}}
    assert len(back.times_s) == len(back.states) and back.times_s[-1] == pytest.approx(3.0)
    np.testing.assert_allclose(back.states[-1], cert.states[-1], rtol=1e-6)
    np.testing.assert_allclose(back.states[1], cert.states[7], rtol=1e-6)
    with pytest.raises(MjBalanceError, match="cannot read certificate"):
        load_certificate(tmp_path / "missing.npz")


def test_bench_bound_solve_reports_time_and_iterations() -> None:
    out = bench_bound_solve("one_link")
    assert out["seconds"] > 0 and out["iterations"] > 0
    assert out["size"] == pytest.approx(exact_one_link(load_model("one_link", "pinned"), "impulse", "head").bound,
                                        rel=5e-3)  # fmt: skip


@pytest.mark.slow
def test_two_link_bound_and_certificate() -> None:
    """Measured 18 Dec 2026: head +x impulse 20.58 N.s (19.78 with a 5 % torque / 0.02 rad reserve, replayed)."""
    bm = load_model("two_link", foot="pinned")
    cert = certify(bm, "impulse", "head", 1)
    assert cert.bound == pytest.approx(20.58, rel=0.01)
    assert cert.certified == pytest.approx(19.78, rel=0.01)
    assert cert.replayed, cert.fail_reason


@pytest.mark.slow
def test_two_link_horizon_converged() -> None:
    """The 3 s bound is within 1 % of the 4.5 s and 6 s ones."""
    bm = load_model("two_link", foot="pinned")
    sizes = [solve_bound(bm, "impulse", "head", 1, BoundNlpConfig(horizon_s=h)).size for h in (3.0, 4.5, 6.0)]
    assert sizes[1] == pytest.approx(sizes[0], rel=0.01)
    assert sizes[2] == pytest.approx(sizes[0], rel=0.01)


def test_horizon_study_sees_a_short_horizon() -> None:
    """one_link: at 1.5 s the NLP reaches the exact bound (0.5 %); 0.3 s is too short to stop the body, and the
    study says the 0.3 s optimum is not converged."""
    from mjbalance.analysis.bounds.horizon import horizon_study

    bm = load_model("one_link", foot="pinned")
    exact_size = exact_one_link(bm, "impulse", "head", 1).bound
    study = horizon_study(bm, "impulse", "head", 1, (0.3, 1.5))
    short, long = study["runs"]
    assert long["size"] == pytest.approx(exact_size, rel=0.005)
    assert short["size"] < 0.9 * exact_size
    assert not study["converged"]
    assert horizon_study(bm, "impulse", "head", 1, (1.5, 2.0))["converged"]


def test_horizon_study_bad_input(capsys) -> None:
    for bad in ("1.5", "1,x", "1,-2"):
        assert cli_main(["limits", "--model", "one_link", "--kind", "impulse", "--horizon-study", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error" in err[0]
    for extra in (["--starts", "best", "--horizon-study", "1,2"], ["--starts", "zero"]):
        assert cli_main(["limits", "--model", "two_link", "--kind", "impulse", *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error" in err[0]


def test_needs_recertify_reads_the_reserve_ladder() -> None:
    """A row is certified again when its certificate did not replay, and with ``from_smallest`` also when it
    replayed only with a larger reserve than the ladder's first (after a tracker change)."""
    from mjbalance.analysis.bounds.rows import RESERVE_LADDER, needs_recertify

    small, large = (c.torque_reserve for c in RESERVE_LADDER[:2])

    def entry(fraction: float, replayed: bool) -> dict:
        return {"details": {"replayed": replayed, "reserve": {"torque_fraction": fraction}}}

    assert needs_recertify(entry(small, False)) and needs_recertify(entry(large, False), from_smallest=True)
    assert not needs_recertify(entry(large, True)) and needs_recertify(entry(large, True), from_smallest=True)
    assert not needs_recertify(entry(small, True), from_smallest=True)


def test_prune_drops_only_another_recipes_entries(tmp_path) -> None:
    from mjbalance.analysis.bounds.cache import cache_key, prune_stale, read_entries, store_entry

    bm = load_model("two_link", foot="pinned")
    path = tmp_path / "cache.json"
    current = cache_key(bm, "impulse", "head", 1)
    old = current.rsplit("|", 1)[0] + "|000000000000"
    for key in (current, old):
        store_entry(path, key, {"bound": 1.0})
    assert prune_stale(path) == [old]
    assert list(read_entries(path)) == [current]
    assert prune_stale(path) == [] and prune_stale(tmp_path / "none.json") == []
