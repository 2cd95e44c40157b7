"""JAX's persistent compilation cache, on by default in a user cache folder.

A second run of the same configuration (the same shapes) then loads its compiled programs
instead of compiling them again. A cache hit returns the executable a fresh compilation would
produce, so results do not depend on the cache.

``compile_cache=default``: ``$XDG_CACHE_HOME/lvmarl/xla`` (``~/.cache/lvmarl/xla``), unless a
cache folder was already chosen (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``), which is
then kept; ``compile_cache=off``: no persistent cache; any other value: that folder. The same
folder holds the program store's entries (``program_store.py``), which ``lvmarl train`` uses
to skip tracing as well.

The cache holds executables that later runs execute, so a folder that other users can write to
(``trusted_folder.py``: the folder or one above it, as ssh checks its keys) is not used: a
warning says why, and the run compiles everything itself. Folders made here get permissions
0700.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from lvmarl.runs.trusted_folder import make_private_folder, warn_untrusted

# Every program is kept, the small ones too: a run's start makes dozens of small eager
# operations (the environment's constructor, the evaluation's keys), each compiled in far more
# time than it takes to read it back, so keeping them brings a second run to its first
# iteration sooner.
MIN_COMPILE_SECONDS = 0.0


def default_folder() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lvmarl" / "xla"


def configure(setting: str) -> str | None:
    """Apply ``compile_cache``; returns the folder in use, or None when disabled (``off``, a
    folder that cannot be created, or one that others can write to)."""
    if setting == "off":
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    if setting == "default":
        chosen = os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir
        folder = Path(chosen) if chosen else default_folder()
    else:
        folder = Path(setting).expanduser()
    try:
        reason = make_private_folder(folder)
    except OSError:
        # An unwritable cache folder costs compile time, never a run.
        return None
    if reason is not None:
        warn_untrusted(folder, reason, "the compilation cache")
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return str(folder)
