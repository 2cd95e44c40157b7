"""Named tasks. ``register`` adds a factory; ``make`` builds a task by name.

A factory takes keyword options (``action_space``, ``episode_length``) and returns a ``Task``
(or a ``HostTask``, stepped from Python, such as the ``mamujoco/...`` family).
Users register their own jaxmarl-API environment in a few lines::

    from lvmarl.envs import register
    from lvmarl.envs.jaxmarl_adapter import JaxMarlTask
    register("mine/foo", lambda action_space="discrete", episode_length=None:
             JaxMarlTask("mine/foo", FooEnv(), episode_length or 100, discrete=True))

A PettingZoo environment needs no registration: ``pettingzoo:MODULE:FACTORY`` names its
factory, and the ``lvmarl.envs`` entry points of installed packages add names of their own
(``user_envs.py``). Registered names come first.

The registry imports the environment modules, never the other way round. Those that import
jaxmarl (``mpe``, ``majority``, ``smax``) are imported when a name first needs them: jaxmarl's
modules take seconds to import, and listing the SMAX maps imports jaxmarl's SMAX (0.7 s).
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any

from lvmarl.envs import mamujoco, pettingzoo_adapter, user_envs
from lvmarl.envs.base import Task

_REGISTRY: dict[str, Callable[..., Task]] = {}
# "prefix/<param>" -> factory(suffix, **options), for parameterized families like majority/8.
_FAMILIES: dict[str, Callable[..., Task]] = {}
# Names of tasks that cannot be built, with the one-line reason (and what stands in for them).
_UNAVAILABLE: dict[str, str] = {}


def register(name: str, factory: Callable[..., Task]) -> None:
    """Add the task ``name``, built by ``factory(**options)``; a name that is taken (a built-in
    SMAX map's included) is a ValueError."""
    if name.startswith("smax/"):
        _register_smax()  # so that a built-in map's name is refused here, not later
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    _REGISTRY[name] = factory


def register_unavailable(name: str, reason: str) -> None:
    """A known name that cannot be built (say, a map the simulator cannot express): ``make``
    raises ValueError(reason); ``available`` does not list it."""
    _UNAVAILABLE[name] = reason


def register_family(pattern: str, factory: Callable[..., Task]) -> None:
    """Register ``prefix/<param>`` names; ``factory(param_text, **options)`` builds one."""
    _FAMILIES[pattern] = factory


def available() -> tuple[str, ...]:
    """Every name ``make`` knows: the registered ones, the families' patterns and the
    entry points' names."""
    _register_builtin()
    _register_smax()
    names = tuple(sorted(_REGISTRY)) + tuple(sorted(_FAMILIES))
    return names + tuple(sorted(_entry_points()))


@functools.cache
def _entry_points() -> dict[str, str]:
    """The ``lvmarl.envs`` entry points whose names are not taken by a registered task or one
    of lvmarl's families (those are left out, with a warning), name -> ``module:attribute``;
    read once per process."""
    _register_builtin()
    points = user_envs.entry_points()
    # smax/ names are lvmarl's too (registered later: listing them imports jaxmarl's SMAX)
    for name in [n for n in points if _registered(n) or n.startswith("smax/")]:
        warnings.warn(
            f"lvmarl: the entry point {name} = {points.pop(name)} is left out: {name} is "
            "taken by lvmarl's own tasks",
            stacklevel=2,
        )
    return points


def _user_reference(name: str) -> Any:
    """The ``user_envs.EnvReference`` that ``name`` makes (None: it makes none); a malformed
    ``pettingzoo:`` name or option is a ValueError."""
    if user_envs.is_reference(name):
        return user_envs.parse(name)
    return user_envs.entry_point_reference(name, _entry_points())


def _registered(name: str) -> bool:
    return name in _REGISTRY or name in _UNAVAILABLE or _family(name) is not None


def _lookup(name: str) -> bool:
    """Whether ``name`` is registered, registering the built-in tasks first (the SMAX maps only
    when the name is neither found without them nor a user's PettingZoo name: listing them
    imports jaxmarl's SMAX, 0.7 s)."""
    _register_builtin()
    if not _registered(name) and not _is_user_name(name):
        _register_smax()
    return _registered(name)


def _is_user_name(name: str) -> bool:
    """A ``pettingzoo:`` name (checked when it is built) or an entry point's name, with options
    or not."""
    return user_envs.is_reference(name) or name.split(":")[0] in _entry_points()


def is_known(name: str) -> bool:
    """Whether ``make`` may build ``name``: a registered name or a user's PettingZoo name."""
    return _lookup(name) or _is_user_name(name)


def is_builtin(name: str) -> bool:
    """Whether ``name`` is one of lvmarl's own tasks (not registered by a user)."""
    _lookup(name)
    family = _family(name)
    return name in _BUILTIN_NAMES or (family is not None and family[0] in _BUILTIN_FAMILIES)


def _family(name: str) -> tuple[Callable[..., Task], str] | None:
    for pattern, factory in _FAMILIES.items():
        prefix = pattern.split("<", 1)[0]
        if name.startswith(prefix) and len(name) > len(prefix):
            return factory, name[len(prefix) :]
    return None


def make(name: str, **options: Any) -> Task:
    """Build the task ``name``; an unknown name raises ValueError listing the valid ones."""
    _lookup(name)
    if name in _UNAVAILABLE:
        raise ValueError(_UNAVAILABLE[name])
    if name in _REGISTRY:
        return _REGISTRY[name](**options)
    family = _family(name)
    if family is None:
        reference = _user_reference(name)
        if reference is not None:
            return user_envs.make_task(reference, **options)
        raise ValueError(
            f"unknown env {name!r}; valid choices: {', '.join(available())}, or a PettingZoo "
            "ParallelEnv's factory as pettingzoo:MODULE:FACTORY"
        )
    factory, suffix = family
    return factory(suffix, **options)


_BUILTIN_DONE = False
_SMAX_DONE = False
_BUILTIN_NAMES: set[str] = set()
_BUILTIN_FAMILIES: set[Callable[..., Task]] = set()


def _register_builtin() -> None:
    global _BUILTIN_DONE
    if _BUILTIN_DONE:
        return
    _BUILTIN_DONE = True
    before = set(_REGISTRY) | set(_UNAVAILABLE)
    _register_builtin_tasks()
    _BUILTIN_NAMES.update((set(_REGISTRY) | set(_UNAVAILABLE)) - before)
    _BUILTIN_FAMILIES.update(_FAMILIES.values())


def _register_builtin_tasks() -> None:
    from lvmarl.envs import mpe

    for scenario in mpe.SCENARIOS:
        register(
            f"mpe/{scenario}",
            lambda scenario=scenario, **options: mpe.make_mpe(scenario, **options),
        )
    register_family("majority/<2N>", _majority_factory)
    # a HostTask, stepped from Python; the mujoco extra is imported when one is built
    register_family("mamujoco/<Task>-<conf>", mamujoco.make_mamujoco)
    # pettingzoo and mpe2 (the "pettingzoo" extra) are imported when the task is built
    register("pettingzoo/mpe2_simple_spread", pettingzoo_adapter.mpe2_simple_spread_task)


def _register_smax() -> None:
    global _SMAX_DONE
    if _SMAX_DONE:
        return
    _SMAX_DONE = True
    from lvmarl.envs import smax

    for map_name in smax.maps():
        register(
            f"smax/{map_name}",
            lambda map_name=map_name, **options: smax.make_smax(map_name, **options),
        )
        _BUILTIN_NAMES.add(f"smax/{map_name}")
    for map_name, reason in smax.UNAVAILABLE.items():
        register_unavailable(f"smax/{map_name}", reason)
        _BUILTIN_NAMES.add(f"smax/{map_name}")


def _majority_factory(suffix: str, **options: Any) -> Task:
    from lvmarl.envs import majority

    if not suffix.isdigit() or int(suffix) < 2 or int(suffix) % 2:
        raise ValueError(f"unknown env 'majority/{suffix}'; the agent count must be even and >= 2")
    return majority.make_majority(int(suffix), **options)
