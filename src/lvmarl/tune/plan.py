"""The keys of ``lvmarl tune`` and the checked plan of a study: its options, the fixed training
keys, the search space, the configuration every trial builds on, and where the study is kept.

Nothing is written while a plan is made: a bad key or value, an empty space, a range on a key
that takes choices only, or a folder or storage that holds another study is a ``ConfigError``.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal

from lvmarl.config.engine import ConfigError, build, field, load_yaml, parse_assignments, to_dict
from lvmarl.sweep.grid import cli_token, split_values
from lvmarl.tune.space import Entry, check_unique, named_space, parse_entry
from lvmarl.tune.study import STUDY_FILE, check_folder, check_storage

if typing.TYPE_CHECKING:
    from lvmarl.config.train import TrainConfig

TRIALS = "trials"
LOGS = "logs"
# Keys that change neither a trial's numbers nor its score: a study that differs from the
# command in these only is the same study; MACHINE_CHOSEN_KEYS count only where given.
_UNCOMPARED = ("out", "progress", "compile_cache", "env_workers")


@dataclass(frozen=True)
class TuneConfig:
    """The keys of the study itself; every other key is a training key (``lvmarl help
    train``), given one value (fixed) or a search entry (choices or a range)."""

    out: str = field(
        "",
        "the study folder: study.db, trials/, trials.csv, best/, the figures (default: "
        "runs/tune/<env>/<algo>, so that the same command run again continues the study)",
    )
    file: str = field("", "a YAML of keys, fixed values and search entries; given keys win")
    space: str = field("", "a named search space (lvmarl tune list); given entries add to it")
    trials: int = field(20, "trials the study ends with (finished, pruned or failed)", min=1)
    objective: Literal["final", "last"] = field(
        "final", "a trial's score: its final evaluation, or the mean of its last evaluations"
    )
    last: int = field(3, "objective=last: how many evaluations are averaged", min=1)
    metric: Literal["auto", "eval_return", "eval_win_rate"] = field(
        "auto", "what is maximized (auto: eval_win_rate on tasks with wins, else eval_return)"
    )
    sampler: Literal["tpe", "random", "grid"] = field(
        "tpe", "tpe: Optuna's TPE; random; grid: every combination of the choices once"
    )
    sampler_seed: int = field(0, "the sampler's random seed", min=0)
    startup_trials: int = field(5, "tpe: trials drawn at random before it models the scores", min=1)
    pruner: Literal["median", "none"] = field(
        "median", "median: stop a trial whose evaluation is below the median of the finished"
    )
    prune_startup: int = field(3, "median: finished trials before any trial is pruned", min=0)
    prune_warmup: float = field(
        0.2,
        "median: fraction of total_steps a trial trains before it can be pruned",
        min=0.0,
        max=1.0,
    )
    workers: int = field(1, "trials at once (each already uses every core it gets)", min=1)
    retries: int = field(1, "attempts after the first for a trial whose process fails", min=0)
    backend: Literal["local", "ray"] = field(
        "local", "local: subprocesses on this machine; ray: one Ray task per trial"
    )
    address: str = field(
        "", "ray: the cluster (auto: the one on this node; default: a new local Ray instance)"
    )
    cpus: float = field(1.0, "ray: CPUs reserved for each trial", gt=0.0)
    gpus: float = field(0.0, "ray: GPUs reserved for each trial", min=0.0)
    storage: str = field(
        "",
        "an Optuna RDB URL (postgresql://, mysql://, sqlite:///) that machines share "
        "(default: sqlite:///OUT/study.db)",
    )
    study: str = field("", "the study's name in its storage (default: the name of out)")

    def validate(self) -> None:
        from lvmarl.sweep.plan import check_ray_keys

        check_ray_keys(self)


TUNE_KEYS = tuple(f.name for f in fields(TuneConfig))


@dataclass
class TunePlan:
    """A checked study (``plan_tune``)."""

    options: TuneConfig
    out: Path
    fixed: dict[str, Any]  # the fixed training keys, as split_values gives them
    entries: list[Entry]
    base: TrainConfig  # the configuration at the space's first point (every check passed)
    storage: str  # the Optuna RDB URL
    study: str  # the study's name
    identity: dict[str, Any]  # what makes two studies the same (kept in the study)

    @property
    def trials_dir(self) -> Path:
        return self.out / TRIALS

    @property
    def logs(self) -> Path:
        return self.out / LOGS

    def pruning(self) -> dict[str, Any]:
        """The pruner's settings, which each trial's process reads from the study."""
        o = self.options
        return {"pruner": o.pruner, "startup": o.prune_startup, "warmup": o.prune_warmup}

    def trial_args(self, params: Mapping[str, Any]) -> list[str]:
        """The ``lvmarl train`` keys of a fresh trial with the drawn ``params`` (no out=)."""
        values = {key: cli_token(value) for key, value in self.fixed.items()}
        for entry in self.entries:
            values.update({k: cli_token(v) for k, v in entry.assign(params[entry.name]).items()})
        args = [f"{key}={token}" for key, token in values.items()]
        if "progress" not in values:
            args.append("progress=false")  # a progress bar is noise in a log file
        return args


def tune_values(argv: Sequence[str]) -> dict[str, Any]:
    """The study's keys from the command line: those of ``file=``, then the given ones."""
    given: dict[str, Any] = parse_assignments(argv)
    values: dict[str, Any] = {}
    if given.get("file"):
        values.update(load_yaml(given["file"]))
        values.pop("file", None)
    values.update(given)
    return values


