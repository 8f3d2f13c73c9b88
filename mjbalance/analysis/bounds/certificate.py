"""A certificate for an NLP bound: the reserve trajectory replayed in MuJoCo by a tracking controller.

The bound NLP (``nlp``) is solved twice: with the full limits (``bound``) and with a reserve of torque and joint
range (``certified``). Open-loop torques drift off the unstable body, so the reserve trajectory is replayed in
``core.sim.simulate`` on the shipped model by a time-varying LQR along it (discrete LQR on the chain's own period
linearization, exact CasADi Jacobians) and then the infinite-horizon LQR at the final posture with its holding
torques. ``replayed`` is the suite's own verdict: balanced and at rest (``SimConfig.rest_window_s``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import casadi as ca
import numpy as np
import scipy.linalg

from mjbalance import constants as C
from mjbalance.analysis.bounds.chain import PlanarChain
from mjbalance.analysis.bounds.nlp import BoundNlp, BoundNlpConfig, BoundNlpResult
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError
from mjbalance.io import atomic_write_npz


@dataclass(frozen=True)
class CertificateConfig:
    """The reserve and the replay.

    Attributes:
        torque_reserve: fraction of every torque limit the certified trajectory leaves to the tracker.
        range_reserve_rad: margin inside every joint range the certified trajectory keeps (rad).
        settle_s: simulated time after the NLP's horizon, under the final LQR (s).
        rest_window_s: the replay must be at rest over this last part (``SimConfig.rest_window_s``).
        state_weight, torque_weight: the tracker's per-period LQR weights Q = T w_x I, R = T w_u I.
    """

    torque_reserve: float = 0.05
    range_reserve_rad: float = 0.02
    settle_s: float = 2.0
    rest_window_s: float = 1.0
    state_weight: float = 1.0
    torque_weight: float = C.TORQUE_COST_WEIGHT

    def __post_init__(self) -> None:
        if not (math.isfinite(self.settle_s) and self.settle_s >= self.rest_window_s > 0):
            raise MjBalanceError(
                f"settle time must be >= the rest window > 0, got {self.settle_s}, {self.rest_window_s}"
            )
        if not (self.state_weight > 0 and self.torque_weight > 0):
            raise MjBalanceError("tracker LQR weights must be > 0")


def _linearization(chain: PlanarChain, site: str) -> ca.Function:
    """(x, tau, force, q_stale) -> (A, B): the period step's Jacobians in x and tau."""
    n = chain.n
    x, tau = ca.SX.sym("x", 2 * n), ca.SX.sym("tau", n)
    f, qs = ca.SX.sym("f"), ca.SX.sym("qs", n)
    x_next = chain.period_function(site)(x, tau, f, qs)[0]
    return ca.Function("lin", [x, tau, f, qs], [ca.jacobian(x_next, x), ca.jacobian(x_next, tau)])


@dataclass
class TrackingController:
    """tau = u_k - K_k (x - x_k) along a trajectory (k = the control period), then u_hold - K_end (x - x_end).

    Implements ``core.sim.Controller``; the simulator clips the torques to the limits. Its states are the chain's,
    whose foot is fixed to the world, so it reads the ankle from the vertical (``base_frame``): on the contact foot
    the foot's small tilt under load then is not mistaken for an ankle error.
    """

    base_frame: ClassVar[str] = "world"
    states: np.ndarray
    torques_ff: np.ndarray
    gains: np.ndarray
    hold_torques: np.ndarray
    final_gains: np.ndarray

    def reset(self, n_cases: int) -> None:
        self._n_cases = n_cases

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        k = round(time_s / C.CONTROL_PERIOD_S)
        x = np.concatenate([q, qd], axis=1)
        if k < len(self.torques_ff):
            return self.torques_ff[k] - (x - self.states[k]) @ self.gains[k].T
        return self.hold_torques - (x - self.states[-1]) @ self.final_gains.T


def tracking_controller(nlp: BoundNlp, result: BoundNlpResult, config: CertificateConfig = CertificateConfig()
                        ) -> TrackingController:  # fmt: skip
    """The time-varying LQR along ``result``'s trajectory and the LQR at its final posture."""
    chain, n, N = nlp.chain, nlp.n, nlp.N
    lin = _linearization(chain, nlp.site)
    period = chain.period_function(nlp.site)
    xs, us, f = result.states, result.torques, result.push_force_n
    q_stale = np.zeros(n)
    a_list, b_list = [], []
    for k in range(N):
        a, b = lin(xs[k], us[k], f[k], q_stale)
        a_list.append(np.array(a))
        b_list.append(np.array(b))
        q_stale = np.array(period(xs[k], us[k], f[k], q_stale)[2]).ravel()
    f_end = f[-1] if nlp.kind == "constant" else 0.0
    q_end = xs[-1, :n]
    hold = np.array(chain.hold_torques(q_end, nlp.site, f_end)).ravel()
    a_end, b_end = (np.array(m) for m in lin(xs[-1], hold, f_end, q_end))
    period_s = C.CONTROL_PERIOD_S
    qw = period_s * config.state_weight * np.eye(2 * n)
    rw = period_s * config.torque_weight * np.eye(n)
    p = scipy.linalg.solve_discrete_are(a_end, b_end, qw, rw)
    k_end = np.linalg.solve(rw + b_end.T @ p @ b_end, b_end.T @ p @ a_end)
    gains = np.zeros((N, n, 2 * n))
    for k in range(N - 1, -1, -1):
        a, b = a_list[k], b_list[k]
        gains[k] = np.linalg.solve(rw + b.T @ p @ b, b.T @ p @ a)
        p = qw + a.T @ p @ (a - b @ gains[k])
        p = 0.5 * (p + p.T)
    return TrackingController(xs.copy(), us.copy(), gains, hold, k_end)


