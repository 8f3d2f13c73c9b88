"""The batched closed-loop simulator on ``mujoco.batch``.

Many cases of one model run at once on MuJoCo's C thread pool (the GIL is released while it steps). Each case has
its own initial state, push and controller parameters. The controller runs every ``CONTROL_PERIOD_S`` (0.01 s, the
paper's T) and its torques are held over the physics substeps (zero-order hold; the model's time step is 2 ms, so
5 substeps). Pushes enter through ``xfrc_applied`` with the moment that puts the force at its point, averaged over
each control period so that the delivered impulse is exact.

Per case the result holds the paper's cost (eq. 3/6/9) summed up to the end or to the failure, and whether, when
and why the case failed (the first rule broken, in this order; ``failure_reasons`` is the one definition, which the
dm_control tasks use too):

- ``diverged``: the state went non-finite, or MuJoCo raised a ``BADQPOS``, ``BADQVEL`` or ``BADQACC`` warning (NaN,
  Inf or a huge value in the state or the acceleration);
- ``joint_limit:<joint>``: a joint left its range (the paper's state constraints; MuJoCo does not enforce them, so
  a joint stop never holds the robot up);
- ``body_touched_floor``: a geom other than the foot touched the floor;
- ``foot_tipped``: the foot's pitch passed ``FOOT_TIP_RAD`` (far above the small tilts the contact checks report);
- ``mujoco_warning:<KIND>``: MuJoCo raised another warning (``CONTACTFULL``, ``CNSTRFULL``, ...): the state is still
  valid but the step was not the model's physics;
- ``not_at_rest`` (only with ``SimConfig.rest_window_s > 0``): nothing else failed, but the RMS speed of some joint
  over the last ``rest_window_s`` of the horizon exceeded ``rest_speed_rad_s``: the robot had not come to rest, so
  it may still be falling, drifting or swinging (a max-push verification must not count such a case as recovered).
  RMS, not the peak: a controller fed noisy encoders jitters (measured: the online controller on three_link at
  rest, single samples up to 0.094 rad/s), while a fall or a swing at half the control rate (0.5 rad/s and more)
  keeps its speed over the whole window.

A failed case stops stepping (and the controller is shown NaN for it from then on); it never stops the others.

Divergence is read from MuJoCo's warning counters, not from the state. On a bad acceleration (or position, or
velocity) MuJoCo resets that simulation's data to the model's default pose at rest and goes on, so a diverged case
looks upright and finite afterwards. The counters (``mjWarningStat.number``, the batch's ``warning[..., 1]``; column
0 is ``lastinfo``, e.g. the DOF index) survive that reset and are read once per control period, so a divergence in
any substep fails the case at the end of its period, before its reset state is costed or shown to the controller.
Setting ``mjDSBL_AUTORESET`` instead would keep the NaN state, but it changes the model's options, which the model
fingerprint covers and the tasks, the renderer and the LQR linearization share; the counters need no change to the
model and also catch the warnings that do not reset. Every warning a case raises is counted in
``SimResult.warning_counts`` (per case and kind) and ``SimResult.warnings`` (totals).
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import mujoco
import mujoco.batch
import numpy as np
import numpy.typing as npt

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push, PushLike, horizontal_push_wrench
from mjbalance.errors import MjBalanceError

FOOT_TIP_RAD = 0.5
"""Foot pitch (about 29 degrees) at which the foot has clearly tipped over: a fall, not a small tilt."""
REST_SPEED_RAD_S = 0.1
"""Default ``SimConfig.rest_speed_rad_s``: every joint's RMS speed over the rest window below this counts as at
rest. A fall that has begun, or a sustained swing, exceeds it."""

_WARNING_NAMES = [mujoco.mjtWarning(i).name.removeprefix("mjWARN_") for i in range(int(mujoco.mjtWarning.mjNWARNING))]
WARNING_NAMES: tuple[str, ...] = tuple(_WARNING_NAMES)
"""MuJoCo's warning kinds without the ``mjWARN_`` prefix, in ``mjtWarning`` order (the columns of warning counts)."""
DIVERGENCE_WARNINGS: tuple[str, ...] = ("BADQPOS", "BADQVEL", "BADQACC")
"""Warnings after which MuJoCo resets the data: the case ``diverged``."""
_DIVERGENCE_COLS = np.array([_WARNING_NAMES.index(w) for w in DIVERGENCE_WARNINGS])


