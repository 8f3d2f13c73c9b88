"""mjbalance.tasks: the dm_control suite, over every registered task (in the manner of dm_control's suite_test),
and its physics held to closed forms and to mjbalance.core.sim."""

from __future__ import annotations

import pickle

import dm_env
import mujoco
import numpy as np
import pytest
from dm_control.rl import control

from mjbalance import tasks
from mjbalance.analysis.maxpush import max_push
from mjbalance.constants import FOOT_VARIANTS, MODEL_NAMES
from mjbalance.control.registry import controller_names, make_controller
from mjbalance.core.pushes import Push, PushProfile
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.tasks.policies import ControllerPolicy, RandomPolicy, ZeroPolicy, run_episode

SHORT_S = 0.3
"""Episode length of the per-task checks: 30 control steps."""
EARLY_START_S = (0.0, 0.1)
"""Push start range of the per-task checks, so the push acts within a short episode."""
RANDOM_TORQUE_SCALE = 0.1
"""Random actions within 10% of the torque limits: full random torques topple the knee models within 0.1 s."""
PUSH_TASKS = [(m, t) for m, t in tasks.ALL_TASKS if not t.startswith("stand")]


def _short_kwargs(task: str, seed: int) -> dict:
    kwargs = {"random": seed, "time_limit": SHORT_S}
    if not task.startswith("stand"):
        kwargs["start_s"] = EARLY_START_S
    return kwargs


def _trajectory(env: control.Environment, seed: int, n_steps: int) -> list[dm_env.TimeStep]:
    policy = RandomPolicy(env, seed=seed, scale=RANDOM_TORQUE_SCALE)
    timestep = env.reset()
    out = [timestep]
    for _ in range(n_steps):
        if timestep.last():
            break
        timestep = env.step(policy(timestep))
        out.append(timestep)
    return out


def _start(push) -> float:
    return push.start_s if isinstance(push, Push) else push.times_s[0]


# --- the registry ------------------------------------------------------------------------------------------------


def test_every_model_has_every_task_for_both_feet():
    kinds = tasks.TASK_KINDS
    want = {(m, k if f == "contact" else f"{k}_{f}") for m in MODEL_NAMES for f in FOOT_VARIANTS for k in kinds}
    assert set(tasks.ALL_TASKS) == want
    assert len(tasks.ALL_TASKS) == len(set(tasks.ALL_TASKS)) == 4 * 2 * 4
    assert set(tasks.tagged("pinned")) == {(m, t) for m, t in want if t.endswith("_pinned")}
    assert set(tasks.tagged("push")) == set(PUSH_TASKS)


def test_unknown_names_raise_with_valid_choices():
    with pytest.raises(MjBalanceError, match="unknown model 'five_link'; valid: one_link, two_link, three_link"):
        tasks.load("five_link", "stand")
    with pytest.raises(MjBalanceError, match="unknown task 'walk' for one_link; valid: stand, impulse, constant"):
        tasks.load("one_link", "walk")
    with pytest.raises(MjBalanceError, match="unknown argument.s. sze for task impulse; valid: time_limit, random"):
        tasks.load("one_link", "impulse", task_kwargs={"sze": 3.0})
    with pytest.raises(MjBalanceError, match="unknown site for one_link 'knee'; valid: head, chest, hip"):
        tasks.load("one_link", "impulse", task_kwargs={"site": "knee"})
    with pytest.raises(MjBalanceError, match="push size must be finite"):
        tasks.load("one_link", "constant", task_kwargs={"size": (5.0, 1.0)})


# --- over every registered task ------------------------------------------------------------------------------------


