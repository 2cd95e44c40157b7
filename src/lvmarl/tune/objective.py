"""A trial's numbers: the value of one evaluation (what a trial reports to the pruner) and the
score of a finished run (what the study maximizes).

Both read the evaluations a run records (``summary.json``'s ``eval_history``: per evaluation
its ``iteration``, ``env_steps`` and one value per seed of ``eval_return``, and of
``eval_win_rate`` on tasks with wins). The metric ``auto`` is the win rate where a task reports
one, else the return. A value is the mean over the seeds; the score is the final evaluation's
value (``objective=final``) or the mean of the last ``last`` evaluations' (``objective=last``),
the evaluation before training left out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

WIN_RATE = "eval_win_rate"
RETURN = "eval_return"


def metric_name(metric: str, evaluation: Mapping[str, Any]) -> str:
    """The column ``metric`` stands for in ``evaluation`` (``auto`` resolved)."""
    if metric == "auto":
        return WIN_RATE if WIN_RATE in evaluation else RETURN
    return metric


def evaluation_value(evaluation: Mapping[str, Any], metric: str) -> float | None:
    """The mean over the seeds of ``metric`` in one evaluation; None when no seed has one (all
    stopped) or the task does not report that metric."""
    values = evaluation.get(metric_name(metric, evaluation))
    finite = [float(v) for v in values or [] if v is not None and math.isfinite(float(v))]
    return sum(finite) / len(finite) if finite else None


def score(
    history: Sequence[Mapping[str, Any]], metric: str, objective: str, last: int
) -> float | None:
    """The score of a run's ``history`` (``eval_history``); None when it has no evaluation
    after training, or one without a value."""
    trained = [e for e in history if int(e["iteration"]) > 0]
    if not trained:
        return None
    window = trained[-1:] if objective == "final" else trained[-last:]
    values = [evaluation_value(e, metric) for e in window]
    if any(v is None for v in values):
        return None
    return sum(values) / len(values)
