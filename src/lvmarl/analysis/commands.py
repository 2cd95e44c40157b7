"""``lvmarl plot SOURCE`` and ``lvmarl report SOURCE``: configurations and runs.

Everything is read and checked before the output folder is created, so a bad SOURCE, key or
metric writes nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from lvmarl.analysis import figures, html, marl_eval, stats, tables
from lvmarl.analysis.runs import Group, RunError, group_runs, load_runs
from lvmarl.config.engine import field

WIN_RATE = "eval_win_rate"
DEFAULT_METRICS = ("eval_return",)


@dataclass(frozen=True)
class PlotConfig:
    """The keys of ``lvmarl plot SOURCE``."""

    out: str = field("", "output folder (default: SOURCE/plots)")
    metric: tuple[str, ...] = field(
        DEFAULT_METRICS,
        "metrics.csv columns to draw as learning curves (by default eval_win_rate is added "
        "where the runs log it)",
    )
    x: Literal["env_steps", "iteration"] = field("env_steps", "x axis of the curves")
    reps: int = field(2000, "bootstrap resamples per confidence interval", min=100)
    confidence: float = field(0.95, "coverage of the confidence intervals", gt=0.0, max=0.999)
    seed: int = field(0, "seed of the bootstrap resampling", min=0)
    tail: float = field(
        0.25,
        "final variance by position: mean over this last fraction of each seed's iterations",
        gt=0.0,
        max=1.0,
    )


@dataclass(frozen=True)
class ReportConfig(PlotConfig):
    """The keys of ``lvmarl report SOURCE``: those of plot, and the marl-eval export."""

    out: str = field("", "output folder (default: SOURCE/report)")
    marl_eval: bool = field(True, "write marl_eval.json (InstaDeep marl-eval's JSON layout)")


@dataclass
class Analysis:
    """The groups of a SOURCE and the metrics to draw, checked."""

    source: Path
    groups: list[Group]
    metrics: list[str]
    variance: bool


def prepare(source: str, config: PlotConfig) -> Analysis:
    """Read and group the runs under ``source`` and check the metrics against their columns.
    Raises RunError (one line) when something does not fit; writes nothing."""
    groups = group_runs(load_runs(source))
    logged = sorted({c for g in groups for c in g.columns()})
    if config.metric == DEFAULT_METRICS:
        metrics = [*config.metric, *([WIN_RATE] if WIN_RATE in logged else [])]
    else:
        metrics = list(config.metric)
    for metric in metrics:
        if metric not in logged and metric != "eval_return":
            raise RunError(
                f"no run under {source!r} logs metric {metric!r}; columns: {', '.join(logged)}"
            )
    if not any(len(s.curve(metrics[0], config.x)[0]) for g in groups for s in g.samples):
        raise RunError(f"no run under {source!r} has logged {metrics[0]!r} yet")
    variance = any(stats.position_columns(g) for g in groups)
    return Analysis(Path(source), groups, metrics, variance)


def _out(analysis: Analysis, config: PlotConfig, default: str) -> Path:
    out = Path(config.out) if config.out else analysis.source / default
    out.mkdir(parents=True, exist_ok=True)
    return out


def _curves(analysis: Analysis, config: PlotConfig, out: Path) -> list[Path]:
    paths = []
    for metric in analysis.metrics:
        curves = [
            c
            for g in analysis.groups
            if (c := stats.curve(g, metric, config.x, config.reps, config.confidence, config.seed))
        ]
        path = out / f"curve_{metric}.png"
        paths.append(figures.learning_curves(curves, metric, config.x, path, config.confidence))
    return paths


def _variance(analysis: Analysis, config: PlotConfig):
    """Per group: the final variance estimate at each position, and each position's curve."""
    finals, over_training = {}, {}
    for group in analysis.groups:
        columns = stats.position_columns(group)
        if not columns:
            continue
        finals[group.label] = [
            stats.estimate(
                stats.tail_means(group, c, config.tail), config.reps, config.confidence,
                config.seed,
            )
            for c in columns
        ]  # fmt: skip
        over_training[group.label] = [
            # the IQM only: a bootstrap per position and iteration would take minutes
            stats.curve(group, c, config.x, intervals=False)
            for c in columns
        ]
    return finals, over_training


