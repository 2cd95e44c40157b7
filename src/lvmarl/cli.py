"""``lvmarl <command> key=value ...``

The commands are the table ``COMMANDS``: what runs each, its lines in the usage text
(``lvmarl help``) and the keys that ``lvmarl help <command>`` describes (``lvmarl help
experiment``: the keys of ``lvmarl experiment NAME``); dispatch, usage, help and the
unknown-command error all read it. Every bad key or value, and every unusable run
folder or checkpoint, is a one-line error naming it and the valid choices, exit code 2.

Exit codes of ``train``: 0 when every seed finished; 1 when a seed was stopped on non-finite
numbers (the others' results are kept); 128 + the signal (130 for SIGINT, 143 for SIGTERM) when
interrupted (a checkpoint is written; ``resume=`` continues).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from functools import partial
from pathlib import Path

from lvmarl.config.engine import ConfigError, build, describe, field, load_yaml, parse_assignments

EXAMPLES = """examples:
  lvmarl train
  lvmarl train algo=happo env=mpe/simple_reference seeds=3 total_steps=2000000
  lvmarl train config=runs/mpe/simple_spread/clip_happo/<stamp>/config.yaml
  lvmarl train resume=runs/mpe/simple_spread/clip_happo/<stamp>
  lvmarl eval runs/mpe/simple_spread/clip_happo/<stamp> episodes=100 render=true
  lvmarl report runs/mpe/simple_spread out=reports/simple_spread
  lvmarl sweep algo=happo,clip_happo env=mpe/simple_spread,mpe/simple_reference out=runs/grid
  lvmarl sweep file=sweep.yaml workers=2 backend=ray address=auto
  lvmarl tune algo=clip_happo env=mpe/simple_spread space=paper/ppo trials=8 out=runs/tune
  lvmarl experiment paper/mpe budget=small
  lvmarl experiment paper/mamujoco budget=paper backend=ray address=auto workers=7
"""


def _error(message: str) -> int:
    print(f"lvmarl: error: {message}", file=sys.stderr)
    return 2


def _train_values(argv: Sequence[str]) -> dict[str, object]:
    """The keys of ``train`` key=value ..., a ``config=`` file's first."""
    given = parse_assignments(argv)
    values: dict[str, object] = {}
    if "config" in given:
        values.update(load_yaml(given.pop("config")))
        # A replay writes a fresh folder unless out= is given again.
        values.pop("out", None)
    values.update(given)
    return values


def _use_compile_cache(setting: str) -> None:
    """Turn the compile cache on (or off) before the task is built: its constructor's small
    programs are then read from the cache too (``train`` applies the same setting again)."""
    from lvmarl.runs import compile_cache

    compile_cache.configure(setting)


def _train_config(argv: Sequence[str]):
    from lvmarl.config.train import make_config

    return make_config(_train_values(argv))


def _train(argv: Sequence[str]) -> int:
    if any(token.startswith("resume=") for token in argv):
        return _resume(argv)
    try:
        from lvmarl.config.train import TrainConfig, make_config_and_task

        values = _train_values(argv)
        _use_compile_cache(build(TrainConfig, values).compile_cache)
        config, task = make_config_and_task(values)
    except ValueError as error:  # checked before JAX is imported: a bad key fails at once
        return _error(str(error))
    from lvmarl.runs.run_folder import prepare_out_dir
    from lvmarl.training.loop import train

    try:
        config, out = prepare_out_dir(config)
        reporter = _trial_reporter(config)
    except ValueError as error:  # ConfigError included
        return _error(str(error))
    summary = train(config, out, task, store_programs=True, on_evaluation=reporter)
    return _report(summary, out)


def _trial_reporter(config):
    """The study's reporter when this run is a trial of ``lvmarl tune`` (tune/reporter.py)."""
    from lvmarl.tune.reporter import reporter_from_environment

    return reporter_from_environment(config.total_steps)


@dataclass(frozen=True)
class ResumeOptions:
    """The keys of ``train resume=DIR``: everything else is the run's own configuration."""

    resume: str = field("", "the run folder to continue")
    checkpoint: int | None = field(None, "the iteration of the checkpoint (default: latest)", min=0)
    progress: bool | None = field(None, "show a progress bar (default: as the run did)")


