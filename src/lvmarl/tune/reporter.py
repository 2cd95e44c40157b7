"""The trial's side of pruning: the training process of a trial reports every evaluation to the
study and stops when the study's pruner says so.

``lvmarl tune`` starts each trial as ``lvmarl train`` with the study's storage, name and the
trial's number in the environment (``trial_environment``); ``lvmarl train`` then hands the
reporter of ``reporter_from_environment`` to the training loop, which calls it after every
evaluation. Pruning thus works wherever the trial runs (another process, a Ray task on another
node): the intermediate values and the pruner's decision go through the shared storage.
"""

from __future__ import annotations

import math
import os
import socket
from collections.abc import Mapping
from typing import Any

from lvmarl.config.engine import ConfigError
from lvmarl.tune.objective import evaluation_value, metric_name

STORAGE = "LVMARL_TUNE_STORAGE"
STUDY = "LVMARL_TUNE_STUDY"
TRIAL = "LVMARL_TUNE_TRIAL"
# The trial's user attribute naming the process that trains it (host:pid).
PROCESS = "process"


def trial_environment(storage: str, study: str, number: int) -> dict[str, str]:
    """The environment variables that make ``lvmarl train`` report to trial ``number``."""
    return {STORAGE: storage, STUDY: study, TRIAL: str(number)}


def process_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class TrialReporter:
    """Reports each evaluation's value (the mean over the seeds) to a trial of a study at the
    evaluation's env step, and says when the study's pruner stops the trial. ``total_steps``:
    the run's, of which the pruner's warm-up is a fraction."""

    def __init__(self, storage_url: str, study_name: str, number: int, total_steps: int):
        import optuna

        from lvmarl.tune.study import IDENTITY, PRUNING, make_pruner, open_storage

        storage = open_storage(storage_url)
        try:
            study_id = storage.get_study_id_from_name(study_name)
            trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, number)
        except KeyError:
            raise ConfigError(
                f"{STUDY}={study_name!r}, {TRIAL}={number}: no such trial in {storage_url!r}"
            ) from None
        attrs = storage.get_study_user_attrs(study_id)
        self.metric = attrs[IDENTITY]["metric"]
        self.pruner = attrs[PRUNING]["pruner"]
        warmup = math.ceil(float(attrs[PRUNING]["warmup"]) * total_steps)
        study = optuna.load_study(
            study_name=study_name, storage=storage, pruner=make_pruner(attrs[PRUNING], warmup)
        )
        self.number = number
        self._storage = storage
        self._trial_id = trial_id
        self._trial = optuna.trial.Trial(study, trial_id)
        try:
            storage.set_trial_user_attr(trial_id, PROCESS, process_name())
        except optuna.exceptions.UpdateFinishedTrialError:
            raise ConfigError(f"trial {number} of study {study_name!r} has ended already") from None

    def __call__(self, evaluation: Mapping[str, Any]) -> str | None:
        """Report ``evaluation`` (an ``eval_history`` entry); the reason to stop, or None."""
        value = evaluation_value(evaluation, self.metric)
        step = int(evaluation["env_steps"])
        if value is None:
            return None
        reported = self._storage.get_trial(self._trial_id).intermediate_values
        # a resumed trial evaluates again where it had reported already
        if step not in reported:
            self._trial.report(value, step)
        if not self._trial.should_prune():
            return None
        best = max([value, *reported.values()])
        name = metric_name(self.metric, evaluation)
        return (
            f"pruned by the study's {self.pruner} pruner at {step:,} env steps: the best "
            f"{name} so far, {best:.4g}, is below the median of the finished trials there"
        )


def reporter_from_environment(total_steps: int) -> TrialReporter | None:
    """The reporter of the trial the environment names (a run of ``total_steps`` env steps),
    or None outside a study."""
    storage = os.environ.get(STORAGE)
    if not storage:
        return None
    study, number = os.environ.get(STUDY, ""), os.environ.get(TRIAL, "")
    if not study or not number.isdigit():
        raise ConfigError(f"{STORAGE} is set, but {STUDY} or {TRIAL} is missing or not a number")
    return TrialReporter(storage, study, int(number), total_steps)
