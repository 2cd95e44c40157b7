"""Where a study lives: its Optuna storage (an SQLite file in the study folder, or any RDB URL
that several machines share), the checks that a folder or a storage holds this study and no
other, and the sampler and pruner it runs with.

The study keeps what identifies it (the fixed training configuration, the space, the objective)
in its user attributes, and the pruner's settings, which every trial's process reads to decide
on pruning. A folder is claimed by its ``tune.yaml``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import yaml

from lvmarl.config.engine import ConfigError

if TYPE_CHECKING:
    import optuna

# The study folder's files: the SQLite storage (unless storage= names another) and the
# ``tune.yaml`` that claims the folder and continues the study.
STUDY_FILE = "study.db"
REPRODUCTION = "tune.yaml"

IDENTITY = "lvmarl_tune"
PRUNING = "lvmarl_tune_pruning"
FORMAT = "lvmarl-tune"
VERSION = 1
# Seconds an SQLite connection waits for another process's write (trials report from their
# own processes while the study asks and tells).
SQLITE_TIMEOUT = 120


class StudyPlan(Protocol):
    """What this module reads of a checked study (``plan.TunePlan``, which imports this
    module, so the dependency runs one way)."""

    out: Path
    storage: str  # the Optuna RDB URL
    study: str  # the study's name
    identity: dict[str, Any]  # what makes two studies the same
    options: Any  # the study's ``TuneConfig``
    entries: list[Any]  # the search space's entries

    def pruning(self) -> dict[str, Any]: ...


def quiet_optuna() -> None:
    """Optuna's info lines (one per trial) would interleave with the study's own."""
    import optuna

    optuna.logging.set_verbosity(logging.WARNING)


def sqlite_path(url: str) -> Path | None:
    """The file of an ``sqlite:///`` URL (None for another database)."""
    prefix = "sqlite:///"
    return Path(url[len(prefix) :]) if url.startswith(prefix) else None


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """The RDB storage at ``url``; a bad URL, a missing driver or an unreadable database is a
    ``ConfigError``."""
    import optuna

    quiet_optuna()
    kwargs = {"connect_args": {"timeout": SQLITE_TIMEOUT}} if sqlite_path(url) else {}
    try:
        return optuna.storages.RDBStorage(url, engine_kwargs=kwargs)
    except Exception as error:  # SQLAlchemy's and the drivers' errors have no common base
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ConfigError(f"storage {url!r} cannot be opened: {first[:200]}") from None


def _exists(url: str) -> bool:
    """Whether opening ``url`` would find a database rather than create one."""
    path = sqlite_path(url)
    return path is None or path.is_file()


def read_identity(storage: Any, name: str) -> dict[str, Any] | None:
    """The identity of the study ``name`` in ``storage`` (None when there is no such study)."""
    try:
        study_id = storage.get_study_id_from_name(name)
    except KeyError:
        return None
    attrs = storage.get_study_user_attrs(study_id)
    if IDENTITY not in attrs:
        raise ConfigError(
            f"the study {name!r} in {storage.url!r} was not made by lvmarl tune; give another "
            "study= or out="
        )
    return attrs[IDENTITY]


def _difference(theirs: dict[str, Any], ours: dict[str, Any]) -> str:
    """What sets two identities apart, in a few words."""
    if theirs.get("space") != ours["space"]:
        names = [e["name"] for e in theirs.get("space", [])]
        return f"it searches {', '.join(names) or 'nothing'} with other choices or ranges"
    for key in sorted(set(theirs.get("train", {})) | set(ours["train"])):
        there, here = theirs.get("train", {}).get(key), ours["train"].get(key)
        if there != here:
            return f"{key}={there!r} there, {here!r} here"
    for key in ("objective", "last", "metric"):
        if theirs.get(key) != ours.get(key):
            return f"{key}={theirs.get(key)!r} there, {ours.get(key)!r} here"
    return "another format"


