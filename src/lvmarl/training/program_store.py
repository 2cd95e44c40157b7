"""Lowered programs kept between runs, so that a second run skips tracing as well as compiling.

JAX's persistent cache (``compile_cache.py``) skips XLA's compilation of a program it has seen
before, but its key is the lowered program: every run still traces its Python functions and
lowers them first, about 2 s of the main job's start. This store keeps the lowered programs
themselves (``jax.export``, serialized), keyed by everything that decides them: lvmarl's source
files, the versions of the libraries that trace them, JAX's configuration, the backend, the
run's configuration (its task included) and the inputs' structure and shapes. A second run
loads the program and compiles it, which the persistent cache answers. Results are the same
with and without the store: the same program is compiled either way.

``lvmarl train`` uses it for built-in tasks only (a task of one's own can change without any of
these sources changing), in a ``programs`` folder inside the compile cache's, and not when the
cache is off. ``LVMARL_PROGRAM_STORE=off`` turns it off: code that patches lvmarl's functions
at run time changes programs the key cannot see.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
from jax import export

import lvmarl

STORE_ENV = "LVMARL_PROGRAM_STORE"
FOLDER_NAME = "programs"
# What traces our programs besides lvmarl itself; their versions are part of every key.
_LIBRARIES = ("jax", "jaxlib", "jaxmarl", "flax", "optax", "chex", "numpy")
_FORMAT = 1

# Keys of the configuration that only the host loop reads (the seed only makes the keys that the
# programs are given): runs differing only in them share their programs.
HOST_ONLY_KEYS = (
    "out",
    "progress",
    "logger",
    "compile_cache",
    "seed",
    "keep_checkpoints",
    "checkpoint_interval",
    "eval_interval",
    "env_workers",
)


def disabled_by_environment() -> bool:
    return os.environ.get(STORE_ENV, "").strip().lower() in ("off", "0", "false", "no")


def store_for(config: Any, cache_folder: str | None) -> ProgramStore | None:
    """The store of a run of ``config`` (a ``TrainConfig``) with the compile cache in
    ``cache_folder`` (None: the cache is off, and so is the store); None for a task that is
    not built in, or with ``LVMARL_PROGRAM_STORE=off``."""
    from lvmarl.envs.registry import is_builtin

    if cache_folder is None or disabled_by_environment() or not is_builtin(config.env):
        return None
    decided = {
        name: getattr(config, name)
        for name in config.__dataclass_fields__
        if name not in HOST_ONLY_KEYS
    }
    return ProgramStore(Path(cache_folder) / FOLDER_NAME, repr(sorted(decided.items())))


def _version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "none"


@functools.cache
def _code_digest() -> str:
    """lvmarl's source files and the libraries' versions."""
    digest = hashlib.sha256()
    root = Path(lvmarl.__file__).parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    for name in _LIBRARIES:
        digest.update(f"{name}={_version(name)}\0".encode())
    return digest.hexdigest()


class ProgramStore:
    """Compile functions of pytrees through the store in ``folder``.

    ``identity``: what, besides the code and the inputs' shapes, decides the programs (the
    run's configuration).
    """

    def __init__(self, folder: Path | str, identity: str):
        self.folder = Path(folder)
        self.identity = identity
        self.loaded: list[str] = []  # the names of the programs that were loaded, not traced

    def _path(self, name: str, leaves: list[Any], in_tree: Any) -> Path:
        device = jax.devices()[0]
        parts = (
            _code_digest(),
            repr(sorted(jax.config.values.items())),
            jax.default_backend(),
            device.client.platform_version,
            device.device_kind,
            self.identity,
            name,
            str(in_tree),
            repr([(tuple(x.shape), str(x.dtype)) for x in leaves]),
        )
        key = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:32]
        return self.folder / f"{name}-{key}.bin"

    def _load(self, path: Path):
        try:
            entry = pickle.loads(path.read_bytes())
            if entry["format"] != _FORMAT:
                return None
            return export.deserialize(bytearray(entry["program"])), entry["outputs"]
        except Exception:  # absent, unreadable or from another version: traced again
            return None

    def _export(self, fn: Callable, leaves: list[Any], in_tree: Any, path: Path):
        out_trees = []

        def flat(*flat_args):
            outputs = fn(*jax.tree.unflatten(in_tree, flat_args))
            out_leaves, out_tree = jax.tree.flatten(outputs)
            out_trees.append(out_tree)
            return out_leaves

        exported = export.export(jax.jit(flat))(*leaves)
        entry = {"format": _FORMAT, "program": bytes(exported.serialize()), "outputs": out_trees[0]}
        temporary = None
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            handle, temporary = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
            with os.fdopen(handle, "wb") as file:
                file.write(pickle.dumps(entry))
            os.replace(temporary, path)
        except OSError:  # an unwritable store costs the next run its tracing, never this run
            if temporary is not None:
                Path(temporary).unlink(missing_ok=True)
        return exported, out_trees[0]

    def compile(self, name: str, fn: Callable, *args: Any) -> Callable:
        """``fn(*args)`` compiled for these shapes: a function of arguments with the same
        structure and shapes as ``args``, returning what ``fn`` returns."""
        leaves, in_tree = jax.tree.flatten(args)
        path = self._path(name, leaves, in_tree)
        found = self._load(path)
        compiled = None
        if found is not None:
            exported, out_tree = found
            try:
                compiled = jax.jit(exported.call).lower(*leaves).compile()
                self.loaded.append(name)
            except Exception:  # an entry that reads but does not fit: traced again, replaced
                compiled = None
        if compiled is None:
            exported, out_tree = self._export(fn, leaves, in_tree, path)
            compiled = jax.jit(exported.call).lower(*leaves).compile()

        def run(*call_args):
            return jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(call_args)))

        return run


def compile_program(store: ProgramStore | None, name: str, fn: Callable, *args: Any) -> Callable:
    """``fn(*args)`` compiled ahead of time, through ``store`` when there is one."""
    if store is not None:
        try:
            return store.compile(name, fn, *args)
        except Exception:  # a program jax.export cannot express: compiled as usual
            pass
    return jax.jit(fn).lower(*args).compile()
