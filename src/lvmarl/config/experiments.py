"""``lvmarl experiment NAME``: the paper's figures as named, budgeted experiments.

``EXPERIMENTS`` is the one table of them. An experiment has panels (one task each, with the keys
that set it apart, such as ``action_space``), a grid swept within every panel (the algorithms
and, for an ablation, the key it varies), keys common to all of its runs, and four budgets:
``paper`` (the paper's steps, every panel), ``medium`` and ``small`` (fewer steps, seeds and
panels, and smaller networks where it says so), and ``cpu`` (what docs/results.md shows, on one
2-core machine). ``paper/theory`` runs the theory commands instead of training.

Each panel is an ordinary sweep (``lvmarl.sweep``) in ``OUT/<panel>/``, so a second call skips
the finished runs, resumes the interrupted ones and retries the failed ones, locally or on Ray;
then ``lvmarl.analysis`` writes the panel's report into ``OUT/<panel>/report/``. Every panel is
planned (every configuration built and checked) before anything is written.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from pathlib import Path
from typing import Any, Literal

from lvmarl.config.engine import ConfigError, build, field
from lvmarl.config.presets import MAMUJOCO_TASKS

BUDGETS = ("small", "medium", "paper", "cpu")
# The paper trains 1e7 environment steps per run (docs/algorithms.md, "Defaults and presets").
PAPER_STEPS = 10_000_000
# The repository does not record the paper's seed count; five is our choice for budget=paper.
PAPER_SEEDS = 5
SEVEN = ("clip_happo", "happo", "clip_hatrpo", "hatrpo", "mappo", "ippo", "coppo")
SIX = ("clip_happo", "happo", "clip_hatrpo", "mappo", "ippo", "coppo")
HAPPO_PAIR = ("clip_happo", "happo")
SMAX_MAPS = ("3m", "8m_vs_9m", "27m_vs_30m", "3s5z_vs_3s6z", "6h_vs_8z", "3s_vs_5z", "2M7m_vs_3M8m")
# budget=small and budget=medium: the steps per seed and the seeds of every training experiment
# but paper/mamujoco (whose small budget is smaller still)
SMALL_STEPS, SMALL_SEEDS = 300_000, 3
MEDIUM_STEPS, MEDIUM_SEEDS = 2_000_000, 3
# budget=cpu: what docs/results.md shows, sized for one 2-core machine (docs/results.md)
CPU_STEPS = 1_000_000
CPU_SEEDS = 2
# What a small budget trains with on a 2-core CPU: networks 64x64 and an evaluation every five
# iterations, so that a few hundred thousand steps still give a curve of many points.
SMALL_KEYS: dict[str, Any] = {"hidden": [64, 64], "eval_interval": 5}
PAPER_THEORY = {"prop1": {"samples": 100_000}, "converge": {"K": (10, 30, 100, 300, 1000)}}


@dataclass(frozen=True)
class Budget:
    """How much one budget trains: ``steps`` per seed (None: each configuration's preset, or
    the training default where it has none), ``seeds`` side by side in each run, the
    ``panels`` it covers (None: all), training ``keys`` that replace the experiment's (a
    list for a grid key replaces that key's values), ``panel_keys`` that replace those of one
    panel (``total_steps`` and ``seeds`` included), and the ``hours`` it is expected to take
    on one shared 2-core machine, two runs at a time (None: no estimate). For
    ``paper/theory``: ``theory`` holds the keys of each theory command instead."""

    steps: int | None = None
    seeds: int = 1
    panels: tuple[str, ...] | None = None
    keys: Mapping[str, Any] = dataclass_field(default_factory=dict)
    panel_keys: Mapping[str, Mapping[str, Any]] = dataclass_field(default_factory=dict)
    hours: float | None = None
    theory: Mapping[str, Mapping[str, Any]] = dataclass_field(default_factory=dict)


@dataclass(frozen=True)
class TheoryJob:
    """One call of ``lvmarl theory <command>`` with its keys (``out`` is the experiment's)."""

    name: str
    command: Literal["prop1", "converge"]
    keys: Mapping[str, Any]


@dataclass(frozen=True)
class Experiment:
    """One figure of the paper: its panels (name -> the training keys of that panel), the grid
    swept within each panel, the keys common to all runs, the budgets, the file of each
    panel's report that is the figure, and keys of that report (``lvmarl help report``). A
    theory experiment has ``jobs`` and no panels."""

    name: str
    figure: str
    description: str
    budgets: Mapping[str, Budget]
    panels: Mapping[str, Mapping[str, Any]] = dataclass_field(default_factory=dict)
    grid: Mapping[str, tuple[Any, ...]] = dataclass_field(default_factory=dict)
    keys: Mapping[str, Any] = dataclass_field(default_factory=dict)
    figure_file: str = "curve_eval_return.png"
    jobs: tuple[TheoryJob, ...] = ()
    # keys of lvmarl report for every panel's report (its out= is the experiment's)
    report: Mapping[str, Any] = dataclass_field(default_factory=dict)

    @property
    def theory(self) -> bool:
        return bool(self.jobs)

    def budget(self, name: str) -> Budget:
        return self.budgets[name]

    def panel_names(self, budget: str) -> tuple[str, ...]:
        """The panels ``budget`` trains, in the table's order."""
        chosen = self.budgets[budget].panels
        return tuple(p for p in self.panels if chosen is None or p in chosen)

    def panel_values(self, panel: str, budget: str) -> dict[str, Any]:
        """The training keys of ``panel`` at ``budget`` (grid keys as lists of values)."""
        spec = self.budgets[budget]
        values: dict[str, Any] = {k: list(v) for k, v in self.grid.items()}
        values.update(self.keys)
        values.update(self.panels[panel])
        values.update(spec.keys)
        if spec.steps is not None:
            values["total_steps"] = spec.steps
        values["seeds"] = spec.seeds
        values.update(spec.panel_keys.get(panel, {}))
        return values


def _mpe_panels() -> dict[str, dict[str, Any]]:
    return {
        f"{task}-{space}": {"env": f"mpe/{task}", "action_space": space}
        for task in ("simple_spread", "simple_reference", "simple_speaker_listener")
        for space in ("continuous", "discrete")
    }


def _mamujoco_panels(tasks: Iterable[str] = MAMUJOCO_TASKS) -> dict[str, dict[str, Any]]:
    return {task: {"env": f"mamujoco/{task}"} for task in tasks}


SPREAD = {"simple_spread": {"env": "mpe/simple_spread"}}
# Figs. 5-6 name these four tasks; Fig. 1 the last two of them.
VARIANCE_TASKS = ("Walker2d-6x1", "HalfCheetah-6x1", "Ant-8x1", "Humanoid-17x1")
# Fig. 7 (fewer threads): the paper names only HalfCheetah-6x1 of its six tasks; the second
# task is our choice.
THREADS_TASKS = ("HalfCheetah-6x1", "Walker2d-6x1")
# Fig. 8 (fixed order): "the two tested environments", Humanoid-17x1 and Walker2d-6x1; budget
# cpu runs HalfCheetah-6x1 beside the random-order runs of paper/variance.
FIXED_ORDER_TASKS = ("HalfCheetah-6x1", "Walker2d-6x1", "Humanoid-17x1")
# Fig. 9 (parameter sharing): the paper's three SMAC maps (MMM2 by its SMAX stand-in).
SHARING_MAPS = ("8m_vs_9m", "2M7m_vs_3M8m", "6h_vs_8z")


def _ablation_budgets(paper: tuple[str, ...], medium: str, cpu: Budget) -> dict[str, Budget]:
    """The paper's panels at its budget, ``medium`` beside simple_spread below it, and the
    one-machine budget ``cpu``."""
    return {
        "small": Budget(SMALL_STEPS, SMALL_SEEDS, panels=("simple_spread",), keys=SMALL_KEYS),
        "medium": Budget(MEDIUM_STEPS, MEDIUM_SEEDS, panels=("simple_spread", medium)),
        "paper": Budget(None, PAPER_SEEDS, panels=paper),
        "cpu": cpu,
    }


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment(
            name="paper/mpe",
            figure="Fig. 4",
            description="MPE, continuous and discrete actions: learning curves of every algorithm",
            panels=_mpe_panels(),
            grid={"algo": SEVEN},
            budgets={
                # measured on 2 shared cores: docs/experiments.md
                "small": Budget(
                    SMALL_STEPS,
                    SMALL_SEEDS,
                    panels=("simple_spread-continuous",),
                    keys={**SMALL_KEYS, "algo": list(SIX)},
                ),
                "medium": Budget(
                    MEDIUM_STEPS,
                    MEDIUM_SEEDS,
                    panels=("simple_spread-continuous", "simple_spread-discrete"),
                ),
                "paper": Budget(PAPER_STEPS, PAPER_SEEDS),
                # the paper's Fig. 4: the three tasks with continuous actions
                "cpu": Budget(
                    CPU_STEPS,
                    CPU_SEEDS,
                    panels=tuple(p for p in _mpe_panels() if p.endswith("-continuous")),
                    hours=1.0,
                ),
            },
        ),
        Experiment(
            name="paper/mamujoco",
            figure="Fig. 2",
            description="multi-agent MuJoCo, the nine tasks: learning curves of every algorithm",
            panels=_mamujoco_panels(),
            grid={"algo": SEVEN},
            budgets={
                "small": Budget(
                    100_000,
                    2,
                    panels=("HalfCheetah-2x3",),
                    keys={"eval_interval": 5, "eval_episodes": 4},
                ),
                "medium": Budget(
                    MEDIUM_STEPS,
                    MEDIUM_SEEDS,
                    panels=("Ant-4x2", "HalfCheetah-6x1", "Walker2d-6x1"),
                ),
                # the presets' steps: 1e7, 2e7 for ManySegmentSwimmer-20x1
                "paper": Budget(None, PAPER_SEEDS),
                # clip_happo and happo on this task are paper/variance's budget=cpu runs
                "cpu": Budget(
                    CPU_STEPS,
                    CPU_SEEDS,
                    panels=("HalfCheetah-6x1",),
                    keys={"algo": ["clip_hatrpo", "hatrpo", "mappo"]},
                    hours=2.5,
                ),
            },
        ),
        Experiment(
            name="paper/smax",
            figure="Fig. 3",
            description="SMAC through SMAX (corridor and MMM2 by stand-ins): win rates and returns",
            panels={m: {"env": f"smax/{m}"} for m in SMAX_MAPS},
            grid={"algo": SEVEN},
            budgets={
                "small": Budget(
                    SMALL_STEPS, SMALL_SEEDS, panels=("3m",), keys={**SMALL_KEYS, "algo": list(SIX)}
                ),
                "medium": Budget(MEDIUM_STEPS, MEDIUM_SEEDS, panels=("3m", "8m_vs_9m", "3s_vs_5z")),
                "paper": Budget(PAPER_STEPS, PAPER_SEEDS),
                "cpu": Budget(
                    CPU_STEPS,
                    CPU_SEEDS,
                    panels=("3m", "27m_vs_30m"),
                    keys={"algo": ["clip_happo", "happo", "clip_hatrpo", "hatrpo", "mappo"]},
                    panel_keys={
                        "27m_vs_30m": {
                            "algo": ["clip_happo", "happo"],
                            "total_steps": 300_000,
                            "seeds": 1,
                        }
                    },
                    hours=2.5,
                ),
            },
        ),
        Experiment(
            name="paper/variance",
            figure="Figs. 1, 5, 6",
            description="weighted-advantage variance by update position, HAPPO against clip-HAPPO",
            panels={**SPREAD, **_mamujoco_panels(VARIANCE_TASKS)},
            grid={"algo": ("clip_happo", "happo", "clip_hatrpo", "hatrpo")},
            figure_file="variance_by_position.png",
            budgets={
                "small": Budget(
                    SMALL_STEPS,
                    SMALL_SEEDS,
                    panels=("simple_spread",),
                    keys={**SMALL_KEYS, "algo": list(HAPPO_PAIR)},
                ),
                "medium": Budget(
                    MEDIUM_STEPS, MEDIUM_SEEDS, panels=("simple_spread", "Humanoid-17x1")
                ),
                "paper": Budget(None, PAPER_SEEDS, panels=VARIANCE_TASKS),
                "cpu": Budget(
                    CPU_STEPS,
                    CPU_SEEDS,
                    panels=VARIANCE_TASKS,
                    keys={"algo": list(HAPPO_PAIR)},
                    panel_keys={"Humanoid-17x1": {"total_steps": 500_000, "seeds": 1}},
                    # measured: HalfCheetah-6x1 1.5 h, Humanoid-17x1 0.9 h (two runs at once)
                    hours=5.0,
                ),
            },
        ),
        Experiment(
            name="paper/threads",
            figure="Fig. 7",
            description="fewer rollout threads (n_envs 20, 10, 5), HAPPO and clip-HAPPO",
            panels={**SPREAD, **_mamujoco_panels(THREADS_TASKS)},
            grid={"algo": HAPPO_PAIR, "n_envs": (20, 10, 5)},
            # n_envs=20 on HalfCheetah-6x1 is paper/variance's budget=cpu panel
            budgets=_ablation_budgets(
                THREADS_TASKS,
                "HalfCheetah-6x1",
                Budget(
                    CPU_STEPS,
                    CPU_SEEDS,
                    panels=("HalfCheetah-6x1",),
                    keys={"n_envs": [10, 5]},
                    hours=4.0,
                ),
            ),
        ),
        Experiment(
            name="paper/fixed_order",
            figure="Fig. 8",
            description="a fixed update order against a random one, HAPPO and clip-HAPPO",
            panels={**SPREAD, **_mamujoco_panels(FIXED_ORDER_TASKS)},
            grid={"algo": HAPPO_PAIR, "fixed_order": (False, True)},
            # the random order (fixed_order=false) on HalfCheetah-6x1 is paper/variance's
            budgets=_ablation_budgets(
                FIXED_ORDER_TASKS[1:],
                "Walker2d-6x1",
                Budget(
                    CPU_STEPS,
                    CPU_SEEDS,
                    panels=("HalfCheetah-6x1",),
                    keys={"fixed_order": [True]},
                    hours=1.5,
                ),
            ),
        ),
        Experiment(
            name="paper/sharing",
            figure="Fig. 9",
            description="one shared actor: HAPPO and clip-HAPPO interleaved, MAPPO, CoPPO",
            panels={**SPREAD, **{m: {"env": f"smax/{m}"} for m in SHARING_MAPS}},
            grid={"algo": ("clip_happo", "happo", "mappo", "coppo")},
            keys={"share_actor": True},
            # the paper's SMAC maps are beyond one CPU; budget=cpu shares on simple_spread
            budgets=_ablation_budgets(
                SHARING_MAPS,
                "8m_vs_9m",
                Budget(CPU_STEPS, CPU_SEEDS, panels=("simple_spread",), hours=0.5),
            ),
        ),
        Experiment(
            name="paper/theory",
            figure="Prop. 1, Thm. 2",
            description="the ratio explosion of Proposition 1; Algorithm 1's O(1/sqrt(K)) gap",
            figure_file="",
            jobs=(
                TheoryJob("prop1", "prop1", {"agents": 8, "C": 1.5}),
                TheoryJob("converge-markov-clipped", "converge", {"game": "markov"}),
                TheoryJob("converge-markov-raw", "converge", {"game": "markov", "weight": "raw"}),
                TheoryJob("converge-coordination", "converge", {"game": "coordination"}),
            ),
            budgets={
                "small": Budget(
                    theory={"prop1": {"samples": 20_000}, "converge": {"K": (10, 30, 100)}}
                ),
                "medium": Budget(
                    theory={"prop1": {"samples": 50_000}, "converge": {"K": (10, 30, 100, 300)}}
                ),
                "paper": Budget(theory=PAPER_THEORY),
                "cpu": Budget(theory=PAPER_THEORY, hours=0.05),
            },
        ),
    )
}


