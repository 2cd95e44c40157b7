"""Named tasks. ``register`` adds a factory; ``make`` builds a task by name.

A factory takes keyword options (``action_space``, ``episode_length``) and returns a ``Task``.
Users register their own jaxmarl-API environment in a few lines::

    from lvmarl.envs import register
    from lvmarl.envs.jaxmarl_adapter import JaxMarlTask
    register("mine/foo", lambda action_space="discrete", episode_length=None:
             JaxMarlTask("mine/foo", FooEnv(), episode_length or 100, discrete=True))
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lvmarl.envs.base import Task

_REGISTRY: dict[str, Callable[..., Task]] = {}


def register(name: str, factory: Callable[..., Task]) -> None:
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    _REGISTRY[name] = factory


def available() -> tuple[str, ...]:
    _register_builtin()
    return tuple(sorted(_REGISTRY))


def make(name: str, **options: Any) -> Task:
    """Build the task ``name``; an unknown name raises ValueError listing the valid ones."""
    _register_builtin()
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; valid choices: {', '.join(available())}")
    return _REGISTRY[name](**options)


_BUILTIN_DONE = False


def _register_builtin() -> None:
    global _BUILTIN_DONE
    if _BUILTIN_DONE:
        return
    _BUILTIN_DONE = True
    from lvmarl.envs import mpe

    for scenario in mpe.SCENARIOS:
        register(
            f"mpe/{scenario}",
            lambda scenario=scenario, **options: mpe.make_mpe(scenario, **options),
        )