def require_optuna() -> None:
    """Optuna missing is a ``ConfigError`` that says how to install it."""
    try:
        import optuna  # noqa: F401
    except ImportError:
        raise ConfigError(
            "tune needs Optuna; install it with: pip install 'lvmarl[tune]'"
        ) from None


def _valid_keys() -> list[str]:
    from lvmarl.config.train import TrainConfig

    return sorted({f.name for f in fields(TrainConfig)} - {"out"} | set(TUNE_KEYS))


def split_space(values: Mapping[str, Any], space: str) -> tuple[dict[str, Any], list[Entry]]:
    """The fixed training keys and the entries of ``values`` (tune keys left out), with the
    named ``space`` first: a given key replaces every entry of it that sets that key."""
    valid = _valid_keys()
    fixed: dict[str, Any] = {}
    given: list[Entry] = []
    for name, raw in values.items():
        if name in TUNE_KEYS:
            continue
        parsed = parse_entry(name, raw, valid)
        if isinstance(parsed, Entry):
            given.append(parsed)
        else:
            fixed.update(parsed)
    check_unique(given)
    entries: list[Entry] = []
    if space:
        taken = set(fixed) | {key for entry in given for key in entry.keys}
        algos = _algorithms(fixed, given)
        named: dict[str, str] = {}
        for algo in algos:
            named = named_space(space, algo)
        for name, text in named.items():
            entry = parse_entry(name, text, valid)
            if isinstance(entry, Entry) and not taken & set(entry.keys):
                entries.append(entry)
    entries.extend(given)
    return fixed, entries


def _algorithms(fixed: Mapping[str, Any], given: Sequence[Entry]) -> list[str]:
    from lvmarl.config.train import TrainConfig

    for entry in given:
        if "algo" in entry.keys:
            return [str(c) for c in entry.choices]
    return [str(fixed.get("algo", TrainConfig.__dataclass_fields__["algo"].default))]


def _first_point(entries: Sequence[Entry]) -> dict[str, Any]:
    point: dict[str, Any] = {}
    for entry in entries:
        point.update(entry.assign(entry.bounds()[0]))
    return point


def _check_values(fixed: Mapping[str, Any], entries: Sequence[Entry]) -> TrainConfig:
    """Build the configuration at every choice and both ends of every range (the others at
    their first value) with ``lvmarl train``'s checks; the first point's, with its task."""
    from lvmarl.config.train import TrainConfig, make_config_and_task

    first = _first_point(entries)
    build(TrainConfig, {**fixed, **first})  # the fixed keys' errors, unprefixed
    for entry in entries:
        for value in entry.bounds():
            try:
                build(TrainConfig, {**fixed, **first, **entry.assign(value)})
            except ConfigError as error:
                raise ConfigError(f"{entry.name}={cli_token(value)}: {error}") from None
    return make_config_and_task({**fixed, **first})[0]


