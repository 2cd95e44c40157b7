"""The study's figures (PNG, matplotlib's Agg backend; no browser): the optimization history
(each trial's score by trial number, pruned trials at their last reported value, and the best
score so far) and the parameter importances (Optuna's PED-ANOVA estimate over the finished
trials: the share of the score's variation among the best trials that each entry explains).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

HISTORY = "history.png"
IMPORTANCE = "importance.png"
# Fewer finished trials give Optuna's importances no meaning (it returns them equal).
MIN_TRIALS_FOR_IMPORTANCE = 2


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def history_figure(trials: list[Any], label: str, path: Path) -> Path:
    """Scores of the finished trials, the last reported values of the pruned ones, and the
    running best, by trial number; ``label`` names the score."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    finished = sorted((t for t in trials if t.state.name == "COMPLETE"), key=lambda t: t.number)
    pruned = [t for t in trials if t.state.name == "PRUNED" and t.intermediate_values]
    if finished:
        ax.plot([t.number for t in finished], [t.value for t in finished], "o", label="finished")
        best, steps = -float("inf"), []
        for t in finished:
            best = max(best, t.value)
            steps.append(best)
        ax.step([t.number for t in finished], steps, where="post", label="best so far")
    if pruned:
        last = [t.intermediate_values[max(t.intermediate_values)] for t in pruned]
        ax.plot([t.number for t in pruned], last, "x", color="gray", label="pruned (last value)")
    ax.set_xlabel("trial")
    ax.set_ylabel(label)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_title("optimization history")
    if finished or pruned:
        ax.legend()
    return _save(fig, path)


def importances(study: Any) -> tuple[dict[str, float], str | None]:
    """Optuna's parameter importances over the finished trials and, when it could not tell
    them apart, why (its warning); empty with a reason for too few trials."""
    import optuna

    finished = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if len(finished) < MIN_TRIALS_FOR_IMPORTANCE:
        return {}, f"{len(finished)} finished trial(s): too few to compare parameters"
    evaluator = optuna.importance.PedAnovaImportanceEvaluator()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            values = optuna.importance.get_param_importances(study, evaluator=evaluator)
        except (ValueError, RuntimeError) as error:
            return {}, str(error).splitlines()[0] if str(error) else type(error).__name__
    note = str(caught[0].message) if caught else None
    return dict(values), note


def importance_figure(values: dict[str, float], note: str | None, path: Path) -> Path:
    """A bar per entry, most important at the top; ``note`` under the title."""
    plt = _pyplot()
    names = list(values)[::-1]
    fig, ax = plt.subplots(figsize=(6.4, 1.2 + 0.45 * max(len(names), 1)))
    ax.barh(names, [values[n] for n in names])
    ax.set_xlabel("importance (PED-ANOVA)")
    ax.set_xlim(0.0, 1.0)
    ax.set_title("parameter importances" + (f"\n{note}" if note else ""), fontsize=9)
    return _save(fig, path)
