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
these sources changing), in a ``programs-2`` folder inside the compile cache's, and not when the
cache is off. ``LVMARL_PROGRAM_STORE=off`` turns it off: code that patches lvmarl's functions
at run time changes programs the key cannot see.

An entry holds no Python code and nothing is unpickled: it is ``MAGIC``, one line of JSON (the
header) and the serialized export. The header is checked before the program is read: the
format, the jax and jaxlib versions, the digest of lvmarl's sources, the entry's name and key,
the inputs' tree and shapes, the outputs' shapes and the program's SHA-256. The outputs' tree is
rebuilt from plain data (``tree_description.py``). Only a folder that no other user can write
to is read or written (``trusted_folder.py``), only files of this user's that no one else can
write to are read, and entries are written with permissions 0600. Entries of the earlier format
(pickles, in ``programs/``) are never opened.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import tempfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
from jax import export

import lvmarl
from lvmarl.runs import tree_description
from lvmarl.runs.trusted_folder import (
    FILE_MODE,
    make_private_folder,
    read_private_file,
    warn_untrusted,
)

STORE_ENV = "LVMARL_PROGRAM_STORE"
# A new format gets a new folder: the entries of the first format (pickles) stay unread there.
FOLDER_NAME = "programs-2"
# What traces our programs besides lvmarl itself; their versions are part of every key.
_LIBRARIES = ("jax", "jaxlib", "jaxmarl", "flax", "optax", "chex", "numpy")
_FORMAT = 2
# The first bytes of an entry; the JSON header follows on one line, then the program.
MAGIC = b"lvmarl program store entry\n"
# A header is a few kilobytes; a longer first line is no header.
_MAX_HEADER = 1 << 20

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


def _avals(values: list[Any]) -> list[list[Any]]:
    """Shapes and dtypes, as the header writes them: [[shape, dtype], ...]."""
    return [[list(x.shape), str(x.dtype)] for x in values]


def _versions() -> dict[str, str]:
    return {"jax": jax.__version__, "jaxlib": _version("jaxlib")}


@dataclass(frozen=True)
class Entry:
    """A read and checked entry: its header and the program, with the outputs' tree."""

    header: dict[str, Any]
    exported: export.Exported
    out_tree: Any

    def fits(self, leaves: list[Any], in_tree: Any) -> bool:
        """Whether the program takes these inputs (flattened ``leaves``, ``in_tree``)."""
        inputs = self.header["inputs"]
        return inputs == {"tree": str(in_tree), "leaves": _avals(leaves)} and _avals(
            list(self.exported.in_avals)
        ) == _avals(leaves)


def _header_problem(header: Any, name: str, key: str) -> str | None:
    """Why ``header`` is not that of this version's entry ``name``-``key`` (None: it is)."""
    if not isinstance(header, dict):
        return "no header"
    expected = {"format": _FORMAT, "name": name, "key": key, "versions": _versions()}
    for field_name, value in expected.items():
        if header.get(field_name) != value:
            return f"another {field_name}"
    if header.get("code") != _code_digest():
        return "other sources"
    for field_name in ("inputs", "outputs", "program"):
        if not isinstance(header.get(field_name), dict):
            return f"no {field_name}"
    return None


def read_entry(path: Path) -> Entry:
    """The entry in ``path`` (``name-key.bin``), checked; ValueError or OSError when it is not
    one this version wrote for that name and key."""
    name, _, key = path.stem.rpartition("-")
    data = read_private_file(path)
    if not data.startswith(MAGIC):
        raise ValueError("not an entry")
    end = data.find(b"\n", len(MAGIC), len(MAGIC) + _MAX_HEADER)
    if end < 0:
        raise ValueError("no header")
    header = json.loads(data[len(MAGIC) : end].decode("utf-8"))
    problem = _header_problem(header, name, key)
    if problem is not None:
        raise ValueError(problem)
    program = data[end + 1 :]
    if header["program"] != {"bytes": len(program), "sha256": hashlib.sha256(program).hexdigest()}:
        raise ValueError("the program is not the one the header describes")
    out_tree = tree_description.rebuild(header["outputs"].get("tree"))
    exported = export.deserialize(bytearray(program))
    outputs = _avals(list(exported.out_avals))
    if header["outputs"].get("leaves") != outputs or out_tree.num_leaves != len(outputs):
        raise ValueError("the outputs are not the ones the header describes")
    # The outputs' containers are built once here, so that one that cannot be fails now.
    jax.tree.unflatten(out_tree, list(exported.out_avals))
    return Entry(header, exported, out_tree)


