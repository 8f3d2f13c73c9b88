"""The batched closed-loop simulator: stability, determinism, failure detection, cost, bad input."""

import math

import numpy as np
import pytest

from mjbalance import constants as C
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.pushes import Push, parse_push
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError


def _lqr(bm):
    return LinearFeedback(solve_lqr(bm).gains, np.zeros(2 * bm.n_joints))


def _zero(bm):
    n = bm.n_joints
    return LinearFeedback(np.zeros((n, 2 * n)), np.zeros(2 * n))


@pytest.mark.parametrize("foot", ["contact", "pinned"])
@pytest.mark.parametrize("name", C.MODEL_NAMES)
def test_every_model_steps_two_seconds_without_warnings(name, foot, model_cache):
    """LQR from a small lean, flexed knee where the model has one: settles, no MuJoCo warnings."""
    bm = model_cache(name, foot)
    q0 = np.zeros(bm.n_joints)
    q0[0] = 0.02
    if "knee" in bm.joint_names:
        q0[bm.joint_names.index("knee")] = 0.05
    result = simulate(bm, _lqr(bm), [None, parse_push("impulse:1@head")], q0=q0,
                      config=SimConfig(horizon_s=2.0, nthread=1, stop_on_failure=False))  # fmt: skip
    assert result.warnings == {}
    assert np.all(np.isfinite(result.q)) and np.all(np.isfinite(result.tau))
    assert np.abs(result.q[:, -1]).max() < np.abs(result.q[:, 0]).max() + 0.05
    assert np.abs(result.qd[:, -1]).max() < 0.2


def test_same_inputs_give_identical_trajectories(model_cache):
    bm = model_cache("three_link")
    pushes = [parse_push("impulse:6@chest"), parse_push("constant:-10@head"), None]
    runs = [simulate(bm, _lqr(bm), pushes, config=SimConfig(horizon_s=1.0, nthread=2)) for _ in range(2)]
    for field in ("q", "qd", "tau", "cop", "ground_force_n", "cost"):
        assert np.array_equal(getattr(runs[0], field), getattr(runs[1], field)), field
    assert runs[0].fail_reason == runs[1].fail_reason


def test_batch_cases_are_independent(model_cache):
    """A case gives the same trajectory alone and among other cases (one that even diverges)."""
    bm = model_cache("two_link")
    push = parse_push("impulse:5@head")
    alone = simulate(bm, _lqr(bm), [push], config=SimConfig(horizon_s=1.0, nthread=1))
    k = solve_lqr(bm).gains
    crazy = np.stack([k, -1e4 * np.ones_like(k)])
    mixed = simulate(bm, LinearFeedback(crazy, np.zeros(4)), [push, push], config=SimConfig(horizon_s=1.0, nthread=2))
    # equal to rounding (numpy's vectorized sums may order differently for other batch sizes)
    assert np.abs(alone.q[0] - mixed.q[0]).max() < 1e-12
    assert mixed.failed[1] and not mixed.failed[0]


def test_a_stopped_case_is_shown_to_the_controller_as_nan(model_cache):
    """Once a case fails it stops stepping, and the controller sees NaN for it (so a per-case controller such as
    the online estimator skips it) while the other cases' states stay finite; with ``stop_on_failure=False`` the
    failed case keeps stepping and stays visible."""
    bm = model_cache("one_link", "pinned")
    k = solve_lqr(bm).gains

    class Seen(LinearFeedback):
        def torques(self, time_s, q, qd):
            self.seen.append((time_s, np.isfinite(q).all(axis=1) & np.isfinite(qd).all(axis=1)))
            return super().torques(time_s, q, qd)

    pushes = [parse_push("impulse:2@head"), parse_push("impulse:60@head")]
    for stop in (True, False):
        ctl = Seen(np.stack([k, k]), np.zeros(2))
        ctl.seen = []
        r = simulate(bm, ctl, pushes, config=SimConfig(horizon_s=2.0, nthread=1, stop_on_failure=stop))
        assert r.failed.tolist() == [False, True]
        after = [finite for t, finite in ctl.seen if t > r.fail_time_s[1] + 1e-9]
        before = [finite for t, finite in ctl.seen if t <= r.fail_time_s[1] - 1e-9]
        assert after and all(f[0] for f in after) and all(f.all() for f in before)
        assert all(f[1] for f in after) is (not stop) and any(f[1] for f in after) is (not stop)