def failure_reasons(
    bm: BalanceModel,
    q: np.ndarray,
    qd: np.ndarray,
    body_touch: np.ndarray,
    foot_pitch: np.ndarray | None,
    new_warnings: np.ndarray,
) -> list[str]:
    """Per case, the first failure rule broken (see the module docstring), or ``""`` while it stands.

    Args:
        bm: the model (joint ranges and names).
        q, qd: (cases, n) joint angles (rad) and velocities (rad/s).
        body_touch: (cases,) whether a geom above the foot touches the floor (the ``body_floor`` sensor).
        foot_pitch: (cases,) the foot's pitch, rad, or None for the pinned foot.
        new_warnings: (cases, mjNWARNING) MuJoCo warnings raised since the case began (counts or booleans).
    """
    q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
    warned = np.asarray(new_warnings) > 0
    reasons = [""] * len(q)

    def put(mask: npt.ArrayLike, reason: str | Callable[[int], str]) -> None:
        for i in np.flatnonzero(mask):
            if not reasons[i]:
                reasons[i] = reason if isinstance(reason, str) else reason(int(i))

    finite = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(qd), axis=1)
    put(~finite | warned[:, _DIVERGENCE_COLS].any(axis=1), "diverged")
    rng = bm.joint_range_rad
    out = (q < rng[:, 0]) | (q > rng[:, 1])
    put(out.any(axis=1), lambda i: f"joint_limit:{bm.joint_names[int(np.argmax(out[i]))]}")
    put(np.asarray(body_touch, dtype=bool), "body_touched_floor")
    if foot_pitch is not None:
        put(np.abs(np.asarray(foot_pitch, dtype=float)) > FOOT_TIP_RAD, "foot_tipped")
    put(warned.any(axis=1), lambda i: f"mujoco_warning:{_WARNING_NAMES[int(np.argmax(warned[i]))]}")
    return reasons


BASE_FRAMES: tuple[str, ...] = ("foot", "world")
"""What a controller's first joint angle is measured from (``Controller``): the foot (the ankle encoder) or the
vertical (the ankle plus the foot's pitch). They differ only on the contact foot, where the foot can tilt."""


