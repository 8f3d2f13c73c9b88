"""What "recovered" means: at rest at the end (the rest window), every size below the max, and local stability of
the gains (closed-loop spectral radius, held to the simulator), in the optimizer and in a table recheck."""

import json

import mujoco
import numpy as np
import pytest

from mjbalance import constants as C
from mjbalance.analysis.maxpush import max_push
from mjbalance.core.equilibrium import desired_state, static_torques
from mjbalance.core.lqr import closed_loop_equilibrium, closed_loop_radius, linearize, radius_function, solve_lqr
from mjbalance.core.pushes import Push
from mjbalance.core.recovery import bisect_max, lqr_gains_for
from mjbalance.core.sim import REST_SPEED_RAD_S, LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.synthesis.optimize import evaluate_gains, push_cases


def test_rest_window_fails_a_case_still_moving_at_the_end(model_cache):
    bm = model_cache("one_link", "pinned")
    ctrl = LinearFeedback(solve_lqr(bm).gains, np.zeros(2))
    pushes = [Push("impulse", 8.0, 1, "head")]
    short = simulate(bm, ctrl, pushes, config=SimConfig(horizon_s=0.2, nthread=1, rest_window_s=0.1))
    assert short.fail_reason == ["not_at_rest"] and short.fail_time_s[0] == pytest.approx(0.2)
    plain = simulate(bm, ctrl, pushes, config=SimConfig(horizon_s=0.2, nthread=1, record=True))
    rms = np.sqrt(np.mean(plain.qd[0, -11:] ** 2, axis=0)).max()  # the window's 11 samples, as the simulator sees
    assert plain.balanced[0] and rms > REST_SPEED_RAD_S
    long = simulate(bm, ctrl, pushes, config=SimConfig(horizon_s=4.0, nthread=1, rest_window_s=0.5))
    assert long.balanced[0]
    with pytest.raises(MjBalanceError, match="rest window"):
        SimConfig(horizon_s=1.0, rest_window_s=2.0)
    with pytest.raises(MjBalanceError, match="rest speed"):
        SimConfig(rest_speed_rad_s=0.0)


def test_max_is_below_every_failing_size(model_cache, monkeypatch):
    """A controller that loses a band of sizes far below its bisection answer: the max stops below the band. The
    band lies between the 0.5 N.s steps of the bisection's first grid, so a bisection alone steps over it."""
    import mjbalance.analysis.maxpush as mp

    bm = model_cache("one_link", "pinned")
    lqr = lqr_gains_for(bm)
    band = (4.1, 4.4)

    def gains_for(size):
        k, xd = lqr(size)
        return (np.zeros_like(k), xd) if band[0] <= size <= band[1] else (k, xd)

    lo, _, _ = bisect_max(bm, "impulse", "head", 1, gains_for, horizon_s=3.0)
    assert lo > 10  # bisection alone never sees the band
    monkeypatch.setattr(mp, "lqr_gains_for", lambda *a, **k: gains_for)
    r = max_push(bm, "impulse", "head", 1, "lqr", horizon_s=3.0)
    assert band[0] * 0.98 <= r.max < band[0] and band[0] <= r.smallest_failed <= band[1]


def _flipping(bm):
    """LQR gains with the velocity gain raised until one period's torque reverses the velocity 1.5 times over."""
    a, b = linearize(bm)
    k = solve_lqr(bm).gains.copy()
    k[0, 1] = 2.5 / b[1, 0]
    return k


def test_radius_is_the_simulated_growth_per_period(model_cache):
    """A velocity gain far above LQR's flips the sign of the velocity every period: the linearization's eigenvalue
    below -1 is the ratio by which a tiny perturbation grows per control period in the simulator."""
    bm = model_cache("one_link", "pinned")
    a, b = linearize(bm)
    k = _flipping(bm)
    ev = np.linalg.eigvals(a - b @ k)
    lam = ev[np.argmax(np.abs(ev))]
    assert lam.real < -1 and abs(lam.imag) < 1e-9
    assert closed_loop_radius(a, b, k[None])[0] == pytest.approx(abs(lam))
    res = simulate(bm, LinearFeedback(k, np.zeros(2)), [None], q0=np.array([1e-6]),
                   config=SimConfig(horizon_s=0.3, nthread=1, record=True, stop_on_failure=False))  # fmt: skip
    x = np.concatenate([res.q[0], res.qd[0]], axis=1)
    growth = np.linalg.norm(x[30]) / np.linalg.norm(x[20])
    assert growth ** (1 / 10) == pytest.approx(abs(lam), rel=1e-3)


