"""Push-recovery tasks for dm_control: the physics read-outs, the push, the reward and the failure rules.

One ``Physics`` per compiled ``BalanceModel`` (the very model ``load_model`` compiles, copied, so the settled stand
keyframe of the contact foot is the same), one ``BalanceTask`` per episode kind:

- ``stand``: no push; the episode starts from a small random lean so that standing still needs control;
- ``impulse``: one impulsive push (``Push(kind="impulse")``, 0.1 s) per episode;
- ``constant``: a constant push from a start time on;
- ``varying``: a time-varying push (``PushProfile``): a random piecewise-linear force.

A push enters through ``xfrc_applied`` with the moment that puts the force at its point
(``mjbalance.core.pushes.horizontal_push_wrench``, as in ``mjbalance.core.sim``), as the mean force over each control
period, so the delivered impulse is exact.

Reward. The paper's per-step cost (eq. 3/6/9) is ``L = T (|x - x_ref|^2 + 0.02 |tau|^2)`` with T = 0.01 s, x = (q,
qdot) at the start of the step, tau the applied (clipped) torque and x_ref upright. The reward of that step is

    r = max(0, 1 - L / L_ref),   L_ref = REWARD_COST_SPAN * T * 0.02 * sum_j tau_max_j^2,

so full torque on every joint at zero state error earns 1 - 1/REWARD_COST_SPAN = 0.5, upright at rest with no torque
earns 1, and r is affine in L wherever it is not clipped: the return of an episode that runs to its time limit is
``N - J / L_ref`` with J the paper's summed cost, so maximizing the return minimizes the paper's cost. A fall ends
the episode with discount 0, by the rules of ``mjbalance.core.sim.failure_reasons``: the state diverged, a joint left
its range, a body geom touched the floor, the foot pitched past ``sim.FOOT_TIP_RAD``, or MuJoCo raised another
warning. MuJoCo's warnings end the episode as a failure (``diverged`` or ``mujoco_warning:<KIND>``) instead of
dm_control's ``PhysicsError``: on a bad acceleration MuJoCo resets the data, so the episode must end there, and a
push-recovery experiment records it as a fall. The step at the time limit is judged too (``BalanceEnvironment``).
Errors are measured from upright for every task; the paper measures the constant-push cost from the push's
equilibrium posture instead, which this reward does not use.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import dm_env
import mujoco as mj
import numpy as np
from dm_control import mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_control.suite import base

from mjbalance import constants as C
from mjbalance import paper
from mjbalance.contact.readouts import floor_contacts
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import Push, PushLike, PushProfile, horizontal_push_wrench
from mjbalance.core.sim import WARNING_NAMES, failure_reasons
from mjbalance.errors import MjBalanceError

CONTROL_TIMESTEP_S = C.CONTROL_PERIOD_S
"""The agent acts every 0.01 s (the paper's T); the physics steps 2 ms, so 5 substeps per action."""

DEFAULT_TIME_LIMIT_S = 4.0
"""Episode length: a push starting by 0.5 s has 3.5 s to be recovered (the paper's plots settle within 3 s)."""

DEFAULT_START_RANGE_S = (0.2, 0.5)
"""A push begins at a time drawn from this range, so the agent sees the robot standing before it arrives."""

PAPER_MAX_IMPULSE_NS: dict[str, float] = {m: v for (m, k), v in paper.TABLE1_HEAD.items() if k == "impulse"}
"""Paper, Table 1: the largest impulse at the head that its optimized controllers recover (N.s)."""

PAPER_MAX_CONSTANT_N: dict[str, float] = {m: v for (m, k), v in paper.TABLE1_HEAD.items() if k == "constant"}
"""Paper, Table 1: the largest constant push at the head that its optimized controllers hold (N)."""

DEFAULT_STAND_LEAN_RAD = 0.05
"""``stand`` starts each joint at an angle drawn from +-this (about 3 degrees): upright with zero torque is an
equilibrium, so an exactly upright start would need no control at all."""

REWARD_COST_SPAN = 2.0
"""L_ref in units of the cost of one step at full torque on every joint (see the module docstring)."""

VARYING_KNOT_INTERVAL_S = 0.25
"""A ``varying`` push changes slope every 0.25 s (slower than the body's sway, faster than the episode)."""

VARYING_KNOTS = 6
"""Number of random knots of a ``varying`` push; it rises from 0 at its start and returns to 0 after the last."""

PUSH_KINDS: tuple[str, ...] = ("none", "impulse", "constant", "varying")


def _fixed_or_range(name: str, value: float | Sequence[float], low_bound: float = 0.0) -> tuple[float, float]:
    """A number (fixed) or a (low, high) pair (drawn uniformly) as (low, high); raises for a bad one."""
    try:
        pair = [float(value)] * 2 if np.isscalar(value) else [float(v) for v in value]  # type: ignore[arg-type,union-attr]
    except (TypeError, ValueError):
        raise MjBalanceError(f"{name} must be a number or a (low, high) pair, got {value!r}") from None
    if len(pair) != 2:
        raise MjBalanceError(f"{name} must be a number or a (low, high) pair, got {value!r}")
    low, high = pair
    if not (math.isfinite(low) and math.isfinite(high)) or low < low_bound or high < low:
        raise MjBalanceError(f"{name} must be finite with {low_bound:g} <= low <= high, got {value!r}")
    return low, high


@dataclass(frozen=True)
class PushRanges:
    """Where an episode's push comes from.

    A number (or one name) is fixed; a ``(low, high)`` pair of numbers is drawn uniformly, a tuple of names or
    directions uniformly among them, once per episode with the task's ``random``.

    Attributes:
        kind: ``none``, ``impulse``, ``constant`` or ``varying``.
        size: impulse in N.s (``impulse``), force in N (``constant``), or the peak force in N (``varying``).
        site: push location (a site such as ``head``, or ``BODY+HEIGHT``), or several to draw from.
        direction: +1 (toward +x, from behind), -1, or a tuple to draw from.
        start_s: when the push begins, s.
        duration_s: length of an impulse (the paper's 0.1 s).
        knot_interval_s, n_knots: shape of a ``varying`` push: ``n_knots`` random forces in [0, size] (or
            [-size, size] with ``reversals``) every ``knot_interval_s`` after a zero at the start, then zero.
        reversals: let a ``varying`` push change sign.
    """

    kind: str = "none"
    size: float | tuple[float, float] = 0.0
    site: str | tuple[str, ...] = "head"
    direction: int | tuple[int, ...] = (1, -1)
    start_s: float | tuple[float, float] = DEFAULT_START_RANGE_S
    duration_s: float = C.IMPULSE_DURATION_S
    knot_interval_s: float = VARYING_KNOT_INTERVAL_S
    n_knots: int = VARYING_KNOTS
    reversals: bool = False

    def validate(self, bm: BalanceModel) -> None:
        """Raise ``MjBalanceError`` for ranges this model cannot use."""
        if self.kind not in PUSH_KINDS:
            raise MjBalanceError(f"unknown push kind {self.kind!r}; valid: {', '.join(PUSH_KINDS)}")
        _fixed_or_range("push size", self.size)
        _fixed_or_range("push start_s", self.start_s)
        for site in self.sites:
            bm.push_point(site)  # raises with the valid names
        if not self.directions or any(d not in (1, -1) for d in self.directions):
            raise MjBalanceError(f"push direction must be +1, -1 or a tuple of them, got {self.direction!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise MjBalanceError(f"push duration_s must be > 0, got {self.duration_s!r}")
        if not (math.isfinite(self.knot_interval_s) and self.knot_interval_s > 0) or self.n_knots < 1:
            raise MjBalanceError("a varying push needs knot_interval_s > 0 and n_knots >= 1")

    @property
    def sites(self) -> tuple[str, ...]:
        return (self.site,) if isinstance(self.site, str) else tuple(self.site)

    @property
    def directions(self) -> tuple[int, ...]:
        return (self.direction,) if isinstance(self.direction, int) else tuple(self.direction)

    def draw(self, random: np.random.RandomState) -> PushLike | None:
        """One episode's push (None for ``none``)."""
        if self.kind == "none":
            return None
        size = random.uniform(*_fixed_or_range("push size", self.size))
        start = random.uniform(*_fixed_or_range("push start_s", self.start_s))
        sites, directions = self.sites, self.directions
        site = sites[random.randint(len(sites))]
        direction = directions[random.randint(len(directions))]
        if self.kind in ("impulse", "constant"):
            return Push(self.kind, size, direction, site, start, self.duration_s)
        low = -1.0 if self.reversals else 0.0
        knots = random.uniform(low, 1.0, self.n_knots)
        forces = direction * size * np.concatenate(([0.0], knots, [0.0]))
        times = start + self.knot_interval_s * np.arange(self.n_knots + 2)
        return PushProfile(tuple(times.tolist()), tuple(forces.tolist()), ((0.0, site),), hold_last=False)


class Physics(mujoco.Physics):
    """dm_control physics of one ``BalanceModel`` with named read-outs (SI units, world frame, x forward, z up)."""

    _bm: BalanceModel

    @classmethod
    def from_balance_model(cls, bm: BalanceModel) -> Physics:
        """A physics on a copy of ``bm.model`` (identical to the compiled model; the original stays untouched)."""
        physics = cls.from_model(wrapper.MjModel(copy.copy(bm.model)))
        physics._attach(bm)
        return physics

    def _attach(self, bm: BalanceModel) -> None:
        m = self.model.ptr
        if list(bm.actuator_ids) != list(range(m.nu)):
            raise MjBalanceError(f"{bm.name}: actuators must be in joint order {bm.joint_names} (one per joint)")
        self._bm = bm
        self._qpos_adr = bm.qpos_adr
        self._dof_adr = bm.dof_adr
        self._pitch_adr = None if bm.root_qpos_adr is None else int(bm.root_qpos_adr[2])
        self._ankle_joint = int(m.joint(bm.joint_names[0]).id)
        self._foot_sensor = bm.sensor_slice(C.FOOT_FLOOR_SENSOR).start
        self._body_floor_sensor = bm.sensor_slice(C.BODY_FLOOR_SENSOR).start
        self._floor_z = float(m.geom_pos[m.geom(C.FLOOR_GEOM).id][2])
        self._points: dict[str, tuple[int, np.ndarray]] = {}

    @contextlib.contextmanager
    def check_invalid_state(self) -> Iterator[None]:
        """No ``PhysicsError``: MuJoCo's warnings are counted in ``data.warning`` and ``failure`` reports them."""
        yield

    def warning_counts(self) -> dict[str, int]:
        """MuJoCo's warnings since the last reset (the episode's), by kind (``{}`` for none)."""
        return {WARNING_NAMES[i]: int(n) for i, n in enumerate(self.data.warning.number) if n}

    def copy(self, share_model: bool = False) -> Physics:
        new = super().copy(share_model)
        new._attach(self._bm)
        return new

    def __getstate__(self) -> Any:
        return (self.data, self._bm)

    def __setstate__(self, state: Any) -> None:
        data, bm = state
        super().__setstate__(data)
        self._attach(bm)

    # --- the model -------------------------------------------------------------------------------------------------
    @property
    def balance_model(self) -> BalanceModel:
        """The ``BalanceModel`` this physics was built from (names, limits, push points)."""
        return self._bm

    def reset_to_stand(self) -> None:
        """Reset to the ``stand`` keyframe (for the contact foot, the resting height ``load_model`` settled)."""
        mj.mj_resetDataKeyframe(self.model.ptr, self.data.ptr, self.model.ptr.key(C.STAND_KEY).id)

    # --- joint state ------------------------------------------------------------------------------------------------
    def joint_angles(self) -> np.ndarray:
        """(n,) actuated joint angles, rad, base to tip (ankle, knee, hip, shoulder)."""
        return self.data.qpos[self._qpos_adr].copy()

    def joint_velocities(self) -> np.ndarray:
        """(n,) actuated joint velocities, rad/s."""
        return self.data.qvel[self._dof_adr].copy()

    def set_joint_state(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        """Set the actuated joints' angles (and velocities); call ``forward`` afterwards."""
        self.data.qpos[self._qpos_adr] = q
        if qd is not None:
            self.data.qvel[self._dof_adr] = qd

    def torques(self) -> np.ndarray:
        """(n,) torques the motors apply now, N.m (the control, clamped to ``ctrlrange`` by MuJoCo)."""
        return self.data.actuator_force.copy()

    # --- foot and body ---------------------------------------------------------------------------------------------
    def foot_pitch(self) -> float:
        """The foot's pitch, rad, same sign rule as the hinges (positive = toe up); 0 for the pinned foot."""
        return 0.0 if self._pitch_adr is None else float(self.data.qpos[self._pitch_adr])

    def ankle_position(self) -> np.ndarray:
        """(3,) world position of the ankle joint."""
        return self.data.xanchor[self._ankle_joint].copy()

    def center_of_mass(self) -> np.ndarray:
        """(3,) world position of the whole robot's centre of mass, foot included."""
        return self.data.subtree_com[self._bm.foot_body_id].copy()

    def linear_momentum(self) -> np.ndarray:
        """(3,) the whole robot's linear momentum, kg.m/s (total mass times the CoM velocity)."""
        mj.mj_subtreeVel(self.model.ptr, self.data.ptr)
        return self._bm.total_mass_kg * self.data.subtree_linvel[self._bm.foot_body_id].copy()

    def body_touches_floor(self) -> bool:
        """Whether a geom above the ankle touches the floor (the ``body_floor`` sensor)."""
        return bool(self.data.sensordata[self._body_floor_sensor] > 0)

    def contact_count(self) -> int:
        """Number of sole-floor contacts (0 for the pinned foot, which is part of the world)."""
        return int(self.data.sensordata[self._foot_sensor])

    # --- ground reaction --------------------------------------------------------------------------------------------
    def ground_force(self) -> np.ndarray:
        """(3,) force of the floor on the foot, N, world frame.

        Contact foot: the ``foot_floor`` contact sensor. Pinned foot: the force a floor would have to apply to hold
        the (welded) foot still, from the force the leg transmits through the ankle (``cfrc_int``) and the foot's
        weight; at rest upright it is the robot's weight.
        """
        if self._pitch_adr is not None:
            s = self._foot_sensor
            return self.data.sensordata[s + 1 : s + 4].copy()
        return self._pinned_ground()[0]

    def normal_force(self) -> float:
        """Vertical ground force on the foot, N."""
        return float(self.ground_force()[2])

    def center_of_pressure(self) -> np.ndarray:
        """(3,) world position of the centre of pressure on the floor; the point under the ankle when unloaded.

        Contact foot: ``mjbalance.contact.readouts.floor_contacts`` (the sole-floor contacts weighted by normal
        force). Pinned foot: the point on the floor where the ground force of ``ground_force`` would have no pitch
        moment (where the CoP of a flat foot would be).
        """
        if self._pitch_adr is not None:
            floor = floor_contacts(self.model.ptr, self.data.ptr)
            if floor.n_contacts > 0:
                return floor.cop_world_m
            under = self.ankle_position()
            under[2] = self._floor_z
            return under
        return self._pinned_ground()[1]

    def cop_offset(self) -> float:
        """How far the centre of pressure lies ahead (+x) of the ankle, m."""
        return float(self.center_of_pressure()[0] - self.ankle_position()[0])

    def _pinned_ground(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground force and CoP that would hold the pinned foot still (its Newton-Euler balance)."""
        m, d = self.model.ptr, self.data.ptr
        mj.mj_rnePostConstraint(m, d)
        leg = self._bm.upper_body_id
        foot = self._bm.foot_body_id
        c = d.subtree_com[m.body_rootid[leg]]  # com-based spatial forces are expressed at this point
        torque_c, force = d.cfrc_int[leg, :3], d.cfrc_int[leg, 3:]  # what the foot applies to the leg
        weight = m.body_mass[foot] * m.opt.gravity
        ground = force - weight  # the foot is still: ground - force + weight = 0
        p = self.ankle_position()
        p[2] = self._floor_z
        # moments on the foot about p: from the leg -(torque_c + (c - p) x force), its weight, and the ground force
        # at the CoP p + (dx, 0, 0), whose pitch (y) moment is -dx * ground_z; they sum to zero.
        moment = -(torque_c + np.cross(c - p, force)) + np.cross(d.xipos[foot] - p, weight)
        dx = moment[1] / ground[2] if ground[2] > 0 else 0.0
        return ground, p + np.array([dx, 0.0, 0.0])

    # --- pushes and failures ----------------------------------------------------------------------------------------
    def push_point_world(self, location: str) -> np.ndarray:
        """(3,) world position of a push location now."""
        body, point = self._point(location)
        return self.data.xpos[body] + self.data.xmat[body].reshape(3, 3) @ point

    def _point(self, location: str) -> tuple[int, np.ndarray]:
        if location not in self._points:
            self._points[location] = self._bm.push_point(location)
        return self._points[location]

    def apply_push(self, force_n: float, location: str) -> None:
        """Put a horizontal force at a point into ``xfrc_applied`` (all other bodies' entries cleared).

        ``xfrc_applied`` acts at the body's CoM, so the moment (p - xipos) x F moves the force to its point
        (``horizontal_push_wrench``). It persists over the following physics steps.
        """
        xfrc = self.data.xfrc_applied
        xfrc[:] = 0.0
        if force_n == 0.0:
            return
        body, _ = self._point(location)
        xfrc[body] = horizontal_push_wrench(force_n, self.push_point_world(location), self.data.xipos[body])

    def failure(self) -> str | None:
        """Why the robot has fallen (``mjbalance.core.sim.failure_reasons``, with the warnings since the last reset),
        or None while it stands."""
        pitch = None if self._pitch_adr is None else np.array([self.foot_pitch()])
        (reason,) = failure_reasons(
            self._bm,
            self.joint_angles()[None],
            self.joint_velocities()[None],
            np.array([self.body_touches_floor()]),
            pitch,
            np.asarray(self.data.warning.number)[None],
        )
        return reason or None


def step_cost(error: np.ndarray, tau: np.ndarray) -> float:
    """The paper's one-step cost T (|x - x_ref|^2 + 0.02 |tau|^2) (eq. 3/6/9)."""
    return float(C.CONTROL_PERIOD_S * (np.sum(error**2) + C.TORQUE_COST_WEIGHT * np.sum(tau**2)))


def reward_cost_scale(bm: BalanceModel) -> float:
    """L_ref of the reward: ``REWARD_COST_SPAN`` times the one-step cost of full torque on every joint."""
    return REWARD_COST_SPAN * step_cost(np.zeros(1), bm.torque_limit_nm)


def reward_from_cost(cost: float, scale: float) -> float:
    """r = max(0, 1 - L / L_ref): affine in the paper's cost, clipped at 0."""
    return float(max(0.0, 1.0 - cost / scale))


class BalanceTask(base.Task):
    """Stand, and recover from the episode's push (see the module docstring for reward and termination)."""

    def __init__(
        self,
        pushes: PushRanges,
        observe_push: bool = False,
        initial_angle_rad: float = 0.0,
        random: int | np.random.RandomState | None = None,
    ) -> None:
        """Args:
        pushes: the push of each episode, or the ranges it is drawn from.
        observe_push: add the true push (``push_force``, ``push_height``) to the observation (oracle experiments).
        initial_angle_rad: each joint starts at an angle drawn uniformly from +-this, within the middle half of
            its range (0: upright).
        random: seed or RandomState for every draw (pushes and initial angles).
        """
        if not (math.isfinite(initial_angle_rad) and initial_angle_rad >= 0):
            raise MjBalanceError(f"initial_angle_rad must be >= 0, got {initial_angle_rad!r}")
        self._ranges = pushes
        self._observe_push = bool(observe_push)
        self._initial_angle = float(initial_angle_rad)
        self._push: PushLike | None = None
        self._step = 0
        self._last_cost = 0.0
        self._last_tau: np.ndarray | None = None
        self.fail_reason: str | None = None
        super().__init__(random=random)

    @property
    def push_ranges(self) -> PushRanges:
        return self._ranges

    @property
    def push(self) -> PushLike | None:
        """This episode's push (drawn at reset), None for ``stand``."""
        return self._push

    @property
    def step_index(self) -> int:
        """Number of control steps taken in this episode."""
        return self._step

    @property
    def last_cost(self) -> float:
        """The paper's cost of the last step (the reward's source)."""
        return self._last_cost

    def initialize_episode(self, physics: Physics) -> None:
        physics.reset_to_stand()
        if self._initial_angle > 0:
            # within +-initial_angle_rad and the middle half of each joint's range (the knee may bend only 0.01 rad
            # backward: a start at its limit would fail at once)
            rng = physics.balance_model.joint_range_rad
            low = np.maximum(-self._initial_angle, rng[:, 0] / 2)
            high = np.minimum(self._initial_angle, rng[:, 1] / 2)
            physics.set_joint_state(self.random.uniform(low, high))
        self._push = self._ranges.draw(self.random)
        self._step = 0
        self._last_cost = 0.0
        self.fail_reason = None
        physics.data.xfrc_applied[:] = 0.0
        super().initialize_episode(physics)

    def _push_now(self) -> tuple[float, str | None]:
        """Mean force over the coming control period and where it acts."""
        if self._push is None:
            return 0.0, None
        t0 = self._step * CONTROL_TIMESTEP_S
        return self._push.mean_force_n(t0, t0 + CONTROL_TIMESTEP_S), self._push.location_at(t0)

    def before_step(self, action: Any, physics: Physics) -> None:
        action = getattr(action, "continuous_actions", action)
        limit = physics.balance_model.torque_limit_nm
        tau = np.clip(np.nan_to_num(np.asarray(action, dtype=float)), -limit, limit)
        error = np.concatenate([physics.joint_angles(), physics.joint_velocities()])
        self._last_cost = step_cost(error, tau)
        physics.set_control(tau)
        force, location = self._push_now()
        if location is None:
            physics.data.xfrc_applied[:] = 0.0
        else:
            physics.apply_push(force, location)
        self._step += 1

    def after_step(self, physics: Physics) -> None:
        # refresh the acceleration-stage read-outs (contact sensor, CoP) for the state just reached
        physics.forward()

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        obs = collections.OrderedDict()
        obs["joint_angles"] = physics.joint_angles()
        obs["joint_velocities"] = physics.joint_velocities()
        obs["foot_pitch"] = np.array([physics.foot_pitch()])
        obs["cop"] = np.array([physics.cop_offset()])
        obs["ground_force"] = np.array([physics.normal_force()])
        if self._observe_push:
            force, location = self._push_now()
            height = 0.0
            if location is not None:
                height = float(physics.push_point_world(location)[2] - physics.ankle_position()[2])
            obs["push_force"] = np.array([force])
            obs["push_height"] = np.array([height])
        return obs

    def get_reward(self, physics: Physics) -> float:
        return reward_from_cost(self._last_cost, reward_cost_scale(physics.balance_model))

    def get_termination(self, physics: Physics) -> float | None:
        reason = physics.failure()
        if reason is None:
            return None
        self.fail_reason = reason
        return 0.0


class BalanceEnvironment(control.Environment):
    """A ``control.Environment`` whose step at the time limit is judged by the failure rules like any other.

    dm_control ends an episode at its time limit with discount 1 without asking the task, so a fall on that step (a
    divergence, a joint past its range) would pass as standing; here it ends with discount 0 and the task's
    ``fail_reason``, as on every other step.
    """

    def step(self, action: Any) -> dm_env.TimeStep:
        timestep = super().step(action)
        if timestep.last() and getattr(self.task, "fail_reason", None) is None:
            discount = self.task.get_termination(self.physics)
            if discount is not None:
                timestep = timestep._replace(discount=discount)
        return timestep


def make_environment(
    model: str,
    foot: str,
    pushes: PushRanges,
    time_limit: float = DEFAULT_TIME_LIMIT_S,
    random: int | np.random.RandomState | None = None,
    environment_kwargs: dict[str, Any] | None = None,
    observe_push: bool = False,
    initial_angle_rad: float = 0.0,
) -> control.Environment:
    """A ``control.Environment`` for one model, foot variant and push distribution."""
    if not (math.isfinite(time_limit) and time_limit > 0):
        raise MjBalanceError(f"time_limit must be a finite number of seconds > 0, got {time_limit!r}")
    bm = load_model(model, foot=foot)
    pushes.validate(bm)
    physics = Physics.from_balance_model(bm)
    task = BalanceTask(pushes, observe_push=observe_push, initial_angle_rad=initial_angle_rad, random=random)
    kwargs = dict(environment_kwargs or {})
    kwargs.setdefault("control_timestep", CONTROL_TIMESTEP_S)
    return BalanceEnvironment(physics, task, time_limit=time_limit, **kwargs)