@dataclass(frozen=True)
class Certificate:
    """A bound and its certificate.

    Attributes:
        bound: the full-limit NLP size (N.s or N); certified: the size solved with the reserve.
        replayed: the reserve trajectory, tracked in ``core.sim`` on the shipped model, ended balanced and at rest.
        fail_reason: the simulator's reason when it did not.
        times_s, states, torques: the certified trajectory (per control period) the tracker followed.
        details: both solves' summaries and the configs (JSON-ready).
    """

    model: str
    foot: str
    kind: str
    site: str
    direction: int
    unit: str
    bound: float
    certified: float
    replayed: bool
    fail_reason: str
    times_s: np.ndarray
    states: np.ndarray
    torques: np.ndarray
    details: dict[str, Any]


def replay(nlp: BoundNlp, result: BoundNlpResult, config: CertificateConfig = CertificateConfig()) -> tuple[bool, str]:
    """Track ``result`` in ``core.sim.simulate`` on ``nlp``'s model: (balanced and at rest, fail reason)."""
    ctrl = tracking_controller(nlp, result, config)
    push = Push(nlp.kind, result.size, nlp.direction, nlp.site)
    sim_cfg = SimConfig(horizon_s=nlp.N * C.CONTROL_PERIOD_S + config.settle_s, nthread=1, record=False,
                        rest_window_s=config.rest_window_s)  # fmt: skip
    res = simulate(nlp.bm, ctrl, [push], config=sim_cfg)
    return bool(not res.failed[0]), res.fail_reason[0]


def certify(bm: BalanceModel, kind: str, site: str = "head", direction: int = 1,
            nlp_config: BoundNlpConfig | None = None, config: CertificateConfig = CertificateConfig()
            ) -> Certificate:  # fmt: skip
    """Solve the full-limit bound and the reserve one, and replay the reserve trajectory in MuJoCo."""
    nlp_config = nlp_config or BoundNlpConfig()
    full = BoundNlp(bm, kind, site, direction, replace(nlp_config, torque_reserve=0.0, range_reserve_rad=0.0)).solve()
    reserve_cfg = replace(nlp_config, torque_reserve=config.torque_reserve, range_reserve_rad=config.range_reserve_rad)
    nlp = BoundNlp(bm, kind, site, direction, reserve_cfg)
    res = nlp.solve()
    ok, reason = replay(nlp, res, config) if res.success else (False, f"nlp:{res.status}")
    return Certificate(
        model=bm.name,
        foot=bm.foot_variant,
        kind=kind,
        site=site,
        direction=direction,
        unit=res.unit,
        bound=full.size,
        certified=res.size,
        replayed=ok,
        fail_reason=reason,
        times_s=res.times_s,
        states=res.states,
        torques=res.torques,
        details={"bound": full.summary(), "certified": res.summary(), "certificate_config": asdict(config)},
    )


def save_certificate(path: str | Path, cert: Certificate, every: int = 1) -> Path:
    """Write ``cert`` as a compressed npz (``io.atomic_write_npz``): the trajectory every ``every`` control periods
    (times, states, torques as float32) and the numbers as JSON in ``meta``."""
    if every < 1:
        raise MjBalanceError(f"downsampling step must be >= 1, got {every}")
    meta = {k: getattr(cert, k) for k in ("model", "foot", "kind", "site", "direction", "unit", "bound", "certified",
                                          "replayed", "fail_reason", "details")}  # fmt: skip
    meta["every"] = every
    states = cert.states[::every]
    if (len(cert.states) - 1) % every:  # keep the final posture
        states = np.concatenate([states, cert.states[-1:]])
    times = cert.times_s[::every] if len(states) == len(cert.times_s[::every]) else np.concatenate(
        [cert.times_s[::every], cert.times_s[-1:]])  # fmt: skip
    return atomic_write_npz(
        path,
        times_s=times.astype(np.float32),
        states=states.astype(np.float32),
        torques=cert.torques[::every].astype(np.float32),
        meta=np.array(json.dumps(meta, default=_jsonable)),
    )


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def load_certificate(path: str | Path) -> Certificate:
    """Read a certificate written by ``save_certificate`` (its trajectory as stored, possibly downsampled)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k].astype(float) for k in ("times_s", "states", "torques")}
    except (OSError, KeyError, ValueError) as e:
        raise MjBalanceError(f"cannot read certificate {path}: {e}") from None
    meta.pop("every", None)
    return Certificate(**meta, **arrays)


__all__ = ["Certificate", "CertificateConfig", "TrackingController", "certify", "load_certificate", "replay",
           "save_certificate", "tracking_controller"]  # fmt: skip
