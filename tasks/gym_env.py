"""A gymnasium view of an ``mjbalance.tasks`` environment, through shimmy (``pip install 'mjbalance[gym]'``).

    from mjbalance.tasks.gym_env import make_gym_env
    env = make_gym_env("one_link", "impulse", render_mode="rgb_array")
    obs, info = env.reset(seed=0)

Observations are a ``gymnasium.spaces.Dict`` of the dm_control observation arrays; actions a ``Box`` within the
torque limits. ``reset(seed=...)`` reseeds the task's ``random`` (the push draws). Rendering uses the ``side`` camera.
"""

from __future__ import annotations

from typing import Any

from mjbalance.constants import SIDE_CAMERA
from mjbalance.errors import MjBalanceError

from . import load

DEFAULT_RENDER_SIZE_PX = (240, 320)
"""(height, width) of a rendered frame."""


def make_gym_env(
    model: str,
    task: str,
    task_kwargs: dict[str, Any] | None = None,
    environment_kwargs: dict[str, Any] | None = None,
    render_mode: str | None = None,
    render_kwargs: dict[str, Any] | None = None,
) -> Any:
    """``shimmy.DmControlCompatibilityV0`` around ``mjbalance.tasks.load(model, task, ...)``."""
    try:
        from shimmy.dm_control_compatibility import DmControlCompatibilityV0
    except ImportError as e:
        raise MjBalanceError("the gymnasium view needs shimmy and gymnasium: pip install 'mjbalance[gym]'") from e
    height, width = DEFAULT_RENDER_SIZE_PX
    kwargs = {"camera_id": SIDE_CAMERA, "height": height, "width": width, **(render_kwargs or {})}
    env = load(model, task, task_kwargs=task_kwargs, environment_kwargs=environment_kwargs)
    return DmControlCompatibilityV0(env, render_mode=render_mode, render_kwargs=kwargs)