@dataclass(frozen=True)
class ExperimentConfig:
    """The keys of ``lvmarl experiment NAME``."""

    budget: Literal["small", "medium", "paper", "cpu"] = field(
        "small",
        "how much to train: small (a laptop), medium, paper (the paper's steps), cpu (what "
        "docs/results.md shows, on one 2-core machine)",
    )
    out: str = field("", "the experiment folder (default: runs/experiments/<name>/<budget>)")
    panels: tuple[str, ...] = field(
        (), "only these panels of the experiment, as a list (default: those of the budget)"
    )
    backend: Literal["local", "ray"] = field(
        "local", "local: subprocesses on this machine; ray: one Ray task per run"
    )
    address: str = field(
        "", "ray: the cluster (auto: the one on this node; default: a new local Ray instance)"
    )
    workers: int = field(1, "runs at once (each run already uses every core it gets)", min=1)
    retries: int = field(1, "attempts after the first for a run that fails", min=0)
    cpus: float = field(1.0, "ray: CPUs reserved for each run", gt=0.0)
    gpus: float = field(0.0, "ray: GPUs reserved for each run", min=0.0)

    def validate(self) -> None:
        from lvmarl.sweep.plan import check_ray_keys

        check_ray_keys(self)


SWEEP_OPTIONS = ("backend", "address", "workers", "retries", "cpus", "gpus")