def _resume(argv: Sequence[str]) -> int:
    from lvmarl.config.train import make_task
    from lvmarl.runs.resume import prepare_resume
    from lvmarl.runs.run_folder import load_run_config
    from lvmarl.training.loop import train

    try:
        given = parse_assignments(argv)
        valid = [f.name for f in fields(ResumeOptions)]
        extra = sorted(k for k in given if k not in valid)
        if extra:
            raise ConfigError(
                f"resume= continues a run with its own configuration; {', '.join(extra)} "
                f"cannot be given with it (valid keys: {', '.join(valid)})"
            )
        options = build(ResumeOptions, given)
        if not options.resume:
            raise ConfigError("resume= needs a run folder")
        config = load_run_config(options.resume, options.progress)
        _use_compile_cache(config.compile_cache)
        task = make_task(config)
        resume = prepare_resume(config, task, options.resume, options.checkpoint)
        reporter = _trial_reporter(config)
    except ValueError as error:  # ConfigError and CheckpointError included
        return _error(str(error))
    if resume.state is None:
        print(f"{options.resume}: no checkpoint yet; starting again from iteration 0")
    summary = train(config, resume=resume, store_programs=True, on_evaluation=reporter)
    return _report(summary, resume.run_dir)


def _report(summary: dict, out) -> int:
    """Print the end of a run; the exit code (see the module docstring)."""
    finals = summary["final_eval_return"]
    initial = sum(summary["initial_eval_return"]) / len(summary["initial_eval_return"])
    shown = ", ".join("stopped" if r is None else f"{r:.2f}" for r in finals)
    mean = summary["final_eval_return_mean"]
    steps = summary["env_steps"]
    resumed = summary["resumed_from"]
    since = f" (resumed at iteration {resumed['iteration']})" if resumed else ""
    print(
        f"{summary['status']}: {steps:,} env steps x {len(summary['seeds'])} seed(s){since}; "
        f"{summary['wall_seconds']:.1f}s of training ({summary['sps']:,.0f} steps/s; compile "
        f"{summary['compile_seconds']:.1f}s)\n"
        f"eval return: {initial:.2f} at start -> "
        f"{'none' if mean is None else f'{mean:.2f}'} at iteration {summary['iterations']} "
        f"(per seed: {shown})\n"
        f"results: {out}/ (config.yaml, metrics.csv, summary.json, checkpoints/)"
    )
    for entry in summary["seed_status"]:
        if entry["status"] == "stopped":
            print(f"seed {entry['seed']} stopped: {entry['reason']}")
    if summary["checkpoint_error"]:
        print(f"the last checkpoint could not be written: {summary['checkpoint_error']}")
    if summary["status"] == "pruned":
        print(f"stopped early: {summary['pruned']}")
    if summary["status"] == "interrupted":
        import signal

        print(
            f"interrupted by {summary['signal']} after iteration {summary['iterations']}; "
            f"checkpoint: {summary['checkpoint']}\nresume with: lvmarl train resume={out}"
        )
        return 128 + int(getattr(signal, summary["signal"]))
    stopped = [e for e in summary["seed_status"] if e["status"] == "stopped"]
    return 1 if stopped else 0