@pytest.mark.parametrize(("model", "task"), tasks.ALL_TASKS)
def test_specs_observations_rewards_discounts(model, task):
    env = tasks.load(model, task, task_kwargs={**_short_kwargs(task, 0), "observe_push": True})
    assert isinstance(env, control.Environment)
    assert env.control_timestep() == pytest.approx(0.01)
    obs_spec, act_spec = env.observation_spec(), env.action_spec()
    bm = env.physics.balance_model
    np.testing.assert_array_equal(act_spec.maximum, bm.torque_limit_nm)
    np.testing.assert_array_equal(act_spec.minimum, -bm.torque_limit_nm)
    assert set(obs_spec) == {"joint_angles", "joint_velocities", "foot_pitch", "cop", "ground_force",
                             "push_force", "push_height"}  # fmt: skip
    steps = _trajectory(env, seed=1, n_steps=round(SHORT_S / 0.01))
    assert steps[0].first() and steps[-1].last()
    for ts in steps:
        assert set(ts.observation) == set(obs_spec)
        for name, spec in obs_spec.items():
            value = ts.observation[name]
            spec.validate(value)
            assert np.all(np.isfinite(value)), name
        if not ts.first():
            assert isinstance(ts.reward, float) and 0.0 <= ts.reward <= 1.0
            assert 0.0 <= ts.discount <= 1.0
    assert len(steps[0].observation["joint_angles"]) == bm.n_joints
    if not task.startswith("stand") and (len(steps) - 2) * 0.01 > _start(env.task.push):
        assert any(abs(ts.observation["push_force"][0]) > 0 for ts in steps), "the push never arrived"


@pytest.mark.parametrize(("model", "task"), tasks.ALL_TASKS)
def test_same_seed_same_trajectory(model, task):
    n = 15
    runs = []
    for _ in range(2):
        env = tasks.load(model, task, task_kwargs=_short_kwargs(task, 7))
        runs.append(_trajectory(env, seed=3, n_steps=n))
    for a, b in zip(*runs, strict=True):
        for name in a.observation:
            np.testing.assert_array_equal(a.observation[name], b.observation[name])
        assert a.reward == b.reward and a.discount == b.discount


@pytest.mark.parametrize(("model", "task"), tasks.ALL_TASKS)
def test_different_seeds_draw_different_episodes(model, task):
    envs = [tasks.load(model, task, task_kwargs=_short_kwargs(task, seed)) for seed in (1, 2)]
    first = [env.reset().observation for env in envs]
    if task.startswith("stand"):  # no push: the start lean differs
        assert not np.array_equal(first[0]["joint_angles"], first[1]["joint_angles"])
    else:
        assert envs[0].task.push != envs[1].task.push
    # and a new episode of the same environment draws again
    push0 = envs[0].task.push
    envs[0].reset()
    if push0 is not None:
        assert envs[0].task.push != push0


# --- the push and its draws ----------------------------------------------------------------------------------------


def test_pushes_are_drawn_from_the_stated_ranges():
    env = tasks.load("two_link", "impulse", task_kwargs={"random": 0, "size": (2.0, 4.0), "site": ("head", "chest"),
                                                         "start_s": (0.1, 0.3)})  # fmt: skip
    draws = []
    for _ in range(40):
        env.reset()
        draws.append(env.task.push)
    assert all(isinstance(p, Push) and p.kind == "impulse" and p.duration_s == 0.1 for p in draws)
    assert all(2.0 <= p.size <= 4.0 and 0.1 <= p.start_s <= 0.3 for p in draws)
    assert {p.location for p in draws} == {"head", "chest"} and {p.direction for p in draws} == {1, -1}
    fixed = tasks.load("two_link", "constant", task_kwargs={"size": 20.0, "direction": -1, "start_s": 0.4})
    fixed.reset()
    assert fixed.task.push == Push("constant", 20.0, -1, "head", 0.4)
    varying = tasks.load("one_link", "varying", task_kwargs={"random": 0, "size": 30.0, "direction": 1})
    varying.reset()
    p = varying.task.push
    assert isinstance(p, PushProfile) and not p.hold_last
    assert p.forces_n[0] == p.forces_n[-1] == 0.0 and max(p.forces_n) <= 30.0 and min(p.forces_n) >= 0.0
    assert len(set(p.forces_n)) > 3