def experiment(name: str) -> Experiment:
    """The experiment ``name``; an unknown one is a ``ConfigError`` naming the valid ones."""
    if name not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {name!r}; valid choices: {', '.join(EXPERIMENTS)}")
    return EXPERIMENTS[name]


def default_out(name: str, budget: str) -> Path:
    """Where ``lvmarl experiment NAME budget=B`` writes unless ``out=`` says otherwise."""
    return Path("runs") / "experiments" / name / budget


@dataclass
class Plan:
    """A checked experiment: the sweep of each panel (name -> ``Sweep``), or the theory
    configurations (job -> (command, config)); nothing is written while one is made."""

    experiment: Experiment
    config: ExperimentConfig
    out: Path
    sweeps: dict[str, Any]
    theory: dict[str, tuple[str, Any]]


def plan_experiment(name: str, config: ExperimentConfig) -> Plan:
    """Check every panel's sweep (or every theory configuration) of experiment ``name`` at
    ``config.budget``; raises ``ConfigError``, writes nothing."""
    from lvmarl.sweep import plan_sweep

    spec = experiment(name)
    out = Path(config.out) if config.out else default_out(name, config.budget)
    out = out.expanduser().absolute()
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out {str(out)!r} is a file, not a folder; choose another out=")
    sweeps: dict[str, Any] = {}
    theory: dict[str, tuple[str, Any]] = {}
    if spec.theory:
        from lvmarl.theory import commands

        if config.panels:
            raise ConfigError(f"{name} has no panels; panels= applies to the training experiments")
        if config.backend != "local" or config.workers != 1:
            # the theory commands are exact computations of seconds, run in this process
            raise ConfigError(f"{name} runs here; backend= and workers= apply to training")
        classes = {"prop1": commands.Prop1Config, "converge": commands.ConvergeConfig}
        budget = spec.budget(config.budget)
        for job in spec.jobs:
            values = {**job.keys, **budget.theory.get(job.command, {}), "out": str(out / job.name)}
            theory[job.name] = (job.command, build(classes[job.command], values))
        return Plan(spec, config, out, sweeps, theory)
    options = {k: getattr(config, k) for k in SWEEP_OPTIONS}
    unknown = [p for p in config.panels if p not in spec.panels]
    if unknown:
        raise ConfigError(
            f"unknown panel {unknown[0]!r} of {name}; valid choices: {', '.join(spec.panels)}"
        )
    for panel in config.panels or spec.panel_names(config.budget):
        values = {**options, **spec.panel_values(panel, config.budget), "out": str(out / panel)}
        try:
            sweeps[panel] = plan_sweep(values)
        except ConfigError as error:
            raise ConfigError(f"{name} panel {panel}: {error}") from None
    return Plan(spec, config, out, sweeps, theory)


