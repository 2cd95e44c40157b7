"""Test-session setup.

The ``learning`` marker tags the short training runs of test_learning.py.

A persistent XLA compilation cache private to this session (a fresh temporary folder, removed
at exit): tests that build the same program twice, such as a run and its replay, compile it
once. A cache hit returns the executable a fresh compilation would produce, so results are
unchanged; only programs that take over a second to compile are stored. A cache folder chosen
by the user (``JAX_COMPILATION_CACHE_DIR``) is left alone.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import jax

if not os.environ.get("JAX_COMPILATION_CACHE_DIR") and not jax.config.jax_compilation_cache_dir:
    _CACHE_DIR = tempfile.mkdtemp(prefix="lvmarl-tests-xla-cache-")
    atexit.register(shutil.rmtree, _CACHE_DIR, ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "learning: a short training run that must improve (deselect: -m 'not learning')"
    )
