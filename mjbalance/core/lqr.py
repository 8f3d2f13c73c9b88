"""LQR gains for upright standing: the paper's initial values and its baseline controller.

The pinned model is linearized by MuJoCo itself (``mjd_transitionFD`` at the stand keyframe, zero torque, which is
an equilibrium since every link is vertical). One physics substep's (A, B) is composed over the substeps of a
control period with the torque held (zero-order hold), giving the exact discrete-time linearization at T = 0.01 s.
The weights are the paper's per-step cost (eq. 3/6/9): Q = T I, R = 0.02 T I, so the DARE solution P is the cost-to-go
of the paper's summed cost: J(x0) = x0' P x0.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np
import scipy.linalg

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel, add_push_actuator, build_spec, load_model
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError


@dataclass(frozen=True)
class LqrSolution:
    """Discrete-time LQR for one model.

    Attributes:
        gains: K, (n, 2n): tau = -K x.
        cost_to_go: P, (2n, 2n): the summed cost from x0 is x0' P x0.
        a, b: the control-period linearization x+ = A x + B tau (joint coordinates, state (q, qdot)).
        closed_loop_radius: spectral radius of A - B K (< 1 when stable).
    """

    gains: np.ndarray
    cost_to_go: np.ndarray
    a: np.ndarray
    b: np.ndarray
    closed_loop_radius: float


def linearize(bm: BalanceModel, eps: float = 1e-6, state: np.ndarray | None = None,
              push: Push | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(A, B) of one control period on the pinned model, about the stand pose with zero torque, or about ``state``
    (q, qdot) under a constant ``push``, the joints holding their static torques there (``equilibrium.static_torques``,
    so that at rest the state is an equilibrium; ``closed_loop_equilibrium`` finds the one a gain set settles at)."""
    if bm.foot_variant != "pinned":
        bm = load_model(bm.name, foot="pinned")
    force = 0.0 if push is None or push.kind != "constant" else float(push.force_n)
    if force != 0.0 and state is None:
        raise MjBalanceError("linearize under a constant push needs the state to linearize about")
    location = push.location if push is not None else ""
    m = bm.model if force == 0.0 else _push_model(bm.name, location)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(C.STAND_KEY).id)
    n = bm.n_joints
    if state is not None:
        x = np.asarray(state, float)
        d.qpos[bm.qpos_adr], d.qvel[bm.dof_adr] = x[:n], x[n:]
        if force != 0.0:
            from mjbalance.core.equilibrium import static_torques

            d.ctrl[bm.actuator_ids] = static_torques(bm, x[:n], force, location)
            d.ctrl[m.actuator(_PUSH_ACTUATOR).id] = force
    mujoco.mj_forward(m, d)
    nv, nu = m.nv, m.nu
    a1 = np.zeros((2 * nv, 2 * nv))
    b1 = np.zeros((2 * nv, nu))
    mujoco.mjd_transitionFD(m, d, eps, True, a1, b1, None, None)
    substeps = round(C.CONTROL_PERIOD_S / m.opt.timestep)
    a, b = np.eye(2 * nv), np.zeros((2 * nv, nu))
    for _ in range(substeps):  # x_{i+1} = A1 x_i + B1 u, u held
        a, b = a1 @ a, a1 @ b + b1
    # reorder actuators and dofs to the model's joint order (they already are; kept explicit)
    dofs = np.concatenate([bm.dof_adr, nv + bm.dof_adr])
    return a[np.ix_(dofs, dofs)], b[np.ix_(dofs, bm.actuator_ids)]


_PUSH_ACTUATOR = "lqr_push"


@functools.lru_cache(maxsize=16)
def _push_model(name: str, location: str) -> mujoco.MjModel:
    """The pinned model with a constant push at ``location`` as a world-x force actuator (``add_push_actuator``)."""
    spec = build_spec(name, "pinned")
    add_push_actuator(spec, load_model(name, foot="pinned"), location, _PUSH_ACTUATOR, _PUSH_ACTUATOR + "_ref")
    return spec.compile()


