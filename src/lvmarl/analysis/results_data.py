"""The reduced data behind docs/results.md: what ``lvmarl results`` keeps of the experiments'
run folders, as small CSV files that the repository holds.

A *panel* is one panel folder of one experiment (``<root>/<experiment>/cpu/<panel>/``, as
``lvmarl experiment NAME budget=cpu`` writes it). Reducing it writes
``<data>/<experiment>/<panel>/`` with three files:

- ``runs.csv``: one row per run folder: the keys that set runs apart (algo, n_envs,
  fixed_order, share_actor), its seeds, steps, status and wall-clock seconds;
- ``curves.csv``: (run, seed, env_steps, metric, value) at a coarse step grid: every
  evaluation, and the per-iteration diagnostics at about ``CURVE_POINTS`` points per run (the
  training return at those points, a diagnostic by position as the maximum since the previous
  point);
- ``finals.csv``: (run, seed, statistic, value): the last evaluation of each seed, and the
  maximum and the final (mean of the last quarter) of each diagnostic over training.

The theory jobs (``paper/theory``) reduce to ``<data>/paper/theory/<job>.csv``: their tables.
Everything on the results page is drawn from these files alone.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from lvmarl.analysis.runs import Run, find_runs, read_run
from lvmarl.analysis.stats import tail_mean
from lvmarl.logging.metrics import column_name

# The config keys that tell the runs of a claim apart; every run records each of them.
RUN_KEYS = ("algo", "env", "n_envs", "fixed_order", "share_actor", "total_steps", "seeds")
# Evaluation columns (every logged value is kept) and per-iteration diagnostics (thinned).
EVAL_METRICS = ("eval_return", "eval_win_rate")
DIAGNOSTICS = ("train_return",)
# Diagnostics by update position (the sequential schemes'; column_name names their columns).
POSITION_METRICS = ("adv_variance", "factor_max", "weight_max")
CURVE_POINTS = 40


@dataclass(frozen=True)
class PanelData:
    """The reduced data of one panel: rows of runs.csv, curves.csv and finals.csv as dicts
    (numbers as floats, the rest as strings)."""

    runs: list[dict[str, Any]]
    curves: list[dict[str, Any]]
    finals: list[dict[str, Any]]

    def run_ids(self, **where: Any) -> list[str]:
        """The runs whose keys equal ``where`` (values compared as text)."""
        return [r["run"] for r in self.runs if all(_same(r.get(k), v) for k, v in where.items())]

    def final(self, run: str, statistic: str) -> np.ndarray:
        """``statistic`` per seed of ``run``, in seed order (empty when never recorded)."""
        rows = [r for r in self.finals if r["run"] == run and r["statistic"] == statistic]
        return np.array([r["value"] for r in sorted(rows, key=lambda r: r["seed"])], float)

    def by_position(self, run: str, kind: str, metric: str) -> list[str]:
        """The statistics ``kind`` (max, tail) of ``metric`` at each update position of
        ``run``, position 0 first (empty when the run has no positions)."""
        found = {r["statistic"] for r in self.finals if r["run"] == run}
        return [f"{kind}_{c}" for c in _positions(found, metric, prefix=f"{kind}_")]

    def curve(self, run: str, metric: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Per seed of ``run``: (env_steps, values) of ``metric``, by step."""
        out: dict[int, list[tuple[float, float]]] = {}
        for r in self.curves:
            if r["run"] == run and r["metric"] == metric:
                out.setdefault(int(r["seed"]), []).append((r["env_steps"], r["value"]))
        return {
            seed: tuple(np.array(v, float) for v in zip(*sorted(points), strict=True))
            for seed, points in sorted(out.items())
        }

    def digest(self) -> str:
        """A SHA-256 of the tables as written (each with its rows' columns), which the figures
        drawn from them record."""
        tables = (self.runs, self.curves, self.finals)
        text = "".join(table_text(rows, list(rows[0])) for rows in tables if rows)
        return hashlib.sha256(text.encode()).hexdigest()


