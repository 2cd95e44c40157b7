"""Scalar loggers beside ``metrics.csv``: TensorBoard event files and offline W&B runs.

``lvmarl train logger=csv,tensorboard,wandb``: the CSV file is always written; the others get
the same scalars, one stream per seed, at step = environment steps, with per-position and
per-agent columns as ``name/pos_k`` and ``name/agent_i`` (``metrics.logger_tag``, named beside
the columns). Both write under the run folder:
``tensorboard/seed_<s>/`` and ``wandb/``. W&B runs in offline mode, so it needs no network or
account (``wandb sync`` uploads a folder later).
"""

from __future__ import annotations

import importlib.util
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

LOGGERS = ("csv", "tensorboard", "wandb")
# logger -> (the module it imports, the extra of pyproject.toml that installs it)
PACKAGES = {"tensorboard": ("tensorboardX", "tensorboard"), "wandb": ("wandb", "wandb")}
# columns that index a row rather than measure anything
_INDEX_COLUMNS = ("seed", "iteration", "env_steps")


def check_loggers(names: Sequence[str]) -> None:
    """Raise ValueError (one line) for an unknown logger or one whose package is missing."""
    for name in names:
        if name not in LOGGERS:
            raise ValueError(f"unknown logger {name!r}; valid choices: {', '.join(LOGGERS)}")
    for name in names:
        if name in PACKAGES:
            module, extra = PACKAGES[name]
            if importlib.util.find_spec(module) is None:
                raise ValueError(
                    f"logger={name} needs the {module} package: pip install 'lvmarl[{extra}]'"
                )


def scalars(row: Mapping[str, Any], tags: Mapping[str, str]) -> dict[str, float]:
    """The finite numbers of a metrics row under their logger names: ``tags`` (column -> tag,
    ``metrics.logger_tags``) where it names the column, else the column's own name. Empty
    cells, such as the eval return between evaluations, are left out."""
    out = {}
    for key, value in row.items():
        if key in _INDEX_COLUMNS or isinstance(value, bool | str) or value is None:
            continue
        value = float(value)
        if math.isfinite(value):
            out[tags.get(key, key)] = value
    return out


def _step(row: Mapping[str, Any]) -> int:
    return int(row.get("env_steps", row.get("iteration", 0)))


class TensorBoardLogger:
    """One ``tensorboardX`` SummaryWriter per seed, under ``<run>/tensorboard/seed_<s>``."""

    def __init__(self, out: Path):
        from tensorboardX import SummaryWriter

        self._writer_class = SummaryWriter
        self._root = out / "tensorboard"
        self._writers: dict[int, Any] = {}

    def write(self, rows: Iterable[Mapping[str, Any]], tags: Mapping[str, str]) -> None:
        for row in rows:
            seed = int(row["seed"])
            if seed not in self._writers:
                self._writers[seed] = self._writer_class(str(self._root / f"seed_{seed}"))
            writer, step = self._writers[seed], _step(row)
            for name, value in scalars(row, tags).items():
                writer.add_scalar(name, value, step)
        for writer in self._writers.values():
            writer.flush()

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()


class WandbLogger:
    """One offline W&B run per seed, under ``<run>/wandb``, grouped by the run folder's name
    and carrying the training configuration."""

    def __init__(self, out: Path, config: Mapping[str, Any]):
        import wandb

        # offline whatever the environment says: training never waits on a network
        os.environ["WANDB_MODE"] = "offline"
        self._wandb = wandb
        self._out = out
        self._config = dict(config)
        self._runs: dict[int, Any] = {}

    def _run(self, seed: int):
        if seed not in self._runs:
            self._runs[seed] = self._wandb.init(
                project="lvmarl",
                dir=str(self._out),
                name=f"{self._out.name}-seed{seed}",
                group=self._out.name,
                config={**self._config, "seed": seed},
                mode="offline",
                reinit="create_new",
                settings=self._wandb.Settings(silent=True, console="off"),
            )
        return self._runs[seed]

    def write(self, rows: Iterable[Mapping[str, Any]], tags: Mapping[str, str]) -> None:
        for row in rows:
            self._run(int(row["seed"])).log(scalars(row, tags), step=_step(row))

    def close(self) -> None:
        for run in self._runs.values():
            run.finish()
        self._runs.clear()


class Loggers:
    """The loggers named in ``names`` other than csv (``MetricsWriter`` writes that one)."""

    def __init__(self, names: Sequence[str], out: Path, config: Mapping[str, Any]):
        check_loggers(names)
        self._loggers: list[Any] = []
        if "tensorboard" in names:
            self._loggers.append(TensorBoardLogger(out))
        if "wandb" in names:
            self._loggers.append(WandbLogger(out, config))

    def write(self, rows: Sequence[Mapping[str, Any]], tags: Mapping[str, str]) -> None:
        """Log the rows just written to ``metrics.csv``; ``tags``: column -> logger name
        (``metrics.logger_tags``)."""
        for logger in self._loggers:
            logger.write(rows, tags)

    def close(self) -> None:
        for logger in self._loggers:
            logger.close()
