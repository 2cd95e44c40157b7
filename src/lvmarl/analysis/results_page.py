"""``lvmarl results``: docs/results.md and its figures, made from the reduced data of the
experiments (``lvmarl.analysis.results_data``) and judged by the claims' rules
(``lvmarl.analysis.claims``).

With ``runs=FOLDER`` it first reduces every finished panel found under
``FOLDER/<experiment>/cpu/<panel>/`` into ``OUT/data/``; without it, it rebuilds the page and the
figures from ``OUT/data/`` alone, so that the repository regenerates its own page. Each figure
records the SHA-256 of the data it was drawn from in its PNG metadata (``Description``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lvmarl.analysis import claims as claim_table  # noqa: E402
from lvmarl.analysis.claims import CLAIMS, Claim, Evidence, Finding, Source  # noqa: E402
from lvmarl.analysis.results_data import (  # noqa: E402
    PanelData,
    read_panel,
    read_table,
    reduce_panel,
    reduce_theory,
    write_panel,
)
from lvmarl.analysis.runs import RunError  # noqa: E402
from lvmarl.config.engine import field  # noqa: E402
from lvmarl.config.experiments import experiment  # noqa: E402

MACHINE = "one 2-core x86-64 CPU, no GPU (the machine CI runs on), shared with other jobs"
DIGEST_KEY = "Description"


@dataclass(frozen=True)
class ResultsConfig:
    """The keys of ``lvmarl results``."""

    runs: str = field(
        "",
        "the experiments' folder, holding <experiment>/cpu/<panel>/ (lvmarl experiment NAME "
        "budget=cpu writes runs/experiments/NAME/cpu: runs=runs/experiments); its finished "
        "panels are reduced into out/data first (default: none, the page from out/data alone)",
    )
    out: str = field("docs/results", "the folder of the reduced data (data/) and figures/")
    page: str = field("docs/results.md", "the page to write")


def sources() -> list[Source]:
    """Every panel a claim reads, once each, in the table's order."""
    seen: dict[Source, None] = {}
    for claim in CLAIMS:
        seen.update(dict.fromkeys(claim.sources))
    return list(seen)


def _finished(folder: Path) -> bool:
    """Whether every run of a sweep folder finished (its sweep.json says so)."""
    try:
        index = json.loads((folder / "sweep.json").read_text())
    except (OSError, ValueError):
        return False
    runs = index.get("runs", [])
    return bool(runs) and all(r.get("status") == "finished" for r in runs)


def reduce_experiments(runs: Path, data: Path, say: Callable[[str], None] = print) -> list[str]:
    """Reduce the finished panels under ``runs`` into ``data``; returns the panels written."""
    written = []
    theory = runs / "paper" / "theory" / "cpu"
    if theory.is_dir():
        jobs = reduce_theory(theory, data / "paper" / "theory")
        written += [f"paper/theory/{job}" for job in jobs]
    for source in sources():
        if source.experiment == "paper/theory":
            continue
        folder = runs / source.experiment / "cpu" / source.panel
        if not folder.is_dir():
            continue
        if not _finished(folder):
            say(f"{source.folder}: not finished, left as it was")
            continue
        try:
            panel = reduce_panel(folder)
        except RunError as error:
            say(f"{source.folder}: {error}")
            continue
        write_panel(data / source.experiment / source.panel, panel)
        written.append(source.folder)
    return written


def load_evidence(data: Path) -> dict[Source, PanelData]:
    """Every panel's reduced data under ``data``; a theory job's table is its ``runs``."""
    evidence: dict[Source, PanelData] = {}
    for source in sources():
        if source.experiment == "paper/theory":
            path = data / source.experiment / f"{source.panel}.csv"
            if path.is_file():
                evidence[source] = PanelData(read_table(path), [], [])
            continue
        panel = read_panel(data / source.experiment / source.panel)
        if panel is not None:
            evidence[source] = panel
    return evidence


# -- figures ------------------------------------------------------------------------------------


def _digest(claim: Claim, evidence: Evidence) -> str:
    parts = [evidence[s].digest() for s in claim.sources if s in evidence]
    return hashlib.sha256("".join(parts).encode()).hexdigest()


