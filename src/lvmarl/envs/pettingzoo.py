"""Any PettingZoo ``ParallelEnv`` as a host task (docs/pettingzoo.md).

- ``register_pettingzoo``: probe one environment for the static layout and register the
  ``HostTask`` under a name, for ``lvmarl.envs.make`` and ``lvmarl train env=<name>``.
- ``ParallelEnvAdapter``, ``pettingzoo_task``, ``simple_spread_env`` and the rest: the adapter
  (``lvmarl.envs.pettingzoo_adapter``). It lives in a module of its own because the registry
  builds on it (``pettingzoo/mpe2_simple_spread``, a user's ``pettingzoo:`` name), while
  ``register_pettingzoo`` builds on the registry: imports go one way.

``env_fn`` builds one fresh environment with no arguments. It travels inside the task's
``make_env`` to worker processes, so it must be picklable: a module-level function or a
``functools.partial`` of one (not a lambda, not a function defined inside another).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lvmarl.envs.host import HostTask
from lvmarl.envs.pettingzoo_adapter import (
    GLOBAL_STATES,
    INSTALL_HINT,
    MPE2_SPREAD,
    REWARDS,
    ParallelEnvAdapter,
    check_options,
    mpe2_simple_spread_task,
    pettingzoo_task,
    simple_spread_env,
    with_episode_length,
)
from lvmarl.envs.registry import register


def register_pettingzoo(
    name: str,
    env_fn: Callable[[], Any],
    *,
    discrete: bool | None = None,
    reward: str = "sum",
    global_state: str = "auto",
    episode_length: int | None = None,
    clip_actions: bool = False,
) -> HostTask:
    """Register ``env_fn`` (a picklable () -> ParallelEnv) as the env ``name``.

    Probes one environment now (see ``pettingzoo_task``) and registers a factory
    ``(action_space="default", episode_length=None, obs_mode="default", obsk=1) -> HostTask``
    so that ``lvmarl.envs.make(name)`` and ``lvmarl train env=<name>`` find it. Returns the
    probed task.
    """
    task = pettingzoo_task(
        name,
        env_fn,
        discrete=discrete,
        reward=reward,
        global_state=global_state,
        episode_length=episode_length,
        clip_actions=clip_actions,
    )

    def factory(
        action_space: str = "default",
        episode_length: int | None = None,
        obs_mode: str = "default",
        obsk: int = 1,
    ) -> HostTask:
        check_options(task, action_space, obs_mode, obsk)
        return with_episode_length(task, episode_length)

    register(name, factory)
    return task


__all__ = [
    "GLOBAL_STATES",
    "INSTALL_HINT",
    "MPE2_SPREAD",
    "REWARDS",
    "ParallelEnvAdapter",
    "check_options",
    "mpe2_simple_spread_task",
    "pettingzoo_task",
    "register_pettingzoo",
    "simple_spread_env",
    "with_episode_length",
]
