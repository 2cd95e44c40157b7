"""Environments: the ``Task`` interface, adapters, and the registry of named tasks."""

import importlib.util
import io
import sys

from lvmarl.envs.base import Observation, StepResult, Task
from lvmarl.envs.registry import available, make, register

# jaxmarl's package modules import every environment it has, matplotlib and all (3–4 s, a
# large share of a short run's wall clock); ours import only the environment modules they use.
_DEFERRED_PACKAGES = ("jaxmarl", "jaxmarl.environments", "jaxmarl.environments.mpe")


def _quietly(load):
    """Run ``load()`` without the lines jaxmarl's package prints on stdout ("Importing
    submoduled environments...").

    jaxmarl also resets ``sys.stdout`` and ``sys.stderr`` to ``sys.__stdout__`` and
    ``sys.__stderr__`` while importing, so both pairs are set aside and restored afterwards:
    a caller's redirected streams stay in place.
    """
    saved = sys.stdout, sys.stderr, sys.__stdout__
    sys.stdout = sys.__stdout__ = io.StringIO()
    try:
        return load()
    finally:
        sys.stdout, sys.stderr, sys.__stdout__ = saved


def _defer_package(name: str) -> None:
    """Put package ``name`` in ``sys.modules`` with its ``__init__`` not yet run, so that its
    submodules import without it; the first attribute the package's own ``__init__`` defines
    (``jaxmarl.make``, say) runs it, so code that uses jaxmarl directly sees the whole package.
    """
    spec = importlib.util.find_spec(name)
    module = importlib.util.module_from_spec(spec)

    def load_on_first_use(attribute: str):
        del module.__getattr__
        _quietly(lambda: spec.loader.exec_module(module))
        return getattr(module, attribute)

    module.__getattr__ = load_on_first_use
    sys.modules[name] = module
    parent, _, child = name.rpartition(".")
    if parent:
        setattr(sys.modules[parent], child, module)


def _defer_jaxmarl_packages() -> None:
    """Every module of ours that uses jaxmarl lives in this package, so this runs before any
    of them. Nothing is deferred once jaxmarl is imported already."""
    for name in _DEFERRED_PACKAGES:
        if name not in sys.modules:
            _defer_package(name)


_defer_jaxmarl_packages()

__all__ = ["Observation", "StepResult", "Task", "available", "make", "register"]