def figure_digest(path: Path) -> str:
    """The data digest a figure written by ``draw`` records."""
    from PIL import Image

    with Image.open(path) as image:
        return str(image.info.get(DIGEST_KEY, "")).removeprefix("lvmarl results data sha256 ")


def _seed_band(ax, curves: dict[int, tuple[np.ndarray, np.ndarray]], label, **style) -> None:
    """The mean over seeds at the steps every seed logged, with the min-max band."""
    if not curves:
        return
    common = sorted(set.intersection(*(set(xs.tolist()) for xs, _ in curves.values())))
    if not common:
        return
    values = np.array([[ys[xs == x][-1] for x in common] for xs, ys in curves.values()])
    (line,) = ax.plot(common, values.mean(axis=0), label=label, **style)
    if len(values) > 1:
        ax.fill_between(common, values.min(0), values.max(0), color=line.get_color(), alpha=0.15)


COLOURS = {a: f"C{i}" for i, a in enumerate(claim_table.SEVEN)}
STYLES = ("-", "--", ":", "-.")


def _label_keys(runs: list[dict]) -> list[str]:
    """The run keys that tell runs of one algorithm apart (n_envs, fixed_order, ...)."""
    keys = ("n_envs", "fixed_order", "share_actor")
    algos = {str(r["algo"]) for r in runs}
    return [
        k
        for k in keys
        if any(len({str(r.get(k)) for r in runs if str(r["algo"]) == a}) > 1 for a in algos)
    ]


