"""A run's folder: where it goes (``out=``, or a stamped folder under ``runs/``), the refusal
of one that already holds something, and reading back the configuration of one that exists."""

from __future__ import annotations

import datetime as _dt
from dataclasses import replace
from pathlib import Path

from lvmarl.config.engine import ConfigError, build, load_yaml
from lvmarl.config.train import TrainConfig
from lvmarl.runs.checkpoint import CheckpointError


def default_out_dir(config: TrainConfig) -> Path:
    """``runs/<env>/<algo>/<date-time>``, the folder of a run without ``out=``."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return Path("runs") / config.env / config.algo / stamp


def prepare_out_dir(config: TrainConfig) -> tuple[TrainConfig, Path]:
    """Resolve the output folder; refuse one that already holds a run (nothing is overwritten)."""
    out = Path(config.out) if config.out else default_out_dir(config)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out {str(out)!r} is a file, not a folder; choose another out=")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"out folder {str(out)!r} is not empty; choose another out=")
    return replace(config, out=str(out)), out


def load_run_config(run_dir: str | Path, progress: bool | None = None) -> TrainConfig:
    """The configuration of the run in ``run_dir``; a folder that is not a run is refused."""
    path = Path(run_dir)
    if not path.exists():
        raise CheckpointError(f"run folder {str(path)!r} does not exist")
    if not path.is_dir():
        raise CheckpointError(f"{str(path)!r} is a file, not a run folder")
    if not (path / "config.yaml").is_file():
        raise CheckpointError(
            f"{str(path)!r} is not a run folder (no config.yaml); give a folder lvmarl train wrote"
        )
    values = load_yaml(path / "config.yaml")
    values["out"] = str(path)
    if progress is not None:
        values["progress"] = progress
    try:
        return build(TrainConfig, values)
    except ConfigError as error:
        raise CheckpointError(f"{str(path / 'config.yaml')!r}: {error}") from None
