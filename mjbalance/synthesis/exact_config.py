"""The exact-gradient optimizer's settings (``synthesis.exact``), apart from its NLP so that ``synthesis.optimize``
can record them without importing the optimizer."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from mjbalance.errors import MjBalanceError

STARTS: tuple[str, ...] = ("lqr", "previous", "bound_fit")
"""The gain sets the exact optimizer starts from: the paper's LQR, the previous entry, the fit to the bound."""


def _check(cfg: Any, label: str, positive: tuple[str, ...]) -> None:
    """The settings both optimizers share: an even sharpness >= 2, the ``positive`` fields finite and > 0 (a margin
    may be 0), the radius in (0, 1), known starts, at least one iteration."""
    if not (isinstance(cfg.sharpness, int) and cfg.sharpness >= 2 and cfg.sharpness % 2 == 0):
        raise MjBalanceError(f"{label} sharpness must be an even integer >= 2, got {cfg.sharpness!r}")
    for name in positive:
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v >= 0) or (name != "range_margin_rad" and v == 0):
            raise MjBalanceError(f"{label} {name} must be a finite number > 0 (margin >= 0), got {v!r}")
    if not 0 < cfg.nlp_radius < 1:
        raise MjBalanceError(f"{label} nlp_radius must be in (0, 1), got {cfg.nlp_radius!r}")
    bad = [s for s in cfg.starts if s not in STARTS]
    if bad or not cfg.starts or isinstance(cfg.starts, str):
        raise MjBalanceError(f"unknown {label} start(s) {bad or cfg.starts!r}; valid: {', '.join(STARTS)}")
    if cfg.max_iter < 1:
        raise MjBalanceError(f"{label} max_iter must be >= 1, got {cfg.max_iter}")


@dataclass(frozen=True)
class ExactConfig:
    """The NLP's settings (the cost, cases, horizon and verification are ``OptimizeConfig``'s).

    Attributes:
        sharpness: m of the smooth saturation u / (1 + (u / tau_max)^m)^(1/m) (even; larger is closer to the clip).
        range_margin_rad: how far inside every joint range the states stay (the verification's clip differs a
            little from the smooth saturation).
        rest_speed_rad_s, rest_angle_rad: at the horizon, the largest joint speed and distance from q*.
        stability: constrain the closed loop's spectral radius at q* below ``nlp_radius`` (Lyapunov equation).
        nlp_radius: that radius (below the verification's ``max_radius``, which MuJoCo's linearization checks).
        lyapunov_trace_max: the largest trace of P: closes the set of stable gains (P grows without bound as the
            radius nears ``nlp_radius``, so without it an optimum on that edge is not attained).
        gain_bound: bound on every scaled gain |K_ij / S_ij|.
        starts: the starts IPOPT runs from (``STARTS``); a start that does not exist for an entry is skipped.
        max_iter, tol: IPOPT's iteration limit and tolerance.
        ipopt_options: extra IPOPT options as (name, value) pairs.
    """

    sharpness: int = 16
    range_margin_rad: float = 1e-3
    rest_speed_rad_s: float = 0.05
    rest_angle_rad: float = 0.05
    stability: bool = True
    nlp_radius: float = 0.995
    lyapunov_trace_max: float = 1e4
    gain_bound: float = 20.0
    starts: tuple[str, ...] = STARTS
    max_iter: int = 1000
    tol: float = 1e-6
    ipopt_options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        _check(self, "exact", ("range_margin_rad", "rest_speed_rad_s", "rest_angle_rad", "gain_bound", "tol",
                               "lyapunov_trace_max"))  # fmt: skip

    def describe(self) -> dict:
        """JSON-ready settings."""
        d = asdict(self)
        d["starts"] = list(self.starts)
        d["ipopt_options"] = [list(o) for o in self.ipopt_options]
        return d


@dataclass(frozen=True)
class ShootingConfig:
    """The single-shooting optimizer's settings (``synthesis.shooting``; cost, cases and verification are
    ``OptimizeConfig``'s).

    Attributes:
        sharpness: m of the smooth saturation, as ``ExactConfig.sharpness``.
        range_margin_rad: how far inside every joint range the rolled-out states stay.
        rest_speed_rad_s: at the horizon, the RMS joint speed of every case at most this.
        nlp_radius: the closed loop's spectral radius at rest at most this (below the verification's ``max_radius``).
        gain_bound: bound on every scaled gain |K_ij / S_ij|.
        starts: the starts SLSQP runs from (``STARTS``); a start that does not exist for an entry is skipped.
        max_iter, ftol: SLSQP's iteration limit and tolerance (on the cost divided by its value at the start).
    """

    sharpness: int = 16
    range_margin_rad: float = 1e-3
    rest_speed_rad_s: float = 0.05
    nlp_radius: float = 0.995
    gain_bound: float = 20.0
    starts: tuple[str, ...] = STARTS
    max_iter: int = 150
    ftol: float = 1e-7

    def __post_init__(self) -> None:
        _check(self, "shooting", ("range_margin_rad", "rest_speed_rad_s", "gain_bound", "ftol"))

    def describe(self) -> dict:
        """JSON-ready settings."""
        d = asdict(self)
        d["starts"] = list(self.starts)
        return d