def _eval(argv: Sequence[str]) -> int:
    from lvmarl.runs.evaluate import EvalConfig, EvalError, run_eval

    # a sweep's run folders are named key=value: a first argument that exists is the folder
    if not argv or ("=" in argv[0] and not Path(argv[0]).exists()):
        return _error("eval needs a run folder: lvmarl eval RUN_DIR [key=value ...]")
    try:
        options = build(EvalConfig, parse_assignments(argv[1:]))
        result = run_eval(argv[0], options)
    except EvalError as error:
        print(f"lvmarl: error: {error}", file=sys.stderr)
        return 1
    except ValueError as error:  # ConfigError and CheckpointError included
        return _error(str(error))
    mode = "deterministic" if result["deterministic"] else "stochastic"
    print(
        f"{result['env']} {result['algo']}, checkpoint {result['checkpoint']} of {result['run']}: "
        f"{result['episodes']} {mode} episode(s) per seed, key {result['key']}"
    )
    for entry in result["seeds"]:
        note = f" (stopped: {entry['stopped']})" if entry["status"] == "stopped" else ""
        print(
            f"  seed {entry['seed']}: mean return {entry['mean_return']:.4f} "
            f"(std {entry['std_return']:.2f}, min {entry['min_return']:.2f}, "
            f"max {entry['max_return']:.2f}){note}"
        )
    if result["mean_return"] is not None:
        print(f"mean return: {result['mean_return']:.4f}")
    print(f"written: {result['file']}")
    if "animation" in result:
        animation = result["animation"]
        print(
            f"animation: {animation['file']} (seed {animation['seed']}, episode "
            f"{animation['episode']}, {animation['frames']} frames at {animation['fps']} fps, "
            f"episode return {animation['episode_return']:.2f})"
        )
    return 0


def _analysis(command: str, run_name: str, argv: Sequence[str]) -> int:
    """``lvmarl plot`` and ``lvmarl report``: ``lvmarl.analysis.commands.<run_name>`` on a
    folder, with the keys of the command's configuration class in ``COMMANDS``."""
    from lvmarl.analysis import commands
    from lvmarl.analysis.stats import MissingExtra

    if not argv or "=" in argv[0]:
        return _error(f"{command} needs a folder: lvmarl {command} SOURCE [key=value ...]")
    try:
        config = build(COMMANDS[command].keys(), parse_assignments(argv[1:]))
        result = getattr(commands, run_name)(argv[0], config)
    except (ValueError, MissingExtra) as error:  # ConfigError and RunError included
        return _error(str(error))
    for group in result["groups"]:
        seeds = len(group.samples)
        print(f"{group.env} {group.label}: {len(group.runs)} run(s), {seeds} seed(s)")
    print(f"written to {result['out']}/: " + ", ".join(p.name for p in result["files"]))
    return 0


def _sweep(argv: Sequence[str]) -> int:
    from lvmarl.sweep import plan_sweep, run_sweep, sweep_values
    from lvmarl.sweep.execute import make_backend

    try:
        sweep = plan_sweep(sweep_values(argv))
        backend = make_backend(sweep)
    except ValueError as error:  # ConfigError included
        return _error(str(error))
    return run_sweep(sweep, backend)


def _experiment(argv: Sequence[str]) -> int:
    from lvmarl.config import experiments

    if not argv or argv[0] == "list":
        if argv[1:]:
            return _error("experiment list takes no keys")
        for line in experiments.table_lines():
            print(line)
        return 0
    if "=" in argv[0]:
        return _error(
            "experiment needs a name: lvmarl experiment NAME [key=value ...]; valid choices: "
            + ", ".join(experiments.EXPERIMENTS)
        )
    try:
        spec = experiments.experiment(argv[0])
        config = build(experiments.ExperimentConfig, parse_assignments(argv[1:]))
        plan = experiments.plan_experiment(spec.name, config)
        backend = None
        if plan.sweeps:
            from lvmarl.sweep.execute import make_backend

            # Ray missing or unreachable is refused here, before anything is written
            backend = make_backend(next(iter(plan.sweeps.values())))
    except ValueError as error:  # ConfigError included
        return _error(str(error))
    return experiments.run_experiment(plan, backend)


def _results(argv: Sequence[str]) -> int:
    from lvmarl.analysis.results_page import ResultsConfig, run_results
    from lvmarl.analysis.runs import RunError

    try:
        config = build(ResultsConfig, parse_assignments(argv))
        run_results(config)
    except (ValueError, RunError) as error:  # ConfigError included
        return _error(str(error))
    return 0


def _tune(argv: Sequence[str]) -> int:
    if argv[:1] == ["list"]:
        from lvmarl.tune.space import space_lines

        if argv[1:]:
            return _error("tune list takes no keys")
        for line in space_lines():
            print(line)
        return 0
    from lvmarl.tune import make_backend, plan_tune, run_tune, tune_values

    try:
        plan = plan_tune(tune_values(argv))
        backend = make_backend(plan)  # Ray missing or unreachable is refused before any write
    except ValueError as error:  # ConfigError included
        return _error(str(error))
    return run_tune(plan, backend)


