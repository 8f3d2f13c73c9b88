"""Every controller of the package by name (the command line's ``--controller``, the videos, the dm_control tasks).

- ``lqr``: the paper's baseline, LQR gains for upright standing aimed at the paper's desired state for the push
  (``feedback.lqr_controller``).
- ``lqr_upright``: the same gains, always aimed upright.
- ``table``: desired state and gains looked up in the push table for the (known) push (``control.table``).
- ``online``: the push estimated online by the EKF bank, then looked up (``control.online``).
- ``trajectory``: the stored optimal recovery for the (known) push tracked by its time-varying LQR, then the LQR at
  its final posture (``control.trajectory``).

Each builder takes the model and the push the case will see (the ``table`` controller reads it as an oracle; the
``online`` one must not) and returns a batched controller for one case.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mjbalance.control.feedback import lqr_controller, lqr_upright_controller
from mjbalance.control.online import online_controller
from mjbalance.control.table import table_controller
from mjbalance.control.trajectory import trajectory_controller
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PushLike
from mjbalance.core.sim import Controller
from mjbalance.errors import MjBalanceError

ControllerBuilder = Callable[..., Controller]

CONTROLLERS: dict[str, ControllerBuilder] = {
    "lqr": lqr_controller,
    "lqr_upright": lqr_upright_controller,
    "table": table_controller,
    "online": online_controller,
    "trajectory": trajectory_controller,
}


def controller_names() -> tuple[str, ...]:
    """The registered controller names."""
    return tuple(CONTROLLERS)


def make_controller(name: str, bm: BalanceModel, push: PushLike | None = None, **options: Any) -> Controller:
    """Build the named controller for one case of ``bm`` under ``push``."""
    if name not in CONTROLLERS:
        raise MjBalanceError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name](bm, push, **options)