def run_experiment(plan: Plan, backend: Any = None, say: Callable[[str], None] = print) -> int:
    """Train every panel's sweep (skipping what is finished), then write each panel's report.
    ``backend`` (default: ``make_backend``) runs the first panel; each later one gets a backend
    of its own, as a sweep closes its backend when it ends. The exit code: 0 when every run
    finished and every report was written, 1 when a run or a report did not, 128 + the signal
    when a sweep was interrupted (no report then)."""
    from lvmarl.logging.metrics import write_json

    if plan.experiment.theory:
        return _run_theory(plan, say)
    from lvmarl.analysis import commands
    from lvmarl.analysis.runs import RunError
    from lvmarl.analysis.stats import MissingExtra
    from lvmarl.sweep import run_sweep
    from lvmarl.sweep.execute import make_backend

    spec = plan.experiment
    say(
        f"experiment {spec.name} ({spec.figure}), budget {plan.config.budget}: "
        f"{len(plan.sweeps)} panel(s), {sum(len(s.runs) for s in plan.sweeps.values())} run(s) "
        f"in {plan.out}"
    )
    code = 0
    index: dict[str, Any] = {}
    for panel, sweep in plan.sweeps.items():
        say(f"-- panel {panel}")
        result = run_sweep(sweep, backend if backend is not None else make_backend(sweep), say)
        backend = None
        if result > 1:  # interrupted: the next call resumes
            return result
        code = max(code, result)
        index[panel] = {"sweep": str(sweep.out / "sweep.json"), "finished": result == 0}
    for panel, sweep in plan.sweeps.items():
        report = sweep.out / "report"
        try:
            config = build(commands.ReportConfig, {**spec.report, "out": str(report)})
            written = commands.run_report(str(sweep.out), config)
        except (RunError, MissingExtra) as error:
            say(f"panel {panel}: no report: {error}")
            code = 1
            continue
        figure = report / spec.figure_file
        index[panel].update(report=str(report / "report.html"), figure=str(figure))
        say(f"{panel}: figure {figure}")
        say(f"{panel}: report {report / 'report.html'} ({len(written['files'])} files)")
    plan.out.mkdir(parents=True, exist_ok=True)
    path = plan.out / "experiment.json"
    # a call for some panels (panels=) keeps what an earlier call wrote about the others
    panels = {**_read_json(path).get("panels", {}), **index}
    write_json(
        path,
        {"experiment": spec.name, "figure": spec.figure, "budget": plan.config.budget,
         "panels": panels},
    )  # fmt: skip
    return code


