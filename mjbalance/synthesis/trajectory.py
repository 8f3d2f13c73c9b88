"""Trajectory entries (``control.trajectory``): the optimal recovery from a known push and its tracking gains.

For one push (model, foot, kind, site, direction, size):

- **Recovery.** The bound NLP of ``analysis.bounds.nlp`` (multiple shooting on the chain's 2 ms steps, exact
  derivatives, IPOPT), with its constraints unchanged (its own constraint function: dynamics, equations of motion,
  joint ranges at every substep, rest at the horizon with holding torques within the limits, the contact foot's CoP
  and friction), but with the push's size *fixed* and the paper's cost as the objective instead of the size:
  T sum_k (|x_k - x_d|^2 + w |tau_k|^2), T = 0.01 s, w = ``constants.TORQUE_COST_WEIGHT``, x_d the paper's desired
  state (``core.equilibrium.desired_state``: upright for an impulse, the leaning equilibrium for a constant push;
  where a constant push has no such equilibrium within the joint and torque limits, the recovery's own final state,
  recorded as ``cost_reference`` ``final_state``). A torque reserve and a range reserve (``TrajectoryConfig``, the
  bound certificates' 5 % and 0.02 rad by default) leave the tracker room for what the chain's model and the
  knots miss.
- **Starts.** The NLP's zero and LQR-rollout starts and, in a chain of sizes, the previous size's recovery
  (continuation); the feasible solution of least cost is kept, and the entry records its start.
- **Gains.** The time-varying LQR along the recovery and the LQR at its final posture
  (``certificate.tracking_controller``, on the chain's exact period linearization, weights T I and T w I).
- **Stored** by knots (``control.trajectory.encode``) and **verified as stored**: the decoded entry tracks its own
  push in ``core.sim`` over the max-push horizon (6 s) and must be at rest at the end (``recovery.verify_config``);
  ``all_balanced`` is that verdict. The entry's **basin** is measured the same way: pushes ``basin_offsets`` below
  and above its size under the entry's own controller; ``basin.below`` / ``basin.above`` is the largest offset up to
  which every tested push is recovered.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mjbalance import constants as C
from mjbalance.control.table import SIZE_DECIMALS, PushTable, chain_key, foot_key, load_table
from mjbalance.control.trajectory import Trajectory, TrajectoryController, decode, encode, unpack_array
from mjbalance.core.equilibrium import NoEquilibriumError, desired_state
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PUSH_KINDS, Push
from mjbalance.core.recovery import REST_WINDOW_S, VERIFY_HORIZON_S
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError

METHOD_VERSION = 1
"""Bumped when the recipe of an entry changes (recorded in the chain's settings)."""
_SOLVERS: dict[tuple, ca.Function] = {}


@dataclass(frozen=True)
class TrajectoryConfig:
    """How a trajectory entry is made (module docstring).

    Attributes:
        horizon_s: the recovery's horizon: it must be at rest there (s).
        torque_reserve: fraction of every torque limit the recovery leaves to the tracker.
        range_reserve_rad: margin inside every joint range the recovery keeps (rad).
        max_iter, tol, feasibility_tol: IPOPT's iteration limit and tolerance; the largest constraint violation a
            solution may keep.
        knot_tol: the stored knots reproduce every period within this fraction of each channel's range.
        verify_horizon_s: simulated time of the verification (s), at rest over its last ``REST_WINDOW_S``.
        basin_offsets: relative size errors the basin is measured at, below and above the entry's size.
    """

    horizon_s: float = 3.0
    torque_reserve: float = 0.05
    range_reserve_rad: float = 0.02
    max_iter: int = 1000
    tol: float = 1e-8
    feasibility_tol: float = 1e-6
    knot_tol: float = 1e-3
    verify_horizon_s: float = VERIFY_HORIZON_S
    basin_offsets: tuple[float, ...] = (0.02, 0.05, 0.1)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.verify_horizon_s) and self.verify_horizon_s >= max(self.horizon_s, REST_WINDOW_S)):
            raise MjBalanceError(f"verify horizon must be >= the recovery's horizon, got {self.verify_horizon_s!r}")
        if not (math.isfinite(self.knot_tol) and 0 < self.knot_tol < 1):
            raise MjBalanceError(f"knot tolerance must be a fraction in (0, 1), got {self.knot_tol!r}")
        if any(not (0 < o < 1) for o in self.basin_offsets):
            raise MjBalanceError(f"basin offsets must be fractions in (0, 1), got {self.basin_offsets!r}")
        self.nlp_config()  # validates horizon and reserves

    def nlp_config(self) -> Any:
        """The bound NLP's settings with this recovery's horizon, reserves and IPOPT settings."""
        from mjbalance.analysis.bounds.nlp import BoundNlpConfig

        return BoundNlpConfig(horizon_s=self.horizon_s, torque_reserve=self.torque_reserve,
                              range_reserve_rad=self.range_reserve_rad, starts=("zero", "lqr"),
                              max_iter=self.max_iter, tol=self.tol, feasibility_tol=self.feasibility_tol)  # fmt: skip

    def settings(self) -> dict[str, Any]:
        """The JSON-ready settings a chain records."""
        return {**asdict(self), "method_version": METHOD_VERSION, "state_weight": 1.0,
                "torque_weight": C.TORQUE_COST_WEIGHT, "control_period_s": C.CONTROL_PERIOD_S}  # fmt: skip


