"""What a study leaves in its folder besides the trials' run folders: ``trials.csv`` (one row per
trial), ``best/`` (the best finished trial's ``config.yaml``, which ``lvmarl train config=``
replays, and ``trial.yaml``: its number, score and parameters) and the figures
(``figures.py``). All are rewritten from the study whenever a trial ends.
"""

from __future__ import annotations

import csv
import io
import shutil
from pathlib import Path
from typing import Any

import yaml

from lvmarl.config.engine import save_yaml
from lvmarl.sweep.grid import cli_token
from lvmarl.tune.plan import TunePlan

TRIALS_CSV = "trials.csv"
BEST = "best"
# Optuna's trial states as the study's files name them.
STATES = {"COMPLETE": "finished", "PRUNED": "pruned", "FAIL": "failed", "RUNNING": "running"}
RUN_DIR = "run_dir"
ENV_STEPS = "env_steps"


def state_name(trial: Any) -> str:
    return STATES.get(trial.state.name, trial.state.name.lower())


def trial_rows(plan: TunePlan, trials: list[Any]) -> list[dict[str, Any]]:
    """A row per trial: number, state, score, each entry's value, the env steps it trained
    (once it ended), its run folder."""
    rows = []
    for trial in sorted(trials, key=lambda t: t.number):
        row: dict[str, Any] = {
            "number": trial.number,
            "state": state_name(trial),
            "score": "" if trial.value is None or trial.state.name != "COMPLETE" else trial.value,
        }
        for entry in plan.entries:
            value = trial.params.get(entry.name)
            row[entry.name] = "" if value is None else cli_token(value)
        row[ENV_STEPS] = trial.user_attrs.get(ENV_STEPS, "")
        row[RUN_DIR] = trial.user_attrs.get(RUN_DIR, "")
        rows.append(row)
    return rows


def write_trials_csv(plan: TunePlan, trials: list[Any]) -> Path:
    """Write ``trials.csv`` (whole, then renamed into place: a reader never sees half)."""
    columns = ["number", "state", "score", *(e.name for e in plan.entries), ENV_STEPS, RUN_DIR]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(trial_rows(plan, trials))
    path = plan.out / TRIALS_CSV
    temporary = path.with_suffix(".csv.tmp")
    temporary.write_text(buffer.getvalue())
    temporary.replace(path)
    return path


def best_trial(trials: list[Any]) -> Any | None:
    """The finished trial with the highest score (the first of equals), or None."""
    finished = [t for t in trials if t.state.name == "COMPLETE" and t.value is not None]
    return max(finished, key=lambda t: (t.value, -t.number)) if finished else None


def write_best(plan: TunePlan, trial: Any) -> Path:
    """``best/config.yaml`` (the trial's own, or, when its run folder is on another machine,
    the configuration its parameters give) and ``best/trial.yaml``."""
    best = plan.out / BEST
    best.mkdir(parents=True, exist_ok=True)
    run_dir = trial.user_attrs.get(RUN_DIR)
    source = Path(run_dir) / "config.yaml" if run_dir else None
    if source is not None and source.is_file():
        shutil.copyfile(source, best / "config.yaml")
    else:
        from lvmarl.config.train import make_config

        values = dict(plan.fixed)
        for entry in plan.entries:
            values.update(entry.assign(trial.params[entry.name]))
        save_yaml(make_config(values), best / "config.yaml")
    document = {
        "number": trial.number,
        "score": trial.value,
        "objective": plan.options.objective,
        "metric": plan.options.metric,
        "params": {name: cli_token(value) for name, value in trial.params.items()},
        RUN_DIR: trial.user_attrs.get(RUN_DIR, ""),
    }
    (best / "trial.yaml").write_text(yaml.safe_dump(document, sort_keys=False))
    return best / "config.yaml"