def run_plot(source: str, config: PlotConfig) -> dict[str, object]:
    """Draw the learning curves and the variance by position; the files written."""
    analysis = prepare(source, config)
    out = _out(analysis, config, "plots")
    files = _curves(analysis, config, out)
    if analysis.variance:
        finals, over_training = _variance(analysis, config)
        path = out / "variance_by_position.png"
        files.append(
            figures.variance_by_position(finals, over_training, config.x, path, config.confidence)
        )
    return {"groups": analysis.groups, "out": out, "files": files}


def final_tables(analysis: Analysis, config: PlotConfig) -> list[tables.Table]:
    """The final value of each metric per group: IQM, mean and their CIs across seeds."""
    result = []
    for metric in analysis.metrics:
        rows = [
            (
                g.label,
                stats.estimate(
                    stats.finals(g, metric), config.reps, config.confidence, config.seed
                ),
            )
            for g in analysis.groups
        ]
        result.append(tables.Table(f"final {metric}", rows))
    return result


def run_report(source: str, config: ReportConfig) -> dict[str, object]:
    """Figures, tables (Markdown, CSV), ``report.html`` and ``marl_eval.json``."""
    analysis = prepare(source, config)
    out = _out(analysis, config, "report")
    curve_files = _curves(analysis, config, out)
    files = list(curve_files)
    finals = final_tables(analysis, config)
    sections = [
        (
            "Learning curves",
            f"Interquartile mean across seeds with {config.confidence:.0%} stratified bootstrap "
            f"confidence intervals ({config.reps} resamples), at the evaluations every seed of a "
            "group made.",
            curve_files,
            [],
        ),
        ("Final results", "The last evaluation of each seed.", [], finals),
    ]
    variance_tables = []
    if analysis.variance:
        estimates, over_training = _variance(analysis, config)
        path = figures.variance_by_position(
            estimates, over_training, config.x, out / "variance_by_position.png", config.confidence
        )
        files.append(path)
        for label, per_position in estimates.items():
            rows = [(f"{label}, k={k}", e) for k, e in enumerate(per_position)]
            variance_tables.append(tables.Table(f"weighted-advantage variance: {label}", rows))
        sections.append(
            (
                "Weighted-advantage variance by update position",
                f"Per seed, the mean over the last {config.tail:.0%} of its iterations; then the "
                "IQM across seeds. A sequential update weights the advantage at position k by "
                "the previous agents' ratio product (clipped in clip-HAPPO).",
                [path],
                variance_tables,
            )
        )
    every_table = [*finals, *variance_tables]
    (out / "tables.md").write_text("\n".join(tables.markdown(t) for t in every_table))
    files.append(out / "tables.md")
    for metric, t in zip(analysis.metrics, finals, strict=True):
        (out / f"final_{metric}.csv").write_text(tables.to_csv(t))
        files.append(out / f"final_{metric}.csv")
    if variance_tables:
        text = "".join(tables.to_csv(t) if i == 0 else tables.to_csv(t).split("\n", 1)[1]
                       for i, t in enumerate(variance_tables))  # fmt: skip
        (out / "variance_by_position.csv").write_text(text)
        files.append(out / "variance_by_position.csv")
    (out / "report.html").write_text(
        html.page(f"lvmarl report: {analysis.source}", analysis.groups, sections)
    )
    files.append(out / "report.html")
    if config.marl_eval:
        document = marl_eval.export(analysis.groups, config.x)
        (out / "marl_eval.json").write_text(json.dumps(document, indent=1) + "\n")
        files.append(out / "marl_eval.json")
    return {"groups": analysis.groups, "out": out, "files": files}