@dataclass(frozen=True)
class Recovery:
    """One solved fixed-size NLP: the recovery, its cost and how it was found."""

    size: float
    states: np.ndarray
    torques: np.ndarray
    cost: float
    cost_reference: str
    reference_state: np.ndarray
    start: str
    status: str
    iterations: int
    cpu_s: float
    violation: float
    success: bool
    w: np.ndarray


class TrajectoryNlp:
    """The fixed-size, paper's-cost NLP of one model, kind, site and direction (built once, solved per size)."""

    def __init__(self, bm: BalanceModel, kind: str, site: str = "head", direction: int = 1,
                 config: TrajectoryConfig = TrajectoryConfig()) -> None:  # fmt: skip
        from mjbalance.analysis.bounds.nlp import BoundNlp

        self.bm, self.kind, self.site, self.direction, self.config = bm, kind, site, direction, config
        self.nlp = BoundNlp(bm, kind, site, direction, config.nlp_config())
        n, N = self.nlp.n, self.nlp.N
        key = (id(bm.model), bm.fingerprint, site, N, config.max_iter, config.tol, bm.foot_variant)
        if key not in _SOLVERS:
            if len(_SOLVERS) > 8:
                _SOLVERS.clear()
            _SOLVERS[key] = self._structure()
        self.solver = _SOLVERS[key]
        self.n, self.N = n, N

    def _structure(self) -> ca.Function:
        """The solver: the bound NLP's own constraint function, the paper's cost; parameters (push profile per unit
        size, x_d, whether x_d is the final state instead)."""
        nlp, cfg = self.nlp, self.config
        n, N = nlp.n, nlp.N
        w = ca.MX.sym("w", nlp.lbx.size)
        profile, x_ref, free = ca.MX.sym("p", N), ca.MX.sym("xd", 2 * n), ca.MX.sym("free")
        i = N
        X = ca.reshape(w[i : i + 2 * n * (N + 1)], 2 * n, N + 1)
        i += 2 * n * (N + 1)
        U = ca.reshape(w[i : i + n * N], n, N)
        tau = ca.DM(np.diag(nlp.chain.torque_limit_nm)) @ U
        ref = (1 - free) * x_ref + free * X[:, N]
        err = X[:, :N] - ca.repmat(ref, 1, N)
        cost = C.CONTROL_PERIOD_S * (ca.sumsqr(err) + C.TORQUE_COST_WEIGHT * ca.sumsqr(tau))
        g = nlp.solver.get_function("nlp_g")(w, profile)
        opts = {"expand": True, "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                "ipopt.max_iter": cfg.max_iter, "ipopt.tol": cfg.tol,
                **{"ipopt." + k: v for k, v in nlp.config.ipopt_options}}  # fmt: skip
        return ca.nlpsol(
            "trajectory", "ipopt", {"x": w, "p": ca.vertcat(profile, x_ref, free), "f": cost, "g": g}, opts
        )

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (N+1, 2n) and torques (N, n) of the NLP's variable vector (the layout of ``BoundNlp.pack``)."""
        n, N = self.n, self.N
        i = N
        states = w[i : i + 2 * n * (N + 1)].reshape((N + 1, 2 * n))
        i += 2 * n * (N + 1)
        torques = w[i : i + n * N].reshape((N, n)) * self.nlp.chain.torque_limit_nm
        return states.copy(), torques

    def reference(self, size: float) -> tuple[np.ndarray, str]:
        """The paper's desired state for the push of ``size`` and its name (``equilibrium``), or zeros and
        ``final_state`` where a constant push has no equilibrium within the limits."""
        try:
            return desired_state(self.bm, Push(self.kind, size, self.direction, self.site)), "equilibrium"
        except NoEquilibriumError:
            return np.zeros(2 * self.n), "final_state"

    def solve(self, size: float, warm: np.ndarray | None = None) -> Recovery:
        """The least-cost recovery from the push of ``size``, best over the zero, LQR and ``warm`` starts."""
        nlp, cfg = self.nlp, self.config
        if not (math.isfinite(size) and size > 0):
            raise MjBalanceError(f"push size must be a finite number > 0, got {size!r}")
        x_ref, ref_name = self.reference(size)
        p = np.concatenate([nlp.unit_force, x_ref, [1.0 if ref_name == "final_state" else 0.0]])
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        lbx[: self.N] = ubx[: self.N] = size
        starts: dict[str, np.ndarray] = {"zero": nlp.zero_start(), "lqr": nlp.lqr_start()}
        if warm is not None:
            starts = {"previous": warm, **starts}
        best: Recovery | None = None
        for name, w0 in starts.items():
            c0 = time.process_time()
            sol = self.solver(x0=np.clip(w0, lbx, ubx), p=p, lbx=lbx, ubx=ubx, lbg=nlp.lbg, ubg=nlp.ubg)
            stats = self.solver.stats()
            w = np.array(sol["x"]).ravel()
            gval = np.array(sol["g"]).ravel()
            viol = max(float(np.max(np.maximum(nlp.lbg - gval, 0), initial=0)),
                       float(np.max(np.maximum(gval - nlp.ubg, 0), initial=0)))  # fmt: skip
            ok = bool(stats["success"]) and viol <= cfg.feasibility_tol
            states, torques = self.unpack(w)
            rec = Recovery(size=float(size), states=states, torques=torques, cost=float(sol["f"]),
                           cost_reference=ref_name, reference_state=states[-1].copy() if ref_name == "final_state"
                           else x_ref, start=name, status=str(stats["return_status"]),
                           iterations=int(stats["iter_count"]), cpu_s=time.process_time() - c0, violation=viol,
                           success=ok, w=w)  # fmt: skip
            if best is None or (rec.success, -rec.cost) > (best.success, -best.cost):
                best = rec
            if ok and name == "previous":
                break  # the continuation converged: the other starts are the fallback
        assert best is not None
        return best

    def trajectory(self, rec: Recovery) -> Trajectory:
        """The recovery with its time-varying LQR and the LQR at its final posture."""
        from mjbalance.analysis.bounds.certificate import CertificateConfig, tracking_controller
        from mjbalance.analysis.bounds.nlp import UNITS, BoundNlpResult

        nlp = self.nlp
        res = BoundNlpResult(
            model=self.bm.name, foot=self.bm.foot_variant, kind=self.kind, site=self.site,
            direction=self.direction, size=rec.size, unit=UNITS[self.kind], success=rec.success,
            status=rec.status, start=rec.start, iterations=rec.iterations, solve_s=rec.cpu_s, total_s=rec.cpu_s,
            violation=rec.violation, times_s=np.arange(self.N + 1) * C.CONTROL_PERIOD_S, states=rec.states,
            torques=rec.torques, push_force_n=rec.size * nlp.unit_force, config=nlp.config,
        )  # fmt: skip
        tc = tracking_controller(nlp, res, CertificateConfig(torque_weight=C.TORQUE_COST_WEIGHT))
        return Trajectory(foot=foot_key(self.bm), kind=self.kind, site=self.site, direction=self.direction,
                          size=rec.size, states=tc.states, torques=tc.torques_ff, gains=tc.gains,
                          final_state=tc.states[-1], hold_torques=tc.hold_torques,
                          final_gains=tc.final_gains)  # fmt: skip