def _read_json(path: Path) -> dict[str, Any]:
    import json

    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _run_theory(plan: Plan, say: Callable[[str], None]) -> int:
    from lvmarl.logging.metrics import write_json
    from lvmarl.theory import commands

    runners = {"prop1": commands.run_prop1, "converge": commands.run_converge}
    index: dict[str, Any] = {}
    for job, (command, config) in plan.theory.items():
        say(f"-- {job}: lvmarl theory {command}")
        runners[command](config)
        index[job] = {"figure": str(Path(config.out) / f"{command}.png")}
    write_json(
        plan.out / "experiment.json",
        {
            "experiment": plan.experiment.name,
            "figure": plan.experiment.figure,
            "budget": plan.config.budget,
            "jobs": index,
        },
    )
    for job, entry in index.items():
        say(f"{job}: figure {entry['figure']}")
    return 0


# -- the table, for lvmarl experiment list ------------------------------------------------------


def _count(values: Mapping[str, Any], key: str) -> int:
    value = values.get(key)
    return len(value) if isinstance(value, list) and key != "hidden" else 1


def _steps(spec: Experiment, budget: str) -> str:
    """The steps per seed of ``budget``'s runs: one value, or the range its panels and the
    presets give."""
    from lvmarl.config.train import TrainConfig, preset_for

    default = TrainConfig.__dataclass_fields__["total_steps"].default
    found, presets = set(), False
    for panel in spec.panel_names(budget):
        values = spec.panel_values(panel, budget)
        if "total_steps" in values:
            found.add(values["total_steps"])
            continue
        presets = True
        for algo in values.get("algo", [TrainConfig.__dataclass_fields__["algo"].default]):
            found.add(preset_for(algo, values["env"]).get("total_steps", default))
    shown = [f"{s:.0e}".replace("e+0", "e") for s in sorted(found)]
    return "-".join(shown) + (" (presets)" if presets else "")


