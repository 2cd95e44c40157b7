"""A user's PettingZoo environment named on the command line (docs/pettingzoo.md).

Two kinds of names reach a factory of a ``ParallelEnv`` without a script:

- ``pettingzoo:MODULE:FACTORY``, such as ``pettingzoo:my_package.my_module:make_env``: the
  module is imported (from the current folder first, as ``python -m`` would, then the path)
  and ``FACTORY`` (a function or class, dotted names allowed) builds the environment;
- the name of an entry point in the group ``lvmarl.envs`` that an installed package declares
  (``tiny/spread = my_package.my_module:make_env``); ``lvmarl list`` shows these names.

Either may end in options, ``:key=value`` each (``pettingzoo:m:make_env:N=5:reward=shared``).
``reward``, ``global_state`` and ``clip_actions`` are the adapter's settings (as for
``register_pettingzoo``); every other option is a keyword argument of the factory. A value is
read as an integer, a float, true/false, none, or else a string. The name, options included,
is the task's name, so that ``config.yaml`` records it and a replay builds the same
environment.

Everything is checked when the task is built: a malformed name, a module that cannot be
imported, a missing attribute, a factory that fails or builds no ``ParallelEnv`` are each a
one-line ``ValueError``. The environments themselves are built by ``build_env``, a module-level
function of plain arguments, so the task's ``make_env`` pickles for worker processes, which
import the module again.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import os
import re
import sys
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from lvmarl.envs.pettingzoo_adapter import (
    INSTALL_HINT,
    check_options,
    pettingzoo_task,
    with_episode_length,
)

PREFIX = "pettingzoo:"
ENTRY_POINT_GROUP = "lvmarl.envs"
# Options that set the adapter up (``pettingzoo_task``) instead of reaching the factory.
ADAPTER_OPTIONS = ("reward", "global_state", "clip_actions")
FORM = "pettingzoo:MODULE:FACTORY[:key=value...]"
_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*\Z")
_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


@dataclass(frozen=True)
class EnvReference:
    """A parsed name: the factory ``module:attribute`` and the options, in the given order."""

    name: str
    module: str
    attribute: str
    options: tuple[tuple[str, Any], ...]

    @property
    def factory_options(self) -> tuple[tuple[str, Any], ...]:
        return tuple((k, v) for k, v in self.options if k not in ADAPTER_OPTIONS)

    @property
    def adapter_options(self) -> dict[str, Any]:
        return {k: v for k, v in self.options if k in ADAPTER_OPTIONS}


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _value(text: str) -> Any:
    """An option's value: an integer, a float, true/false, none, else the text itself."""
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _options(name: str, parts: list[str]) -> tuple[tuple[str, Any], ...]:
    options: list[tuple[str, Any]] = []
    for part in parts:
        key, sep, text = part.partition("=")
        if not sep or not _KEY.match(key):
            raise ValueError(f"env {name!r}: option {part!r} is not key=value ({FORM})")
        if any(key == seen for seen, _ in options):
            raise ValueError(f"env {name!r}: option {key!r} is given twice")
        options.append((key, _value(text)))
    clip = dict(options).get("clip_actions", False)
    if not isinstance(clip, bool):
        raise ValueError(f"env {name!r}: clip_actions must be true or false, got {clip!r}")
    return tuple(options)


def is_reference(name: str) -> bool:
    """Whether ``name`` has the ``pettingzoo:`` form (well formed or not)."""
    return name.startswith(PREFIX)


def parse(name: str) -> EnvReference:
    """``pettingzoo:MODULE:FACTORY[:key=value...]``; a malformed one is a one-line ValueError."""
    parts = name[len(PREFIX) :].split(":") if is_reference(name) else []
    if len(parts) < 2 or not _DOTTED.match(parts[0]) or not _DOTTED.match(parts[1]):
        raise ValueError(
            f"env {name!r} is not of the form {FORM}, such as "
            "pettingzoo:my_package.my_module:make_env"
        )
    return EnvReference(name, parts[0], parts[1], _options(name, parts[2:]))


# -- entry points ----------------------------------------------------------------------------


def entry_points() -> dict[str, str]:
    """The installed packages' ``lvmarl.envs`` entry points, name -> ``module:attribute``
    (nothing is imported). A name that another entry point also declares, or that could not
    be told from a ``pettingzoo:`` name or its options, is left out with a warning."""
    found: dict[str, str] = {}
    for point in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        problem = None
        if ":" in point.name or not point.name.strip():
            problem = "an environment's name cannot contain ':'"
        elif point.name in found and found[point.name] != point.value:
            problem = f"it is also {found[point.name]}"
        if problem is not None:
            warnings.warn(
                f"lvmarl: the entry point {point.name} = {point.value} is left out: {problem}",
                stacklevel=2,
            )
            continue
        found[point.name] = point.value
    return found


