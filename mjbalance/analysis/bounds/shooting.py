"""Multi-link bounds by direct single shooting (SLSQP, finite differences) from the best verified controller.

``trajopt`` (two_link to four_link, and one_link as its check): direct shooting over piecewise-constant joint
torques (knots every ``knot_s``) within the torque limits, simulated with ``mujoco.batch`` on the pinned model like
``mjbalance.sim`` (0.01 s control periods, 2 ms physics steps; the push is a horizontal world-x force at the moving
push point, a site actuator with a world reference site). The torque over each knot is u_ff - K x(t_knot) (K: the
LQR gain of the knot-sampled system), which spans every piecewise-constant torque history but keeps single shooting
through the unstable robot well conditioned; |torque| <= tau_max is a constraint per knot. SLSQP (finite-difference
gradients, one batch per gradient) first finds a feasible trajectory for a start push, then maximizes the push in
rounds, each allowed to raise it by at most ``_TRUST`` over the last feasible one. Constraints: (i) every joint inside
its range at every control period, (ii) at the horizon nearly at rest (|qdot| <= ``rest_speed_rad_s``) in a posture
whose static holding torques (with the push, for a constant one) are within ``1 - torque_margin`` of the limits,
(iii) with a foot, the CoP of the ground wrench (a force/torque sensor on the welded foot, at the floor under the
ankle) on the sole and the wrench in the friction cone at every control period and in the final static posture.
Several starts (the LQR alone under two push sizes, then perturbed feed-forward); the bound is the largest push over
all starts whose constraints hold within ``feasibility_tol``, replayed in ``mjbalance.sim`` as a check. A found
trajectory is a certificate that the push can be recovered (by a controller that knows the push), so this bound is
exact from below only if the optimizer found the global optimum: a controller that beats it reveals a better
trajectory the optimizer missed, not a violation of physics. Convergence check: on one_link it recovers the exact
bound within 1% (tests).

Starts. The knot-LQR starts above (``TrajoptConfig()``, 2 s) made the shipped two_link bounds; on three_link and
four_link they ended below what the LQR and the push table already recover (the knee sits 0.01 rad from its range
at upright, and a 0.1 s knot-sampled LQR does not hold it there). So every multi-link bound now also starts from the
**best verified controller** (``controller_start``: the larger of the LQR's and the push table's simulated max push,
with that controller's gains and desired state): the torque is then clip(u_ff(knot) - K (x(t) - x_d)) every control
period, exactly the simulator's controller when u_ff = 0, so the start is feasible up to the constraints' margins
and the push only grows from there (``CONTROLLER_CONFIG``, 3 s, constraint (ii) asking for rest at its end; the
max push itself now runs 6 s with a rest window, see ``maxpush``). Clipping zeroes the gradient
of a saturated torque, so this start climbs less far than an unclipped one could; the knot-LQR family keeps its
place as a certificate where it was computed. The default bound (``viability_bound`` without a config) is the
largest push any cached certificate recovers (``details["certificates"]``). The controller start on one_link climbs
from the table's 13.13 N.s to the exact 13.58 N.s (tests).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

import mujoco
import mujoco.batch
import numpy as np
import scipy.integrate
import scipy.optimize

from mjbalance import constants as C
from mjbalance.analysis.bounds.exact import KINDS, UNITS, Bound
from mjbalance.core.models import BalanceModel, add_push_actuator, build_spec
from mjbalance.errors import MjBalanceError

TRAJOPT_VERSION = 3
"""Bump when the trajectory optimization changes, so that cached bounds are recomputed."""


@dataclass(frozen=True)
class TrajoptConfig:
    """Direct shooting over piecewise-constant torques, solved by SLSQP.

    Attributes:
        horizon_s: time the robot has to come to rest.
        knot_s: torque knot spacing (a multiple of the 0.01 s control period, so the simulator can replay it).
        rest_speed_rad_s: largest joint speed at the horizon that counts as at rest.
        joint_margin_rad: joints stay this far inside their ranges (the simulator's replay, whose push is applied a
            little differently, then does not touch a limit the optimum rides on).
        torque_margin: the final posture must be held with at most (1 - margin) of each torque limit, so that a
            feedback controller has room to stabilize it.
        n_starts: knot-LQR starts (the LQR's responses to two pushes, then perturbed ones); 0 for none.
        maxiter: SLSQP iterations per feasibility search.
        fd_step: forward-difference step in the scaled variables (torque / limit, push / scale).
        feasibility_tol: largest constraint violation (scaled) of an accepted trajectory.
        bisect_rel_tol: the push bisection stops when (infeasible - feasible) / feasible is below this.
        seed: random perturbation of the later starts.
        controller_start: also start from the best verified controller (``controller_start``): its feedback acts
            every control period, its torques clipped like the simulator's, with the feed-forward added.
        max_rounds: most maximization rounds per start.
        replay_accept: a push counts only if its trajectory, replayed in ``mjbalance.core.sim`` on the model's own foot,
            keeps balance: the candidates are each round's optimum and the start, largest first.
    """

    horizon_s: float = 2.0
    knot_s: float = 0.1
    rest_speed_rad_s: float = 0.05
    joint_margin_rad: float = 0.005
    torque_margin: float = 0.05
    n_starts: int = 2
    maxiter: int = 60
    fd_step: float = 1e-5
    feasibility_tol: float = 1e-4
    bisect_rel_tol: float = 0.005
    seed: int = 0
    controller_start: bool = False
    max_rounds: int = 14
    replay_accept: bool = False

    def key(self) -> str:
        """A short hash of the settings and the method's version (a cache entry of another method is not reused).
        Settings added after version 3 enter the hash only when they differ from their default, so the bounds
        cached before them keep their keys."""
        doc = {**dataclasses.asdict(self), "method_version": TRAJOPT_VERSION}
        for name, default in _LATER_SETTINGS.items():
            if doc[name] == default:
                doc.pop(name)
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]


_LATER_SETTINGS = {"controller_start": False, "max_rounds": 14, "replay_accept": False}
"""Settings added after the bounds in the shipped cache were computed, with the value those bounds used."""

OTHER_CERTIFICATES: tuple[TrajoptConfig, ...] = (TrajoptConfig(),)
"""Other trajectory optimizations whose cached results also certify a push (the knot-LQR starts over 2 s, which
made the two_link bounds first); they are read from the cache, never computed by default."""

CONTROLLER_CONFIG = TrajoptConfig(horizon_s=3.0, n_starts=0, maxiter=30, controller_start=True, replay_accept=True)
"""The default for every multi-link bound: the controller start only (over 3 s, at rest at the end), at most 14
maximization rounds of 30 SLSQP iterations (minutes per bound on one core)."""


_PUSH_SCALE = {"impulse": 10.0, "constant": 40.0}
"""Push sizes are optimized as multiples of these (N.s, N), the order of the paper's Table 1, for scaling."""
_PUSH_MAX = {"impulse": 60.0, "constant": 400.0}
"""Upper bounds of the optimized push (N.s, N): far above what a 50 kg robot recovers, below where the open-loop
rollouts blow up numerically."""
_START_FRACTIONS = (0.3, 0.6)
"""Starts: the LQR alone (no feed-forward) under pushes of these fractions of the scale; further starts add Gaussian
feed-forward noise (0.2 of the limit) to the last one."""
_GROW = 1.25
"""Factor by which the push grows from a feasible one until a feasibility search fails."""
_U_FF_MAX = 3.0
"""Bound of the feed-forward torque in units of the limit (the applied torque is constrained to the limit)."""
_TRUST = 1.3
"""Each maximization round may raise the push by at most this factor over the last feasible one (beyond the frontier
the robot falls, where gradients say nothing)."""
_ROUNDS = 14
"""Most maximization rounds per start (each ends when SLSQP stops; the next starts from its best feasible point)."""
_TRUST_MIN = 0.01
"""The search ends when a round may raise the push by less than this fraction (after failed rounds divide the
region's growth by 3: 30%, 10%, 3.3%, 1.1%)."""


def knot_lqr_gains(bm: BalanceModel, per_knot: int) -> np.ndarray:
    """LQR gain of the pinned model sampled once per knot (``per_knot`` control periods, torque held), with the
    paper's weights per unit time; it stabilizes the upright robot at the knot rate."""
    from mjbalance.core.lqr import dlqr, linearize

    a, b = linearize(bm)
    ak, bk = np.eye(len(a)), np.zeros_like(b)
    for _ in range(per_knot):
        ak, bk = a @ ak, a @ bk + b
    dt = per_knot * C.CONTROL_PERIOD_S
    q, r = dt * np.eye(len(a)), C.TORQUE_COST_WEIGHT * dt * np.eye(b.shape[1])
    return dlqr(ak, bk, q, r)[0]


@dataclass
class _Problem:
    """The shooting problem: z = (push / scale, feed-forward torques / limit at each knot and joint).

    The torque over knot k is u_ff[k] - K x(t_k), held for the knot, with K the LQR gain of the knot-sampled system,
    and |torque| <= tau_max is a constraint per knot: any piecewise-constant torque history within the limits can be
    written this way (u_ff = tau + K x), but single shooting through the unstable open loop is ill-conditioned (a
    two-link mode grows about e^12-fold in 2 s), and the feedback keeps the sensitivities tame. Clipping instead of
    constraining would zero the gradient of every saturated torque, which is where the optimum lies.
    The loop runs like ``mjbalance.core.sim``: 0.01 s control periods, 2 ms physics steps.
    """

    bm: BalanceModel
    model: mujoco.MjModel
    kind: str
    direction: int
    contact: bool
    cfg: TrajoptConfig
    toe_m: float
    heel_m: float
    friction: float
    weight_n: float
    feedback: np.ndarray | None = None
    target: np.ndarray | None = None

    def __post_init__(self) -> None:
        m = self.model
        self.n = self.bm.n_joints
        self.substeps = round(C.CONTROL_PERIOD_S / m.opt.timestep)
        self.nctrl = round(self.cfg.horizon_s / C.CONTROL_PERIOD_S)
        self.per_knot = round(self.cfg.knot_s / C.CONTROL_PERIOD_S)
        self.nknot = math.ceil(self.nctrl / self.per_knot)
        self.nz = 1 + self.nknot * self.n
        self.push_ctrl = round(C.IMPULSE_DURATION_S / C.CONTROL_PERIOD_S) if self.kind == "impulse" else self.nctrl
        self.work = mujoco.MjData(m)
        self.lo, self.hi = self.bm.joint_range_rad[:, 0], self.bm.joint_range_rad[:, 1]
        self.tau_max = self.bm.torque_limit_nm
        # knot-LQR feedback sampled at the knots (torque limits as constraints), or a controller's own feedback
        # every control period with its torques clipped like the simulator's (``controller_start``)
        self.every_period = self.feedback is not None
        self.gains = knot_lqr_gains(self.bm, self.per_knot) if self.feedback is None else np.asarray(self.feedback)
        self.target_x = np.zeros(2 * self.n) if self.target is None else np.asarray(self.target, float)
        self.sens = m.sensor("limits_grf").adr[0]
        self.qadr = np.array([m.joint(j).qposadr[0] for j in self.bm.joint_names])
        self.dadr = np.array([m.joint(j).dofadr[0] for j in self.bm.joint_names])
        self.act = np.array([m.actuator(j).id for j in self.bm.joint_names])
        self.push_act = m.actuator("limits_push").id
        self.push_site, self.floor_site = m.site("limits_push").id, m.site("limits_floor").id
        self.batches: dict[int, mujoco.batch.Batch] = {}
        self.cache: dict[bytes, np.ndarray] = {}
        self.best: tuple[float, np.ndarray | None] = (-math.inf, None)
        self.stop_when_feasible = False

    def push_n(self, z: np.ndarray) -> float:
        """The push size (N.s or N) of z."""
        return float(z[0]) * _PUSH_SCALE[self.kind]

    def feedforward(self, zs: np.ndarray) -> np.ndarray:
        """(b, nctrl, n) feed-forward torques per control period."""
        u = zs[:, 1:].reshape(zs.shape[0], self.nknot, self.n) * self.tau_max
        return np.repeat(u, self.per_knot, axis=1)[:, : self.nctrl]

    def run(self, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closed loop of every z: q, qd (b, nctrl + 1, n), torque (b, nctrl, n), ground wrench (b, nctrl, 6),
        alive (b,). The torque is not clipped here: the limits are constraints, so their gradients stay informative."""
        m = self.model
        b = zs.shape[0]
        batch = self.batches.get(b)
        if batch is None:
            batch = self.batches[b] = mujoco.batch.Batch(m, b, 1, persistent=True)
        batch.reset(keyframe=m.key(C.STAND_KEY).id, stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos, qvel, ctrl, sd = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl"), batch.bind("sensordata")
        site_xpos = batch.bind("site_xpos")
        batch.forward()
        uff = self.feedforward(zs)
        size = zs[:, 0] * _PUSH_SCALE[self.kind]
        force = self.direction * (size / C.IMPULSE_DURATION_S if self.kind == "impulse" else size)
        q = np.zeros((b, self.nctrl + 1, self.n))
        qd = np.zeros((b, self.nctrl + 1, self.n))
        wrench = np.zeros((b, self.nctrl, 6))
        tau = np.zeros((b, self.nctrl, self.n))
        alive = np.ones(b, dtype=bool)
        for k in range(self.nctrl + 1):
            q[:, k], qd[:, k] = qpos[:, self.qadr], qvel[:, self.dadr]
            if k == self.nctrl:
                break
            if self.every_period or k % self.per_knot == 0:  # knot LQR: sampled at the knots, held over the knot
                x = np.concatenate([q[:, k], qd[:, k]], axis=1) - self.target_x
                held = np.nan_to_num(uff[:, k] - x @ self.gains.T)
                if self.every_period:
                    held = np.clip(held, -self.tau_max, self.tau_max)
            tau[:, k] = held
            ctrl[:, self.act] = held
            ctrl[:, self.push_act] = force if k < self.push_ctrl else 0.0
            ids = np.nonzero(alive)[0]
            try:
                if len(ids) == b:
                    batch.step(nstep=self.substeps)
                else:
                    batch.step(ids=ids, nstep=self.substeps)
            except mujoco.batch.SimulationError as e:
                alive[np.asarray(e.ids, dtype=int)] = False
            f = force if k < self.push_ctrl else np.zeros(b)
            wrench[:, k] = self.ground_wrench(sd[:, self.sens : self.sens + 6], site_xpos, f)
        return q, qd, tau, wrench, alive

    def ground_wrench(self, sensed: np.ndarray, site_xpos: np.ndarray, force: np.ndarray) -> np.ndarray:
        """The ground's wrench on the foot from the foot's force/torque sensor, less the push.

        The push is an actuator force (a generalized force), which MuJoCo's body interaction forces do not see as an
        external force, so the sensor reads the push as if the ground carried it: x-force F and moment z_p F about
        the floor point (z_p: push point height above the floor). Checked against ``xfrc_applied`` in the tests.
        """
        out = np.array(sensed, dtype=float, copy=True)
        height = site_xpos[..., self.push_site, 2] - site_xpos[..., self.floor_site, 2]
        out[..., 0] -= force
        out[..., 4] -= height * force
        return out

    def constraints(self, zs: np.ndarray) -> np.ndarray:
        """Scaled constraint values (>= 0 when met) of each z in the batch."""
        q, qd, tau, wrench, alive = self.run(zs)
        b = zs.shape[0]
        pad = self.nknot * self.per_knot - self.nctrl

        def windows(a: np.ndarray, reduce) -> np.ndarray:  # per-knot extremes over the samples after t = 0
            a = a[:, 1:] if a.shape[1] == self.nctrl + 1 else a
            a = np.concatenate([a, np.repeat(a[:, -1:], pad, axis=1)], axis=1)
            return reduce(a.reshape(b, self.nknot, self.per_knot, -1), axis=2).reshape(b, -1)

        out = [
            windows(q, np.min) - np.tile(self.lo + self.cfg.joint_margin_rad, self.nknot),
            np.tile(self.hi - self.cfg.joint_margin_rad, self.nknot) - windows(q, np.max),
            1.0 - windows(tau / self.tau_max, np.max),
            1.0 + windows(tau / self.tau_max, np.min),
            self.cfg.rest_speed_rad_s - qd[:, -1],
            self.cfg.rest_speed_rad_s + qd[:, -1],
        ]
        static = np.zeros((b, 2 * self.n))
        static_foot = np.zeros((b, 3))
        for i in range(b):
            final_force = self.direction * zs[i, 0] * _PUSH_SCALE[self.kind] if self.kind == "constant" else 0.0
            tau, w = self.static_hold(q[i, -1], final_force)
            ratio = tau / self.tau_max
            static[i] = np.concatenate([1 - self.cfg.torque_margin - ratio, 1 - self.cfg.torque_margin + ratio])
            if self.contact:
                static_foot[i] = self.foot_rows(w[None])[0]
        out.append(static)
        if self.contact:
            rows = self.foot_rows(wrench.reshape(-1, 6)).reshape(b, self.nctrl, 3)
            out.append(windows(rows, np.min))
            out.append(static_foot)
        c = np.concatenate(out, axis=1)
        c[~alive] = -1e3
        return np.nan_to_num(c, nan=-1e3, posinf=-1e3, neginf=-1e3)

    def foot_rows(self, w: np.ndarray) -> np.ndarray:
        """(toe Fz + My, heel Fz - My, mu Fz - |Fx|) / weight: CoP on the sole and friction (world wrench on foot).

        The sensor site lies on the floor under the ankle, so the CoP is x_p = -My / Fz (push frame: times the
        direction).
        """
        fx, fz, my = w[:, 0] * self.direction, w[:, 2], w[:, 4] * self.direction
        rows = [self.toe_m * fz + my, self.heel_m * fz - my, self.friction * fz - np.abs(fx)]
        return np.stack(rows, 1) / self.weight_n

    def static_hold(self, q: np.ndarray, force: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint torques that hold posture q at rest under the push force, and the ground wrench then."""
        m, d = self.model, self.work
        d.qpos[:] = 0.0
        d.qpos[self.qadr] = q
        d.qvel[:] = 0.0
        d.ctrl[:] = 0.0
        d.ctrl[self.push_act] = force
        mujoco.mj_forward(m, d)
        tau = (d.qfrc_bias - d.qfrc_actuator)[self.dadr]
        d.ctrl[self.act] = tau
        mujoco.mj_forward(m, d)
        return tau, self.ground_wrench(d.sensordata[self.sens : self.sens + 6], d.site_xpos, np.asarray(force))

    def evaluate(self, z: np.ndarray) -> np.ndarray:
        """Constraint values and their forward-difference Jacobian, one batched closed loop (cached by z)."""
        key = z.tobytes()
        if key not in self.cache:
            if len(self.cache) > 8:
                self.cache.clear()
            h = self.cfg.fd_step
            step = np.full(self.nz, h)
            step[1:][z[1:] + h > _U_FF_MAX] = -h  # step back from the upper bound
            zs = np.tile(z, (self.nz + 1, 1))
            zs[1:] += np.diag(step)
            c = self.constraints(zs)
            jac = (c[1:] - c[0]) / step[:, None]
            self.cache[key] = np.concatenate([c[:1], jac], axis=0)
            if c[0].min() >= -self.cfg.feasibility_tol and z[0] > self.best[0]:
                self.best = (float(z[0]), z.copy())
        if self.stop_when_feasible and self.best[1] is not None:
            raise _Feasible
        return self.cache[key]


def _trajopt_model(bm: BalanceModel, location: str) -> mujoco.MjModel:
    """The pinned model with the foot of ``bm``, a ground-wrench sensor on the floor under the ankle, and the push
    as a world-x force actuator at the push point (a site transmission with a world reference site)."""
    spec = build_spec(bm.name, "pinned", bm.foot)
    foot = spec.body(C.FOOT_BODY)
    site = foot.add_site()
    site.name = "limits_floor"
    site.pos = [0.0, 0.0, -bm.foot.ankle_height_m]
    for name, kind in (("limits_grf", mujoco.mjtSensor.mjSENS_FORCE), ("limits_grm", mujoco.mjtSensor.mjSENS_TORQUE)):
        sensor = spec.add_sensor()
        sensor.name = name
        sensor.type = kind
        sensor.objtype = mujoco.mjtObj.mjOBJ_SITE
        sensor.objname = "limits_floor"
    add_push_actuator(spec, bm, location, "limits_push", "limits_ref")
    return spec.compile()


class _Feasible(Exception):
    """Raised inside SLSQP as soon as an evaluated point meets every constraint (a feasibility search)."""


def _feasible(prob: _Problem, z0: np.ndarray) -> np.ndarray | None:
    """A feasible z with the push of z0 held fixed, searched by SLSQP from z0 (closest to z0); None if none found."""
    bounds = [(z0[0], z0[0])] + [(-_U_FF_MAX, _U_FF_MAX)] * (prob.nz - 1)
    prob.best = (-math.inf, None)
    prob.stop_when_feasible = True
    try:
        scipy.optimize.minimize(
            lambda z: float(np.sum((z - z0) ** 2)),
            z0,
            jac=lambda z: 2 * (z - z0),
            bounds=bounds,
            constraints=[
                {"type": "ineq", "fun": lambda z: prob.evaluate(z)[0], "jac": lambda z: prob.evaluate(z)[1:].T}
            ],  # noqa: E501
            method="SLSQP",
            options={"maxiter": prob.cfg.maxiter, "ftol": 1e-6},
        )
    except _Feasible:
        pass
    finally:
        prob.stop_when_feasible = False
    return prob.best[1]


def trajopt_bound(
    bm: BalanceModel, kind: str, location: str, direction: int = 1, config: TrajoptConfig = TrajoptConfig()
) -> Bound:
    """An estimate of the bound by direct shooting (see the module docstring); no cache."""
    if kind not in KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(KINDS)}")
    contact = bm.foot_variant != "pinned"
    model = _trajopt_model(bm, location)
    foot = bm.foot
    toe, heel = (foot.toe_m, foot.heel_m) if direction > 0 else (foot.heel_m, foot.toe_m)
    weight = float(-model.opt.gravity[2] * model.body_subtreemass[model.body(C.FOOT_BODY).id])
    friction = float(model.geom_friction[model.geom(C.SOLE_GEOM).id][0])
    prob = _Problem(bm, model, kind, direction, contact, config, toe, heel, friction, weight)
    rng = np.random.default_rng(config.seed)
    starts = [np.concatenate([[f], np.zeros(prob.nz - 1)]) for f in _START_FRACTIONS]
    while len(starts) < config.n_starts:
        noise = np.clip(rng.normal(0.0, 0.2, prob.nz - 1), -_U_FF_MAX, _U_FF_MAX)
        starts.append(np.concatenate([[_START_FRACTIONS[-1]], noise]))
    jobs: list[tuple[str, _Problem, np.ndarray]] = [(f"knot_lqr:{i}", prob, z0) for i, z0 in
                                                     enumerate(starts[: config.n_starts])]  # fmt: skip
    controller = None
    if config.controller_start:
        controller = controller_start(bm, kind, location, direction)
        if controller is not None:
            cprob = _Problem(bm, model, kind, direction, contact, config, toe, heel, friction, weight,
                             feedback=controller["gains"], target=controller["desired_state"])  # fmt: skip
            z0 = np.concatenate([[controller["push"] / _PUSH_SCALE[kind]], np.zeros(cprob.nz - 1)])
            jobs.append((f"controller:{controller['controller']}", cprob, z0))
    runs = []
    best, best_z, best_prob, best_replay = 0.0, None, None, None
    for label, p, z0 in jobs:
        run_info, history = _maximize(p, z0, config)
        rep = None
        if config.replay_accept:
            z, rep, checked = _replay_accepted(bm, kind, location, direction, p, [z0, *history])
            run_info = {**run_info, "optimum_push": run_info["push"], "push": 0.0 if z is None else p.push_n(z),
                        "replays": checked}  # fmt: skip
        else:
            z = history[-1] if history else None
        runs.append({"start": label, **run_info})
        if z is not None and p.push_n(z) > best:
            best, best_z, best_prob, best_replay = p.push_n(z), z, p, rep
    pushes = [r["push"] for r in runs if r["push"] > 0] or [0.0]
    details: dict[str, Any] = {
        "config": dataclasses.asdict(config),
        "starts": runs,
        "spread_rel": (max(pushes) - min(pushes)) / max(pushes) if max(pushes) > 0 else math.nan,  # feasible starts
        "n_variables": prob.nz,
    }
    if controller is not None:
        details["controller"] = {k: v for k, v in controller.items() if k not in ("gains", "desired_state")}
    if best_z is not None and best_prob is not None:
        details["feedforward_nm"] = (
            (best_z[1:].reshape(best_prob.nknot, best_prob.n) * best_prob.tau_max).round(4).tolist()
        )
        details["verification"] = best_replay or replay(bm, kind, location, direction, best_z, best_prob)
    return Bound(best, UNITS[kind], "trajopt", bm.name, bm.foot_variant, kind, location, direction, "trajopt",
                 details)  # fmt: skip


def _maximize(prob: _Problem, z0: np.ndarray, config: TrajoptConfig) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Feasibility at z0's push, then the push maximized round after round within a trust region above the last
    feasible one; a round that finds nothing better shrinks the region, and the search ends when the region is below
    ``_TRUST_MIN`` or after ``config.max_rounds`` rounds. Returns (what happened, the feasible z of every round,
    increasing in push; empty if none)."""
    s_max = _PUSH_MAX[prob.kind] / _PUSH_SCALE[prob.kind]
    constraints = [{"type": "ineq", "fun": lambda z: prob.evaluate(z)[0], "jac": lambda z: prob.evaluate(z)[1:].T}]
    z_lo = _feasible(prob, z0)
    lo = float(z0[0])
    if z_lo is None:
        return {"push": 0.0, "start_push": prob.push_n(z0), "feasible_start": False}, []
    history = [z_lo]
    nit, trust, rounds, message = 0, _TRUST, 0, ""
    while rounds < config.max_rounds and trust - 1 >= _TRUST_MIN:
        rounds += 1
        prob.best = (-math.inf, None)
        res = scipy.optimize.minimize(
            lambda z: -z[0],
            z_lo,
            jac=lambda z: -np.eye(len(z))[0],
            bounds=[(lo, min(lo * trust, s_max))] + [(-_U_FF_MAX, _U_FF_MAX)] * (prob.nz - 1),
            constraints=constraints,
            method="SLSQP",
            options={"maxiter": config.maxiter, "ftol": 1e-8},
        )
        nit += int(res.nit)
        message = str(res.message)
        if prob.best[1] is None or prob.best[0] <= lo * (1 + 1e-4):
            trust = 1 + (trust - 1) / 3
            continue
        lo, z_lo = prob.best[0], prob.best[1]
        history.append(z_lo)
    info = {"push": prob.push_n(z_lo), "start_push": prob.push_n(z0), "feasible_start": True,
            "slsqp_iterations": nit, "rounds": rounds, "final_trust": trust, "last_message": message}  # fmt: skip
    return info, history


def _replay_accepted(
    bm: BalanceModel, kind: str, location: str, direction: int, prob: _Problem, candidates: list[np.ndarray]
) -> tuple[np.ndarray | None, dict[str, Any] | None, list[dict[str, Any]]]:
    """The largest-push candidate whose replay in ``mjbalance.core.sim`` on ``bm``'s own foot keeps balance (the
    optimization's model applies the push as an actuator; near a joint limit of an unstable robot that small
    difference can decide), its replay, and what each replay tried gave. The start (u_ff = 0 at the controller's
    verified max) is the simulator's own controller, so with a controller start some candidate always passes."""
    checked = []
    for z in sorted(candidates, key=lambda z: -float(z[0])):
        rep = replay(bm, kind, location, direction, z, prob)
        ok = bool(rep[bm.foot_variant]["balanced"])
        checked.append({"push": prob.push_n(z), "balanced": ok, "fail_reason": rep[bm.foot_variant]["fail_reason"]})
        if ok:
            return z, rep, checked
    return None, None, checked