def _seeds(spec: Experiment, budget: str) -> str:
    """The seeds of ``budget``'s runs: one count, or the range over its panels."""
    found = sorted({spec.panel_values(p, budget)["seeds"] for p in spec.panel_names(budget)})
    return "-".join(map(str, found))


def runs_of(spec: Experiment, budget: str) -> int:
    """How many runs ``budget`` trains (panels times the grid's combinations)."""
    total = 0
    for panel in spec.panel_names(budget):
        values = spec.panel_values(panel, budget)
        total += math.prod(_count(values, key) for key in spec.grid)
    return total


def describe_budget(spec: Experiment, budget: str) -> str:
    """One budget in a line: steps x seeds x runs, or the theory keys."""
    b = spec.budget(budget)
    if spec.theory:
        return "; ".join(
            f"{command} " + " ".join(f"{k}={_text(v)}" for k, v in keys.items())
            for command, keys in b.theory.items()
        )
    hours = "" if b.hours is None else f", about {b.hours:g} h on 2 cores"
    runs = runs_of(spec, budget)
    return f"{_steps(spec, budget)} steps x {_seeds(spec, budget)} seeds x {runs} runs{hours}"


def _text(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, list | tuple) else str(value)


def table_lines() -> list[str]:
    """What ``lvmarl experiment list`` prints: per experiment its figure, grid and budgets."""
    lines = []
    for spec in EXPERIMENTS.values():
        lines.append(f"{spec.name}  ({spec.figure}) {spec.description}")
        if spec.theory:
            jobs = ", ".join(f"{j.name} (theory {j.command})" for j in spec.jobs)
            lines.append(f"  jobs: {jobs}")
        else:
            grid = " x ".join(f"{k}={_text(v)}" for k, v in spec.grid.items())
            extra = " ".join(f"{k}={_text(v)}" for k, v in spec.keys.items())
            panels = textwrap.wrap(
                f"{len(spec.panels)} panel(s): {', '.join(spec.panels)}",
                width=90,
                initial_indent="  grid: ",
                subsequent_indent="        ",
                break_on_hyphens=False,
            )
            lines.extend(panels)
            lines.append(f"        x {grid}{'  ' + extra if extra else ''}")
        for budget in BUDGETS:
            lines.append(f"  {budget:7s} {describe_budget(spec, budget)}")
    return lines


__all__ = [
    "BUDGETS",
    "EXPERIMENTS",
    "Budget",
    "Experiment",
    "ExperimentConfig",
    "Plan",
    "TheoryJob",
    "default_out",
    "describe_budget",
    "experiment",
    "plan_experiment",
    "run_experiment",
    "runs_of",
    "table_lines",
]