@pytest.mark.parametrize("model", MODEL_NAMES)
@pytest.mark.parametrize("location", ["head", "chest", "hip"])
@pytest.mark.parametrize("integrator", ["rk4", "implicitfast"])
def test_impulse_changes_linear_momentum_by_the_impulse(model, location, integrator):
    """With contacts off, no horizontal external force acts but the push: dP_x = direction * impulse (gravity
    changes only P_z, by -M g dt). Checked on the contact model (its planar root makes the robot free in x), with the
    momentum from MuJoCo's mass matrix (M qdot, row root_x) and from the CoM velocity.

    RK4 conserves the momentum balance exactly (to round-off). The model's own integrator (implicitfast, 2 ms) takes
    the mass matrix at the start of each step, an O(h) error: 0.03-0.2% here, 4x less at h = 0.5 ms."""
    impulse = 5.0
    env = tasks.load(model, "impulse", task_kwargs={"size": impulse, "direction": -1, "start_s": 0.05,
                                                    "site": location})  # fmt: skip
    physics = env.physics
    m, d = physics.model.ptr, physics.data.ptr
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    if integrator == "rk4":
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    env.reset()
    root_x = m.joint("root_x").dofadr[0]

    def momentum() -> tuple[float, np.ndarray]:
        mqd = np.zeros(m.nv)
        mujoco.mj_mulM(m, d, mqd, d.qvel)
        return float(mqd[root_x]), physics.linear_momentum()

    p0, pc0 = momentum()
    n_steps = 20  # 0.2 s: the push (0.05 - 0.15 s) and after; stepped without the fall rule (the robot is in the air)
    for _ in range(n_steps):
        env.task.before_step(np.zeros(m.nu), physics)
        physics.step(5)
        env.task.after_step(physics)
    p1, pc1 = momentum()
    assert p1 - p0 == pytest.approx(-impulse, rel=1e-9 if integrator == "rk4" else 3e-3)
    assert pc1[0] - pc0[0] == pytest.approx(p1 - p0, rel=1e-9)
    weight = physics.balance_model.total_mass_kg * m.opt.gravity[2]
    assert pc1[2] - pc0[2] == pytest.approx(weight * n_steps * 0.01, rel=1e-9 if integrator == "rk4" else 3e-3)
    assert np.abs(physics.joint_velocities()).max() > 0.1  # the push also turned the joints


def _horizontal_momentum_gain(model: str, impulse: float, timestep_s: float) -> tuple[float, float]:
    """(dP_x, ground's horizontal impulse) over 0.3 s of an impulse at the head on the standing contact model.

    Stepped one physics step at a time: after each step the contact sensor holds the force that acted in it."""
    env = tasks.load(model, "impulse", task_kwargs={"size": impulse, "direction": 1, "start_s": 0.05})
    physics = env.physics
    m = physics.model.ptr
    m.opt.timestep = timestep_s
    substeps = round(0.01 / timestep_s)
    env.reset()
    sensor = physics.balance_model.sensor_slice("foot_floor").start
    p0, ground = physics.linear_momentum()[0], 0.0
    for _ in range(30):
        env.task.before_step(np.zeros(m.nu), physics)
        for _ in range(substeps):
            physics.step(1)
            ground += timestep_s * physics.data.sensordata[sensor + 1]
        env.task.after_step(physics)
    assert physics.failure() is None and physics.contact_count() > 0
    return physics.linear_momentum()[0] - p0, ground


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_impulse_on_the_standing_contact_model_balances_with_the_ground_force(model):
    """On the floor, dP_x = impulse + the floor's horizontal impulse (the only other horizontal force). The
    implicitfast integrator makes this balance first-order in h (measured: residual 0.03-3% of the impulse at the
    model's 2 ms, exactly 4x less per 4x smaller step), so the check runs at 0.5 and 0.125 ms and extrapolates
    (Richardson, first order) to h -> 0."""
    impulse = 5.0
    coarse, fine = (_horizontal_momentum_gain(model, impulse, h) for h in (0.0005, 0.000125))
    delivered_coarse, delivered_fine = coarse[0] - coarse[1], fine[0] - fine[1]
    assert delivered_fine == pytest.approx(impulse, rel=5e-3)
    assert (4 * delivered_fine - delivered_coarse) / 3 == pytest.approx(impulse, rel=2e-4)
    assert abs(fine[1]) > 0.1 * impulse  # the floor did take part


