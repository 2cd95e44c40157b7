"""How lvmarl compiles its programs: ahead of time, with one option for XLA's CPU backend.

``xla_cpu_parallel_codegen_split_count=1``: each program's machine code is generated as one
LLVM module instead of several compiled on parallel threads. A training run compiles its
programs side by side (``training.backends.JaxBackend``), so the cores are busy already, and
splitting a program costs more processor time than it saves. The machine code computes the
same numbers, bit for bit (``tests/test_compiler.py``); docs/performance.md, "Compile time",
has the measurements. (LLVM's optimization level, the other lever on compile time, changes
the rounding of some programs at every level but the default, so it is left alone.)

An option given in ``XLA_FLAGS`` is left to it. Other backends get no options.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import jax

CPU_OPTIONS = {"xla_cpu_parallel_codegen_split_count": 1}


def compiler_options() -> dict[str, Any] | None:
    """The options every lvmarl program is compiled with on this backend (None: XLA's own)."""
    if jax.default_backend() != "cpu":
        return None
    flags = os.environ.get("XLA_FLAGS", "")
    options = {name: value for name, value in CPU_OPTIONS.items() if f"--{name}" not in flags}
    return options or None


def compile_now(fn: Callable, *args: Any) -> Any:
    """``fn`` compiled for ``args`` (arrays or ``jax.ShapeDtypeStruct``) with
    ``compiler_options``: a function of arguments with the same shapes."""
    return jax.jit(fn).lower(*args).compile(compiler_options=compiler_options())


def jit(fn: Callable) -> Callable:
    """``jax.jit(fn)`` with ``compiler_options``, for the programs compiled on first call."""
    return jax.jit(fn, compiler_options=compiler_options())