def window_max(values: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """At each kept index, the maximum of ``values`` since the previous kept index (the first:
    of everything up to it)."""
    starts = np.concatenate([[0], keep[:-1] + 1])
    return np.array([values[a : b + 1].max() for a, b in zip(starts, keep, strict=True)])


def _same(a: Any, b: Any) -> bool:
    """Equal as numbers where both are numbers (a table reads 20 back as 20.0), else as text."""
    try:
        return float(a) == float(b)
    except (TypeError, ValueError):
        return str(a) == str(b)


def _thin(n: int, points: int = CURVE_POINTS) -> np.ndarray:
    """Indices of about ``points`` evenly spaced rows of ``n``, the last one included."""
    if n <= points:
        return np.arange(n)
    return np.unique(np.append(np.linspace(0, n - 1, points).round().astype(int), n - 1))


def _run_row(run: Run, name: str) -> dict[str, Any]:
    summary = run.summary
    row: dict[str, Any] = {"run": name}
    row.update({k: run.config.get(k) for k in RUN_KEYS})
    row.update(
        status=summary.get("status", "unknown"),
        env_steps=summary.get("env_steps", math.nan),
        wall_seconds=summary.get("total_wall_seconds", math.nan),
        compile_seconds=summary.get("compile_seconds", math.nan),
        finished=_date(run.path / "summary.json"),
    )
    return row


def _date(path: Path) -> str:
    """The UTC date ``path`` was last written (empty when it does not exist)."""
    if not path.is_file():
        return ""
    return datetime.fromtimestamp(path.stat().st_mtime, UTC).strftime("%Y-%m-%d")


def reduce_run(run: Run, name: str) -> tuple[list[dict], list[dict]]:
    """Curves and finals rows of one run (``name``: its id in the panel's tables)."""
    curves, finals = [], []
    for sample in run.samples:
        positions = [c for m in POSITION_METRICS for c in _positions(sample.columns, m)]

        def add(metric: str, xs: np.ndarray, ys: np.ndarray, sample=sample) -> None:
            for x, y in zip(xs, ys, strict=True):
                curves.append(
                    {"run": name, "seed": sample.seed, "env_steps": float(x), "metric": metric,
                     "value": float(y)}
                )  # fmt: skip

        for metric in EVAL_METRICS:
            xs, ys = sample.curve(metric)
            if len(ys):
                add(metric, xs, ys)
                finals.append(_final(name, sample.seed, f"final_{metric}", ys[-1]))
        for metric in (*DIAGNOSTICS, *positions):
            xs, ys = sample.curve(metric)
            if not len(ys):
                continue
            keep = _thin(len(ys))
            if metric in DIAGNOSTICS:
                add(metric, xs[keep], ys[keep])
            else:
                # a diagnostic by position keeps the largest value of each stretch of the grid,
                # so that a spike between two grid points is not lost
                add(metric, xs[keep], window_max(ys, keep))
            if metric != "train_return":
                finals.append(_final(name, sample.seed, f"max_{metric}", np.max(ys)))
            tail = tail_mean(ys)
            if metric != "train_return" and math.isfinite(tail):
                finals.append(_final(name, sample.seed, f"tail_{metric}", tail))
    return curves, finals


def _positions(names: Iterable[str], metric: str, prefix: str = "") -> list[str]:
    """The columns of ``metric`` at positions 0, 1, ... present in ``names`` (each behind
    ``prefix``), up to the first missing one."""
    names, columns = set(names), []
    while prefix + (column := column_name(metric, "position", len(columns))) in names:
        columns.append(column)
    return columns


def _final(run: str, seed: int, statistic: str, value: float) -> dict[str, Any]:
    return {"run": run, "seed": seed, "statistic": statistic, "value": float(value)}


def reduce_panel(folder: Path) -> PanelData:
    """The reduced data of every run folder under ``folder`` (``RunError`` when none)."""
    runs, curves, finals = [], [], []
    for path in find_runs(folder):
        run = read_run(path)
        name = path.relative_to(folder).as_posix()
        runs.append(_run_row(run, name))
        c, f = reduce_run(run, name)
        curves.extend(c)
        finals.extend(f)
    return PanelData(runs, curves, finals)


# -- CSV files ---------------------------------------------------------------------------------

TABLES = ("runs", "curves", "finals")


def _cell(value: Any) -> str:
    """A value as the tables write it: numbers in one canonical form (20 and 20.0 alike), so
    that a table read back and written again is the same text."""
    if isinstance(value, bool) or value is None:
        return "" if value is None else str(value)
    if isinstance(value, int | float | np.integer | np.floating):
        value = float(value)
        if math.isnan(value):
            return ""
        return str(int(value)) if value.is_integer() and abs(value) < 2**53 else repr(value)
    return str(value)


def table_text(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    """The CSV text of ``rows`` with ``columns``."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    return buffer.getvalue()


def write_table(path: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(table_text(rows, columns))


def _value(text: str) -> Any:
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        return text


def read_table(path: Path, text_columns: Iterable[str] = ()) -> list[dict[str, Any]]:
    """A table written by ``write_table``: numbers as floats except ``text_columns``."""
    keep = set(text_columns)
    with path.open(newline="") as f:
        return [
            {k: (v if k in keep else _value(v)) for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


COLUMNS = {
    "runs": (
        "run",
        *RUN_KEYS,
        "status",
        "env_steps",
        "wall_seconds",
        "compile_seconds",
        "finished",
    ),
    "curves": ("run", "seed", "env_steps", "metric", "value"),
    "finals": ("run", "seed", "statistic", "value"),
}
TEXT = {"runs": ("run", "algo", "env", "fixed_order", "share_actor", "status", "finished"),
        "curves": ("run", "metric"), "finals": ("run", "statistic")}  # fmt: skip


def write_panel(folder: Path, data: PanelData) -> None:
    """Write the panel's three tables into ``folder``."""
    for table in TABLES:
        write_table(folder / f"{table}.csv", getattr(data, table), COLUMNS[table])


def read_panel(folder: Path) -> PanelData | None:
    """The panel's tables from ``folder``, or None when it holds none."""
    if not all((folder / f"{t}.csv").is_file() for t in TABLES):
        return None
    return PanelData(*(read_table(folder / f"{t}.csv", TEXT[t]) for t in TABLES))


# -- the theory jobs ---------------------------------------------------------------------------

PROP1_COLUMNS = (
    "position",
    "expected_ratio_product",
    "expected_ratio_product_clipped",
    "variance",
    "variance_clipped",
)
CONVERGE_COLUMNS = ("K", "nash_gap_mean", "nash_gap_last", "max_weight")


def reduce_theory(folder: Path, data: Path) -> list[str]:
    """The tables of the theory jobs under ``folder`` (``prop1.json``, ``converge.json``) as
    ``<data>/<job>.csv``, with the fitted slope of a convergence job in its own column; returns
    the jobs written."""
    written = []
    for path in sorted(folder.glob("*/prop1.json")) + sorted(folder.glob("*/converge.json")):
        payload = json.loads(path.read_text())
        job = path.parent.name
        if path.name == "prop1.json":
            columns = PROP1_COLUMNS
        else:
            columns = CONVERGE_COLUMNS
        rows = [
            dict(zip(columns, values, strict=True))
            for values in zip(*(payload[c] for c in columns), strict=True)
        ]
        if path.name == "converge.json":
            for row in rows:
                row["fitted_slope"] = payload["fitted_slope"]
            columns = (*columns, "fitted_slope")
        else:
            for row in rows:
                row["agents"], row["C"] = payload["agents"], payload["C"]
            columns = (*columns, "agents", "C")
        write_table(data / f"{job}.csv", rows, columns)
        written.append(job)
    return written
