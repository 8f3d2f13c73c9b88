"""Every number the paper (Xing & Liu, 2011) states that the suite compares against, once.

The suite's own conventions (MJCF names, paths) live in ``constants``; the paper's timing and cost weights, which the
simulation uses, are re-exported there from here.
"""

from __future__ import annotations

CONTROL_PERIOD_S = 0.01
"""T: the controller's period and the cost's time step (eq. 3, 6, 9)."""
TORQUE_COST_WEIGHT = 0.02
"""Weight of squared torque relative to squared state error in the per-step cost."""
IMPULSE_DURATION_S = 0.1
"""Duration of an impulsive push, so force = impulse / 0.1 s."""
ANKLE_TORQUE_ASSUMED_NM = 50.0
"""The ankle torque the paper assumes never tilts the foot (+-50 N.m, section 2)."""

TABLE1_HEAD: dict[tuple[str, str], float] = {
    ("one_link", "impulse"): 10.0,
    ("two_link", "impulse"): 12.0,
    ("three_link", "impulse"): 14.0,
    ("four_link", "impulse"): 19.0,
    ("one_link", "constant"): 38.0,
    ("two_link", "constant"): 46.0,
    ("three_link", "constant"): 46.0,
    ("four_link", "constant"): 100.0,
}
"""Table 1: the optimized controller's largest push to the right at the head, (model, kind) -> N.s or N."""

TWO_LINK_CONSTANT_HEAD: dict[tuple[str, int], float] = {
    ("lqr", 1): 35.0,
    ("lqr", -1): 35.0,
    ("optimized", 1): 46.0,
    ("optimized", -1): 40.0,
}
"""Section 2.2: two_link constant pushes at the head, (controller, direction) -> N.

LQR holds [-35, 35] N, the optimized controller [-40, 46] N."""


def table1_value(model: str, controller: str, kind: str, direction: int) -> float | None:
    """The paper's figure for a Table 1 row (head push), or None where it gives none."""
    if model == "two_link" and kind == "constant":
        return TWO_LINK_CONSTANT_HEAD.get((controller, direction))
    if controller == "optimized" and direction == 1:
        return TABLE1_HEAD.get((model, kind))
    return None