@dataclass(frozen=True)
class TheoryCommand:
    """One ``lvmarl theory NAME``: its line in the usage text, and the names of its
    configuration class and of the function that runs it in ``lvmarl.theory.commands``
    (imported only when the command runs or help asks for its keys)."""

    usage: str
    config: str
    run: str


# The one table of lvmarl theory's commands: dispatch, usage, help and the error read it.
THEORY_COMMANDS: dict[str, TheoryCommand] = {
    "prop1": TheoryCommand(
        "Proposition 1: ratio-product growth in the 2N-agent majority game",
        "Prop1Config",
        "run_prop1",
    ),
    "converge": TheoryCommand(
        "Algorithm 1 with exact updates on small cooperative games",
        "ConvergeConfig",
        "run_converge",
    ),
}
THEORY_MODULE = "lvmarl.theory.commands"


def _theory(argv: Sequence[str]) -> int:
    if not argv or argv[0] not in THEORY_COMMANDS:
        name = argv[0] if argv else ""
        return _error(
            f"unknown theory command {name!r}; valid choices: {', '.join(THEORY_COMMANDS)}"
        )
    command = THEORY_COMMANDS[argv[0]]
    try:
        config = build(_keys(THEORY_MODULE, command.config), parse_assignments(argv[1:]))
    except ConfigError as error:
        return _error(str(error))
    getattr(importlib.import_module(THEORY_MODULE), command.run)(config)
    return 0


def _list() -> int:
    from lvmarl.algorithms.registry import ALGORITHMS
    from lvmarl.envs.registry import available

    environments = available()
    print("algorithms:")
    for name, spec in ALGORITHMS.items():
        print(
            f"  {name:12s} update={spec.update} trust_region={spec.trust_region} "
            f"weight={spec.weight} critic={spec.critic} shared={spec.share_actor}"
        )
    print("environments:")
    for name in environments:
        print(f"  {name}")
    return 0


def _keys(module: str, name: str) -> type:
    """The configuration class ``module.name``, imported only when a command or help needs it."""
    return getattr(importlib.import_module(module), name)


ANY_TRAIN_KEY = "  and every key of lvmarl help train: "


@dataclass(frozen=True)
class Command:
    """One command of ``lvmarl``: the function that runs it (given the words after its name),
    its lines in the usage text (form, what it does), the configuration class that ``lvmarl
    help <help_name>`` describes (a function importing it when asked; None: no keys), and the
    lines that help prints after the keys."""

    run: Callable[[Sequence[str]], int]
    usage: tuple[tuple[str, str], ...]
    keys: Callable[[], type] | None = None
    help_name: str = ""
    notes: tuple[str, ...] = ()