def entry_point_reference(name: str, points: Mapping[str, str]) -> EnvReference | None:
    """``name`` (``NAME[:key=value...]``) as a reference to the entry point ``NAME`` of
    ``points``; None when there is no such entry point."""
    base, *parts = name.split(":")
    if base not in points:
        return None
    module, sep, attribute = points[base].partition(":")
    attribute = attribute.split("[", 1)[0].strip()  # "module:attr [extra]"
    if not sep or not _DOTTED.match(module.strip()) or not _DOTTED.match(attribute):
        raise ValueError(f"env {base!r}: its entry point {points[base]!r} is not module:attribute")
    return EnvReference(name, module.strip(), attribute, _options(name, parts))


# -- building --------------------------------------------------------------------------------


def _import(name: str, module: str) -> Any:
    """Import ``module`` with the current folder first on the path, as ``python -m`` has it."""
    here = os.getcwd()
    added = here not in sys.path and "" not in sys.path
    if added:
        sys.path.insert(0, here)
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ValueError(
            f"env {name!r}: cannot import module {module!r} ({_first_line(error)})"
        ) from None
    except Exception as error:  # the module's own code failed
        raise ValueError(
            f"env {name!r}: importing module {module!r} failed: {type(error).__name__}: "
            f"{_first_line(error)}"
        ) from None
    finally:
        if added:
            sys.path.remove(here)


def _factory(name: str, module: str, attribute: str) -> Any:
    found = _import(name, module)
    for part in attribute.split("."):
        if not hasattr(found, part):
            raise ValueError(
                f"env {name!r}: module {module!r} has no attribute {attribute!r}"
            ) from None
        found = getattr(found, part)
    if not callable(found):
        raise ValueError(f"env {name!r}: {module}:{attribute} is not callable")
    return found


def _call(module: str, attribute: str, options: tuple[tuple[str, Any], ...]) -> str:
    shown = ", ".join(f"{k}={v!r}" for k, v in options)
    return f"{module}:{attribute}({shown})"


def build_env(
    name: str, module: str, attribute: str, options: tuple[tuple[str, Any], ...] = ()
) -> Any:
    """A fresh environment from ``module:attribute(**options)``, checked to be a PettingZoo
    ``ParallelEnv``; ``name`` is the environment's name, for the error messages."""
    try:
        from pettingzoo import AECEnv, ParallelEnv
    except ImportError:
        raise ValueError(f"env {name!r} needs pettingzoo: {INSTALL_HINT}") from None
    factory = _factory(name, module, attribute)
    call = _call(module, attribute, options)
    try:
        env = factory(**dict(options))
    except Exception as error:
        raise ValueError(
            f"env {name!r}: {call} failed: {type(error).__name__}: {_first_line(error)}"
        ) from None
    if not isinstance(env, ParallelEnv):
        hint = (
            " (pettingzoo.utils.conversions.aec_to_parallel turns an AECEnv into one)"
            if isinstance(env, AECEnv)
            else ""
        )
        raise ValueError(
            f"env {name!r}: {call} returned a {type(env).__name__}, not a PettingZoo "
            f"ParallelEnv{hint}"
        )
    return env


@functools.cache
def _probed(reference: EnvReference) -> Any:
    """The task of ``reference``, probed once per process (an environment is built and reset)."""
    env_fn = functools.partial(
        build_env,
        reference.name,
        reference.module,
        reference.attribute,
        reference.factory_options,
    )
    try:
        return pettingzoo_task(reference.name, env_fn, **reference.adapter_options)
    except ValueError as error:
        if str(error).startswith("env "):
            raise
        raise ValueError(f"env {reference.name!r}: {_first_line(error)}") from None
    except Exception as error:  # the environment failed at its first reset, say
        raise ValueError(
            f"env {reference.name!r}: {type(error).__name__}: {_first_line(error)}"
        ) from None


def make_task(
    reference: EnvReference,
    action_space: str = "default",
    episode_length: int | None = None,
    obs_mode: str = "default",
    obsk: int = 1,
) -> Any:
    """The ``HostTask`` of ``reference`` with the usual task options, checked as a registered
    PettingZoo environment's are (``register_pettingzoo``)."""
    task = _probed(reference)
    check_options(task, action_space, obs_mode, obsk)
    return with_episode_length(task, episode_length)
