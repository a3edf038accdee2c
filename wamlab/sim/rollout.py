"""The one episode loop of wamlab: :func:`rollout` steps an env with an actor and calls hooks.

Every closed loop goes through it: closed-loop evaluation (``wamlab.evaluate``, a policy
or the scripted expert behind a :class:`~wamlab.sim.env.WamEnv`), RISE's subtask
sequencing (``wamlab.models.rise.transitions``), dataset collection
(``wamlab.data.collect``) and the scripted experts' episodes
(``wamlab.sim.experts.run_episode``), the last two on a bare
:class:`~wamlab.sim.world.World` seen through :class:`WorldStepper`.

One iteration, in this order::

    hooks.before_act(env, obs, info)           # the frame the action is chosen from
    action = actor.act(env, obs, info)         # None: the env's autopilot acts
    (check_finite: a non-finite action ends the episode with an error, unstepped)
    hooks.before_step(env, obs, action)
    obs, _, terminated, truncated, info = env.step(action)
    hooks.on_step(env, obs, info, action)
    stop on info["error"], on terminated / truncated, or ``settle_steps`` steps after
    the actor became ``finished`` (a scripted expert whose plan is over: objects settle)

``hooks.on_reset(env, obs, info)`` runs once before the first iteration and
``hooks.on_end(env, result)`` once after the last (not when a hook or the env raised).
The env must be reset, and the actor ready for its first action, before the call.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any, Protocol

import numpy as np

__all__ = ["SETTLE_STEPS", "Actor", "RolloutHooks", "RolloutResult", "WorldStepper", "rollout"]

SETTLE_STEPS = 5  # steps after the scripted expert's plan is over, so that released objects come to rest


class Actor(Protocol):
    """What picks the actions: ``act(env, obs, info)``; ``finished`` (optional, default
    False) turns True when its plan is over."""

    def act(self, env: Any, obs: Any, info: Any) -> Any: ...


class RolloutHooks:
    """Hook points of :func:`rollout` (each a no-op here; subclasses override what they need)."""

    def on_reset(self, env: Any, obs: Any, info: Any) -> None:
        """Once, before the first action."""

    def before_act(self, env: Any, obs: Any, info: Any) -> None:
        """Before the actor picks each action."""

    def before_step(self, env: Any, obs: Any, action: Any) -> None:
        """After the action was picked (and checked), before the env steps with it."""

    def on_step(self, env: Any, obs: Any, info: Any, action: Any) -> None:
        """After each env step (``obs``, ``info``: the step's new observation and info)."""

    def on_end(self, env: Any, result: RolloutResult) -> None:
        """Once, after the last step."""


@dataclasses.dataclass
class RolloutResult:
    """How an episode loop ended.

    Attributes:
        steps: env steps taken.
        error: why the episode was cut short (a non-finite action, the env's
            ``info["error"]``), or None.
        terminated, truncated: the last step's flags.
        settled: the loop stopped ``settle_steps`` steps after the actor finished.
        obs, info: the last observation and info.
    """

    steps: int
    error: str | None
    terminated: bool
    truncated: bool
    settled: bool
    obs: Any = None
    info: Any = None


def rollout(env: Any, actor: Actor, hooks: Iterable[RolloutHooks] = (), *, obs: Any = None,
            info: Any = None, settle_steps: int = SETTLE_STEPS, check_finite: bool = False) -> RolloutResult:
    """Step ``env`` (already reset; ``obs``, ``info``: its reset output) with ``actor``
    until an error, ``terminated`` / ``truncated``, or ``settle_steps`` steps after
    ``actor.finished`` turned True (see the module docstring for the order of the calls).

    ``check_finite``: a policy's action with a NaN / inf ends the episode before the
    env steps, with the error ``"the policy produced a non-finite action at step N"``.
    """
    hooks = tuple(hooks)
    info = {} if info is None else info
    for hook in hooks:
        hook.on_reset(env, obs, info)
    steps, error, settle = 0, None, None
    terminated = truncated = False
    while True:
        for hook in hooks:
            hook.before_act(env, obs, info)
        action = actor.act(env, obs, info)
        if check_finite and action is not None and not np.isfinite(action).all():
            error = f"the policy produced a non-finite action at step {steps}"
            break
        for hook in hooks:
            hook.before_step(env, obs, action)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        for hook in hooks:
            hook.on_step(env, obs, info, action)
        if info.get("error"):
            error = str(info["error"])
            break
        if terminated or truncated:
            break
        if getattr(actor, "finished", False):
            settle = 0 if settle is None else settle + 1
            if settle >= settle_steps:
                break
    result = RolloutResult(steps=steps, error=error, terminated=bool(terminated), truncated=bool(truncated),
                           settled=settle is not None and settle >= settle_steps, obs=obs, info=info)
    for hook in hooks:
        hook.on_end(env, result)
    return result


class WorldStepper:
    """A bare :class:`~wamlab.sim.world.World` as an env of :func:`rollout`, without rendering.

    ``step(action)`` applies the robot's action (``World.apply_action``) or the human's
    ``(hand_targets, closure, command)`` (``World.apply_human``) and returns
    ``(None, 0.0, terminated, truncated, info)``: terminated on the task's success,
    truncated at ``limit`` control steps, ``info["error"]`` the divergence
    (``World.diverged``) unless ``check_divergence`` is False.
    """

    def __init__(self, world: Any, limit: int, *, check_divergence: bool = True) -> None:
        self.world = world
        self.limit = int(limit)
        self.check_divergence = check_divergence

    def step(self, action: Any) -> tuple[None, float, bool, bool, dict[str, Any]]:
        world = self.world
        if world.is_human:
            world.apply_human(*action)
        else:
            world.apply_action(action)
        error = world.diverged() if self.check_divergence else None
        return None, 0.0, bool(world.success()), world.steps >= self.limit, {"error": error}


class ExpertActor:
    """A scripted expert acting on the :class:`WorldStepper`'s world: the robot's action
    (``Expert.act``) or the human's targets (``Expert.act_human``); ``finished`` when its
    plan is over."""

    def __init__(self, expert: Any) -> None:
        self.expert = expert

    @property
    def finished(self) -> bool:
        return bool(self.expert.done)

    def act(self, env: WorldStepper, obs: Any, info: Any) -> Any:
        world = env.world
        return self.expert.act_human(world) if world.is_human else self.expert.act(world)


__all__ += ["ExpertActor"]