# The one table of the commands: dispatch, usage, help and the errors all read it.
COMMANDS: dict[str, Command] = {
    "train": Command(
        _train,
        (
            ("train", "train an algorithm on a task (default: clip_happo on mpe/simple_spread)"),
            ("train resume=DIR", "continue an interrupted run from its latest checkpoint"),
        ),
        partial(_keys, "lvmarl.config.train", "TrainConfig"),
        notes=(
            f"  {'config':24s} {'':28s} a config.yaml to start from (replays a run)",
            f"  {'resume':24s} {'':28s} a run folder to continue from its latest checkpoint",
            f"  {'checkpoint':24s} {'':28s} with resume: the iteration of an older checkpoint",
        ),
    ),
    "eval": Command(
        _eval,
        (
            (
                "eval DIR",
                "evaluate a run's saved policies (render=true: an animation of an episode)",
            ),
        ),
        partial(_keys, "lvmarl.runs.evaluate", "EvalConfig"),
    ),
    "sweep": Command(
        _sweep,
        (
            (
                "sweep out=DIR",
                "train a grid of configurations (algo=happo,clip_happo hidden=[64],[128]),\n"
                "one run folder each; again: skip finished, resume interrupted, retry failed",
            ),
        ),
        partial(_keys, "lvmarl.sweep", "SweepConfig"),
        notes=(
            ANY_TRAIN_KEY + "one value, or several to sweep (a comma list; for hidden and "
            "weight_clip bracketed values: hidden=[64,64],[128,128])",
        ),
    ),
    "tune": Command(
        _tune,
        (
            (
                "tune key=...",
                "search hyperparameters with Optuna (space=paper/ppo, lr=1e-4:1e-3:log,\n"
                "clip=0.1,0.2): a run folder per trial; again: the study goes on",
            ),
            ("tune list", "the named search spaces"),
        ),
        partial(_keys, "lvmarl.tune", "TuneConfig"),
        notes=(
            ANY_TRAIN_KEY + "one value (fixed), choices to search (clip=0.1,0.2; "
            "hidden=[64],[128]), a range (lr=1e-4:1e-3:log, n_envs=10:40), or keys tied to one "
            "value (ppo_epochs+critic_epochs=5,10); lvmarl tune list: named spaces",
        ),
    ),
    "theory": Command(
        _theory, tuple((f"theory {name}", c.usage) for name, c in THEORY_COMMANDS.items())
    ),
    "plot": Command(
        partial(_analysis, "plot", "run_plot"),
        (("plot SOURCE", "learning curves (IQM, bootstrap CIs) of the runs under SOURCE"),),
        partial(_keys, "lvmarl.analysis.commands", "PlotConfig"),
    ),
    "report": Command(
        partial(_analysis, "report", "run_report"),
        (("report SOURCE", "figures, tables, one HTML page and a marl-eval JSON of those runs"),),
        partial(_keys, "lvmarl.analysis.commands", "ReportConfig"),
    ),
    "experiment": Command(
        _experiment,
        (
            (
                "experiment NAME",
                "one of the paper's figures: its sweep (budget=small|medium|paper|cpu), then\n"
                "its report; again: skip what is finished, redo the report",
            ),
            ("experiment list", "the named experiments, their grids and budgets"),
        ),
        partial(_keys, "lvmarl.config.experiments", "ExperimentConfig"),
        notes=("  lvmarl experiment list: the experiments (NAME), their grids and budgets",),
    ),
    "results": Command(
        _results,
        (
            (
                "results",
                "docs/results.md and its figures, from the reduced data of the\n"
                "budget=cpu experiments (runs=DIR: reduce their finished panels first)",
            ),
        ),
        partial(_keys, "lvmarl.analysis.results_page", "ResultsConfig"),
    ),
    "list": Command(lambda argv: _list(), (("list", "the algorithms and environments"),)),
    "help": Command(
        lambda argv: _help(argv), (("help [command]", "the keys of a command, with defaults"),)
    ),
}
# what lvmarl help describes beyond the commands' own names
HELP_TOPICS: dict[str, Command] = {
    **{c.help_name or name: c for name, c in COMMANDS.items() if c.keys is not None},
    **{
        f"theory {name}": Command(_theory, (), partial(_keys, THEORY_MODULE, c.config))
        for name, c in THEORY_COMMANDS.items()
    },
}


def usage() -> str:
    """The usage text: every command's lines from ``COMMANDS``, then the examples."""
    lines = ["usage: lvmarl <command> [key=value ...]", "", "commands:"]
    for command in COMMANDS.values():
        for form, text in command.usage:
            first, *rest = text.split("\n")
            lines.append(f"  {form:18s} {first}")
            lines += [f"  {'':18s} {more}" for more in rest]
    return "\n".join(lines) + "\n\n" + EXAMPLES


USAGE = usage()


def _help(argv: Sequence[str]) -> int:
    if not argv:
        print(USAGE)
        return 0
    topic = HELP_TOPICS.get(" ".join(argv[:2])) or HELP_TOPICS.get(argv[0])
    if topic is None:
        return _error(f"no help for {' '.join(argv)!r}; try: {', '.join(HELP_TOPICS)}")
    for key, default, text in describe(topic.keys()):
        print(f"  {key:24s} {default:28s} {text}")
    for line in topic.notes:
        print(line)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        return _error(f"unknown command {command!r}; valid choices: {', '.join(COMMANDS)}")
    return COMMANDS[command].run(rest)


if __name__ == "__main__":
    sys.exit(main())
