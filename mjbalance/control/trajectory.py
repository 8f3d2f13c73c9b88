"""Trajectory entries: a stored optimal recovery and its time-varying LQR, tracked from the push's onset.

After Liu and Atkeson (2009, standing balance with a trajectory library). An entry holds, for one push (foot, kind,
site, direction, size), the recovery that minimizes the paper's cost at that size (``synthesis.trajectory``: the
bound NLP at a fixed size with a torque and range reserve), the time-varying LQR gains along it and the LQR at its
final posture with the static holding torques there. This module is the stored form and the controller; it knows
nothing of how an entry was made.

**Stored form** (``TRAJECTORY_VERSION``): the states, feed-forward torques and gains at *knots*, a subset of the
control periods chosen so that linear interpolation between knots reproduces every period's values within
``knot_tol`` of each channel's range (``choose_knots``), each array as little-endian float32 in base64
(``pack_array``; the push table's JSON writes one number a line, which made a two_link entry 30 kB); ``decode``
restores every period. An entry is verified in MuJoCo as decoded, so what is verified is what is stored.

**Controller.** At period k after the push's onset, tau = u_k - K_k (x - x_k); after the entry's horizon
tau = u_hold - K_end (x - x_end) (the time-varying LQR along the recovery, then the LQR at its final posture).
Before the onset the robot is held upright by the first period's gains. A push other than the entry's own (the
lookup gives the entry at or above the push; the push is known, as for the ``table`` controller) is handled by
``mode``:

- ``feedforward`` (default): during the recovery the stored trajectory plus J(q)^T (f_entry,k - f_k), the
  difference of the two pushes as generalized forces at the measured posture (J the push point's horizontal
  Jacobian): the body follows the entry's own motion while the torques stay within the limits. After the
  horizon a constant push is held by the static torques of the *actual* force (``equilibrium.static_torques``) at
  the posture nearest the entry's final one where that force can be held within the limits less
  ``HOLD_TORQUE_RESERVE`` (``equilibrium.holding_posture``: with the foot pinned every posture is an equilibrium
  under its static torques, so this is the final posture itself unless its hold exceeds the limits); where it is
  another, the reference moves there in ``SETTLE_PERIODS`` (smoothstep). The holding torque follows the actual
  force. (Moving instead to the paper's least-effort equilibrium of the actual force, a 0.1-2.8 rad move, lost
  four_link's -x constant pushes 2-5 % below the entries near the bound, the knee meeting its stop in the move.)
- ``scale``: the reference states, the feed-forward torques and the final posture scaled by r = size / entry
  size, the feed-forward corrected by inverse dynamics (the scaled motion's torques under the actual push minus r
  times the entry's, so r = 1 is the entry itself), the hold the static torques of the scaled final posture under
  the actual push. Exact for the linearized body; near the bound the optimum does not scale (the scaled motion
  needs more ankle torque than the limits: ``docs/notes/2026-12-21-trajectory-entries.md``).
- ``plain``: the entry as stored, for comparison (a constant push's end posture and hold are then its own
  force's).
"""

from __future__ import annotations

import base64
import binascii
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.core.equilibrium import holding_posture, static_torques
from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import BalanceModel, load_model
from mjbalance.core.pushes import PUSH_UNITS, Push
from mjbalance.core.sim import Controller, LinearFeedback
from mjbalance.errors import TableError

TRAJECTORY_VERSION = 1
"""Version of a trajectory entry's stored form; an entry of another version is refused."""
SETTLE_PERIODS = 100
"""Control periods (1 s) over which ``feedforward`` moves a constant push's final posture to where the actual force
is held (``equilibrium.holding_posture``), where that is another posture."""
HOLD_TORQUE_RESERVE = 0.05
"""Fraction of each torque limit the hold of the actual force leaves free (the certificates' reserve)."""


@dataclass(frozen=True)
class Trajectory:
    """A decoded trajectory entry, every control period.

    Attributes:
        size: the push the entry was made for (N.s or N); kind, site, direction, foot: its push and foot.
        states (N+1, 2n), torques (N, n), gains (N, n, 2n): the recovery and its time-varying LQR.
        final_state (2n,), hold_torques (n,), final_gains (n, 2n): the LQR it hands over to at the horizon.
    """

    foot: str
    kind: str
    site: str
    direction: int
    size: float
    states: np.ndarray
    torques: np.ndarray
    gains: np.ndarray
    final_state: np.ndarray
    hold_torques: np.ndarray
    final_gains: np.ndarray

    @property
    def n_periods(self) -> int:
        return len(self.torques)

    @property
    def push(self) -> Push:
        """The entry's own push."""
        return Push(self.kind, self.size, self.direction, self.site)