def recovered(bm: BalanceModel, traj: Trajectory, sizes: Sequence[float], horizon_s: float = VERIFY_HORIZON_S,
              mode: str = "feedforward") -> tuple[np.ndarray, list[str]]:  # fmt: skip
    """Whether the entry's own controller recovers a push of each size (the max-push rule: nothing fails within
    ``horizon_s`` and at rest over its last ``REST_WINDOW_S``), and each case's failure reason."""
    pushes = [Push(traj.kind, float(s), traj.direction, traj.site) for s in sizes]
    ctrl = TrajectoryController(bm, [traj] * len(pushes), pushes, mode=mode)
    cfg = SimConfig(horizon_s=horizon_s, nthread=1, record=False, rest_window_s=REST_WINDOW_S)
    res = simulate(bm, ctrl, pushes, config=cfg)
    return ~res.failed, list(res.fail_reason)


def basin(bm: BalanceModel, traj: Trajectory, offsets: Sequence[float], horizon_s: float = VERIFY_HORIZON_S,
          mode: str = "feedforward") -> dict[str, Any]:  # fmt: skip
    """The entry's basin: pushes ``offsets`` below and above its size under its own controller (one batch);
    ``below``/``above``: the largest offset up to which every tested one is recovered (0 if the smallest is not)."""
    offs = sorted(float(o) for o in offsets)
    sizes = [traj.size * (1 - o) for o in offs] + [traj.size * (1 + o) for o in offs]
    ok, why = recovered(bm, traj, sizes, horizon_s, mode)

    def reach(flags: np.ndarray) -> float:
        n_ok = int(np.argmin(flags)) if not flags.all() else len(flags)
        return offs[n_ok - 1] if n_ok else 0.0

    m = len(offs)
    return {"offsets": offs, "below": reach(ok[:m]), "above": reach(ok[m:]),
            "recovered_below": ok[:m].tolist(), "recovered_above": ok[m:].tolist(),
            "fail_below": why[:m], "fail_above": why[m:]}  # fmt: skip


