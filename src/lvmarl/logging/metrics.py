"""Self-describing run outputs: ``metrics.csv`` (one row per iteration per seed) and
``summary.json``."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import numpy as np

if TYPE_CHECKING:  # the readers of metrics.csv (lvmarl report) name columns without JAX
    from lvmarl.algorithms.metrics import UpdateMetrics

# What a vector metric's entries are indexed by (``UpdateMetrics.by_position`` / ``by_agent``).
Index = Literal["position", "agent"]

# Short column names for the paper's diagnostic; every other metric keeps its name.
_SHORT_NAMES = {"adv_variance": "adv_var"}
# What the column of a vector metric's entry adds to its name: ``_pos_k`` or ``_agent_i``.
_INDEX_SUFFIX: dict[Index, str] = {"position": "pos", "agent": "agent"}
LEADING_COLUMNS = ("env_steps", "seed", "iteration", "train_return", "eval_return")
# Placed after the leading columns when the run has them (tasks with wins, such as SMAX).
OUTCOME_COLUMNS = ("win_rate", "eval_win_rate")


class Cell(NamedTuple):
    """One number of a metrics row: its ``metrics.csv`` column and the name the scalar
    loggers (TensorBoard, W&B) give it."""

    column: str
    tag: str
    value: float | int


def column_name(metric: str, by: Index | None = None, index: int = 0) -> str:
    """The ``metrics.csv`` column of a metric: its own name for a scalar (``by=None``); for
    entry ``index`` of one by update position ``<name>_pos_<k>``, by agent
    ``<name>_agent_<i>`` (``adv_variance`` is shortened to ``adv_var``)."""
    if by is None:
        return metric
    return f"{_SHORT_NAMES.get(metric, metric)}_{_INDEX_SUFFIX[by]}_{index}"


def logger_tag(metric: str, by: Index | None = None, index: int = 0) -> str:
    """The scalar loggers' name of the same number: ``<name>/pos_<k>``, ``<name>/agent_<i>``,
    or the scalar's own name."""
    if by is None:
        return metric
    return f"{_SHORT_NAMES.get(metric, metric)}/{_INDEX_SUFFIX[by]}_{index}"


def iteration_cells(metrics: UpdateMetrics, index: int) -> list[Cell]:
    """Iteration ``index`` of metrics stacked [iterations, ...] (already on the host) as cells:
    every scalar, and every entry of the vectors by position and by agent."""
    cells = []
    groups: tuple[tuple[Index | None, dict[str, Any]], ...] = (
        (None, metrics.scalars),
        ("position", metrics.by_position),
        ("agent", metrics.by_agent),
    )
    for by, group in groups:
        for name, values in group.items():
            entries = np.asarray(values)[index].reshape(-1)
            for k, item in enumerate(entries):
                cells.append(Cell(column_name(name, by, k), logger_tag(name, by, k), item.item()))
    return cells


def flatten_iteration(metrics: UpdateMetrics, index: int) -> dict[str, float | int]:
    """Iteration ``index`` of metrics stacked [iterations, ...] as one row of ``metrics.csv``
    columns (``column_name``)."""
    return {cell.column: cell.value for cell in iteration_cells(metrics, index)}


def logger_tags(metrics: UpdateMetrics) -> dict[str, str]:
    """Every metrics column of ``metrics`` (stacked [iterations, ...]) -> its logger tag."""
    return {cell.column: cell.tag for cell in iteration_cells(metrics, 0)}


class MetricsWriter:
    """Appends rows to ``metrics.csv``; the columns are fixed by the first row.

    ``size`` and ``sha256()`` describe the bytes written so far (a checkpoint records them, so
    that a resumed run can drop the rows written after it). ``MetricsWriter.resume`` continues a
    file from such a point.
    """

    def __init__(self, path: Path):
        self.path = path
        self._file = None
        self._fieldnames: list[str] | None = None
        self._hash = hashlib.sha256()
        self.size = 0

    @classmethod
    def resume(cls, path: Path, size: int, sha256: str) -> MetricsWriter:
        """Continue ``path`` after its first ``size`` bytes, whose SHA-256 must be ``sha256``;
        the rest of the file is dropped. Raises ValueError if the file does not start so."""
        writer = cls(path)
        if size == 0:
            return writer
        if not metrics_prefix_ok(path, size, sha256):
            raise ValueError(f"{str(path)!r} does not start with the rows its checkpoint covers")
        data = path.read_bytes()[:size]
        header = data.split(b"\r\n", 1)[0].decode()
        writer._fieldnames = next(csv.reader([header]))
        writer._hash.update(data)
        writer.size = size
        writer._file = path.open("r+b")
        writer._file.truncate(size)
        writer._file.seek(size)
        return writer

    def write(self, rows: list[dict[str, Any]]) -> None:
        if not rows:
            return
        text = io.StringIO(newline="")
        if self._fieldnames is None:
            outcomes = [k for k in OUTCOME_COLUMNS if k in rows[0]]
            first = (*LEADING_COLUMNS, *outcomes)
            rest = sorted(k for k in rows[0] if k not in first)
            self._fieldnames = [*first, *rest]
            self._file = self.path.open("wb")
            csv.DictWriter(text, fieldnames=self._fieldnames).writeheader()
        writer = csv.DictWriter(text, fieldnames=self._fieldnames)
        for row in rows:
            writer.writerow({k: _cell(v) for k, v in row.items()})
        data = text.getvalue().encode()
        self._file.write(data)
        self._file.flush()
        self._hash.update(data)
        self.size += len(data)

    def sha256(self) -> str:
        return self._hash.hexdigest()

    def sync(self) -> None:
        """Flush the rows to the disk (before a checkpoint records them)."""
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def metrics_prefix_ok(path: Path, size: int, sha256: str) -> bool:
    """Whether ``path`` starts with ``size`` bytes whose SHA-256 is ``sha256`` (an empty prefix
    always matches, even a missing file)."""
    if size == 0:
        return True
    try:
        with path.open("rb") as f:
            data = f.read(size)
    except OSError:
        return False
    return len(data) == size and hashlib.sha256(data).hexdigest() == sha256


def _cell(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return ""
    if isinstance(value, float):
        return f"{value:.7g}"
    return value


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``path`` atomically: a crash leaves the old file or the new one, never a part."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serializable: {type(value)}")
