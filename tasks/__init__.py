"""mjbalance's humanoids as dm_control environments for push-recovery experiments.

In the style of ``dm_control.suite``::

    from mjbalance import tasks
    env = tasks.load("two_link", "impulse", task_kwargs={"random": 0, "size": (4.0, 8.0)})
    timestep = env.reset()

Models: ``one_link``, ``two_link``, ``three_link``, ``four_link``. Tasks (contact foot, and the pinned foot with the
``_pinned`` suffix): ``stand``, ``impulse``, ``constant``, ``varying`` (``stand_pinned``, ``impulse_pinned``, ...).
``ALL_TASKS`` lists every (model, task) pair. Task arguments (``task_kwargs``): ``time_limit`` (s), ``random`` (seed or
RandomState), ``size``, ``site``, ``direction``, ``start_s`` (a value, or a range / tuple drawn per episode),
``observe_push``, ``initial_angle_rad``, and for ``varying`` ``knot_interval_s``, ``n_knots``, ``reversals``.
Controllers as policies: ``mjbalance.tasks.policies``; a gymnasium view: ``mjbalance.tasks.gym_env``.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any

from mjbalance.media.gl import default_mujoco_gl

# Headless by default: dm_control picks its OpenGL backend at import (GLFW needs a display); the user's choice wins.
default_mujoco_gl()

from dm_control.rl import control  # noqa: E402
from dm_control.utils import containers  # noqa: E402

from mjbalance.constants import FOOT_VARIANTS, MODEL_NAMES  # noqa: E402
from mjbalance.errors import MjBalanceError  # noqa: E402

from .balance import (  # noqa: E402
    CONTROL_TIMESTEP_S,
    DEFAULT_STAND_LEAN_RAD,
    DEFAULT_START_RANGE_S,
    DEFAULT_TIME_LIMIT_S,
    PAPER_MAX_CONSTANT_N,
    PAPER_MAX_IMPULSE_NS,
    BalanceTask,
    Physics,
    PushRanges,
    make_environment,
    reward_cost_scale,
    reward_from_cost,
    step_cost,
)

__all__ = [
    "ALL_TASKS",
    "CONTROL_TIMESTEP_S",
    "SUITES",
    "TASKS_BY_MODEL",
    "TASK_KINDS",
    "BalanceTask",
    "Physics",
    "PushRanges",
    "load",
    "make_environment",
    "reward_cost_scale",
    "reward_from_cost",
    "step_cost",
]

TASK_KINDS: tuple[str, ...] = ("stand", "impulse", "constant", "varying")


def stand(
    model: str,
    foot: str,
    time_limit: float = DEFAULT_TIME_LIMIT_S,
    random: Any = None,
    environment_kwargs: dict | None = None,
    initial_angle_rad: float = DEFAULT_STAND_LEAN_RAD,
    observe_push: bool = False,
) -> control.Environment:
    """No push: stand upright from a small random lean (each joint within +-``initial_angle_rad``)."""
    return make_environment(
        model, foot, PushRanges("none"), time_limit, random, environment_kwargs, observe_push, initial_angle_rad
    )


def impulse(
    model: str,
    foot: str,
    time_limit: float = DEFAULT_TIME_LIMIT_S,
    random: Any = None,
    environment_kwargs: dict | None = None,
    size: float | tuple[float, float] | None = None,
    site: str | tuple[str, ...] = "head",
    direction: int | tuple[int, ...] = (1, -1),
    start_s: float | tuple[float, float] = DEFAULT_START_RANGE_S,
    duration_s: float = 0.1,
    observe_push: bool = False,
    initial_angle_rad: float = 0.0,
) -> control.Environment:
    """One impulsive push (``duration_s`` long) per episode.

    Default ranges: size uniform in [0, the paper's Table 1 maximum at the head] N.s, direction +1 or -1, at the
    head, starting uniformly in ``DEFAULT_START_RANGE_S``.
    """
    size = (0.0, PAPER_MAX_IMPULSE_NS[model]) if size is None else size
    ranges = PushRanges("impulse", size, site, direction, start_s, duration_s)
    return make_environment(
        model, foot, ranges, time_limit, random, environment_kwargs, observe_push, initial_angle_rad
    )


def constant(
    model: str,
    foot: str,
    time_limit: float = DEFAULT_TIME_LIMIT_S,
    random: Any = None,
    environment_kwargs: dict | None = None,
    size: float | tuple[float, float] | None = None,
    site: str | tuple[str, ...] = "head",
    direction: int | tuple[int, ...] = (1, -1),
    start_s: float | tuple[float, float] = DEFAULT_START_RANGE_S,
    observe_push: bool = False,
    initial_angle_rad: float = 0.0,
) -> control.Environment:
    """A constant push from ``start_s`` to the end of the episode.

    Default ranges: size uniform in [0, the paper's Table 1 maximum at the head] N, direction +1 or -1, at the head.
    """
    size = (0.0, PAPER_MAX_CONSTANT_N[model]) if size is None else size
    ranges = PushRanges("constant", size, site, direction, start_s)
    return make_environment(
        model, foot, ranges, time_limit, random, environment_kwargs, observe_push, initial_angle_rad
    )


def varying(
    model: str,
    foot: str,
    time_limit: float = DEFAULT_TIME_LIMIT_S,
    random: Any = None,
    environment_kwargs: dict | None = None,
    size: float | tuple[float, float] | None = None,
    site: str | tuple[str, ...] = "head",
    direction: int | tuple[int, ...] = (1, -1),
    start_s: float | tuple[float, float] = DEFAULT_START_RANGE_S,
    knot_interval_s: float = 0.25,
    n_knots: int = 6,
    reversals: bool = False,
    observe_push: bool = False,
    initial_angle_rad: float = 0.0,
) -> control.Environment:
    """A time-varying push (``PushProfile``): piecewise linear through ``n_knots`` random forces.

    The force is 0 at ``start_s``, then every ``knot_interval_s`` takes a value drawn uniformly from [0, peak]
    (or [-peak, peak] with ``reversals``) times ``direction``, and returns to 0 after the last knot. Default peak:
    uniform in [0, the paper's Table 1 constant-push maximum at the head] N.
    """
    size = (0.0, PAPER_MAX_CONSTANT_N[model]) if size is None else size
    ranges = PushRanges("varying", size, site, direction, start_s, 0.1, knot_interval_s, n_knots, reversals)
    return make_environment(
        model, foot, ranges, time_limit, random, environment_kwargs, observe_push, initial_angle_rad
    )


_FACTORIES: dict[str, Callable[..., control.Environment]] = {
    "stand": stand,
    "impulse": impulse,
    "constant": constant,
    "varying": varying,
}


def _bind(factory: Callable[..., control.Environment], model: str, foot: str) -> Callable[..., control.Environment]:
    """The factory of one model and foot, named like a dm_control task (``impulse``, ``impulse_pinned``)."""

    @functools.wraps(factory)
    def bound(**kwargs: Any) -> control.Environment:
        return factory(model, foot, **kwargs)

    bound.__name__ = factory.__name__ if foot == "contact" else f"{factory.__name__}_{foot}"
    params = list(inspect.signature(factory).parameters.values())[2:]
    bound.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    return bound


def _model_suite(model: str) -> containers.TaggedTasks:
    suite = containers.TaggedTasks()
    for foot in FOOT_VARIANTS:
        for kind, factory in _FACTORIES.items():
            tags = (foot, kind, "no_push" if kind == "stand" else "push")
            suite.add(*tags)(_bind(factory, model, foot))
    return suite


SUITES: dict[str, containers.TaggedTasks] = {model: _model_suite(model) for model in MODEL_NAMES}
"""Per model, its tasks registered with ``containers.TaggedTasks`` (tags: contact/pinned, the kind, push/no_push)."""

ALL_TASKS: tuple[tuple[str, str], ...] = tuple((model, task) for model in MODEL_NAMES for task in SUITES[model])
"""Every (model, task) pair."""

TASKS_BY_MODEL: dict[str, tuple[str, ...]] = {model: tuple(SUITES[model]) for model in MODEL_NAMES}


def tagged(tag: str) -> tuple[tuple[str, str], ...]:
    """The (model, task) pairs with a tag (``contact``, ``pinned``, ``push``, ``no_push``, or a kind)."""
    return tuple((model, task) for model in MODEL_NAMES for task in SUITES[model].tagged(tag))


def load(
    model: str,
    task: str,
    task_kwargs: dict[str, Any] | None = None,
    environment_kwargs: dict[str, Any] | None = None,
) -> control.Environment:
    """The environment of a model and task (like ``dm_control.suite.load``).

    Args:
        model: ``one_link``, ``two_link``, ``three_link`` or ``four_link``.
        task: one of ``TASKS_BY_MODEL[model]``.
        task_kwargs: the task's arguments (``random``, ``time_limit``, push ranges ...).
        environment_kwargs: passed to ``control.Environment`` (``control_timestep`` defaults to 0.01 s).
    """
    if model not in SUITES:
        raise MjBalanceError(f"unknown model {model!r}; valid: {', '.join(SUITES)}")
    if task not in SUITES[model]:
        raise MjBalanceError(f"unknown task {task!r} for {model}; valid: {', '.join(SUITES[model])}")
    factory = SUITES[model][task]
    kwargs = dict(task_kwargs or {})
    valid = [p for p in inspect.signature(factory).parameters if p != "environment_kwargs"]
    unknown = sorted(set(kwargs) - set(valid))
    if unknown:
        raise MjBalanceError(f"unknown argument(s) {', '.join(unknown)} for task {task}; valid: {', '.join(valid)}")
    if environment_kwargs is not None:
        kwargs["environment_kwargs"] = environment_kwargs
    return factory(**kwargs)