def closed_loop_radius(a: np.ndarray, b: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """Spectral radius of A - B K for each gain set (..., n, 2n): below 1 the feedback is locally stable at the
    control period; above 1 the state grows near the linearization point (the optimized gains of this kind swing at
    half the control rate, an eigenvalue below -1, held to a limit cycle by the torque limits)."""
    k = np.asarray(gains, float)
    return np.abs(np.linalg.eigvals(a - b @ k)).max(axis=-1)


def closed_loop_equilibrium(bm: BalanceModel, gains: np.ndarray, desired_state: np.ndarray, push: Push) -> np.ndarray:
    """The posture q* (n,) where tau = -K (x - x_d) holds the robot at rest under a constant ``push``:
    -K_q (q* - q_d) = the static torques at q* (``equilibrium.static_torques``). At x_d itself the feedback gives
    zero torque, so with more than one joint the closed loop settles a little off x_d (measured: 0.01-0.02 rad).
    Solved by ``scipy.optimize.root`` from q_d; raises ``MjBalanceError`` when it does not converge."""
    from mjbalance.core.equilibrium import static_torques

    n = bm.n_joints
    k = np.asarray(gains, float)[:, :n]
    qd = np.asarray(desired_state, float)[:n]
    sol = scipy.optimize.root(lambda q: static_torques(bm, q, push.force_n, push.location) + k @ (q - qd), qd)
    if not sol.success:
        raise MjBalanceError(f"no closed-loop equilibrium found for {bm.name} under {push}: {sol.message}")
    return sol.x


def radius_function(bm: BalanceModel, push: Push, desired_state: np.ndarray):
    """gains (m, n, 2n) -> closed-loop spectral radius (m,) where each gain set holds the robot at rest: upright for
    an impulse (one linearization), the set's own ``closed_loop_equilibrium`` under a constant push (NaN where
    none is found, which counts as unstable)."""
    n = bm.n_joints
    if push.kind != "constant" or push.size == 0:
        a, b = linearize(bm)
        return lambda gains: closed_loop_radius(a, b, gains)

    def f(gains: np.ndarray) -> np.ndarray:
        out = np.full(len(gains), np.nan)
        for i, k in enumerate(np.asarray(gains, float)):
            try:
                q = closed_loop_equilibrium(bm, k, desired_state, push)
            except MjBalanceError:
                continue
            a, b = linearize(bm, state=np.concatenate([q, np.zeros(n)]), push=push)
            out[i] = closed_loop_radius(a, b, k)
        return out

    return f


def solve_lqr(bm: BalanceModel, torque_weight: float = C.TORQUE_COST_WEIGHT) -> LqrSolution:
    """The paper's LQR for standing upright; raises if the closed loop is unstable.

    The gains depend only on the pinned body (the foot is not in the linearization), so they are cached per model.
    """
    return _solve_lqr(bm.name, float(torque_weight))


@functools.cache
def _solve_lqr(name: str, torque_weight: float) -> LqrSolution:
    bm = load_model(name, foot="pinned")
    a, b = linearize(bm)
    n = b.shape[1]
    period = C.CONTROL_PERIOD_S
    q = period * np.eye(2 * n)
    r = torque_weight * period * np.eye(n)
    k, p, radius = dlqr(a, b, q, r)
    if not radius < 1.0:
        raise MjBalanceError(f"LQR closed loop of {bm.name} is unstable (spectral radius {radius:.4f})")
    return LqrSolution(gains=k, cost_to_go=p, a=a, b=b, closed_loop_radius=radius)


def dlqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Discrete LQR of x+ = A x + B u with stage cost x'Qx + u'Ru: gains K (u = -K x), cost-to-go P (DARE) and the
    closed loop's spectral radius."""
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    return k, p, float(np.max(np.abs(np.linalg.eigvals(a - b @ k))))


def weighted_lqr_gains(bm: BalanceModel, state_weights: np.ndarray, torque_weights: np.ndarray) -> np.ndarray:
    """LQR gains (n, 2n) of the upright pinned model with diagonal weights Q = T diag(state_weights) and
    R = T diag(torque_weights) (the paper's are ones and 0.02); raises if the closed loop is not stable."""
    sol = solve_lqr(bm)
    a, b = sol.a, sol.b
    n = b.shape[1]
    qw, rw = np.asarray(state_weights, float), np.asarray(torque_weights, float)
    if qw.shape != (2 * n,) or rw.shape != (n,) or not (np.all(qw > 0) and np.all(rw > 0)):
        raise MjBalanceError(f"LQR weights must be {2 * n} state and {n} torque weights > 0")
    period = C.CONTROL_PERIOD_S
    q, r = period * np.diag(qw), period * np.diag(rw)
    try:
        k, _, radius = dlqr(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise MjBalanceError(f"LQR with these weights has no solution for {bm.name}: {e}") from None
    if not radius < 1.0:
        raise MjBalanceError(f"LQR with these weights does not stabilize {bm.name}")
    return k
