"""The paper's full-state feedback and what is added on top of it.

- ``SwitchingFeedback``: tau = -K (x - x_d) whose gains and desired state change per case at a switch time; the
  one switching controller of the package (LQR aimed at a constant push's equilibrium from the push's start, a
  predicted candidate replaced once an impulse's end would be seen, the zero-push entry until a late entry acts).
- ``LimitGuard``: a one-sided spring-damper near the paper's state constraints (the online controller adds it).
- ``Guarded``: a batched controller with a ``LimitGuard``'s torques added.
- ``lqr_controller`` and ``lqr_upright_controller``: the paper's LQR baseline (``control.registry`` builds every
  controller by name).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PushLike
from mjbalance.core.sim import Controller, LinearFeedback, check_gains, check_state
from mjbalance.errors import MjBalanceError


@dataclass
class SwitchingFeedback(LinearFeedback):
    """``LinearFeedback`` whose gains and desired state become ``gains_after`` and ``desired_after`` from
    ``switch_s`` on (s, per case or one for all; ``np.inf``: never). ``gains_after`` None keeps the gains,
    ``desired_after`` None keeps the desired state. The cost is measured from ``desired_after``, where the loop
    settles once it switched."""

    switch_s: np.ndarray | float = math.inf
    gains_after: np.ndarray | None = None
    desired_after: np.ndarray | None = None

    def reset(self, n_cases: int) -> None:
        super().reset(n_cases)
        n = self.gains.shape[-2]
        after = self.gains if self.gains_after is None else self.gains_after
        self._gains_after = check_gains(after, n, n_cases)
        after = self.desired_state if self.desired_after is None else self.desired_after
        self._desired_after = check_state(after, n, n_cases, "desired state after the switch")
        self._switch_s = np.broadcast_to(np.asarray(self.switch_s, float), (n_cases,))

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        x = np.concatenate([q, qd], axis=1)
        after = time_s >= self._switch_s - 1e-9
        # both laws on every case, then picked: einsum over a broadcast (stride-0) gain array rounds differently from
        # one over a copy, and this keeps each law's torques those of its own LinearFeedback to the bit
        tau_before = -np.einsum("cij,cj->ci", self.gains, x - self.desired_state)
        tau_after = -np.einsum("cij,cj->ci", self._gains_after, x - self._desired_after)
        return np.where(after[:, None], tau_after, tau_before)

    @property
    def cost_reference(self) -> np.ndarray:
        """The state (2n,) or (cases, 2n) the cost is measured from: the desired state after the switch."""
        if hasattr(self, "_desired_after"):
            return self._desired_after
        return np.asarray(self.desired_state if self.desired_after is None else self.desired_after, float)


@dataclass(frozen=True)
class LimitGuard:
    """A one-sided spring-damper that keeps each joint off its state constraint (leaving one is a failure).

    Where the angle predicted ``lookahead_s`` ahead, p = q + lookahead_s * qd, comes within ``band_rad`` of a limit,
    the joint gets ``stiffness_nm_per_rad`` times that intrusion, pushing back:

        tau_j = k max(0, lo_j + band - p_j) - k max(0, p_j - (hi_j - band))

    that is stiffness k and damping k * lookahead_s, engaged only inside the band, zero everywhere else. So it leaves
    every rest posture farther than ``band_rad`` inside the ranges where it was (the online controller rests 0.04 rad
    inside, ``constants.REST_MARGIN_RAD``), and upright, 0.01 rad from the knee's stop, is outside the default band.
    """

    stiffness_nm_per_rad: float = 1000.0
    lookahead_s: float = 0.05
    band_rad: float = 0.005

    def __post_init__(self) -> None:
        for name in ("stiffness_nm_per_rad", "lookahead_s", "band_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise MjBalanceError(f"limit guard {name} must be a finite number >= 0, got {v!r}")

    def torques(self, q: np.ndarray, qd: np.ndarray, joint_range_rad: np.ndarray) -> np.ndarray:
        """Guard torques (N.m) for angles ``q`` and speeds ``qd`` (..., n) and ranges ``joint_range_rad`` (n, 2)."""
        p = np.asarray(q, float) + self.lookahead_s * np.asarray(qd, float)
        lo = joint_range_rad[:, 0] + self.band_rad
        hi = joint_range_rad[:, 1] - self.band_rad
        return self.stiffness_nm_per_rad * (np.maximum(0.0, lo - p) - np.maximum(0.0, p - hi))


class Guarded:
    """A batched controller with a ``LimitGuard``'s torques added to its own (the online controller's guard, for
    the simulations that must see what it will do: late entries' cases, the predicted choice)."""

    def __init__(self, inner: Controller, guard: LimitGuard, joint_range_rad: np.ndarray) -> None:
        self.inner, self.guard, self.joint_range_rad = inner, guard, joint_range_rad

    def reset(self, n_cases: int) -> None:
        self.inner.reset(n_cases)

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return self.inner.torques(time_s, q, qd) + self.guard.torques(q, qd, self.joint_range_rad)


def lqr_controller(bm: BalanceModel, push: PushLike | None = None, **_: Any) -> Controller:
    """LQR gains for upright standing aimed at the paper's desired state for ``push``: upright, and from a constant
    push's start its equilibrium (paper Sec. 2.2, Fig. 8: the LQR trajectories "move to the equilibrium state");
    upright where the push is unknown, time-varying or has no equilibrium inside the joint limits."""
    from mjbalance.core.equilibrium import NoEquilibriumError, desired_state
    from mjbalance.core.pushes import Push

    upright = np.zeros(2 * bm.n_joints)
    gains = solve_lqr(bm).gains
    if isinstance(push, Push) and push.kind == "constant" and push.size > 0:
        try:
            return SwitchingFeedback(gains, upright, push.start_s, desired_after=desired_state(bm, push))
        except NoEquilibriumError:
            pass
    return LinearFeedback(gains=gains, desired_state=upright)


def lqr_upright_controller(bm: BalanceModel, push: PushLike | None = None, **_: Any) -> Controller:
    """LQR for standing upright, whatever the push."""
    return LinearFeedback(gains=solve_lqr(bm).gains, desired_state=np.zeros(2 * bm.n_joints))