def pack_array(a: np.ndarray, dtype: str = "<f4") -> dict[str, Any]:
    """An array as JSON: its shape, its dtype (little-endian float32 by default) and its bytes in base64."""
    a = np.ascontiguousarray(a, dtype=dtype)
    return {"dtype": dtype, "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode("ascii")}


def unpack_array(obj: Any) -> np.ndarray:
    """The array of ``pack_array`` (as float64, or int for an integer dtype); ``TableError`` when malformed."""
    try:
        if obj["dtype"] not in ("<f4", "<f8", "<i4"):
            raise ValueError(f"dtype {obj['dtype']!r}")
        dtype = np.dtype(obj["dtype"])
        a = np.frombuffer(base64.b64decode(obj["data"], validate=True), dtype=dtype).reshape(obj["shape"])
    except (KeyError, TypeError, ValueError, binascii.Error) as e:
        raise TableError(f"malformed trajectory entry (array: {type(e).__name__}: {e})") from None
    return a.astype(int if dtype.kind == "i" else float)


def _channels(states: np.ndarray, torques: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """Every stored channel per period 0..N, (N+1, m): torques and gains repeat their last period at N."""
    n_per = len(torques)
    t = np.concatenate([torques, torques[-1:]])
    g = np.concatenate([gains, gains[-1:]]).reshape(n_per + 1, -1)
    return np.concatenate([states, t, g], axis=1)


def choose_knots(values: np.ndarray, tol: float) -> list[int]:
    """Knots (increasing period indices, first and last included) such that linear interpolation between them
    reproduces every row of ``values`` (N+1, m) within ``tol`` x each column's range (greedy: each segment as long
    as it may be)."""
    n = len(values)
    span = np.ptp(values, axis=0)
    scale = np.where(span > 1e-12, span, 1.0) * tol
    knots = [0]
    while knots[-1] < n - 1:
        a = knots[-1]
        b = a + 1
        while b + 1 < n:
            c = b + 1
            w = (np.arange(a, c + 1) - a)[:, None] / (c - a)
            interp = values[a] + w * (values[c] - values[a])
            if np.any(np.abs(interp - values[a : c + 1]) > scale):
                break
            b = c
        knots.append(b)
    return knots


def _interpolate(knots: np.ndarray, values: np.ndarray, n_rows: int) -> np.ndarray:
    rows = np.arange(n_rows)
    flat = values.reshape(len(knots), -1)
    out = np.stack([np.interp(rows, knots, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return out.reshape(n_rows, *values.shape[1:])


def encode(traj: Trajectory, knot_tol: float = 1e-3) -> dict[str, Any]:
    """The stored fields of a trajectory entry (the caller adds how it was made and its verification)."""
    if not (math.isfinite(knot_tol) and knot_tol > 0):
        raise TableError(f"knot tolerance must be a finite number > 0, got {knot_tol!r}")
    knots = choose_knots(_channels(traj.states, traj.torques, traj.gains), knot_tol)
    n_per = traj.n_periods
    tk = [min(k, n_per - 1) for k in knots]
    return {
        "foot": traj.foot,
        "kind": traj.kind,
        "site": traj.site,
        "direction": int(traj.direction),
        "size": float(traj.size),
        "unit": PUSH_UNITS[traj.kind],
        "version": TRAJECTORY_VERSION,
        "period_s": C.CONTROL_PERIOD_S,
        "n_periods": n_per,
        "knots": pack_array(np.asarray(knots), "<i4"),
        "states": pack_array(traj.states[knots]),
        "torques": pack_array(traj.torques[tk]),
        "gains": pack_array(traj.gains[tk]),
        "final_state": pack_array(traj.final_state),
        "hold_torques": pack_array(traj.hold_torques),
        "final_gains": pack_array(traj.final_gains),
    }


def decode(entry: dict[str, Any]) -> Trajectory:
    """The trajectory of a stored entry, every control period; raises ``TableError`` for another version or a
    malformed entry."""
    if entry.get("version") != TRAJECTORY_VERSION:
        raise TableError(f"trajectory entry of version {entry.get('version')!r}, this is {TRAJECTORY_VERSION}; "
                         "compute it again with: mjbalance trajectory")  # fmt: skip
    if entry.get("period_s") != C.CONTROL_PERIOD_S:
        raise TableError(f"trajectory entry made for a control period of {entry.get('period_s')} s, "
                         f"not {C.CONTROL_PERIOD_S}")  # fmt: skip
    try:
        n_per = int(entry["n_periods"])
        knots = unpack_array(entry["knots"])
        states = unpack_array(entry["states"])
        torques = unpack_array(entry["torques"])
        gains = unpack_array(entry["gains"])
        n = torques.shape[1]
        m = len(knots)
        ok = (knots[0] == 0 and knots[-1] == n_per and np.all(np.diff(knots) > 0) and states.shape == (m, 2 * n)
              and torques.shape == (m, n) and gains.shape == (m, n, 2 * n))  # fmt: skip
        final = (unpack_array(entry["final_state"]), unpack_array(entry["hold_torques"]),
                 unpack_array(entry["final_gains"]))  # fmt: skip
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise TableError(f"malformed trajectory entry ({type(e).__name__}: {e})") from None
    if not ok or final[0].shape != (2 * n,) or final[1].shape != (n,) or final[2].shape != (n, 2 * n):
        raise TableError("malformed trajectory entry (knots or array shapes do not agree)")
    return Trajectory(
        foot=str(entry["foot"]),
        kind=str(entry["kind"]),
        site=str(entry["site"]),
        direction=int(entry["direction"]),
        size=float(entry["size"]),
        states=_interpolate(knots, states, n_per + 1),
        torques=_interpolate(knots, torques, n_per + 1)[:n_per],
        gains=_interpolate(knots, gains, n_per + 1)[:n_per],
        final_state=final[0],
        hold_torques=final[1],
        final_gains=final[2],
    )


def push_jacobian_x(bm: BalanceModel, q: np.ndarray, location: str) -> np.ndarray:
    """J_x(q)^T (n,): the joint torques a unit horizontal force at ``location`` exerts at posture ``q`` (pinned
    body), from ``equilibrium.static_torques`` by linearity in the force."""
    return static_torques(bm, q, 0.0, location) - static_torques(bm, q, 1.0, location)


MODES: tuple[str, ...] = ("feedforward", "scale", "plain")
"""How the tracker treats a push other than the entry's own (module docstring): ``scale`` (the default),
``feedforward`` (the push difference as generalized forces) or ``plain`` (the entry as stored)."""


@functools.lru_cache(maxsize=8)
def _pinned(name: str) -> tuple[BalanceModel, mujoco.MjData]:
    pb = load_model(name, foot="pinned")
    return pb, mujoco.MjData(pb.model)


def inverse_torques(bm: BalanceModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """Joint torques (m, n) that give accelerations ``qdd`` at states (``q``, ``qd``), each (m, n), with no push
    (MuJoCo's inverse dynamics ``mj_inverse`` on the pinned body)."""
    pb, d = _pinned(bm.name)
    out = np.empty_like(np.asarray(q, float))
    for i in range(len(out)):
        d.qpos[pb.qpos_adr], d.qvel[pb.dof_adr], d.qacc[pb.dof_adr] = q[i], qd[i], qdd[i]
        mujoco.mj_inverse(pb.model, d)
        out[i] = d.qfrc_inverse[pb.dof_adr]
    return out


def _pushed_inverse(bm: BalanceModel, states: np.ndarray, forces: np.ndarray, location: str) -> np.ndarray:
    """Per period k (N, n): the torques of the motion ``states`` (N+1, 2n) under the horizontal ``forces`` (N,),
    the accelerations from consecutive velocities."""
    n = bm.n_joints
    q, qd = states[:-1, :n], states[:-1, n:]
    qdd = np.diff(states[:, n:], axis=0) / C.CONTROL_PERIOD_S
    push = np.array([push_jacobian_x(bm, qk, location) for qk in q]) * forces[:, None]
    return inverse_torques(bm, q, qd, qdd) - push


class TrajectoryController:
    """The trajectory controller (module docstring) for a batch: one (entry, push) per case.

    Implements ``core.sim.Controller``; the simulator clips the torques to the limits. ``mode`` (``MODES``): what a
    push other than the entry's own changes. Its trajectories and gains are on the chain whose foot is fixed to the
    world, so it reads the ankle from the vertical (``base_frame``; the same as the encoder on the pinned foot).
    """

    base_frame: ClassVar[str] = "world"

    def __init__(self, bm: BalanceModel, entries: Sequence[Trajectory], pushes: Sequence[Push],
                 mode: str = "feedforward") -> None:  # fmt: skip
        if len(entries) != len(pushes) or not entries:
            raise TableError("the trajectory controller needs one entry per push (and at least one)")
        if mode not in MODES:
            raise TableError(f"unknown trajectory tracking mode {mode!r}; valid: {', '.join(MODES)}")
        n = bm.n_joints
        if any(e.states.shape[1] != 2 * n for e in entries):
            raise TableError(f"trajectory entry for another number of joints than {bm.name}'s {n}")
        if any(e.kind != p.kind or e.site != p.location or e.direction != p.direction for e, p in
               zip(entries, pushes, strict=True)):  # fmt: skip
            raise TableError("a trajectory entry tracks pushes of its own kind, site and direction only")
        self.bm, self.entries, self.pushes, self.mode = bm, list(entries), list(pushes), mode
        n_max = max(e.n_periods for e in entries)
        ratio = np.array([p.size / e.size if mode == "scale" and e.size > 0 else 1.0
                          for e, p in zip(entries, pushes, strict=True)])  # fmt: skip
        self.ratio = ratio
        self.n_periods = np.array([e.n_periods for e in entries])
        self.states = ratio[:, None, None] * np.stack([_pad(e.states[:-1], n_max) for e in entries])
        self.ff = ratio[:, None, None] * np.stack([_pad(e.torques, n_max) for e in entries])
        self.gains = np.stack([_pad(e.gains, n_max) for e in entries])
        self.final_state = ratio[:, None] * np.stack([e.final_state for e in entries])
        self.hold = np.stack([e.hold_torques for e in entries])
        if mode == "scale":  # the static torques of the scaled final posture under the push that stays
            for c, p in enumerate(pushes):
                if ratio[c] != 1.0:
                    f_end = p.force_n if p.kind == "constant" else 0.0
                    self.hold[c] = static_torques(bm, self.final_state[c, :n], f_end, p.location)
        if mode == "scale":  # the scaled motion's own torques under the actual push, as a correction
            for c, (e, p) in enumerate(zip(entries, pushes, strict=True)):
                if ratio[c] != 1.0:
                    f0 = e.push.mean_forces_n(e.n_periods, C.CONTROL_PERIOD_S)
                    at_onset = Push(p.kind, p.size, p.direction, p.location, 0.0, p.duration_s)
                    f = at_onset.mean_forces_n(e.n_periods, C.CONTROL_PERIOD_S)
                    corr = (_pushed_inverse(bm, ratio[c] * e.states, f, p.location)
                            - ratio[c] * _pushed_inverse(bm, e.states, f0, p.location))  # fmt: skip
                    self.ff[c, : e.n_periods] += corr
        self.final_gains = np.stack([e.final_gains for e in entries])
        self.onset_k = np.array([round(p.start_s / C.CONTROL_PERIOD_S) for p in pushes])
        # after the horizon: the reference and the hold for every period of the settling (the last one holds on)
        j = np.arange(SETTLE_PERIODS + 1) / SETTLE_PERIODS
        self.settle_s = 3 * j**2 - 2 * j**3  # smoothstep 0 -> 1
        self.settle_rate = (6 * j - 6 * j**2) / (SETTLE_PERIODS * C.CONTROL_PERIOD_S)
        self.settle_to = self.final_state[:, :n].copy()
        self.settle_hold = np.repeat(self.hold[:, None], SETTLE_PERIODS + 1, axis=1)
        if mode == "feedforward":
            for c, (e, p) in enumerate(zip(entries, pushes, strict=True)):
                f_end = p.force_n if p.kind == "constant" else 0.0
                if p.kind == "constant" and p.size != e.size:
                    q_hold = holding_posture(bm, self.final_state[c, :n], float(f_end), p.location,
                                             HOLD_TORQUE_RESERVE)  # fmt: skip
                    if q_hold is not None:
                        self.settle_to[c] = q_hold
                q_path = self.final_state[c, :n] + self.settle_s[:, None] * (
                    self.settle_to[c] - self.final_state[c, :n]
                )
                self.settle_hold[c] = [static_torques(bm, qk, f_end, p.location) for qk in q_path]

    @property
    def cost_reference(self) -> np.ndarray:
        """The state the paper's cost is measured from: each case's final reference state."""
        return np.concatenate([self.settle_to, np.zeros_like(self.settle_to)], axis=1)

    def reset(self, n_cases: int) -> None:
        if n_cases != len(self.entries):
            raise TableError(f"trajectory controller built for {len(self.entries)} cases, simulated with {n_cases}")

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        k_abs = round(time_s / C.CONTROL_PERIOD_S)
        k = k_abs - self.onset_k
        x = np.concatenate([q, qd], axis=1)
        cases = np.arange(len(k))
        in_traj = (k >= 0) & (k < self.n_periods)
        ki = np.clip(k, 0, self.states.shape[1] - 1)
        js = np.clip(k - self.n_periods, 0, SETTLE_PERIODS)
        q0 = self.final_state[:, : q.shape[1]]
        settle = np.concatenate([q0 + self.settle_s[js, None] * (self.settle_to - q0),
                                 self.settle_rate[js, None] * (self.settle_to - q0)], axis=1)  # fmt: skip
        ref = np.where(in_traj[:, None], self.states[cases, ki], settle)
        ff = np.where(in_traj[:, None], self.ff[cases, ki], self.settle_hold[cases, js])
        gains = np.where(in_traj[:, None, None], self.gains[cases, ki], self.final_gains)
        before = k < 0
        ref[before] = 0.0
        ff[before] = 0.0
        gains[before] = self.gains[cases[before], 0]
        tau = ff - np.einsum("cij,cj->ci", gains, x - ref)
        if self.mode == "feedforward":
            t0, t1 = time_s, time_s + C.CONTROL_PERIOD_S
            for c, (e, p) in enumerate(zip(self.entries, self.pushes, strict=True)):
                if not in_traj[c] or not np.all(np.isfinite(q[c])):
                    continue  # after the horizon the hold is the actual push's own
                onset = self.onset_k[c] * C.CONTROL_PERIOD_S
                df = e.push.mean_force_n(t0 - onset, t1 - onset) - p.mean_force_n(t0, t1)
                if df:
                    tau[c] += push_jacobian_x(self.bm, q[c], p.location) * df
        return tau


def default_path(model: str) -> Path:
    """The shipped trajectory entries of a model: a push table of its own (``<model>-trajectories.json`` beside the
    paper's table, with the same schema and checks), so that the paper's table and what is keyed by its checksum
    (Table 1's stored answers) do not change when trajectory entries are added."""
    return C.TABLES_DIR / f"{model}-trajectories.json"


def trajectory_table(model: str, table: Any = None) -> Any:
    """The push table holding ``model``'s trajectory entries: ``table`` itself when loaded, else the file at
    ``table`` or at ``default_path`` (``table.cached_table``: checked and memoized)."""
    from mjbalance.control.table import PushTable, cached_table

    if isinstance(table, PushTable):
        return table
    path = Path(table) if table is not None else default_path(model)
    if not path.is_file():
        raise TableError(f"no trajectory entries at {path}; make them with: mjbalance trajectory --model {model} "
                         f"--kind KIND --fractions 0.5,0.7,0.85,0.95 --out {path}")  # fmt: skip
    return cached_table(model, path)


def trajectory_controller(bm: BalanceModel, push: Any = None, table: Any = None, mode: str = "feedforward",
                          **_: Any) -> Controller:  # fmt: skip
    """The trajectory controller for a known push: the trajectory entry at or above its size
    (``PushTable.lookup_trajectory``) in ``table`` (default: the shipped ``default_path``); a push of size 0 gets
    the paper's LQR, upright."""
    if not isinstance(push, Push):
        raise TableError("the trajectory controller needs the push (kind, size, direction, site) to look up")
    t = trajectory_table(bm.name, table)
    if push.size == 0:
        t.check_model(bm)
        return LinearFeedback(gains=solve_lqr(bm).gains, desired_state=np.zeros(2 * bm.n_joints))
    return TrajectoryController(bm, [decode(t.lookup_trajectory(bm, push))], [push], mode=mode)


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    return a if len(a) == n else np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)])


__all__ = ["MODES", "TRAJECTORY_VERSION", "Trajectory", "TrajectoryController", "choose_knots", "decode",
           "default_path", "encode",
           "pack_array", "push_jacobian_x", "trajectory_controller", "trajectory_table", "unpack_array"]  # fmt: skip
