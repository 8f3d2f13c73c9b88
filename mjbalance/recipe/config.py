"""What the recipe builds: which models, pushes and chains, with which optimizer, and which stages."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError

if TYPE_CHECKING:
    from mjbalance.synthesis.trajectory import TrajectoryConfig

LIBRARY_FRACTIONS: tuple[float, ...] = (0.02, 0.03, 0.05, 0.08, 0.12, 0.17, 0.25, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6,
                                       0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 0.97)  # fmt: skip
"""The trajectory entries' sizes as fractions of the bound: geometric to 0.35, then every 0.05, and 0.97 (an entry's
basin below reaches 10-30 % on three and four links, so the max push's 1 % grid needs them this close)."""
STAGES: tuple[str, ...] = ("paper", "bounds", "trajectory", "late", "contact", "table1", "videos")
"""Every stage, in dependency order: the paper's entries (push tables), the physical bounds (their chest rows and the
controller start read the tables), the trajectory entries (sizes as fractions of the bounds), the late entries (they
extend the tables' pinned head constant chains), the contact-validity file (the tables' gains on the real foot),
Table 1's stored answers (tables and bounds), the showcase videos (Table 1's maxima)."""


@dataclass(frozen=True)
class ChainGroup:
    """Frontier chains (``synthesis.sweep``) of one resolution: every model x ``feet`` x ``sites`` x the recipe's
    kinds and directions.

    Attributes:
        feet: foot variants (``pinned``, ``contact``).
        sites: push sites (``head``, ``chest``).
        resolution: the frontier bisection stops when the gap is below this fraction of the size.
    """

    feet: tuple[str, ...]
    sites: tuple[str, ...]
    resolution: float

    def __post_init__(self) -> None:
        bad = [f for f in self.feet if f not in C.FOOT_VARIANTS]
        if bad or not self.feet:
            raise MjBalanceError(f"unknown foot variant(s) {bad or self.feet!r}; valid: {', '.join(C.FOOT_VARIANTS)}")
        if not self.sites:
            raise MjBalanceError("a chain group needs at least one push site")
        if not 0 < self.resolution < 1:
            raise MjBalanceError(f"chain resolution must be a fraction in (0, 1), got {self.resolution!r}")


@dataclass(frozen=True)
class RecipeConfig:
    """The recipe.

    Attributes:
        models: the models built (every stage restricts itself to them).
        kinds, directions: the pushes of every chain (``impulse``/``constant``; +1: toward +x).
        chains: the chain groups of the ``paper`` stage, in order (the pinned head chains first: Table 1 reads them).
        optimize: ``synthesis.optimize.OptimizeConfig`` settings of every entry, as (name, value) pairs.
        trajectory_fractions: per push kind, the trajectory entries' sizes as fractions of the row's bound (pinned
            foot, head, every model and direction); empty: none.
        trajectory_reserve: the trajectory entries' (torque fraction, range margin in rad) left to the tracker.
        late_directions: directions of the late entries (pinned foot, head, multi-link models).
        stages: the stages to run (a subset of ``STAGES``; run in ``STAGES`` order).
        workers: processes (or Ray tasks) for the chains and the bounds.
        backend: ``local`` (a process pool) or ``ray``.
    """

    models: tuple[str, ...] = C.MODEL_NAMES
    kinds: tuple[str, ...] = ("impulse", "constant")
    directions: tuple[int, ...] = (1, -1)
    chains: tuple[ChainGroup, ...] = (
        ChainGroup(("pinned",), ("head",), 0.01),
        ChainGroup(("contact",), ("head",), 0.05),
        ChainGroup(("pinned", "contact"), ("chest",), 0.05),
    )
    optimize: tuple[tuple[str, Any], ...] = (("optimizer", "exact"),)
    trajectory_fractions: tuple[tuple[str, tuple[float, ...]], ...] = (
        ("impulse", LIBRARY_FRACTIONS),
        ("constant", LIBRARY_FRACTIONS),
    )
    trajectory_reserve: tuple[float, float] = (0.02, 0.01)
    late_directions: tuple[int, ...] = (1, -1)
    stages: tuple[str, ...] = STAGES
    workers: int = 2
    backend: str = "local"

    def __post_init__(self) -> None:
        from mjbalance.synthesis.optimize import OptimizeConfig

        bad = [m for m in self.models if m not in C.MODEL_NAMES]
        if bad or not self.models:
            raise MjBalanceError(f"unknown model(s) {bad or self.models!r}; valid: {', '.join(C.MODEL_NAMES)}")
        if any(k not in ("impulse", "constant") for k in self.kinds) or not self.kinds:
            raise MjBalanceError(f"push kinds must be impulse and/or constant, got {self.kinds!r}")
        if any(d not in (1, -1) for d in (*self.directions, *self.late_directions)) or not self.directions:
            raise MjBalanceError(f"directions must be +1 and/or -1, got {self.directions!r}, {self.late_directions!r}")
        bad = [s for s in self.stages if s not in STAGES]
        if bad or not self.stages:
            raise MjBalanceError(f"unknown stage(s) {bad or self.stages!r}; valid: {', '.join(STAGES)}")
        if "videos" in self.stages and set(self.models) != set(C.MODEL_NAMES):
            raise MjBalanceError("the videos stage shows every model: build all four, or leave it out (--stages)")
        if self.workers < 1:
            raise MjBalanceError(f"workers must be >= 1, got {self.workers}")
        if self.backend not in ("local", "ray"):
            raise MjBalanceError(f"unknown backend {self.backend!r}; valid: local, ray")
        OptimizeConfig(**dict(self.optimize))  # bad optimizer settings refused before any work
        for kind, fractions in self.trajectory_fractions:
            if kind not in ("impulse", "constant") or not all(0 < f <= 1 for f in fractions):
                raise MjBalanceError(f"trajectory fractions: a push kind and fractions in (0, 1], got {kind!r} "
                                     f"{fractions!r}")  # fmt: skip
        self.trajectory_config()  # a bad reserve refused here

    def trajectory_config(self) -> TrajectoryConfig:
        """The trajectory entries' settings (``synthesis.trajectory``), with the recipe's reserve."""
        from mjbalance.synthesis.trajectory import TrajectoryConfig

        torque, range_rad = self.trajectory_reserve
        return TrajectoryConfig(torque_reserve=torque, range_reserve_rad=range_rad)

    @property
    def ordered_stages(self) -> tuple[str, ...]:
        return tuple(s for s in STAGES if s in self.stages)

    def describe(self) -> dict[str, Any]:
        """Everything that decides the outputs (not ``workers`` or ``backend``: the results do not depend on them)."""
        d = asdict(self)
        for k in ("workers", "backend", "stages"):
            d.pop(k)
        d["optimize"] = {k: v for k, v in self.optimize}
        d["trajectory"] = self.trajectory_config().settings()
        return d

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.describe(), sort_keys=True).encode()).hexdigest()[:16]


SHIPPED_RECIPE = RecipeConfig()
"""The recipe of the shipped data."""
