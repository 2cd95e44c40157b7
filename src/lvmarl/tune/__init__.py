"""``lvmarl tune``: a hyperparameter search with Optuna, each trial an ordinary ``lvmarl train``
run in a subprocess or a Ray task (the sweep's backends), the study kept in an Optuna storage
(an SQLite file in the study folder, or any RDB URL), pruned on the trials' evaluations from
their own processes, and resumable (``docs/tuning.md``).

``space`` parses the search space and holds the named spaces, ``plan`` checks a study before
anything is written, ``study`` opens its storage and makes its sampler and pruner, ``reporter``
is the trial's side of pruning, ``objective`` turns evaluations into scores, ``execute`` runs
the trials, ``outputs`` and ``figures`` write what a study leaves besides its run folders.
"""

from lvmarl.tune.execute import make_backend, run_tune
from lvmarl.tune.plan import TuneConfig, TunePlan, plan_tune, tune_values
from lvmarl.tune.space import NAMED_SPACES, Entry, space_lines

__all__ = [
    "NAMED_SPACES",
    "Entry",
    "TuneConfig",
    "TunePlan",
    "make_backend",
    "plan_tune",
    "run_tune",
    "space_lines",
    "tune_values",
]