@pytest.mark.parametrize("location", ["head", "chest", "torso+0.2"])
def test_push_acts_at_its_point(location):
    """The xfrc_applied wrench (force at the CoM plus the moment) gives the same accelerations as MuJoCo's own
    mj_applyFT of the force at the world point."""
    kwargs = {"size": 40.0, "direction": 1, "start_s": 0.0, "site": location, "initial_angle_rad": 0.0}
    env = tasks.load("three_link", "constant_pinned", task_kwargs=kwargs)
    env.reset()
    physics = env.physics
    physics.set_joint_state(np.array([-0.1, 0.3, -0.4]), np.array([0.2, -0.1, 0.3]))
    physics.forward()
    env.task.before_step(np.zeros(3), physics)
    physics.forward()
    qacc = physics.data.qacc.copy()
    m, d = physics.model.ptr, physics.data.ptr
    body, _ = physics.balance_model.push_point(location)
    point = physics.push_point_world(location)
    d.xfrc_applied[:] = 0.0
    mujoco.mj_applyFT(m, d, np.array([40.0, 0, 0]), np.zeros(3), point, body, d.qfrc_applied)
    physics.forward()
    np.testing.assert_allclose(physics.data.qacc, qacc, rtol=1e-9, atol=1e-9)
    assert np.abs(qacc).max() > 1.0


# --- read-outs against closed forms -------------------------------------------------------------------------------


