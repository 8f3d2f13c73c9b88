"""``mjbalance bench``: how fast the closed loop runs against MuJoCo's own limits (a benchmark, not a test).

All three rates are measured in one run, on the same model, cases and threads, so their ratios are meaningful on a
shared, noisy machine:

- ``closed_loop``: ``sim.simulate`` (the paper's feedback every 10 ms, failure checks and cost) on ``mujoco.batch``;
- ``open_loop``: ``mujoco.rollout`` of the same number of physics steps with zero torques (the physics limit);
- ``naive``: a plain Python loop over one ``MjData`` per case doing the same job: the same feedback with numpy, the
  paper's cost and the failure checks every control period;
- ``physics_only``: the naive loop's own controls replayed open loop with ``mujoco.rollout`` on one thread: the same
  trajectories (so the same contacts and solver work) with no Python between steps.

No implementation of the closed loop on ``nthread`` threads can be faster than ``nthread`` copies of
``physics_only``, so ``speedup_bound = nthread * physics_only / naive`` is the largest ``speedup_over_naive`` this
machine allows for this model; ``fraction_of_speedup_bound`` says how much of it the batch reaches.

Rates count physics substeps (2 ms) per second, summed over cases.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import mujoco
import mujoco.rollout
import numpy as np

from mjbalance import constants as C
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import load_model
from mjbalance.core.sim import FOOT_TIP_RAD, LinearFeedback, SimConfig, simulate


@dataclass(frozen=True)
class BenchConfig:
    """What the benchmark runs (default: 256 cases of four_link on the contact foot, 1 s each, on 2 threads)."""

    model: str = "four_link"
    foot: str = "contact"
    n_cases: int = 256
    nthread: int = 2
    horizon_s: float = 1.0
    naive_cases: int = 16
    repeats: int = 3
    initial_offset_rad: float = 0.01


def _best_interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """Best wall time of each function over ``repeats`` rounds, every round running each once, so that a burst of
    load on a shared machine slows all of them alike instead of one."""
    best = {name: math.inf for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def run_bench(config: BenchConfig = BenchConfig()) -> dict:
    """Measure the three rates; returns the JSON document ``mjbalance bench --json`` prints."""
    bm = load_model(config.model, foot=config.foot)
    m = bm.model
    n, nj = config.n_cases, bm.n_joints
    gains = solve_lqr(bm).gains
    rng = np.random.default_rng(0)
    # small random lean, flexed slightly where upright sits at a joint's range (the knee's -0.01 rad)
    lo, hi = bm.joint_range_rad[:, 0], bm.joint_range_rad[:, 1]
    q0 = np.clip(rng.uniform(-1, 1, (n, nj)) * config.initial_offset_rad, lo + 0.02, hi - 0.02)
    substeps = round(C.CONTROL_PERIOD_S / m.opt.timestep)
    n_ctrl = round(config.horizon_s / C.CONTROL_PERIOD_S)
    n_phys = n_ctrl * substeps
    # every case runs the whole horizon (a joint-limit "failure" must not shorten the measured work)
    sim_config = SimConfig(horizon_s=config.horizon_s, nthread=config.nthread, record=False, stop_on_failure=False)

    def closed() -> None:
        result = simulate(bm, LinearFeedback(gains, np.zeros(2 * nj)), [None] * n, q0=q0, config=sim_config)
        if result.warnings:
            raise RuntimeError(f"MuJoCo warnings in the benchmark: {result.warnings}")

    closed()  # warm-up (batch allocation, LQR cache)

    data = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, data, m.key(C.STAND_KEY).id)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, data, state0, spec)
    states = np.tile(state0, (n, 1))
    states[:, 1 + bm.qpos_adr] = q0  # full-physics state starts with time
    control = np.zeros((n, n_phys, m.nu))
    datas = [mujoco.MjData(m) for _ in range(config.nthread)]
    roll = mujoco.rollout.Rollout(nthread=config.nthread)

    def opened() -> None:
        roll.rollout(m, datas, states, control)

    opened()

    lo, hi = bm.joint_range_rad[:, 0], bm.joint_range_rad[:, 1]
    body_floor = bm.sensor_slice(C.BODY_FLOOR_SENSOR).start
    pitch_adr = None if bm.root_qpos_adr is None else bm.root_qpos_adr[2]

    def naive(ctrl_log: np.ndarray | None = None) -> None:
        """The same job as ``simulate`` (feedback, the paper's cost, the failure checks), one case at a time;
        ``ctrl_log`` (cases, periods, nu), when given, receives the controls it applied."""
        d = mujoco.MjData(m)
        for c in range(config.naive_cases):
            mujoco.mj_resetDataKeyframe(m, d, m.key(C.STAND_KEY).id)
            d.qpos[bm.qpos_adr] = q0[c]
            mujoco.mj_forward(m, d)
            cost, failed = 0.0, False
            for k in range(n_ctrl):
                q, qd = d.qpos[bm.qpos_adr], d.qvel[bm.dof_adr]
                failed = failed or bool(
                    np.any(q < lo) or np.any(q > hi) or d.sensordata[body_floor] > 0
                    or (pitch_adr is not None and abs(d.qpos[pitch_adr]) > FOOT_TIP_RAD)
                )  # fmt: skip
                x = np.concatenate([q, qd])
                tau = np.clip(-gains @ x, -bm.torque_limit_nm, bm.torque_limit_nm)
                cost += C.CONTROL_PERIOD_S * (x @ x + C.TORQUE_COST_WEIGHT * tau @ tau)
                d.ctrl[bm.actuator_ids] = tau
                if ctrl_log is not None:
                    ctrl_log[c, k] = d.ctrl
                for _ in range(substeps):
                    mujoco.mj_step(m, d)

    ctrl_log = np.zeros((config.naive_cases, n_ctrl, m.nu))
    naive(ctrl_log)
    replay_control = np.repeat(ctrl_log, substeps, axis=1)
    replay_states = states[: config.naive_cases].copy()
    replay = mujoco.rollout.Rollout(nthread=1)
    replay_data = [mujoco.MjData(m)]

    def physics_only() -> None:
        replay.rollout(m, replay_data, replay_states, replay_control)

    try:
        best = _best_interleaved(
            {"closed": closed, "open": opened, "naive": naive, "physics": physics_only}, config.repeats
        )
    finally:
        roll.close()
        replay.close()
    t_closed, t_open, t_naive, t_physics = best["closed"], best["open"], best["naive"], best["physics"]
    closed_rate = n * n_phys / t_closed
    open_rate = n * n_phys / t_open
    naive_rate = config.naive_cases * n_phys / t_naive
    physics_rate = config.naive_cases * n_phys / t_physics
    speedup_bound = config.nthread * physics_rate / naive_rate
    return {
        "config": asdict(config),
        "mujoco_version": mujoco.__version__,
        "physics_steps_per_case": n_phys,
        "closed_loop_steps_per_s": closed_rate,
        "open_loop_steps_per_s": open_rate,
        "naive_steps_per_s": naive_rate,
        "ratio_to_open_loop": closed_rate / open_rate,
        "speedup_over_naive": closed_rate / naive_rate,
        "physics_only_steps_per_s": physics_rate,
        "speedup_bound": speedup_bound,
        "fraction_of_speedup_bound": closed_rate / naive_rate / speedup_bound,
        "targets": {"ratio_to_open_loop": 0.95, "speedup_over_naive": 3.0},
    }