class ProgramStore:
    """Compile functions of pytrees through the store in ``folder``.

    ``identity``: what, besides the code and the inputs' shapes, decides the programs (the
    run's configuration).
    """

    def __init__(self, folder: Path | str, identity: str):
        self.folder = Path(folder)
        self.identity = identity
        self.loaded: list[str] = []  # the names of the programs that were loaded, not traced
        self._trusted: bool | None = None

    def trusted(self) -> bool:
        """Whether the folder is usable: created if missing, and writable by this user alone
        (warned about, once, when it is not)."""
        if self._trusted is None:
            try:
                reason = make_private_folder(self.folder)
            except OSError:  # an unwritable store costs the next run its tracing, never this one
                reason = None
            if reason is not None:
                warn_untrusted(self.folder, reason, "the program store")
            self._trusted = reason is None
        return self._trusted

    def _path(self, name: str, leaves: list[Any], in_tree: Any) -> Path:
        device = jax.devices()[0]
        parts = (
            f"format {_FORMAT}",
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

    def _load(self, path: Path) -> Entry | None:
        try:
            return read_entry(path)
        except Exception:  # absent, unreadable, not ours or from another version: traced again
            return None

    def _export(self, fn: Callable, leaves: list[Any], in_tree: Any, path: Path):
        out_trees = []

        def flat(*flat_args):
            outputs = fn(*jax.tree.unflatten(in_tree, flat_args))
            out_leaves, out_tree = jax.tree.flatten(outputs)
            out_trees.append(out_tree)
            return out_leaves

        exported = export.export(jax.jit(flat))(*leaves)
        try:
            self._write(path, exported, leaves, in_tree, out_trees[0])
        except tree_description.Undescribable:  # kept for this run only
            pass
        return exported, out_trees[0]

    def _write(self, path: Path, exported: Any, leaves: list[Any], in_tree: Any, out_tree: Any):
        program = bytes(exported.serialize())
        name, _, key = path.stem.rpartition("-")
        header = {
            "format": _FORMAT,
            "name": name,
            "key": key,
            "versions": _versions(),
            "code": _code_digest(),
            "inputs": {"tree": str(in_tree), "leaves": _avals(leaves)},
            "outputs": {
                "tree": tree_description.describe(out_tree),
                "leaves": _avals(list(exported.out_avals)),
            },
            "program": {"bytes": len(program), "sha256": hashlib.sha256(program).hexdigest()},
        }
        line = json.dumps(header, separators=(",", ":")).encode("utf-8")
        temporary = None
        try:
            handle, temporary = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
            if hasattr(os, "fchmod"):  # mkstemp makes it 0600 already; said here
                os.fchmod(handle, FILE_MODE)
            with os.fdopen(handle, "wb") as file:
                file.write(MAGIC + line + b"\n" + program)
            os.replace(temporary, path)
        except OSError:  # an unwritable store costs the next run its tracing, never this run
            if temporary is not None:
                Path(temporary).unlink(missing_ok=True)

    def lower(self, name: str, fn: Callable, *args: Any) -> LoweredProgram:
        """``fn(*args)`` for these shapes, loaded or traced but not yet compiled: its outputs'
        shapes, and ``compile()`` for a function of arguments with the same structure and
        shapes as ``args``, returning what ``fn`` returns. In a folder others can write to,
        ``fn`` is traced directly and nothing is read or written."""
        if not self.trusted():
            return _lowered(jax.jit(fn).lower(*args))
        leaves, in_tree = jax.tree.flatten(args)
        path = self._path(name, leaves, in_tree)
        found = self._load(path)
        lowered = None
        if found is not None and found.fits(leaves, in_tree):
            exported, out_tree = found.exported, found.out_tree
            try:
                lowered = jax.jit(exported.call).lower(*leaves)
                self.loaded.append(name)
            except Exception:  # an entry that reads but does not fit: traced again, replaced
                lowered = None
        if lowered is None:
            exported, out_tree = self._export(fn, leaves, in_tree, path)
            lowered = jax.jit(exported.call).lower(*leaves)
        out_info = jax.tree.unflatten(
            out_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exported.out_avals]
        )

        def compile_flat() -> Callable:
            try:
                compiled = lowered.compile()
            except Exception:  # what XLA cannot compile from the store's program: traced again
                return jax.jit(fn).lower(*args).compile()

            def run(*call_args):
                return jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(call_args)))

            return run

        return LoweredProgram(out_info, compile_flat)


class LoweredProgram(NamedTuple):
    """A program traced (or loaded) for given shapes and not yet compiled: ``out_info``, the
    shapes of its outputs (a pytree of ``jax.ShapeDtypeStruct``), and ``compile()``, which
    compiles it (XLA's work, which another thread can do)."""

    out_info: Any
    compile: Callable[[], Callable]


def _lowered(lowered: Any) -> LoweredProgram:
    return LoweredProgram(lowered.out_info, lowered.compile)


def lower_program(
    store: ProgramStore | None, name: str, fn: Callable, *args: Any
) -> LoweredProgram:
    """``fn(*args)`` traced ahead of time, through ``store`` when there is one, for
    compiling later (``LoweredProgram``)."""
    if store is not None:
        try:
            return store.lower(name, fn, *args)
        except Exception:  # a program jax.export cannot express: traced as usual
            pass
    return _lowered(jax.jit(fn).lower(*args))


def compile_program(store: ProgramStore | None, name: str, fn: Callable, *args: Any) -> Callable:
    """``fn(*args)`` compiled ahead of time, through ``store`` when there is one."""
    return lower_program(store, name, fn, *args).compile()


# A lowering of ``compile_together``: from the programs lowered before it, by name, one program.
Lowering = Callable[[dict[str, LoweredProgram]], LoweredProgram]


def compile_together(lowerings: dict[str, Lowering]) -> dict[str, Callable]:
    """Every program of ``lowerings`` compiled, by name: each traced on this thread in turn
    and handed to a worker thread to compile as soon as it is traced.

    lowerings: name -> a function of the programs lowered before it (so that a program's
    inputs can take the shapes of an earlier one's outputs) that lowers one program. Tracing
    holds Python's lock and XLA's compiles do not, so the later traces run while the earlier
    programs compile, and the compiles share the cores (one worker per core)."""
    lowered: dict[str, LoweredProgram] = {}
    workers = max(1, min(len(lowerings), os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="lvmarl-compile") as pool:
        compiling = {}
        for name, lower in lowerings.items():
            lowered[name] = lower(lowered)
            compiling[name] = pool.submit(lowered[name].compile)
        return {name: future.result() for name, future in compiling.items()}