@pytest.mark.parametrize("tau", [-30.0, 0.0, 20.0])
def test_pinned_ground_force_and_cop_closed_form(tau):
    """One link, pinned, upright at rest, ankle torque tau: the body turns with qddot = tau / I_ankle, so the
    ground must carry G_x = -m l qddot (the CoM accelerates backward for tau > 0) and G_z = M g, and the moment
    balance about the floor point under the ankle puts the CoP at x = tau (1 + h_a m l / I_ankle) / (M g)."""
    env = tasks.load("one_link", "stand_pinned", task_kwargs={"initial_angle_rad": 0.0})
    env.reset()
    physics = env.physics
    bm = physics.balance_model
    physics.set_control([tau])
    physics.forward()
    m = physics.model.ptr
    mb, l_cm, big_m = bm.body_mass_kg, bm.com_height_m, bm.total_mass_kg
    i_ankle = m.body_inertia[bm.upper_body_id][1] + mb * l_cm**2
    g = -m.opt.gravity[2]
    h_a = physics.ankle_position()[2]
    assert physics.joint_velocities()[0] == 0.0
    assert physics.data.qacc[0] == pytest.approx(tau / i_ankle, rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(physics.ground_force(), [-mb * l_cm * tau / i_ankle, 0.0, big_m * g], atol=1e-9)
    assert physics.cop_offset() == pytest.approx(tau * (1 + h_a * mb * l_cm / i_ankle) / (big_m * g), abs=1e-12)


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_contact_foot_at_rest_carries_the_weight_under_the_ankle(model):
    env = tasks.load(model, "impulse", task_kwargs={"start_s": 1.0})
    ts = env.reset()
    for _ in range(20):
        ts = env.step(np.zeros(env.action_spec().shape))
    bm = env.physics.balance_model
    weight = bm.total_mass_kg * -env.physics.model.opt.gravity[2]
    assert ts.observation["ground_force"][0] == pytest.approx(weight, rel=1e-6)
    assert abs(ts.observation["cop"][0]) < 1e-6 and abs(ts.observation["foot_pitch"][0]) < 1e-6
    assert env.physics.contact_count() == 4
    np.testing.assert_allclose(env.physics.center_of_mass()[0], 0.0, atol=1e-9)


@pytest.mark.parametrize("model", ["two_link", "four_link"])
def test_cop_is_the_readouts_cop_at_a_lean_under_a_push(model):
    """Leaning, pushed and driven by random torques: the task's CoP is ``contact.readouts.floor_contacts``'s (on a
    fresh copy of the state), the net ground moment about it has no pitch part, and it agrees with the
    ``foot_floor`` sensor's own correction pos_x - torque_y / F_z."""
    from mjbalance.contact.readouts import floor_contacts

    env = tasks.load(model, "impulse", task_kwargs={"random": 3, "size": 6.0, "direction": 1, "start_s": 0.0,
                                                    "initial_angle_rad": 0.05})  # fmt: skip
    env.reset()
    rng = np.random.RandomState(0)
    limit = env.physics.balance_model.torque_limit_nm
    for _ in range(8):
        env.step(rng.uniform(-0.4, 0.4) * limit)
    physics = env.physics
    m, d = physics.model.ptr, physics.data.ptr
    assert np.abs(d.xfrc_applied).max() > 0 and np.abs(physics.joint_angles()).max() > 1e-3
    cop = physics.center_of_pressure()
    fresh = mujoco.MjData(m)
    fresh.qpos[:], fresh.qvel[:], fresh.ctrl[:] = d.qpos, d.qvel, d.ctrl
    fresh.xfrc_applied[:], fresh.qacc_warmstart[:] = d.xfrc_applied, d.qacc_warmstart
    mujoco.mj_forward(m, fresh)
    np.testing.assert_allclose(cop, floor_contacts(m, fresh).cop_world_m, rtol=0, atol=1e-12)
    # the pitch moment of every contact force about the CoP vanishes
    f6, moment, fz = np.zeros(6), np.zeros(3), 0.0
    sole = m.geom("sole").id
    for i in range(d.ncon):
        con = d.contact[i]
        mujoco.mj_contactForce(m, d, i, f6)
        w = con.frame.reshape(3, 3).T @ f6[:3] * (-1.0 if con.geom[0] == sole else 1.0)
        moment += np.cross(con.pos - cop, w)
        fz += w[2]
    assert physics.contact_count() >= 2 and fz > 0
    assert abs(moment[1]) / fz < 1e-5
    s = physics.balance_model.sensor_slice("foot_floor").start
    sd = d.sensordata
    assert cop[0] == pytest.approx(sd[s + 7] - sd[s + 5] / sd[s + 3], abs=1e-4)


# --- the same physics as mjbalance.core.sim
# ----------------------------------------------------------------------------


@pytest.mark.parametrize(("model", "task"), [("one_link", "impulse"), ("two_link", "impulse_pinned"),
                                             ("three_link", "constant"), ("four_link", "varying_pinned")])  # fmt: skip
def test_lqr_episode_matches_sim(model, task):
    """The LQR policy in the environment and the LQR controller in mjbalance.core.sim give the same trajectory and the
    same paper cost (sum of (1 - r) L_ref). Not bit-exact with a push: sim takes the push's lever arm from the body
    positions of the period's last substep, the environment from the current ones (differences ~1e-6 rad)."""
    horizon = 1.0
    size = (3.0, 4.0) if "impulse" in task else (10.0, 15.0)
    env = tasks.load(model, task, task_kwargs={"random": 5, "time_limit": horizon, "size": size, "direction": 1})
    episode = run_episode(env, ControllerPolicy(env, "lqr"))
    bm, push = env.physics.balance_model, env.task.push
    # the task's reward measures errors from upright (see tasks.balance), so the cost is compared from upright
    res = simulate(bm, make_controller("lqr", bm, push), [push], cost_reference=np.zeros(2 * bm.n_joints),
                   config=SimConfig(horizon_s=horizon, nthread=1))  # fmt: skip
    q = np.array([o["joint_angles"] for o in episode.observations])
    assert episode.fail_reason is None and not res.failed[0]
    assert q.shape == res.q[0].shape
    np.testing.assert_allclose(q, res.q[0], atol=1e-5)
    cost = np.sum(1.0 - episode.rewards) * tasks.reward_cost_scale(bm)
    assert cost == pytest.approx(res.cost[0], rel=1e-4)


def test_a_world_frame_controller_sees_the_same_in_the_environment_as_in_sim(monkeypatch):
    """A controller that reads the ankle from the vertical (``base_frame = "world"``) gets the same view from the
    policy as from ``core.sim``: the same trajectory on the contact foot under a push, and not the encoder view's."""
    from mjbalance.tasks import policies

    def world_lqr(name, bm, push, **options):
        ctrl = make_controller("lqr", bm, push)
        ctrl.base_frame = "world"
        return ctrl

    env_args = {"random": 5, "time_limit": 1.0, "size": (20.0, 20.0), "direction": 1}
    env = tasks.load("two_link", "constant", task_kwargs=env_args)
    monkeypatch.setattr(policies, "make_controller", world_lqr)
    episode = run_episode(env, ControllerPolicy(env, "lqr"))
    bm, push = env.physics.balance_model, env.task.push
    config = SimConfig(horizon_s=1.0, nthread=1)
    res = simulate(bm, world_lqr("lqr", bm, push), [push], config=config)
    plain = simulate(bm, make_controller("lqr", bm, push), [push], config=config)
    q = np.array([o["joint_angles"] for o in episode.observations])
    assert episode.fail_reason is None and not res.failed[0]
    np.testing.assert_allclose(q, res.q[0], atol=1e-5)
    assert np.abs(res.q[0] - plain.q[0]).max() > 1e-4


@pytest.mark.parametrize("model", ["one_link", "three_link"])
def test_fall_matches_sim_and_ends_with_discount_zero(model):
    """Zero torque under a push: the episode ends at the step and for the reason mjbalance.core.sim reports."""
    env = tasks.load(model, "impulse", task_kwargs={"size": 6.0, "direction": 1, "start_s": 0.2})
    episode = run_episode(env, ZeroPolicy(env))
    bm, push = env.physics.balance_model, env.task.push
    zero = LinearFeedback(gains=np.zeros((bm.n_joints, 2 * bm.n_joints)), desired_state=np.zeros(2 * bm.n_joints))
    res = simulate(bm, zero, [push], config=SimConfig(horizon_s=tasks.DEFAULT_TIME_LIMIT_S, nthread=1))
    assert res.failed[0] and episode.fell
    assert episode.fail_reason == res.fail_reason[0]
    assert episode.n_steps * 0.01 == pytest.approx(res.fail_time_s[0])
    assert episode.discounts[-1] == 0.0 and np.all(episode.discounts[:-1] == 1.0)


def test_reward_is_affine_in_the_paper_cost():
    bm = tasks.load("two_link", "stand").physics.balance_model
    scale = tasks.reward_cost_scale(bm)
    assert scale == pytest.approx(2 * 0.01 * 0.02 * (50.0**2 + 157.0**2))
    full = tasks.step_cost(np.zeros(4), bm.torque_limit_nm)
    assert tasks.reward_from_cost(full, scale) == pytest.approx(0.5)
    assert tasks.reward_from_cost(0.0, scale) == 1.0 and tasks.reward_from_cost(10 * scale, scale) == 0.0
    assert tasks.step_cost(np.array([0.1, 0, 0, 0.2]), np.array([10.0, 0])) == pytest.approx(0.01 * (0.05 + 2.0))


# --- controllers as policies: survive and fall --------------------------------------------------------------------


def _survive_and_fall(model: str, task: str, controller: str, size: float) -> None:
    kwargs = {"size": size, "direction": 1, "site": "head", "start_s": 0.2, "time_limit": 3.0}
    env = tasks.load(model, task, task_kwargs=kwargs)
    kept = run_episode(env, ControllerPolicy(env, controller))
    assert env.task.push == Push("impulse", size, 1, "head", 0.2)
    assert not kept.fell and kept.n_steps == 300 and kept.discounts[-1] == 1.0, kept.fail_reason
    passive = run_episode(env, ZeroPolicy(env))
    assert passive.fell and passive.discounts[-1] == 0.0
    assert passive.n_steps < 300


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_lqr_policy_survives_half_its_max_push_and_zero_torque_falls(model):
    bm = tasks.load(model, "impulse").physics.balance_model
    lqr_max = max_push(bm, "impulse", "head", 1, controller="lqr", resolution=0.05, nthread=1).max
    assert lqr_max > 1.0
    _survive_and_fall(model, "impulse", "lqr", lqr_max / 2)


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_table_policy_survives_half_its_max_push_and_zero_torque_falls(model):
    """The shipped push table (optimized for the pinned foot) as a policy on ``impulse_pinned``."""
    bm = tasks.load(model, "impulse_pinned").physics.balance_model
    table_max = max_push(bm, "impulse", "head", 1, controller="table", resolution=0.05, nthread=1).max
    assert table_max > 1.0
    _survive_and_fall(model, "impulse_pinned", "table", table_max / 2)


@pytest.mark.parametrize("name", controller_names())
def test_every_registered_controller_runs_as_a_policy(name):
    """One loop for any controller: each registered one keeps the pinned one-link up under a 6 N.s impulse
    (half the paper's 10 N.s and below the LQR's own maximum)."""
    kwargs = {"size": 6.0, "direction": 1, "start_s": 0.2, "time_limit": 2.0}
    env = tasks.load("one_link", "impulse_pinned", task_kwargs=kwargs)
    episode = run_episode(env, ControllerPolicy(env, name))
    assert not episode.fell and episode.n_steps == 200
    assert np.all(np.abs(episode.actions) <= env.physics.balance_model.torque_limit_nm)
    assert np.abs(episode.actions).max() > 1.0


def test_unknown_controller_policy_raises():
    env = tasks.load("one_link", "stand")
    policy = ControllerPolicy(env, "pid")
    with pytest.raises(MjBalanceError, match="unknown controller 'pid'; valid: lqr"):
        policy(env.reset())


# --- views: gymnasium and rendering --------------------------------------------------------------------------------


# check_env's advice, not faults: the action space is the joint torques in N.m (the actuators' ranges, by design not
# normalized) and the observations (velocities, forces) have no finite bounds
@pytest.mark.filterwarnings("ignore:.*For Box action spaces, we recommend:UserWarning")
@pytest.mark.filterwarnings("ignore:.*A Box observation space (minimum|maximum) value is:UserWarning")
def test_gymnasium_view_passes_check_env():
    pytest.importorskip("shimmy")
    from gymnasium.utils.env_checker import check_env

    from mjbalance.tasks.gym_env import make_gym_env

    env = make_gym_env("two_link", "impulse", task_kwargs={"time_limit": 0.5})
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=4)
    push = env.unwrapped._env.task.push
    env.reset(seed=4)
    assert env.unwrapped._env.task.push == push
    assert env.action_space.shape == (2,) and set(obs) >= {"joint_angles", "cop", "ground_force"}