def controller_view(bm: BalanceModel, controller: object, q: np.ndarray, qd: np.ndarray, qpos: np.ndarray,
                    qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The joint state (cases, n) a controller sees (``Controller``): the encoders' ``q``, ``qd``, or for a
    ``base_frame = "world"`` controller on the contact foot the ankle's angle and speed plus the foot's pitch and pitch
    rate, read from the full ``qpos``, ``qvel`` (cases, nq / nv). Raises for an unknown base frame."""
    base_frame = getattr(controller, "base_frame", "foot")
    if base_frame not in BASE_FRAMES:
        raise MjBalanceError(f"unknown controller base frame {base_frame!r}; valid: {', '.join(BASE_FRAMES)}")
    if base_frame == "foot" or bm.root_qpos_adr is None or bm.root_dof_adr is None:
        return q, qd
    q, qd = np.array(q, dtype=float), np.array(qd, dtype=float)
    q[:, 0] += qpos[:, bm.root_qpos_adr[2]]
    qd[:, 0] += qvel[:, bm.root_dof_adr[2]]
    return q, qd


class Controller(Protocol):
    """A batched torque controller: joint state of every case in, desired joint torques out (clipped later).

    A controller built on a model whose foot is fixed to the world (the bound NLP's chain) may set the attribute
    ``base_frame = "world"`` (``BASE_FRAMES``): on the contact foot it then sees the shank's angle and speed from the
    vertical, the ankle's plus the foot's pitch, which is that model's first coordinate. The default is ``"foot"``.
    """

    def reset(self, n_cases: int) -> None: ...

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray: ...


def check_gains(gains: np.ndarray, n_joints: int, n_cases: int | None = None) -> np.ndarray:
    """Gains as an (n_cases, n, 2n) float array; raises for a wrong shape or non-finite entries."""
    k = np.asarray(gains, dtype=float)
    want = (n_joints, 2 * n_joints)
    if k.shape == want and n_cases is not None:
        k = np.broadcast_to(k, (n_cases, *want))
    if k.shape[-2:] != want or k.ndim not in (2, 3) or (n_cases is not None and k.shape[0] != n_cases):
        raise MjBalanceError(
            f"gains must have shape {want} (n_joints x 2 n_joints) or (cases, {want[0]}, {want[1]}), got {k.shape}"
        )
    if not np.all(np.isfinite(k)):
        raise MjBalanceError("gains contain NaN or infinite entries")
    return k


def _per_case(x: np.ndarray | None, n: int, n_cases: int, what: str) -> np.ndarray:
    """(n,) or (n_cases, n) values per case as (n_cases, n); zeros for None."""
    if x is None:
        return np.zeros((n_cases, n))
    arr = np.asarray(x, dtype=float)
    if arr.shape not in ((n,), (n_cases, n)):
        raise MjBalanceError(f"{what} must have shape ({n},) or ({n_cases}, {n}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MjBalanceError(f"{what} contains NaN or infinite entries")
    return np.broadcast_to(arr, (n_cases, n))


def check_state(x: np.ndarray, n_joints: int, n_cases: int, what: str) -> np.ndarray:
    """A state (q, qdot) per case as (n_cases, 2n); raises for a wrong shape or non-finite entries."""
    arr = np.asarray(x, dtype=float)
    if arr.shape == (2 * n_joints,):
        arr = np.broadcast_to(arr, (n_cases, 2 * n_joints))
    if arr.shape != (n_cases, 2 * n_joints):
        raise MjBalanceError(
            f"{what} must have shape ({2 * n_joints},) or ({n_cases}, {2 * n_joints}), got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise MjBalanceError(f"{what} contains NaN or infinite entries")
    return arr


@dataclass
class LinearFeedback:
    """The paper's controller tau = -K (x - x_d), one K (n, 2n) and x_d (2n,) per case."""

    gains: np.ndarray
    desired_state: np.ndarray

    def reset(self, n_cases: int) -> None:
        n = self.gains.shape[-2]
        self.gains = check_gains(self.gains, n, n_cases)
        self.desired_state = check_state(self.desired_state, n, n_cases, "desired state")

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        err = np.concatenate([q, qd], axis=1) - self.desired_state
        return -np.einsum("cij,cj->ci", self.gains, err)


@dataclass(frozen=True)
class SimConfig:
    """Horizon, threads and what to record.

    Attributes:
        horizon_s: simulated time per case.
        nthread: MuJoCo threads (0: one per CPU).
        record: keep the per-step trajectory (off for optimization, which needs only costs and failures).
        stop_on_failure: stop stepping a case once it failed (its cost then sums up to the failure).
        rest_window_s: if > 0, a case must also be at rest over this last part of the horizon (``not_at_rest``).
        rest_speed_rad_s: the largest RMS joint speed over the rest window that counts as at rest.
    """

    horizon_s: float = 3.0
    nthread: int = 0
    record: bool = True
    stop_on_failure: bool = True
    rest_window_s: float = 0.0
    rest_speed_rad_s: float = REST_SPEED_RAD_S

    def __post_init__(self) -> None:
        if not math.isfinite(self.horizon_s) or self.horizon_s <= 0:
            raise MjBalanceError(f"horizon must be a finite number of seconds > 0, got {self.horizon_s!r}")
        if self.nthread < 0:
            raise MjBalanceError(f"nthread must be >= 0, got {self.nthread}")
        if not (math.isfinite(self.rest_window_s) and 0 <= self.rest_window_s <= self.horizon_s):
            raise MjBalanceError(
                f"rest window must be within 0..horizon ({self.horizon_s} s), got {self.rest_window_s!r}"
            )
        if not (math.isfinite(self.rest_speed_rad_s) and self.rest_speed_rad_s > 0):
            raise MjBalanceError(f"rest speed must be a finite number of rad/s > 0, got {self.rest_speed_rad_s!r}")


@dataclass
class SimResult:
    """Outcome of a batch: per-case cost and failure, and (with ``record``) trajectories at the control rate.

    Trajectory arrays have a leading case axis; states are sampled at the start of each control period and once at
    the end (n_steps + 1 samples), torques and push forces once per period (n_steps). ``warnings`` counts MuJoCo's
    warnings of every case by kind, ``warning_counts`` per case, (n_cases, mjNWARNING) in ``WARNING_NAMES`` order.
    ``stopped_on_failure``: whether a failed case stopped stepping (then its later samples repeat its last state).
    """

    time_s: np.ndarray
    cost: np.ndarray
    failed: np.ndarray
    fail_time_s: np.ndarray
    fail_reason: list[str]
    q: np.ndarray | None = None
    qd: np.ndarray | None = None
    tau: np.ndarray | None = None
    push_force_n: np.ndarray | None = None
    foot_pose: np.ndarray | None = None
    cop: np.ndarray | None = None
    ground_force_n: np.ndarray | None = None
    contact_found: np.ndarray | None = None
    final_qpos: np.ndarray | None = None
    final_qvel: np.ndarray | None = None
    warnings: dict[str, int] = field(default_factory=dict)
    warning_counts: np.ndarray | None = None
    stopped_on_failure: bool = True

    @property
    def n_cases(self) -> int:
        return len(self.cost)

    @property
    def balanced(self) -> np.ndarray:
        """True for the cases that did not fail within the horizon."""
        return ~self.failed

    def case_warnings(self, i: int) -> dict[str, int]:
        """The MuJoCo warnings case i raised, by kind (``{}`` for none)."""
        if self.warning_counts is None:
            return {}
        return {WARNING_NAMES[j]: int(n) for j, n in enumerate(self.warning_counts[i]) if n}

    def case_summary(self, i: int) -> dict:
        """JSON-ready outcome of case i."""
        return {
            "balanced": bool(not self.failed[i]),
            "cost": float(self.cost[i]),
            "fail_time_s": None if math.isnan(self.fail_time_s[i]) else float(self.fail_time_s[i]),
            "fail_reason": self.fail_reason[i] or None,
        }


_BATCHES: dict[tuple[int, int, int, int], mujoco.batch.Batch] = {}


def _batch(model: mujoco.MjModel, n_cases: int, nthread: int, slot: int = 0) -> mujoco.batch.Batch:
    """A persistent batch for this model and size, reused across calls (creating one allocates n MjData); ``slot``
    tells apart batches of the same key that are stepped at once (a simulation inside a controller)."""
    key = (id(model), n_cases, nthread, slot)
    batch = _BATCHES.get(key)
    if batch is None or batch.model is not model:
        if len(_BATCHES) > 16:
            _BATCHES.clear()
        batch = mujoco.batch.Batch(model, n_cases, nthread, persistent=True)
        _BATCHES[key] = batch
    return batch


_IN_USE: set[int] = set()
"""ids of the batches a ``simulate`` call is stepping now."""


@contextlib.contextmanager
def _claimed_batch(model: mujoco.MjModel, n_cases: int, nthread: int) -> Iterator[mujoco.batch.Batch]:
    """The persistent batch for this model and size that no ``simulate`` is stepping now: a controller may itself
    simulate (``online``'s predicted choice) with the same model and number of cases, and gets the next slot's."""
    slot = 0
    while id(batch := _batch(model, n_cases, nthread, slot)) in _IN_USE:
        slot += 1
    _IN_USE.add(id(batch))
    try:
        yield batch
    finally:
        _IN_USE.discard(id(batch))


def _default_threads() -> int:
    return max(1, min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1, 8))


def push_schedule(
    bm: BalanceModel, pushes: Sequence[PushLike | None], n_steps: int, period_s: float = C.CONTROL_PERIOD_S
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per case and control step: mean x-force (N), body id, and body-frame point of every push.

    Computed before the loop, since pushes are open-loop inputs.
    """
    n = len(pushes)
    force = np.zeros((n, n_steps))
    body = np.zeros((n, n_steps), dtype=int)
    point = np.zeros((n, n_steps, 3))
    points: dict[str, tuple[int, np.ndarray]] = {}
    first_case: dict[PushLike, int] = {}  # an optimization repeats each push for every perturbed gain set
    for c, push in enumerate(pushes):
        if push is None:
            continue
        if push in first_case:
            j = first_case[push]
            force[c], body[c], point[c] = force[j], body[j], point[j]
            continue
        first_case[push] = c
        for loc in push.locations():
            if loc not in points:
                points[loc] = bm.push_point(loc)
        if isinstance(push, Push):  # one location, a closed-form profile
            force[c] = push.mean_forces_n(n_steps, period_s)
            body[c], point[c] = points[push.location]
            continue
        for k in range(n_steps):
            t0 = k * period_s
            force[c, k] = push.mean_force_n(t0, t0 + period_s)
            body[c, k], point[c, k] = points[push.location_at(t0)]
    return force, body, point


def simulate(
    bm: BalanceModel,
    controller: Controller,
    pushes: Sequence[PushLike | None],
    q0: np.ndarray | None = None,
    qd0: np.ndarray | None = None,
    cost_reference: np.ndarray | None = None,
    config: SimConfig = SimConfig(),
) -> SimResult:
    """Run every case in one batch.

    Args:
        bm: the model.
        controller: batched controller (``LinearFeedback`` for the paper's gains).
        pushes: one push (or None) per case; their number sets the number of cases.
        q0, qd0: initial joint angles and velocities, (n,) or (cases, n); default upright at rest.
        cost_reference: the state x_d the cost measures errors from, (2n,) or (cases, 2n); default the controller's
            desired state if it has one, else upright.
        config: horizon, threads, recording.
    """
    n_cases = len(pushes)
    if n_cases == 0:
        raise MjBalanceError("simulate needs at least one case (one push or None per case)")
    nj = bm.n_joints
    x0 = np.zeros((n_cases, 2 * nj))
    x0[:, :nj] = _per_case(q0, nj, n_cases, "initial angles")
    x0[:, nj:] = _per_case(qd0, nj, n_cases, "initial velocities")
    controller.reset(n_cases)
    reference: np.ndarray
    if cost_reference is None:  # the controller's own target if it has one, else upright
        reference = getattr(controller, "cost_reference", getattr(controller, "desired_state", np.zeros(2 * nj)))
    else:
        reference = cost_reference
    x_ref = check_state(reference, nj, n_cases, "cost reference")

    model = bm.model
    period = C.CONTROL_PERIOD_S
    substeps = round(period / model.opt.timestep)
    if not math.isclose(substeps * model.opt.timestep, period, rel_tol=1e-9):
        raise MjBalanceError(f"the model's time step {model.opt.timestep} s does not divide the {period} s period")
    n_steps = round(config.horizon_s / period)
    force, push_body, push_point = push_schedule(bm, pushes, n_steps, period)
    has_push = np.any(force != 0, axis=1)

    with _claimed_batch(model, n_cases, config.nthread or _default_threads()) as batch:
        batch.reset(keyframe=model.key(C.STAND_KEY).id, stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos, qvel, ctrl = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl")
        xfrc = batch.bind("xfrc_applied")
        qpos[:, bm.qpos_adr] = x0[:, :nj]
        qvel[:, bm.dof_adr] = x0[:, nj:]
        xfrc[:] = 0.0
        batch.forward()
        sensordata = batch.bind("sensordata")
        if has_push.any():
            xpos, xmat, xipos = batch.bind("xpos"), batch.bind("xmat"), batch.bind("xipos")
        counters = batch.warning[:, :, 1]  # mjWarningStat.number (column 0 is lastinfo)
        warnings0 = counters.copy()

        tau_max = bm.torque_limit_nm
        pitch_adr = None if bm.root_qpos_adr is None else bm.root_qpos_adr[2]
        controller_view(bm, controller, x0[:, :nj], x0[:, nj:], qpos, qvel)  # an unknown base frame fails here
        foot_sl = bm.sensor_slice(C.FOOT_FLOOR_SENSOR)
        body_floor_adr = bm.sensor_slice(C.BODY_FLOOR_SENSOR).start
        act = bm.actuator_ids

        cost = np.zeros(n_cases)
        failed = np.zeros(n_cases, dtype=bool)
        fail_time = np.full(n_cases, np.nan)
        reasons = [""] * n_cases
        rec = config.record
        if rec:
            shape = (n_cases, n_steps + 1)
            q_rec, qd_rec = np.zeros((*shape, nj)), np.zeros((*shape, nj))
            tau_rec = np.zeros((n_cases, n_steps, nj))
            foot_rec = np.zeros((*shape, 3))
            cop_rec, grf_rec = np.zeros((*shape, 3)), np.zeros((*shape, 3))
            found_rec = np.zeros(shape)
        w_tau = C.TORQUE_COST_WEIGHT
        active = np.arange(n_cases)
        rest_from = n_steps - round(config.rest_window_s / period) if config.rest_window_s > 0 else n_steps + 1
        speed2 = np.zeros((n_cases, nj))  # per joint, the sum of squared speeds over the rest window's samples

        def fail(ids: np.ndarray, reason: str | list[str], t: float) -> None:
            for j, i in enumerate(ids):
                if not failed[i]:
                    failed[i] = True
                    fail_time[i] = t
                    reasons[i] = reason if isinstance(reason, str) else reason[j]

        for k in range(n_steps + 1):
            t = k * period
            q = qpos[:, bm.qpos_adr]
            qd = qvel[:, bm.dof_adr]
            if rec:
                q_rec[:, k], qd_rec[:, k] = q, qd
                sd = sensordata
                found_rec[:, k] = sd[:, foot_sl.start]
                grf_rec[:, k] = sd[:, foot_sl.start + 1 : foot_sl.start + 4]
                # the sensor's point is force-weighted; the centre of pressure also removes the net moment about it
                # (contacts lie in the floor plane, so c_x = p_x - tau_y / F_z)
                cop_rec[:, k] = sd[:, foot_sl.start + 7 : foot_sl.start + 10]
                fz = grf_rec[:, k, 2]
                loaded = fz > 1e-9
                cop_rec[loaded, k, 0] -= sd[loaded, foot_sl.start + 5] / fz[loaded]
                if bm.root_qpos_adr is not None:
                    foot_rec[:, k] = qpos[:, bm.root_qpos_adr]
            # failure checks at the start of each period (the state the controller sees)
            if len(active):
                pitch = None if pitch_adr is None else qpos[active, pitch_adr]
                why = failure_reasons(bm, q[active], qd[active], sensordata[active, body_floor_adr] > 0, pitch,
                                      counters[active] - warnings0[active])  # fmt: skip
                ids = [j for j, r in enumerate(why) if r]
                if ids:
                    fail(active[ids], [why[j] for j in ids], t)
                if k >= rest_from:
                    speed2[active] += np.nan_to_num(qd[active], nan=np.inf) ** 2
                    if k == n_steps:
                        rms = np.sqrt(speed2[active] / (n_steps - rest_from + 1)).max(axis=1)
                        fail(active[rms > config.rest_speed_rad_s], "not_at_rest", t)
                if config.stop_on_failure:
                    active = active[~failed[active]]
            if k == n_steps:
                break
            # control: zero-order hold over the substeps. A case that stopped stepping is shown to the controller as
            # NaN, so a controller that works per case (the online estimator and its predictions) skips it.
            q_seen, qd_seen = controller_view(bm, controller, q, qd, qpos, qvel)
            if len(active) < n_cases:
                stopped = np.ones(n_cases, dtype=bool)
                stopped[active] = False
                q, qd = np.where(stopped[:, None], np.nan, q), np.where(stopped[:, None], np.nan, qd)
                q_seen = np.where(stopped[:, None], np.nan, q_seen)
                qd_seen = np.where(stopped[:, None], np.nan, qd_seen)
            tau = np.clip(np.nan_to_num(controller.torques(t, q_seen, qd_seen)), -tau_max, tau_max)
            ctrl[:, act] = tau
            err = np.concatenate([q, qd], axis=1) - x_ref
            step_cost = period * (np.sum(err**2, axis=1) + w_tau * np.sum(tau**2, axis=1))
            live = np.zeros(n_cases, dtype=bool)
            live[active] = True
            cost += np.where(live, np.nan_to_num(step_cost, nan=0.0, posinf=0.0), 0.0)
            if rec:
                tau_rec[:, k] = tau
            # pushes: force at the point = force at the CoM + moment (p - xipos) x F
            if has_push.any():
                xfrc[:] = 0.0
                on = np.nonzero(force[:, k])[0]
                if len(on):
                    b = push_body[on, k]
                    world = xpos[on, b] + np.einsum("cij,cj->ci", xmat[on, b].reshape(-1, 3, 3), push_point[on, k])
                    xfrc[on, b] = horizontal_push_wrench(force[on, k], world, xipos[on, b])
            if not len(active):
                continue
            try:
                if len(active) == n_cases:
                    batch.step(nstep=substeps)
                else:
                    batch.step(ids=active, nstep=substeps)
            except mujoco.batch.SimulationError as e:
                fail(np.asarray(e.ids), [f"mujoco_error:{batch.error(int(i))}" for i in e.ids], t)
                active = active[~failed[active]]

        raised = (counters - warnings0).astype(int)
        result = SimResult(
            time_s=np.arange(n_steps + 1) * period,
            cost=cost,
            failed=failed,
            fail_time_s=fail_time,
            fail_reason=reasons,
            warnings={_WARNING_NAMES[i]: int(n) for i, n in enumerate(raised.sum(axis=0)) if n},
            warning_counts=raised,
            stopped_on_failure=config.stop_on_failure,
        )
        result.final_qpos, result.final_qvel = qpos.copy(), qvel.copy()
        if rec:
            result.q, result.qd, result.tau = q_rec, qd_rec, tau_rec
            result.push_force_n = force
            result.foot_pose = foot_rec
            result.cop, result.ground_force_n, result.contact_found = cop_rec, grf_rec, found_rec
        return result