def test_zero_torque_falls_past_the_ankle_limit_unheld(model_cache):
    """The joint range is a state constraint only: the unactuated pendulum is reported at -0.52 rad and keeps
    falling (no stop holds it), until the body reaches the floor."""
    bm = model_cache("one_link", "pinned")
    result = simulate(bm, _zero(bm), [parse_push("impulse:2@head")],
                      config=SimConfig(horizon_s=3.0, nthread=1, stop_on_failure=False))  # fmt: skip
    assert result.fail_reason[0] == "joint_limit:ankle"
    t_fail = result.fail_time_s[0]
    k = round(t_fail / C.CONTROL_PERIOD_S)
    assert result.q[0, k, 0] < -0.52 <= result.q[0, k - 1, 0]
    assert result.q[0, -1, 0] < -1.0  # fell far past the range


def test_cost_is_the_papers_sum(model_cache):
    """Recompute eq. (6) from the recorded trajectory: L = T sum(dx^2) + 0.02 T sum(tau^2)."""
    bm = model_cache("two_link", "pinned")
    xd = np.array([0.01, -0.02, 0.0, 0.0])
    ctrl = LinearFeedback(solve_lqr(bm).gains, xd)
    result = simulate(bm, ctrl, [parse_push("constant:5@head")], config=SimConfig(horizon_s=1.0, nthread=1))
    x = np.concatenate([result.q[0, :-1], result.qd[0, :-1]], axis=1) - xd
    t = C.CONTROL_PERIOD_S
    expected = t * np.sum(x**2) + 0.02 * t * np.sum(result.tau[0] ** 2)
    assert result.cost[0] == pytest.approx(expected, rel=1e-12)


def test_torques_are_clipped_to_the_limits(model_cache):
    bm = model_cache("four_link", "pinned")
    result = simulate(bm, _lqr(bm), [parse_push("impulse:12@head")], config=SimConfig(horizon_s=0.5, nthread=1))
    assert np.all(np.abs(result.tau[0]) <= bm.torque_limit_nm + 1e-12)
    assert np.abs(result.tau[0][:, 0]).max() == pytest.approx(50.0)


def test_a_short_foot_tilts_where_the_default_foot_stays_flat(model_cache):
    """Under 20 N at the head the LQR's ankle saturates at 50 N.m: far above M g d_toe = 24.5 N.m of a 0.1 m sole,
    which tilts within a fraction of a second, and below the 59 N.m of the default 0.24 m sole, which stays flat."""
    from mjbalance.core.models import load_model

    push = [parse_push("constant:20@head")]
    config = SimConfig(horizon_s=1.0, nthread=1)
    short_foot = load_model("one_link", foot_length=0.1)
    short = simulate(short_foot, _lqr(short_foot), push, config=config)
    assert short.failed[0] and short.fail_time_s[0] < 0.3
    k = round(short.fail_time_s[0] / C.CONTROL_PERIOD_S)
    assert np.abs(short.foot_pose[0, : k + 1, 2]).max() > 0.1
    default_foot = model_cache("one_link")
    flat = simulate(default_foot, _lqr(default_foot), push, config=config)
    assert not flat.failed[0]
    assert np.abs(flat.foot_pose[0, :, 2]).max() < 0.01


