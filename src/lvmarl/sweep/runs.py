"""A sweep's run folders: what state each is in, the command that takes it further, and what an
attempt's exit code and folder say about it.

A run folder is an ordinary ``lvmarl train`` folder (``docs/checkpoints.md``). Its state comes
from the folder alone, so that a sweep started again (or another node of a cluster) reads the
same thing: ``finished`` when its ``summary.json`` says so; ``failed`` when every seed stopped
on non-finite numbers (training it again would do the same); ``interrupted`` when it has a
``config.yaml`` but did not finish (``lvmarl train resume=`` continues it, from its latest
checkpoint or, with none yet, from the start); ``pending`` when there is no folder yet.
"""

from __future__ import annotations

import json
import signal
from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lvmarl.config.engine import ConfigError, build, load_yaml

if TYPE_CHECKING:
    from lvmarl.config.train import TrainConfig

PENDING = "pending"
RUNNING = "running"
FINISHED = "finished"
FAILED = "failed"
INTERRUPTED = "interrupted"

# Keys that change neither a run's numbers nor its state: a folder that differs from the sweep's
# configuration in these only is the same run. MACHINE_CHOSEN_KEYS are chosen per machine unless
# given (a cluster's nodes may choose differently), so they are compared only when given.
_UNCOMPARED = ("out", "progress", "compile_cache", "env_workers")
# How much of a log the last error line is looked for in.
_LOG_TAIL_BYTES = 64 * 1024
_MAX_ERROR = 300


def read_summary(path: Path) -> dict[str, Any] | None:
    """The run's ``summary.json``, or None when there is none (or it cannot be read)."""
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) else None


def _stopped_seeds(summary: Mapping[str, Any]) -> str | None:
    stopped = [e for e in summary.get("seed_status", []) if e.get("status") == "stopped"]
    if not stopped:
        return None
    return "; ".join(f"seed {e.get('seed')} stopped: {e.get('reason')}" for e in stopped)


def folder_state(path: Path) -> tuple[str, str | None]:
    """The state of the run folder ``path`` (see the module docstring) and, for a finished run
    with stopped seeds or a failed one, what happened."""
    if not path.is_dir() or not any(path.iterdir()):
        return PENDING, None
    summary = read_summary(path)
    status = summary.get("status") if summary else None
    if status == FINISHED:
        return FINISHED, _stopped_seeds(summary)
    if status == "stopped":
        return FAILED, _stopped_seeds(summary) or "every seed stopped"
    return INTERRUPTED, None


def check_run_folder(path: Path, config: TrainConfig, given: Mapping[str, Any]) -> None:
    """Refuse (``ConfigError``) a folder at ``path`` that is not a run folder, or that holds a
    run of another configuration than ``config``; ``given`` names the keys the sweep gives."""
    from lvmarl.config.train import MACHINE_CHOSEN_KEYS, TrainConfig

    if path.exists() and not path.is_dir():
        raise ConfigError(f"{str(path)!r} is a file, not a run folder; remove it or change out=")
    if not path.is_dir() or not any(path.iterdir()):
        return
    if not (path / "config.yaml").is_file():
        raise ConfigError(
            f"{str(path)!r} is not empty and not a run folder (no config.yaml); remove it or "
            "change out="
        )
    try:
        theirs = build(TrainConfig, load_yaml(path / "config.yaml"))
    except ConfigError as error:
        raise ConfigError(f"{str(path / 'config.yaml')!r}: {error}") from None
    for f in fields(TrainConfig):
        if f.name in _UNCOMPARED or (f.name in MACHINE_CHOSEN_KEYS and f.name not in given):
            continue
        ours, there = getattr(config, f.name), getattr(theirs, f.name)
        if ours != there:
            raise ConfigError(
                f"{str(path)!r} holds a run of another configuration ({f.name}={there!r} there, "
                f"{ours!r} in this sweep); remove it or change out="
            )


def train_args(args: list[str], path: Path) -> list[str]:
    """The ``lvmarl`` arguments of the next attempt at the run in ``path``: a fresh run, or
    ``train resume=`` where the folder already holds one."""
    if (path / "config.yaml").is_file():
        return ["train", f"resume={path}"]
    return ["train", *args, f"out={path}"]


def interrupted_code(code: int | None) -> bool:
    """Whether ``code`` is the exit code of an interrupted ``lvmarl train`` (128 + SIGINT or
    SIGTERM: it wrote a checkpoint and can be resumed)."""
    return code is not None and code - 128 in (signal.SIGINT, signal.SIGTERM)


def outcome(path: Path, code: int | None) -> tuple[str, str | None, bool]:
    """(state, note, final) of the run in ``path`` after an attempt that exited with ``code``
    (None: no exit code, the attempt itself was lost). ``final`` says that another attempt
    would not change the result."""
    state, note = folder_state(path)
    if state == FINISHED:
        return FINISHED, note, True
    if state == FAILED:
        return FAILED, note, True
    if interrupted_code(code):
        return INTERRUPTED, None, True
    return FAILED, None, False


def last_error_line(log: Path, start: int = 0) -> str | None:
    """The line of ``log`` (from byte ``start``: this attempt's part) that says what went wrong:
    the last ``lvmarl: error:`` line, else the last non-empty one (a traceback's exception)."""
    try:
        with log.open("rb") as file:
            file.seek(max(start, log.stat().st_size - _LOG_TAIL_BYTES))
            text = file.read().decode("utf-8", "replace")
    except OSError:
        return None
    lines = [line.strip() for line in text.replace("\r", "\n").splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("lvmarl: error:")]
    line = (errors or lines or [None])[-1]
    if line is None:
        return None
    return line if len(line) <= _MAX_ERROR else line[: _MAX_ERROR - 3] + "..."
