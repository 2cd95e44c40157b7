"""jaxmarl's environment modules without its package ``__init__`` files, until they are used.

jaxmarl's packages (``jaxmarl``, ``jaxmarl.environments``, ``jaxmarl.environments.mpe``) import
every environment jaxmarl has, matplotlib and all (3–4 s, a large share of a short run's wall
clock), print "Importing submoduled environments..." on stdout, and reset ``sys.stdout`` and
``sys.stderr``. Python runs a module's parent packages before the module, so the few modules
lvmarl uses (``jaxmarl.environments.mpe.simple_spread``, ``...multi_agent_env``) cannot be
imported on their own any other way: their packages have to exist as modules whose
``__init__`` has not run. ``importlib.util.LazyLoader`` does not give that: the import system
reads a parent's ``__path__`` to find its submodules, which would run the parent at once.

Inside ``package_inits_deferred()`` an import hook loads each of those packages as such a
module; the first name the package's own ``__init__`` defines (``jaxmarl.make``, say) runs it,
silently, so code that uses jaxmarl directly sees the whole package and the same classes.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import io
import sys
from collections.abc import Callable, Iterator
from importlib.machinery import ModuleSpec
from types import ModuleType
from typing import Any

DEFERRED_PACKAGES = ("jaxmarl", "jaxmarl.environments", "jaxmarl.environments.mpe")


def _quietly(load: Callable[[], Any]) -> Any:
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


class _DeferredInit(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds the packages of ``DEFERRED_PACKAGES`` where the other finders do, and loads each
    as a module that runs its ``__init__`` on the first name it lacks."""

    def find_spec(
        self, fullname: str, path: Any = None, target: ModuleType | None = None
    ) -> ModuleSpec | None:
        if fullname not in DEFERRED_PACKAGES:
            return None
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            spec = None if finder is self or find is None else find(fullname, path, target)
            if spec is not None:
                break
        else:
            return None
        if spec.loader is None:  # a namespace package has no __init__ to defer
            return spec
        spec.loader_state = spec.loader  # the loader that runs the __init__ when it is used
        spec.loader = self
        return spec

    def create_module(self, spec: ModuleSpec) -> None:
        return None  # the import system's default module

    def exec_module(self, module: ModuleType) -> None:
        spec = module.__spec__
        init = spec.loader_state

        def run_init(attribute: str) -> Any:
            del module.__getattr__
            module.__loader__ = spec.loader = init
            _quietly(lambda: init.exec_module(module))
            return getattr(module, attribute)

        module.__getattr__ = run_init


@contextlib.contextmanager
def package_inits_deferred() -> Iterator[None]:
    """Within the block, importing a module under jaxmarl's packages leaves those packages'
    ``__init__`` to run when one of their own names is first used; packages imported already
    stay as they are."""
    finder = _DeferredInit()
    sys.meta_path.insert(0, finder)
    try:
        yield
    finally:
        sys.meta_path.remove(finder)