@pytest.mark.parametrize("frame", ["foot", "world"])
def test_a_world_frame_controller_sees_the_ankle_from_the_vertical(frame, model_cache):
    """On the contact foot a controller with ``base_frame = "world"`` sees the ankle's angle and speed plus the
    foot's pitch (which tilts under a push that loads the toe); the other joints, the recorded states and the cost
    are the encoders' either way, so the two frames' runs differ only through what the controller sees."""
    bm = model_cache("one_link", "contact")
    k = solve_lqr(bm).gains

    class Seen(LinearFeedback):
        base_frame = frame

        def torques(self, time_s, q, qd):
            self.seen.append((q.copy(), qd.copy()))
            return super().torques(time_s, q, qd)

    ctl = Seen(k, np.zeros(2))
    ctl.seen = []
    r = simulate(bm, ctl, [parse_push("constant:20@head")], config=SimConfig(horizon_s=0.5, nthread=1))
    q_seen = np.array([s[0][0] for s in ctl.seen])
    qd_seen = np.array([s[1][0] for s in ctl.seen])
    n = len(q_seen)
    pitch = r.foot_pose[0, :n, 2]
    assert np.abs(pitch).max() > 1e-3  # the foot tilts, so the frames differ
    shift = pitch if frame == "world" else 0.0
    np.testing.assert_allclose(q_seen[:, 0], r.q[0, :n, 0] + shift, atol=1e-12)
    speed_shift = qd_seen[:, 0] - r.qd[0, :n, 0]
    if frame == "world":  # the pitch rate, against a central difference of the pitch
        rate = np.gradient(pitch, C.CONTROL_PERIOD_S)
        assert np.abs(speed_shift).max() > 1e-3
        np.testing.assert_allclose(speed_shift[1:-1], rate[1:-1], atol=0.2 * np.abs(speed_shift).max())
    else:
        assert np.all(speed_shift == 0)


def test_an_unknown_base_frame_is_refused(model_cache):
    bm = model_cache("one_link", "pinned")
    ctl = LinearFeedback(solve_lqr(bm).gains, np.zeros(2))
    ctl.base_frame = "ankle"
    with pytest.raises(MjBalanceError, match="base frame"):
        simulate(bm, ctl, [None], config=SimConfig(horizon_s=0.1, nthread=1))


def test_diverging_case_is_a_failure_not_a_crash(model_cache):
    bm = model_cache("two_link")
    q0 = np.array([[0.0, 0.0], [1e6, 0.0]])
    result = simulate(bm, _lqr(bm), [None, None], q0=q0, config=SimConfig(horizon_s=0.3, nthread=1))
    assert not result.failed[0]
    assert result.failed[1]


@pytest.mark.parametrize(
    ("gains", "message"),
    [
        (np.zeros((2, 3)), r"gains must have shape \(2, 4\)"),
        (np.full((2, 4), np.nan), "gains contain NaN"),
    ],
)
def test_bad_gains_are_refused(gains, message, model_cache):
    bm = model_cache("two_link")
    with pytest.raises(MjBalanceError, match=message):
        simulate(bm, LinearFeedback(gains, np.zeros(4)), [None], config=SimConfig(horizon_s=0.1))


def test_bad_config_and_state_are_refused(model_cache):
    bm = model_cache("two_link")
    with pytest.raises(MjBalanceError, match="horizon must be a finite number"):
        SimConfig(horizon_s=math.nan)
    with pytest.raises(MjBalanceError, match="initial angles must have shape"):
        simulate(bm, _lqr(bm), [None], q0=np.zeros(3))
    with pytest.raises(MjBalanceError, match="at least one case"):
        simulate(bm, _lqr(bm), [])
    with pytest.raises(MjBalanceError, match="unknown site"):
        simulate(bm, _lqr(bm), [Push("impulse", 1.0, 1, "elbow")])


def test_recorded_cop_is_the_centre_of_pressure_of_the_contact_forces(model_cache):
    """The recorded CoP (sensor point less tau_y / F_z) matches one computed from MuJoCo's contact list."""
    from mjbalance.contact import readouts as contact

    bm = model_cache("two_link")
    push = parse_push("impulse:12@head")
    result = simulate(bm, _lqr(bm), [push], config=SimConfig(horizon_s=1.0, nthread=1))
    replay = contact.contact_trace(bm, result, [push])
    cop = np.asarray(replay.cop_x_m)[0]
    n = min(len(cop), result.cop.shape[1])
    loaded = np.isfinite(cop[:n])
    assert loaded.sum() > 50
    assert np.abs(result.cop[0, :n, 0][loaded] - cop[:n][loaded]).max() < 1e-3