def check_identity(plan: StudyPlan, theirs: dict[str, Any] | None) -> None:
    """Refuse a storage whose study of this name is another study."""
    if theirs is None:
        return
    ours = {"format": FORMAT, "format_version": VERSION, **plan.identity}
    if theirs != ours:
        raise ConfigError(
            f"the study {plan.study!r} in {plan.storage!r} is a different study "
            f"({_difference(theirs, ours)}); choose another out= or study="
        )


def check_folder(plan: StudyPlan) -> None:
    """Refuse an ``out`` that is a file, a non-empty folder that is no study folder, or the
    folder of another storage or study name."""
    out = plan.out
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out {str(out)!r} is a file, not a folder; choose another out=")
    if not out.is_dir() or not any(out.iterdir()):
        return
    claim = out / REPRODUCTION
    if not claim.is_file():
        raise ConfigError(
            f"out {str(out)!r} is not empty and holds no study (no {REPRODUCTION}); choose "
            "another out="
        )
    try:
        document = yaml.safe_load(claim.read_text()) or {}
    except yaml.YAMLError:
        raise ConfigError(f"{str(claim)!r} is not valid YAML; choose another out=") from None
    storage = document.get("storage") or f"sqlite:///{out / STUDY_FILE}"
    study = document.get("study") or out.name
    if (storage, study) != (plan.storage, plan.study):
        raise ConfigError(
            f"out {str(out)!r} holds the study {study!r} of {storage!r}, not {plan.study!r} "
            f"of {plan.storage!r}; choose another out="
        )


def check_storage(plan: StudyPlan) -> None:
    """Refuse a storage that holds another study under this name (nothing is created: a new
    SQLite file is not opened)."""
    if not _exists(plan.storage):
        return
    storage = open_storage(plan.storage)
    try:
        check_identity(plan, read_identity(storage, plan.study))
    finally:
        storage.remove_session()
        storage.engine.dispose()


def make_sampler(plan: StudyPlan) -> optuna.samplers.BaseSampler:
    import optuna

    options = plan.options
    if options.sampler == "grid":

        class StudyGrid(optuna.samplers.GridSampler):
            """Optuna's grid, which leaves the study's end to lvmarl tune (it would stop the
            study from inside an objective function, which tune has none of)."""

            def after_trial(self, study: Any, trial: Any, state: Any, values: Any) -> None:
                pass

        grid = {entry.name: list(entry.choices) for entry in plan.entries}
        return StudyGrid(grid, seed=options.sampler_seed)
    if options.sampler == "random":
        return optuna.samplers.RandomSampler(seed=options.sampler_seed)
    return optuna.samplers.TPESampler(
        seed=options.sampler_seed, n_startup_trials=options.startup_trials
    )


def make_pruner(settings: dict[str, Any], warmup_steps: int) -> optuna.pruners.BasePruner:
    """The pruner of the study's ``settings`` (``PRUNING``) for a trial that may be pruned after
    ``warmup_steps`` env steps."""
    import optuna

    if settings.get("pruner") == "median":
        return optuna.pruners.MedianPruner(
            n_startup_trials=int(settings["startup"]), n_warmup_steps=warmup_steps
        )
    return optuna.pruners.NopPruner()


def open_study(plan: StudyPlan) -> tuple[optuna.Study, Any]:
    """The study (created when new, checked again otherwise) and its storage; the pruner's
    settings are the plan's from now on."""
    import optuna

    storage = open_storage(plan.storage)
    check_identity(plan, read_identity(storage, plan.study))
    study = optuna.create_study(
        storage=storage,
        study_name=plan.study,
        direction="maximize",
        sampler=make_sampler(plan),
        load_if_exists=True,
    )
    study.set_user_attr(IDENTITY, {"format": FORMAT, "format_version": VERSION, **plan.identity})
    study.set_user_attr(PRUNING, plan.pruning())
    return study, storage