def test_closed_loop_equilibrium_under_a_constant_push_is_at_rest(model_cache):
    """three_link LQR aimed at the least-effort lean of a 10 N push to the left (the knee at its stop margin, so the
    knee holds a static torque): where it holds the robot, MuJoCo's forward dynamics with those torques and the push
    (as a site actuator) give zero acceleration."""
    bm = model_cache("three_link", "pinned")
    push = Push("constant", 10.0, -1, "head")
    xd = desired_state(bm, push)
    k = solve_lqr(bm).gains
    q = closed_loop_equilibrium(bm, k, xd, push)
    tau = static_torques(bm, q, push.force_n, "head")
    assert tau == pytest.approx(-k[:, : bm.n_joints] @ (q - xd[: bm.n_joints]), abs=1e-8)
    assert np.abs(q - xd[: bm.n_joints]).max() > 1e-4  # not x_d itself: the knee and hip hold static torques
    from mjbalance.core.lqr import _PUSH_ACTUATOR, _push_model

    m = _push_model(bm.name, "head")
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(C.STAND_KEY).id)
    d.qpos[bm.qpos_adr] = q
    d.ctrl[bm.actuator_ids] = tau
    d.ctrl[m.actuator(_PUSH_ACTUATOR).id] = push.force_n
    mujoco.mj_forward(m, d)
    assert np.abs(d.qacc).max() < 1e-6
    r = radius_function(bm, push, xd)(k[None])[0]
    a, b = linearize(bm, state=np.concatenate([q, np.zeros(bm.n_joints)]), push=push)
    assert r == pytest.approx(closed_loop_radius(a, b, k[None])[0]) and r < 1


def test_unstable_gains_cost_more_and_do_not_count_as_balanced(model_cache):
    bm = model_cache("one_link", "pinned")
    push = Push("impulse", 4.0, 1, "head")
    cases = push_cases(bm, push)
    k = solve_lqr(bm).gains
    k_bad = _flipping(bm)
    f = radius_function(bm, push, cases.desired_state)
    plain = evaluate_gains(bm, np.stack([k, k_bad]), cases, 1.0)
    checked = evaluate_gains(bm, np.stack([k, k_bad]), cases, 1.0, radius_of=f, max_radius=0.999)
    assert checked.closed_loop_radius[0] < 0.999 < checked.closed_loop_radius[1]
    assert checked.cost[0] == pytest.approx(plain.cost[0]) and checked.balanced[0] == plain.balanced[0]
    assert checked.cost[1] > plain.cost[1] and not checked.balanced[1]


def test_recheck_flags_an_unstable_entry_and_keeps_the_others(tmp_path, model_cache):
    from mjbalance.control.table import load_table
    from mjbalance.synthesis.sweep import ChainSpec, recheck, sweep

    out = tmp_path / "t.json"
    cfg = {"horizon_s": 0.5, "verify_horizon_s": 3.0, "maxiter": 1}
    spec = ChainSpec("one_link", "pinned", "impulse", "head", 1, (3.0, 5.0))
    sweep([spec], out, workers=1, config_kwargs=cfg)
    doc = json.loads(out.read_text())
    assert all(e["all_balanced"] for e in doc["entries"])
    t = load_table("one_link", out)
    e = next(e for e in t.entries if e["size"] == 5.0)
    e["gains"] = _flipping(model_cache("one_link", "pinned")).tolist()  # an entry that swings at half the control rate
    t.save(out)
    r = recheck([spec], out, cfg)
    assert r["checked"] == 2 and [c["size"] for c in r["changed"]] == [5.0]
    after = {e["size"]: e for e in load_table("one_link", out).entries}
    assert after[5.0]["all_balanced"] is False and "closed_loop_radius" in after[5.0]["fail_reasons"]
    assert after[5.0]["optimized_balanced"] is True and after[5.0]["closed_loop_radius"] > 1
    assert after[3.0]["all_balanced"] is True and after[3.0]["closed_loop_radius"] < 1
    assert after[3.0]["rechecked"]["verify_horizon_s"] == 3.0
