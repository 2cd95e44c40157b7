"""The keys of ``lvmarl sweep``, and the checked plan of a sweep: every configuration of its grid
built with the training configuration's own checks, and the run folder of each.

Nothing is written while a plan is made: a bad key or value, a grid that names two runs the
same, or a run folder that holds another configuration is a ``ConfigError``.
"""

from __future__ import annotations

import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

from lvmarl.config.engine import ConfigError, build, field, load_yaml, parse_assignments
from lvmarl.sweep.grid import cli_token, expand, run_name, split_values
from lvmarl.sweep.runs import PENDING, check_run_folder, folder_state

if typing.TYPE_CHECKING:
    from lvmarl.config.train import TrainConfig

LOGS = "logs"


@dataclass(frozen=True)
class SweepConfig:
    """The keys of the sweep itself; every other key is a training key (``lvmarl help train``),
    given one value or several."""

    out: str = field("", "the sweep folder: a run folder per configuration, sweep.json, sweep.yaml")
    file: str = field("", "a sweep YAML (key: a value or a list of values); given keys win")
    workers: int = field(1, "runs at once (each run already uses every core it gets)", min=1)
    retries: int = field(1, "attempts after the first for a run that fails", min=0)
    backend: Literal["local", "ray"] = field(
        "local", "local: subprocesses on this machine; ray: one Ray task per run"
    )
    address: str = field(
        "", "ray: the cluster (auto: the one on this node; default: a new local Ray instance)"
    )
    cpus: float = field(1.0, "ray: CPUs reserved for each run", gt=0.0)
    gpus: float = field(0.0, "ray: GPUs reserved for each run", min=0.0)

    def validate(self) -> None:
        if not self.out.strip():
            raise ValueError("sweep needs out=DIR, the folder that holds its runs")
        check_ray_keys(self)


def check_ray_keys(config) -> None:
    """Refuse the Ray-only keys (address, cpus, gpus) away from their defaults unless
    ``config.backend`` is ray: one rule for sweeps, experiments and studies."""
    if config.backend != "ray":
        for key, default in (("address", ""), ("cpus", 1.0), ("gpus", 0.0)):
            if getattr(config, key) != default:
                raise ValueError(f"{key} applies to backend=ray, not to backend={config.backend}")


SWEEP_KEYS = tuple(f.name for f in fields(SweepConfig))


@dataclass
class Run:
    """One configuration of the grid and what became of it."""

    name: str
    keys: dict[str, Any]  # the swept keys, as the run's configuration holds them
    args: list[str]  # the ``lvmarl train`` keys of the run, without out=
    path: Path
    config: TrainConfig
    status: str = PENDING
    attempts: int = 0
    exit_code: int | None = None
    error: str | None = None


@dataclass
class Sweep:
    """A checked sweep: its options, grid (the keys given several values, in order), fixed keys
    and runs (the cartesian product of the grid, in order)."""

    options: SweepConfig
    out: Path
    grid: dict[str, list[Any]]
    fixed: dict[str, Any]
    runs: list[Run]

    @property
    def logs(self) -> Path:
        return self.out / LOGS


def sweep_values(argv: Sequence[str]) -> dict[str, Any]:
    """The sweep's keys from the command line: those of ``file=`` (a YAML mapping), then the
    given ones, which win."""
    given: dict[str, Any] = parse_assignments(argv)
    values: dict[str, Any] = {}
    if given.get("file"):
        values.update(load_yaml(given["file"]))
        values.pop("file", None)
    values.update(given)
    return values


def _train_hints() -> dict[str, Any]:
    from lvmarl.config.train import TrainConfig

    return typing.get_type_hints(TrainConfig)


def grid_axes(values: Mapping[str, Any]) -> dict[str, list[Any]]:
    """Every training key of ``values`` with the list of values it takes (one for a fixed key).
    An unknown key, or several values of ``seeds``, is a ``ConfigError``."""
    hints = _train_hints()
    axes: dict[str, list[Any]] = {}
    for key, raw in values.items():
        if key in SWEEP_KEYS:
            continue
        if key not in hints or key == "out":
            valid = sorted({*hints, *SWEEP_KEYS})
            raise ConfigError(f"unknown key {key!r}; valid keys: {', '.join(valid)}")
        axes[key] = split_values(key, raw, typing.get_origin(hints[key]) is tuple)
        if key == "seeds" and len(axes[key]) > 1:
            raise ConfigError(
                "seeds is not swept: a run trains its seeds side by side in one process; give "
                "one number, or sweep seed= (the first seed of a run)"
            )
    return axes


def _build(combo: Mapping[str, Any], swept: Sequence[str]) -> TrainConfig:
    from lvmarl.config.train import make_config

    try:
        return make_config(dict(combo))
    except ConfigError as error:
        if not swept:
            raise
        where = " ".join(f"{k}={cli_token(combo[k])}" for k in swept)
        raise ConfigError(f"{where}: {error}") from None


def _json_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def plan_sweep(values: Mapping[str, Any]) -> Sweep:
    """Check the sweep ``values`` (sweep keys and training keys, as ``sweep_values`` gives
    them) and every configuration of its grid; raises ``ConfigError``, writes nothing."""
    options = build(SweepConfig, {k: v for k, v in values.items() if k in SWEEP_KEYS})
    axes = grid_axes(values)
    swept = [k for k, v in axes.items() if len(v) > 1]
    out = Path(options.out).expanduser().absolute()
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out {str(out)!r} is a file, not a folder; choose another out=")
    runs: list[Run] = []
    names: dict[str, dict[str, Any]] = {}
    for combo in expand(axes):
        config = _build(combo, swept)
        keys = {k: _json_value(getattr(config, k)) for k in swept}
        name = run_name(keys)
        if name in names:
            raise ConfigError(
                f"the grid gives two runs the same name {name!r} "
                f"({_show(names[name], swept)} and {_show(combo, swept)}); give each value once"
            )
        names[name] = combo
        path = out / name
        config = replace(config, out=str(path))
        args = [f"{k}={cli_token(v)}" for k, v in combo.items()]
        if "progress" not in combo:
            # a progress bar is noise in a log file
            args.append("progress=false")
        check_run_folder(path, config, given=combo)
        status, error = folder_state(path)
        runs.append(Run(name, keys, args, path, config, status, error=error))
    fixed = {k: v[0] for k, v in axes.items() if k not in swept}
    return Sweep(options, out, {k: axes[k] for k in swept}, fixed, runs)


def _show(combo: Mapping[str, Any], swept: Sequence[str]) -> str:
    return " ".join(f"{k}={cli_token(combo[k])}" for k in swept)


def reproduction(sweep: Sweep) -> dict[str, Any]:
    """What ``sweep.yaml`` holds: the sweep keys that differ from their defaults, the fixed
    keys and the grid; ``lvmarl sweep file=DIR/sweep.yaml`` runs the same sweep again."""
    document: dict[str, Any] = {"out": str(sweep.out)}
    for f in fields(SweepConfig):
        value = getattr(sweep.options, f.name)
        if f.name not in ("out", "file") and value != f.default:
            document[f.name] = value
    document.update(sweep.fixed)
    document.update(sweep.grid)
    return document