def make_entry(tnlp: TrajectoryNlp, size: float, warm: np.ndarray | None = None) -> tuple[dict[str, Any], Recovery]:
    """One stored, verified trajectory entry (module docstring) and its recovery (a warm start for the next)."""
    cfg = tnlp.config
    c0 = time.process_time()
    size = round(float(size), SIZE_DECIMALS)  # the size the table stores
    rec = tnlp.solve(size, warm)
    stored = encode(tnlp.trajectory(rec), cfg.knot_tol)
    traj = decode(stored)  # verify what is stored
    ok, why = recovered(tnlp.bm, traj, [size], cfg.verify_horizon_s)
    entry = {
        **stored,
        "cost": rec.cost,
        "cost_reference": rec.cost_reference,
        "reference_state": rec.reference_state.tolist(),
        "all_balanced": bool(rec.success and ok[0]),
        "fail_reason": "" if ok[0] else why[0],
        "nlp": {
            "start": rec.start,
            "status": rec.status,
            "iterations": rec.iterations,
            "violation": rec.violation,
            "success": rec.success,
        },  # fmt: skip
        "basin": basin(tnlp.bm, traj, cfg.basin_offsets, cfg.verify_horizon_s),
        "n_knots": len(unpack_array(stored["knots"])),
        "solve_s": rec.cpu_s,  # IPOPT's CPU seconds (timing fields stay out of the table's checksum)
        "cpu_s": time.process_time() - c0,
    }
    return entry, rec


