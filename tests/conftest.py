"""Test-session setup.

Markers: ``learning`` tags the short training runs that must improve; ``slow`` tags the tests
left out of the default run (``-m "not slow"`` in pyproject.toml); ``pytest -m ""`` runs
everything, ``pytest -m slow`` only those.

The suite runs in worker processes (pytest-xdist, ``-n`` in pyproject.toml). Tests that share a
module fixture carry an ``xdist_group`` marker, so that one worker builds the fixture once.

A persistent XLA compilation cache private to this session (a fresh temporary folder, shared
by the workers, removed at exit): tests that build the same program twice, such as a run and its
replay, compile it once. A cache hit returns the executable a fresh compilation would produce,
so results are unchanged; only programs that take over a second to compile are stored. A cache
folder chosen by the user (``JAX_COMPILATION_CACHE_DIR``) is left alone. The program store is
off.

The CPU backend compiles at LLVM optimization level 0 (``--xla_backend_optimization_level=0``
in ``XLA_FLAGS``). Most tests compile a program and run it for a few steps, so compilation is
most of the suite's time, and level 0 cuts it by about 40%. The compiled programs compute the
same functions; only their rounding differs from the default level's. Every test of the
default run, the golden and recorded-numbers ones included, passes at both levels within its
stated tolerance, and so do the slow learning runs at level 0.
``LVMARL_TEST_BACKEND_OPT=default`` keeps XLA's default level; a level already given in
``XLA_FLAGS`` is kept too. Worker processes and the tests' subprocesses inherit the setting.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import jax

_SESSION_CACHE = "LVMARL_TEST_XLA_CACHE"
_BACKEND_LEVEL = "--xla_backend_optimization_level"

# XLA reads its flags when the first backend starts, which no import above has done yet
if os.environ.get("LVMARL_TEST_BACKEND_OPT") != "default" and _BACKEND_LEVEL not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_BACKEND_LEVEL}=0".strip()

if not os.environ.get("JAX_COMPILATION_CACHE_DIR") and not jax.config.jax_compilation_cache_dir:
    if _SESSION_CACHE not in os.environ:
        # the controlling process (or a run without workers) owns the folder; workers inherit it
        os.environ[_SESSION_CACHE] = tempfile.mkdtemp(prefix="lvmarl-tests-xla-cache-")
        atexit.register(shutil.rmtree, os.environ[_SESSION_CACHE], ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", os.environ[_SESSION_CACHE])

# Tests patch lvmarl's functions, which the program store's key cannot see
# (runs/program_store.py); its own tests turn it back on.
os.environ["LVMARL_PROGRAM_STORE"] = "off"


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "learning: a short training run that must improve (deselect: -m 'not learning')"
    )
    config.addinivalue_line(
        "markers", "slow: left out of the default run (run them with -m slow, all with -m '')"
    )
