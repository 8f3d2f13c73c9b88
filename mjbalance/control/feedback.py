"""Controllers behind one small interface (``sim.Controller``), built by name.

- ``lqr``: the paper's baseline, LQR gains for upright standing, aimed at the paper's desired state for the push:
  upright for an impulse, the leaning equilibrium for a constant push (paper Sec. 2.2, Fig. 8: the LQR trajectories
  "move to the equilibrium state"); upright where the push is unknown, time-varying or has no equilibrium inside
  the joint limits.
- ``lqr_upright``: the same gains, always aimed upright.
- ``table``: desired state and gains looked up in the push table for the (known) push (``mjbalance.control.table``).
- ``online``: the push estimated online by the EKF, then looked up (``mjbalance.control.estimator``).

``LimitGuard`` is a torque term a controller may add on top of its feedback: a one-sided spring-damper near the
paper's state constraints (the online controller uses it, ``mjbalance.control.online``).

Each builder takes the model and the push the case will see (the ``table`` controller reads it as an oracle; the
``online`` one must not) and returns a batched controller for one case.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mjbalance.core.lqr import solve_lqr
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PushLike
from mjbalance.core.sim import Controller, LinearFeedback, check_state
from mjbalance.errors import MjBalanceError


@dataclass
class SwitchedTarget(LinearFeedback):
    """The paper's feedback whose desired state switches from ``desired_state`` (upright) to ``after`` (the push's
    equilibrium) when the push starts; the cost is measured from ``after``, the state the controller settles to."""

    after: np.ndarray = field(default_factory=lambda: np.zeros(0))
    switch_time_s: float = 0.0

    def reset(self, n_cases: int) -> None:
        super().reset(n_cases)
        self.after = check_state(self.after, self.gains.shape[-2], n_cases, "desired state after the push starts")

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        target = self.after if time_s >= self.switch_time_s - 1e-9 else self.desired_state
        err = np.concatenate([q, qd], axis=1) - target
        return -np.einsum("cij,cj->ci", self.gains, err)

    @property
    def cost_reference(self) -> np.ndarray:
        return self.after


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


ControllerBuilder = Callable[..., Controller]
_BUILDERS: dict[str, ControllerBuilder] = {}


def register(name: str) -> Callable[[ControllerBuilder], ControllerBuilder]:
    """Register a controller builder under a name (used by ``make_controller`` and the command line)."""

    def deco(fn: ControllerBuilder) -> ControllerBuilder:
        _BUILDERS[name] = fn
        return fn

    return deco


def controller_names() -> tuple[str, ...]:
    _load_optional()
    return tuple(_BUILDERS)


def make_controller(name: str, bm: BalanceModel, push: PushLike | None = None, **options: Any) -> Controller:
    """Build the named controller for one case of ``bm`` under ``push``."""
    _load_optional()
    if name not in _BUILDERS:
        raise MjBalanceError(f"unknown controller {name!r}; valid: {', '.join(_BUILDERS)}")
    return _BUILDERS[name](bm, push, **options)


@register("lqr")
def lqr_controller(bm: BalanceModel, push: PushLike | None = None, **_: Any) -> Controller:
    """LQR gains aimed at the paper's desired state for ``push`` (the equilibrium for a constant push)."""
    from mjbalance.core.equilibrium import NoEquilibriumError, desired_state
    from mjbalance.core.pushes import Push

    upright = np.zeros(2 * bm.n_joints)
    gains = solve_lqr(bm).gains
    if isinstance(push, Push) and push.kind == "constant" and push.size > 0:
        try:
            return SwitchedTarget(gains, upright, desired_state(bm, push), push.start_s)
        except NoEquilibriumError:
            pass
    return LinearFeedback(gains=gains, desired_state=upright)


@register("lqr_upright")
def lqr_upright_controller(bm: BalanceModel, push: PushLike | None = None, **_: Any) -> Controller:
    """LQR for standing upright, whatever the push."""
    return LinearFeedback(gains=solve_lqr(bm).gains, desired_state=np.zeros(2 * bm.n_joints))


def _load_optional() -> None:
    """Import the modules that register further controllers (table, online) if they are present."""
    import importlib

    for module in ("mjbalance.control.table", "mjbalance.control.online"):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