def _draw_curves(claim: Claim, evidence: Evidence, fig) -> None:
    merged = claim_table.merge(evidence, claim.sources)
    panels = sorted({s.panel for s in claim.sources if s in evidence})
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, panel in zip(axes, panels, strict=True):
        parts = [s for s in claim.sources if s.panel == panel and s in evidence]
        data = claim_table.merge(merged, tuple(parts))[Source("merged", panel)]
        keys = _label_keys(data.runs)
        values = sorted({str(r.get(keys[0])) for r in data.runs}) if keys else []
        metric = "eval_return"
        for run in sorted(
            data.runs, key=lambda r: (str(r["algo"]), str(r.get(keys[0] if keys else "algo")))
        ):
            metric = claim_table.final_metric(data, run["run"])[0]
            extra = " ".join(f"{k}={_text(run.get(k))}" for k in keys)
            style = STYLES[values.index(str(run.get(keys[0]))) % len(STYLES)] if keys else "-"
            colour = COLOURS.get(str(run["algo"]), "k")
            label = f"{run['algo']} {extra}".strip()
            curves = data.curve(run["run"], metric)
            _seed_band(ax, curves, label, color=colour, linestyle=style, marker="o", ms=2)
        ax.set_title(panel, fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(f"{metric} (mean; band: min-max over seeds)", fontsize=8)
        ax.grid(alpha=0.3)
        _legend(ax)


def _text(value) -> str:
    """A table's value as written in a label or a sentence: whole numbers without a point."""
    if isinstance(value, float) and value.is_integer():
        return f"{int(value):,}" if abs(value) >= 10_000 else str(int(value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)


def _draw_variance(claim: Claim, evidence: Evidence, fig) -> None:
    present = [s for s in claim.sources if s in evidence]
    axes = fig.subplots(2, len(present), squeeze=False)
    for column, source in enumerate(present):
        data = evidence[source]
        top, bottom = axes[0][column], axes[1][column]
        for algo in ("happo", "clip_happo"):
            run = claim_table._run(data, algo=algo)
            if run is None:
                continue
            maxima = claim_table.position_maxima(data, run)
            positions = np.arange(maxima.shape[1])
            middle = maxima.mean(axis=0)
            top.errorbar(positions, middle, yerr=[middle - maxima.min(0), maxima.max(0) - middle],
                         marker="o", ms=3, capsize=2, label=algo, color=COLOURS[algo])  # fmt: skip
            last = data.by_position(run, "max", "adv_variance")[-1].removeprefix("max_")
            factor = data.by_position(run, "max", "factor_max")[-1].removeprefix("max_")
            for column, name, style in ((last, "variance", "-"), (factor, "factor_max", "--")):
                label = f"{algo} {name}, last position"
                curves = data.curve(run, column)
                _seed_band(bottom, curves, label, color=COLOURS[algo], linestyle=style)
        top.set_yscale("log")
        top.set_title(source.panel, fontsize=9)
        top.set_xlabel("update position k")
        top.set_ylabel("max over training of adv_var_pos_k\n(mean; bars: min-max over seeds)",
                       fontsize=7)  # fmt: skip
        bottom.set_yscale("log")
        bottom.set_xlabel("environment steps")
        bottom.set_ylabel("largest since the previous point", fontsize=7)
        for ax in (top, bottom):
            ax.grid(alpha=0.3, which="both")
            _legend(ax)


def _draw_theory(claim: Claim, evidence: Evidence, fig) -> None:
    left, right = fig.subplots(1, 2)
    prop1 = evidence.get(Source("paper/theory", "prop1"))
    if prop1 is not None:
        m = [r["position"] for r in prop1.runs]
        left.plot(m, [r["variance"] for r in prop1.runs], "o-", label="raw weight R")
        left.plot(m, [r["variance_clipped"] for r in prop1.runs], "s-", label="clipped min(R, 1)")
        left.set_yscale("log")
        left.set_xlabel("position m")
        left.set_ylabel("variance of the weighted advantage")
        left.set_title("Proposition 1", fontsize=9)
        left.legend(fontsize=7)
        left.grid(alpha=0.3, which="both")
    for source in claim.sources[1:]:
        data = evidence.get(source)
        if data is None:
            continue
        k = np.array([r["K"] for r in data.runs])
        right.loglog(k, [r["nash_gap_mean"] for r in data.runs], "o-", label=source.panel)
    right.set_xlabel("iterations K")
    right.set_ylabel("mean Nash gap")
    right.set_title("Theorem 2: O(1/sqrt(K))", fontsize=9)
    right.grid(alpha=0.3, which="both")
    right.legend(fontsize=7)


DRAW = {"curves": _draw_curves, "variance": _draw_variance, "theory": _draw_theory}


def draw(claim: Claim, evidence: Evidence, path: Path) -> Path | None:
    """The claim's figure from its data (None when none of its panels has data)."""
    present = [s for s in claim.sources if s in evidence]
    if not present:
        return None
    width = 3.6 * max(2, len({s.panel for s in present}))
    fig = plt.figure(figsize=(min(width, 14.4), 6.4 if claim.plot == "variance" else 3.6))
    DRAW[claim.plot](claim, evidence, fig)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    digest = f"lvmarl results data sha256 {_digest(claim, evidence)}"
    fig.savefig(path, dpi=72, metadata={DIGEST_KEY: digest})
    plt.close(fig)
    return path


# -- the page -----------------------------------------------------------------------------------


def budget_lines(claim: Claim, evidence: Evidence) -> list[str]:
    """Steps, seeds, environments, wall-clock hours and dates of the claim's runs."""
    runs = [r for s in claim.sources if s in evidence and s.experiment != "paper/theory"
            for r in evidence[s].runs]  # fmt: skip
    if not runs:
        return [f"- Machine: {MACHINE}."] if any(s in evidence for s in claim.sources) else []

    def values(key: str) -> str:
        return ", ".join(_text(v) for v in sorted({r[key] for r in runs}))

    hours = sum(r["wall_seconds"] for r in runs if np.isfinite(r["wall_seconds"])) / 3600
    dates = sorted({r["finished"] for r in runs if r["finished"]})
    return [
        f"- Budget: {values('total_steps')} steps per seed, {values('seeds')} seed(s) per run, "
        f"n_envs {values('n_envs')}; {len(runs)} run(s).",
        f"- Machine: {MACHINE}; two runs at a time.",
        f"- Wall-clock: {hours:.1f} h of training over the runs, compilation excluded"
        + (
            f"; finished {dates[0]}" + (f" to {dates[-1]}" if len(dates) > 1 else "")
            if dates
            else ""
        )
        + ".",
    ]


def _not_run_note(claim: Claim) -> str:
    """Why a claim is not run here: its experiment's expected hours at budget=cpu on this
    2-core machine, beside the claims that were run first; the commands below run it."""
    name = claim.sources[-1].experiment
    hours = experiment(name).budgets["cpu"].hours
    cost = f"about {hours:g} h" if hours is not None else "hours"
    return (
        f"**Why not run.** `{name}` at budget=cpu takes {cost} of a 2-core machine "
        "(`lvmarl experiment list`), beyond what was run for this page after the first tier; "
        "the commands under Reproduce train it, and `lvmarl results runs=...` adds it here."
    )


def section(claim: Claim, finding: Finding, figure: Path | None, page: Path, evidence) -> list[str]:
    lines = [f"## {claim.figure}: {claim.title}", ""]
    lines += [f"**Verdict: {finding.verdict}.** {finding.reason}.", ""]
    if finding.verdict == claim_table.NOT_RUN:
        lines += [_not_run_note(claim), ""]
    lines += [f"**The paper.** {claim.paper}", ""]
    if finding.lines:
        lines += ["**lvmarl.**", "", *finding.lines, ""]
    if figure is not None:
        relative = Path(os.path.relpath(figure, page.parent)).as_posix()
        lines += [f"![{claim.figure}]({relative})", ""]
    lines += budget_lines(claim, evidence)
    if claim.caveats:
        lines += [f"- Differences from the paper's setting: {claim.caveats}"]
    lines += ["- Reproduce:", "", "  ```", *[f"  {c}" for c in claim.commands], "  ```", ""]
    return lines


HEADER = """# Results: the paper's claims beside what lvmarl measured

Each section states one claim of the paper, what lvmarl measured on the same task (or the
nearest one a 2-core CPU trains), the figure, the budget, the machine, the command that
reproduces it, and a verdict. The verdicts follow rules fixed before the runs
(`src/lvmarl/analysis/claims.py`): a claim that did not reproduce is reported as it came out.
Numbers are interquartile means (IQM) over seeds with 95% stratified bootstrap intervals
(`lvmarl report`'s statistics); with two seeds an interval spans the two values.

This page and its figures are generated from the reduced data in
[`results/data/`](results/data/) (curves at a coarse step grid, per-seed final values) by

```
lvmarl results                                  # the page from the committed data
lvmarl results runs=runs/experiments           # first reduce the finished budget=cpu panels
```

after `lvmarl experiment NAME budget=cpu` for each experiment below (`lvmarl experiment list`
shows their steps, seeds and expected hours).
"""


def render(evidence: Evidence, out: Path, page: Path) -> tuple[str, list[Path]]:
    """The page's text and the figures written into ``out/figures``."""
    findings = [(claim, claim.judge(evidence)) for claim in CLAIMS]
    lines = [HEADER, "| claim | figure | tier | verdict |", "|---|---|---|---|"]
    lines += [f"| {c.title} | {c.figure} | {c.tier} | {f.verdict} |" for c, f in findings]
    lines.append("")
    figures = []
    for claim, finding in findings:
        figure = draw(claim, evidence, out / "figures" / f"{claim.key}.png")
        if figure is not None:
            figures.append(figure)
        lines += section(claim, finding, figure, page, evidence)
    return "\n".join(lines).rstrip() + "\n", figures


def run_results(config: ResultsConfig, say: Callable[[str], None] = print) -> dict[str, object]:
    """Reduce (with ``runs``), then write the page and its figures; returns what was written."""
    out, page = Path(config.out), Path(config.page)
    reduced = []
    if config.runs:
        runs = Path(config.runs)
        if not runs.is_dir():
            raise RunError(f"runs {str(runs)!r} is not a folder")
        reduced = reduce_experiments(runs, out / "data", say)
    evidence = load_evidence(out / "data")
    text, figures = render(evidence, out, page)
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text(text)
    say(f"wrote {page} ({len(figures)} figures in {out / 'figures'}); reduced {len(reduced)}")
    return {"page": str(page), "figures": [str(f) for f in figures], "reduced": reduced}