@pytest.mark.render
def test_episode_renders_from_the_side_camera():
    env = tasks.load("one_link", "impulse", task_kwargs={"size": 8.0, "direction": 1, "start_s": 0.0})
    env.reset()
    before = env.physics.render(height=120, width=160, camera_id="side")
    for _ in range(40):
        env.step(np.zeros(1))
    after = env.physics.render(height=120, width=160, camera_id="side")
    assert before.shape == (120, 160, 3) and before.std() > 1.0
    assert np.abs(after.astype(int) - before.astype(int)).mean() > 0.1  # the robot moved


@pytest.mark.parametrize("foot", FOOT_VARIANTS)
def test_physics_is_the_compiled_balance_model(foot, model_cache):
    """The environment steps a copy of load_model's MjModel: same fingerprint, same (settled) stand keyframe."""
    env = tasks.load("three_link", "stand" if foot == "contact" else "stand_pinned")
    physics = env.physics
    bm = model_cache("three_link", foot)
    m = physics.model.ptr
    assert m is not bm.model and m is not physics.balance_model.model
    np.testing.assert_array_equal(m.key_qpos, bm.model.key_qpos)
    for name in ("body_mass", "body_inertia", "geom_size", "actuator_ctrlrange", "jnt_range", "site_pos"):
        np.testing.assert_array_equal(getattr(m, name), getattr(bm.model, name), err_msg=name)
    assert m.opt.timestep == bm.model.opt.timestep and m.opt.integrator == bm.model.opt.integrator
    for copied in (physics.copy(), pickle.loads(pickle.dumps(physics))):
        assert copied.balance_model.fingerprint == physics.balance_model.fingerprint
        np.testing.assert_array_equal(copied.joint_angles(), physics.joint_angles())