def controller_start(bm: BalanceModel, kind: str, location: str, direction: int) -> dict[str, Any] | None:
    """The best verified controller for this push: the larger of the LQR's and the shipped table's max push
    (``maxpush.max_push``, simulated), with its gains and desired state there; None if neither keeps any push."""
    from mjbalance.analysis.maxpush import max_push
    from mjbalance.control.table import cached_table
    from mjbalance.core.recovery import lqr_gains_for, table_gains_for

    found = []
    for name in ("lqr", "table"):
        try:
            r = max_push(bm, kind, location, direction, controller=name)
        except MjBalanceError:  # e.g. no table entries at this site
            continue
        found.append((r.max, name))
    if not found or max(found)[0] <= 0:
        return None
    size, name = max(found)
    if name == "lqr":
        chosen = lqr_gains_for(bm, kind, location, direction)(size)
    else:
        chosen = table_gains_for(bm, cached_table(bm.name), kind, location, direction)(size)
    if chosen is None:
        return None
    gains, xd = chosen
    return {"controller": name, "push": float(size), "gains": np.asarray(gains, float),
            "desired_state": np.asarray(xd, float), "maxes": {n: float(m) for m, n in found}}  # fmt: skip


def replay(bm: BalanceModel, kind: str, location: str, direction: int, z: np.ndarray, prob: _Problem) -> dict[str, Any]:
    """Replay the optimized controller (feed-forward plus the LQR term) in ``mjbalance.core.sim``, with its own push
    (``xfrc_applied``) and failure checks, on the pinned model and (with a foot) on the contact model."""
    from mjbalance.core.pushes import Push
    from mjbalance.core.sim import SimConfig, simulate

    uff = prob.feedforward(z[None])[0]
    gains, per_knot, every, target = prob.gains, prob.per_knot, prob.every_period, prob.target_x

    class Replay:
        def reset(self, n_cases: int) -> None:
            self.held = np.zeros((n_cases, len(gains)))

        def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
            k = min(round(time_s / C.CONTROL_PERIOD_S), len(uff) - 1)
            if every or k % per_knot == 0:  # the feedback is sampled as in the optimization
                self.held = uff[k] - (np.concatenate([q, qd], axis=1) - target) @ gains.T
            return self.held  # the simulator clips

    push = Push(kind, prob.push_n(z), direction, location)
    out = {}
    variants = [("pinned", bm if bm.foot_variant == "pinned" else _pinned_twin(bm))]
    if bm.foot_variant != "pinned":
        variants.append((bm.foot_variant, bm))
    for name, model in variants:
        res = simulate(model, Replay(), [push], config=SimConfig(horizon_s=prob.cfg.horizon_s, nthread=1))
        assert res.qd is not None  # recorded
        out[name] = {**res.case_summary(0), "final_speed_rad_s": float(np.abs(res.qd[0, -1]).max())}
    return out


def _pinned_twin(bm: BalanceModel) -> BalanceModel:
    """The pinned model with the same foot geometry as ``bm``."""
    model = build_spec(bm.name, "pinned", bm.foot).compile()
    return BalanceModel(name=bm.name, foot_variant="pinned", foot=bm.foot, model=model, joint_names=bm.joint_names)


# ---------------------------------------------------------------------------------------------------------------
# the public entry point, with the cache
# ---------------------------------------------------------------------------------------------------------------
