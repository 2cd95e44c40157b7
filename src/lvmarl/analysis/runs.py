"""Run folders on disk: finding them, reading them, and grouping them into configurations.

A run folder holds ``config.yaml`` and ``metrics.csv`` (``summary.json`` too once a run has
started). A run may train several seeds side by side (its rows carry a ``seed`` column), and a
configuration may be split across runs that differ only by their seeds; both kinds of seed are
samples of one group.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

# Keys that differ between runs without changing what is learned: the seeds themselves, where
# a run writes, and how a run is executed (progress bar, compile cache, worker processes,
# checkpoint bookkeeping, how many seeds share one vmapped update step).
NON_GROUPING_KEYS = frozenset(
    {
        "seed",
        "seeds",
        "out",
        "progress",
        "compile_cache",
        "env_workers",
        "checkpoint_interval",
        "keep_checkpoints",
        "update_seed_batch",
        "overlap",
        "logger",
    }
)


class RunError(ValueError):
    """A SOURCE folder that holds no usable run; the message is one line for the user."""


@dataclass
class Sample:
    """One seed of one run: its metrics as float columns (NaN where a row has no value)."""

    run: Path
    seed: int
    columns: dict[str, np.ndarray]
    initial_eval: float | None = None

    def column(self, name: str) -> np.ndarray:
        """The column ``name`` (all NaN when the run does not log it)."""
        if name in self.columns:
            return self.columns[name]
        return np.full(len(self.columns["iteration"]), np.nan)

    def curve(self, metric: str, x: str = "env_steps") -> tuple[np.ndarray, np.ndarray]:
        """(x, value) at the rows where ``metric`` was logged; the eval return also gets its
        evaluation before training (x = 0) from ``summary.json``."""
        xs = self.column(x)
        ys = self.column(metric)
        keep = np.isfinite(ys) & np.isfinite(xs)
        xs, ys = xs[keep], ys[keep]
        if metric == "eval_return" and self.initial_eval is not None:
            xs = np.concatenate([[0.0], xs])
            ys = np.concatenate([[self.initial_eval], ys])
        return xs, ys

    def final(self, metric: str) -> float:
        """The last logged value of ``metric`` (NaN when it never was)."""
        _, ys = self.curve(metric)
        return float(ys[-1]) if len(ys) else math.nan


@dataclass
class Run:
    """A run folder: its configuration, its summary (empty if missing) and its seeds."""

    path: Path
    config: dict[str, Any]
    summary: dict[str, Any]
    samples: list[Sample]

    @property
    def columns(self) -> list[str]:
        return sorted({name for s in self.samples for name in s.columns})


@dataclass
class Group:
    """The runs of one configuration; ``key`` holds the values that set it apart."""

    env: str
    algo: str
    key: dict[str, Any]
    runs: list[Run] = field(default_factory=list)

    @property
    def label(self) -> str:
        """``algo`` followed by every other distinguishing ``key=value`` (commas inside values
        become ``-``, so that labels survive CSV files and marl-eval's rule against commas)."""
        extra = [f"{k}={_text(v)}" for k, v in self.key.items() if k not in ("env", "algo")]
        return " ".join([self.algo, *extra])

    @property
    def samples(self) -> list[Sample]:
        return [s for run in self.runs for s in run.samples]

    def columns(self) -> list[str]:
        return sorted({name for run in self.runs for name in run.columns})


def _text(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "-".join(_text(v) for v in value)
    return str(value)


def is_run(folder: Path) -> bool:
    """Whether ``folder`` is a run folder (``config.yaml`` and ``metrics.csv``)."""
    return (folder / "config.yaml").is_file() and (folder / "metrics.csv").is_file()


def find_runs(source: str | Path) -> list[Path]:
    """``source`` itself when it is a run folder, else every run folder below it (sorted).
    Raises RunError when there is none."""
    root = Path(source)
    if not root.is_dir():
        raise RunError(f"SOURCE {str(root)!r} is not a folder")
    if is_run(root):
        return [root]
    found = sorted(p.parent for p in root.rglob("metrics.csv") if is_run(p.parent))
    # a run's own subfolders are never runs of their own
    runs = [p for p in found if not any(q != p and q in p.parents for q in found)]
    if not runs:
        raise RunError(
            f"SOURCE {str(root)!r} holds no run folder (a folder with config.yaml and metrics.csv)"
        )
    return runs


def _float(cell: str) -> float:
    try:
        return float(cell) if cell != "" else math.nan
    except ValueError:
        return math.nan


def read_run(path: str | Path) -> Run:
    """Read one run folder. Raises RunError on a malformed config.yaml or metrics.csv."""
    path = Path(path)
    try:
        config = yaml.safe_load((path / "config.yaml").read_text())
    except yaml.YAMLError:
        raise RunError(f"{str(path / 'config.yaml')!r} is not valid YAML") from None
    if not isinstance(config, dict) or "algo" not in config or "env" not in config:
        raise RunError(f"{str(path / 'config.yaml')!r} does not name an algo and an env")
    with (path / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "seed" not in rows[0] or "iteration" not in rows[0]:
        raise RunError(f"{str(path / 'metrics.csv')!r} has no rows with seed and iteration")
    summary: dict[str, Any] = {}
    if (path / "summary.json").is_file():
        try:
            summary = json.loads((path / "summary.json").read_text())
        except json.JSONDecodeError:
            summary = {}  # a run killed mid-write: the metrics are still good
    seeds, initial_returns = summary.get("seeds", []), summary.get("initial_eval_return", [])
    # a summary that does not list one return per seed is not trusted for the x = 0 point
    initial = (
        dict(zip(seeds, initial_returns, strict=True)) if len(seeds) == len(initial_returns) else {}
    )
    by_seed: dict[int, list[dict[str, str]]] = {}
    for row in rows:
        by_seed.setdefault(int(_float(row["seed"])), []).append(row)
    samples = []
    for seed, seed_rows in sorted(by_seed.items()):
        seed_rows.sort(key=lambda r: _float(r["iteration"]))
        columns = {name: np.array([_float(r[name]) for r in seed_rows]) for name in seed_rows[0]}
        value = initial.get(seed)
        samples.append(Sample(path, seed, columns, None if value is None else float(value)))
    return Run(path, config, summary, samples)


def load_runs(source: str | Path) -> list[Run]:
    """Every run under ``source`` (``find_runs``), read."""
    return [read_run(path) for path in find_runs(source)]


def _hashable(value: Any) -> Any:
    return tuple(_hashable(v) for v in value) if isinstance(value, list | tuple) else value


def group_runs(runs: Iterable[Run]) -> list[Group]:
    """Group runs by env, algo and every other config key whose value differs between runs
    (``NON_GROUPING_KEYS`` aside). Groups come sorted by env, then algo, then key."""
    runs = list(runs)
    keys = sorted({k for run in runs for k in run.config} - NON_GROUPING_KEYS - {"env", "algo"})
    differing = [k for k in keys if len({repr(_hashable(run.config.get(k))) for run in runs}) > 1]
    groups: dict[tuple, Group] = {}
    for run in runs:
        key = {"env": run.config["env"], "algo": run.config["algo"]}
        key.update({k: run.config.get(k) for k in differing})
        ident = tuple(repr(_hashable(v)) for v in key.values())
        if ident not in groups:
            groups[ident] = Group(str(key["env"]), str(key["algo"]), key)
        groups[ident].runs.append(run)
    return sorted(groups.values(), key=lambda g: (g.env, g.algo, g.label))