def _grid_size(entries: Sequence[Entry]) -> int:
    size = 1
    for entry in entries:
        if entry.kind != "categorical":
            raise ConfigError(
                f"sampler=grid draws choices only; {entry.name} is a range (give a comma list, "
                "or use sampler=tpe or random)"
            )
        size *= len(entry.choices)
    return size


def _identity(
    options: TuneConfig, fixed: Mapping[str, Any], entries: Sequence[Entry], base: TrainConfig
) -> dict[str, Any]:
    from lvmarl.config.train import MACHINE_CHOSEN_KEYS

    searched = {key for entry in entries for key in entry.keys}
    train = {
        key: value
        for key, value in to_dict(base).items()
        if key not in searched
        and key not in _UNCOMPARED
        and (key not in MACHINE_CHOSEN_KEYS or key in fixed)
    }
    objective: dict[str, Any] = {"objective": options.objective, "metric": options.metric}
    if options.objective == "last":
        objective["last"] = options.last
    return {"train": train, "space": [e.to_json() for e in entries], **objective}


def default_out(base: TrainConfig, entries: Sequence[Entry]) -> Path:
    """``runs/tune/<env>/<algo>`` (the searched algorithms joined by ``+``)."""
    algos = next((e.choices for e in entries if "algo" in e.keys), (base.algo,))
    return Path("runs") / "tune" / base.env / "+".join(map(str, algos))


def plan_tune(values: Mapping[str, Any]) -> TunePlan:
    """Check the study ``values`` (``tune_values``): its keys, its space, every configuration
    it can draw at its choices and range ends, and the folder and storage it would use; raises
    ``ConfigError``, writes nothing."""
    require_optuna()
    options = build(TuneConfig, {k: v for k, v in values.items() if k in TUNE_KEYS})
    fixed, entries = split_space(values, options.space)
    if not entries:
        raise ConfigError(
            "tune needs a search space: space=NAME (lvmarl tune list), key=choice1,choice2 or "
            "key=low:high (key=low:high:log)"
        )
    if options.sampler == "grid":
        size = _grid_size(entries)
        if options.trials > size:
            raise ConfigError(
                f"sampler=grid has {size} combination(s); trials={options.trials} would repeat "
                f"them (give trials={size} or fewer)"
            )
    base = _check_values(fixed, entries)
    out = Path(options.out or default_out(base, entries)).expanduser().absolute()
    storage = options.storage or f"sqlite:///{out / STUDY_FILE}"
    study = options.study or out.name
    plan = TunePlan(options, out, fixed, entries, base, storage, study, {})
    plan.identity = _identity(options, fixed, entries, base)
    check_folder(plan)
    check_storage(plan)
    return plan


def reproduction(plan: TunePlan) -> dict[str, Any]:
    """What ``tune.yaml`` holds: ``lvmarl tune file=DIR/tune.yaml`` continues the same study."""
    document: dict[str, Any] = {"out": str(plan.out)}
    for f in fields(TuneConfig):
        value = getattr(plan.options, f.name)
        if f.name not in ("out", "file", "space") and value != f.default:
            document[f.name] = value
    document.update(plan.fixed)
    hints = typing.get_type_hints(type(plan.base))
    for entry in plan.entries:
        if entry.kind == "categorical":
            is_tuple = typing.get_origin(hints[entry.keys[0]]) is tuple
            document[entry.name] = [
                split_values(entry.name, c, True)[0] if is_tuple else c for c in entry.choices
            ]
        else:
            low, high = entry.bounds()
            document[entry.name] = {"low": low, "high": high, "log": entry.log}
    return document


def warmup_steps(fraction: float, config: TrainConfig) -> int:
    """The env steps a trial of ``config`` trains before the pruner may stop it."""
    return math.ceil(fraction * config.total_steps)