def trajectory_chain(bm: BalanceModel, kind: str, site: str, direction: int, sizes: Sequence[float],
                     out: str | Path | None = None, config: TrajectoryConfig = TrajectoryConfig(),
                     progress: Callable[[dict], None] | None = None, table: PushTable | None = None
                     ) -> PushTable:  # fmt: skip
    """Trajectory entries at ``sizes`` (solved by increasing size, each warm-started from the previous) into a push
    table: ``table``, or the table at ``out`` (created when missing), saved after every entry (a killed run keeps
    what it finished; an entry already stored with the same settings is not computed again)."""
    if kind not in PUSH_KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(PUSH_KINDS)}")
    if table is None:
        if out is None:
            raise MjBalanceError("trajectory_chain needs a table or an output path")
        table = load_table(bm.name, out) if Path(out).is_file() else PushTable.new(bm.name)
        table.path = Path(out)
    table.add_fingerprint(bm)
    settings = config.settings()
    foot = foot_key(bm)
    chain = table.doc.get("trajectories", {}).get(chain_key(foot, kind, site, direction), {})
    have = {e["size"] for e in chain.get("entries", []) if e.get("settings", chain.get("settings")) == settings}
    tnlp = TrajectoryNlp(bm, kind, site, direction, config)
    warm = None
    for size in sorted(float(s) for s in sizes):
        if round(size, SIZE_DECIMALS) in have:
            continue
        entry, rec = make_entry(tnlp, size, warm)
        if rec.success:
            warm = rec.w
        table.put_trajectory(entry, settings)
        if table.path is not None:
            table.save()
        if progress is not None:
            progress(entry)
    return table


def rebasin_chain(bm: BalanceModel, kind: str, site: str, direction: int, out: str | Path,
                  config: TrajectoryConfig = TrajectoryConfig(),
                  progress: Callable[[dict], None] | None = None) -> PushTable:  # fmt: skip
    """Verify every stored entry of one chain again and measure its basin again under today's controller (after a
    change to ``control.trajectory``), in the table at ``out``, saved after every entry; the recoveries are kept."""
    if kind not in PUSH_KINDS:
        raise MjBalanceError(f"unknown push kind {kind!r}; valid: {', '.join(PUSH_KINDS)}")
    if not Path(out).is_file():
        raise MjBalanceError(f"no trajectory table at {out}")
    table = load_table(bm.name, out)
    table.path = Path(out)
    foot = table.check_model(bm)
    for e in table.trajectory_entries(foot, kind, site, direction, balanced_only=False):
        traj = decode(e)
        ok, why = recovered(bm, traj, [float(e["size"])], config.verify_horizon_s)
        e["all_balanced"] = bool(e["nlp"]["success"] and ok[0])
        e["fail_reason"] = "" if ok[0] else why[0]
        e["basin"] = basin(bm, traj, config.basin_offsets, config.verify_horizon_s)
        table.save()
        if progress is not None:
            progress(e)
    return table


__all__ = ["METHOD_VERSION", "Recovery", "TrajectoryConfig", "TrajectoryNlp", "basin", "make_entry", "rebasin_chain",
           "recovered", "trajectory_chain"]  # fmt: skip
