"""mjbalance's controllers as policies: callables from a ``TimeStep`` to an action (joint torques).

One loop runs either an agent or a controller::

    env = tasks.load("one_link", "impulse", task_kwargs={"random": 0})
    policy = ControllerPolicy(env, "lqr")
    episode = run_episode(env, policy)

``ControllerPolicy`` wraps ``mjbalance.control.registry.make_controller(name, bm, push, ...)``: at each episode's first
step it builds the controller for the episode's push (``env.task.push``; the ``table`` controller reads it as an
oracle, the ``online`` one must not), then feeds it the observed joint angles and velocities.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import dm_env
import numpy as np
from dm_control.rl import control

from mjbalance.control.registry import make_controller
from mjbalance.core.sim import Controller, controller_view

from .balance import CONTROL_TIMESTEP_S, BalanceTask, Physics


def _task_and_physics(env: control.Environment) -> tuple[BalanceTask, Physics]:
    task, physics = env.task, env.physics
    if not isinstance(task, BalanceTask) or not isinstance(physics, Physics):
        raise TypeError("policies need an mjbalance.tasks environment (BalanceTask on tasks.Physics)")
    return task, physics


class ControllerPolicy:
    """A named mjbalance controller (``lqr``, ``table``, ``online``) as a policy for one environment."""

    def __init__(self, env: control.Environment, name: str = "lqr", **options: Any) -> None:
        """Args:
        env: an ``mjbalance.tasks`` environment (its model and the episode's push build the controller).
        name: the controller's registered name.
        options: passed to the controller's builder.
        """
        self._task, self._physics = _task_and_physics(env)
        self.name = name
        self._options = options
        self._controller: Controller | None = None
        self._step = 0
        self._limit = self._physics.balance_model.torque_limit_nm

    @property
    def controller(self) -> Controller | None:
        """The controller of the current episode (built at its first step)."""
        return self._controller

    def __call__(self, timestep: dm_env.TimeStep) -> np.ndarray:
        if timestep.first() or self._controller is None:
            bm = self._physics.balance_model
            self._controller = make_controller(self.name, bm, self._task.push, **self._options)
            self._controller.reset(1)
            self._step = 0
        obs = timestep.observation
        q, qd = controller_view(  # what core.sim shows the controller
            self._physics.balance_model,
            self._controller,
            np.asarray(obs["joint_angles"], dtype=float)[None],
            np.asarray(obs["joint_velocities"], dtype=float)[None],
            np.asarray(self._physics.data.qpos)[None],
            np.asarray(self._physics.data.qvel)[None],
        )
        tau = np.asarray(self._controller.torques(self._step * CONTROL_TIMESTEP_S, q, qd), dtype=float)[0]
        self._step += 1
        return np.clip(np.nan_to_num(tau), -self._limit, self._limit)


class ZeroPolicy:
    """Zero torque at every joint (the passive robot)."""

    def __init__(self, env: control.Environment) -> None:
        self._n = env.action_spec().shape[0]

    def __call__(self, timestep: dm_env.TimeStep) -> np.ndarray:
        return np.zeros(self._n)


class RandomPolicy:
    """Torques drawn uniformly within ``scale`` times the torque limits (for smoke tests and baselines)."""

    def __init__(self, env: control.Environment, seed: int | None = None, scale: float = 1.0) -> None:
        spec = env.action_spec()
        self._low, self._high = scale * spec.minimum, scale * spec.maximum
        self._random = np.random.RandomState(seed)

    def __call__(self, timestep: dm_env.TimeStep) -> np.ndarray:
        return self._random.uniform(self._low, self._high)


@dataclass
class Episode:
    """One episode's record.

    Attributes:
        rewards, discounts: per step (the discount of the last step is 0 after a fall).
        observations: the observation dicts, the first one included (steps + 1).
        actions: the actions taken.
        fail_reason: why the robot fell (``mjbalance.core.sim``'s reasons), None if it stood to the time limit.
        mujoco_warnings: the MuJoCo warnings the episode raised, by kind (``{}`` for none).
    """

    rewards: np.ndarray
    discounts: np.ndarray
    observations: list[dict[str, np.ndarray]]
    actions: np.ndarray
    fail_reason: str | None
    mujoco_warnings: dict[str, int] = field(default_factory=dict)

    @property
    def fell(self) -> bool:
        return self.fail_reason is not None

    @property
    def total_reward(self) -> float:
        return float(np.sum(self.rewards))

    @property
    def n_steps(self) -> int:
        return len(self.rewards)


def run_episode(env: control.Environment, policy: Any, max_steps: int | None = None) -> Episode:
    """Reset ``env`` and run ``policy`` (any callable TimeStep -> action) until the episode ends or ``max_steps``."""
    timestep = env.reset()
    observations = [dict(timestep.observation)]
    rewards: list[float] = []
    discounts: list[float] = []
    actions: list[np.ndarray] = []
    while not timestep.last() and (max_steps is None or len(rewards) < max_steps):
        action = policy(timestep)
        timestep = env.step(action)
        actions.append(np.asarray(action, dtype=float))
        rewards.append(timestep.reward)
        discounts.append(timestep.discount)
        observations.append(dict(timestep.observation))
    task = env.task
    return Episode(
        rewards=np.asarray(rewards, dtype=float),
        discounts=np.asarray(discounts, dtype=float),
        observations=observations,
        actions=np.asarray(actions, dtype=float).reshape(len(actions), -1),
        fail_reason=getattr(task, "fail_reason", None),
        mujoco_warnings=env.physics.warning_counts() if hasattr(env.physics, "warning_counts") else {},
    )
