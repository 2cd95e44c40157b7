"""What the loop keeps across chunks and across a resume (in the checkpoint's meta): the
iteration and chunk reached, the evaluations, the stopped seeds and the run's segments; and
the ``metrics.csv`` rows of a chunk."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import jax
import numpy as np

from lvmarl.algorithms.metrics import UpdateMetrics
from lvmarl.logging.metrics import flatten_iteration


@dataclass
class Book:
    """The run's records; its fields are the checkpoint meta's keys of the same names."""

    iteration: int
    chunk: int
    initial_eval: list[float]
    eval_return: list[float | None]
    eval_history: list[dict[str, Any]]
    stopped: list[dict[str, Any]]
    segments: list[dict[str, Any]]
    # Per-seed evaluation columns beyond the return (eval_win_rate, ...; tasks that report
    # outcomes): at iteration 0 and from the latest evaluation (None for a stopped seed).
    initial_extras: dict[str, list[float]] = field(default_factory=dict)
    eval_extras: dict[str, list[float | None]] = field(default_factory=dict)

    @classmethod
    def start(cls, initial: np.ndarray, extras: Mapping[str, np.ndarray]) -> Book:
        """The records of a new run, whose evaluation before training gave ``initial`` [S]
        and ``extras`` (name -> [S])."""
        values = [float(x) for x in initial]
        columns = {name: [float(x) for x in v] for name, v in extras.items()}
        history = [{"iteration": 0, "env_steps": 0, "eval_return": values, **columns}]
        return cls(0, 0, values, list(values), history, [], [], columns, dict(columns))

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> Book:
        return cls(**{k: meta[k] for k in cls.__dataclass_fields__ if k in meta})

    def to_meta(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def stopped_mask(self, seeds: int) -> np.ndarray:
        """[S] bool: the seeds the NaN guard stopped."""
        mask = np.zeros((seeds,), bool)
        for entry in self.stopped:
            mask[entry["index"]] = True
        return mask

    def record_evaluation(
        self,
        env_steps: int,
        returns: np.ndarray,
        extras: Mapping[str, np.ndarray],
        stopped: np.ndarray,
    ) -> dict[str, Any]:
        """Record the evaluation after the current iteration (returns [S], extras name -> [S];
        None for the ``stopped`` seeds); returns its ``eval_history`` entry."""
        self.eval_return = [None if stopped[s] else float(r) for s, r in enumerate(returns)]
        self.eval_extras = {
            name: [None if stopped[s] else float(v) for s, v in enumerate(values)]
            for name, values in extras.items()
        }
        entry = {
            "iteration": self.iteration,
            "env_steps": env_steps,
            "eval_return": self.eval_return,
            **self.eval_extras,
        }
        self.eval_history.append(entry)
        return entry

    def rows(
        self, metrics: UpdateMetrics, seeds: list[int], stopped: np.ndarray, evaluated: bool
    ) -> list[dict[str, Any]]:
        """The ``metrics.csv`` rows of the chunk that just ended (metrics [S, size, ...]) for the
        running seeds; its last row carries the evaluation when one ran after it."""
        size = np.asarray(metrics.scalars["train_return"]).shape[1]
        rows = []
        for s_index, seed in enumerate(seeds):
            if stopped[s_index]:
                continue
            seed_metrics = jax.tree.map(lambda v, s=s_index: v[s], metrics)
            for i in range(size):
                row = flatten_iteration(seed_metrics, i)
                row["seed"] = seed
                row["iteration"] = self.iteration - size + i + 1
                last = i == size - 1
                row["eval_return"] = self.eval_return[s_index] if evaluated and last else ""
                for name, values in self.eval_extras.items():
                    row[name] = values[s_index] if evaluated and last else ""
                rows.append(row)
        return rows
