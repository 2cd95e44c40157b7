"""``lvmarl experiment``: the table (every experiment plans at every budget, the budgets scale as
stated), refusals that write nothing, the listing, the theory experiment, and (marked slow) one
real experiment of two tiny runs run twice (the second call trains nothing and only writes the
report again).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import jax
import pytest

from lvmarl import cli
from lvmarl.config import experiments
from lvmarl.config.experiments import (
    BUDGETS,
    EXPERIMENTS,
    Budget,
    Experiment,
    ExperimentConfig,
    TheoryJob,
    plan_experiment,
    runs_of,
)
from lvmarl.config.train import MACHINE_CHOSEN_KEYS, TrainConfig, preset_for
from lvmarl.envs.registry import is_known

pytestmark = pytest.mark.xdist_group("experiment")

DEFAULT_STEPS = TrainConfig.__dataclass_fields__["total_steps"].default


def run_main(args, capsys) -> tuple[int, str, str]:
    code = cli.main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(err: str, *fragments: str) -> None:
    assert err.startswith("lvmarl: error: ") and err.count("\n") == 1, repr(err)
    for fragment in fragments:
        assert fragment in err, f"{fragment!r} not in {err!r}"


def _registered(spec: Experiment) -> bool:
    return all(is_known(keys["env"]) for keys in spec.panels.values())


# -- the table -----------------------------------------------------------------------------------


def test_the_table_names_the_paper_figures():
    assert set(EXPERIMENTS) == {
        "paper/mpe",
        "paper/mamujoco",
        "paper/smax",
        "paper/variance",
        "paper/threads",
        "paper/fixed_order",
        "paper/sharing",
        "paper/theory",
    }
    for spec in EXPERIMENTS.values():
        assert tuple(spec.budgets) == BUDGETS, spec.name
        assert spec.figure and spec.description
        for budget in spec.budgets.values():
            # a budget names panels of its own experiment only
            assert budget.panels is None or set(budget.panels) <= set(spec.panels), spec.name
            if not spec.theory:
                assert budget.seeds >= 1
    assert EXPERIMENTS["paper/theory"].theory and not EXPERIMENTS["paper/mpe"].theory
    assert EXPERIMENTS["paper/variance"].figure_file == "variance_by_position.png"
    assert {k["env"] for k in EXPERIMENTS["paper/smax"].panels.values()} >= {
        "smax/3m",
        "smax/3s_vs_5z",
        "smax/2M7m_vs_3M8m",
    }


def _steps(spec: Experiment, budget: str, panel: str, algo: str) -> int:
    """What the table says a run trains: the panel's or the budget's steps, else the preset's,
    else the default."""
    steps = spec.budgets[budget].panel_keys.get(panel, {}).get("total_steps")
    steps = spec.budgets[budget].steps if steps is None else steps
    if steps is not None:
        return steps
    return int(preset_for(algo, spec.panels[panel]["env"]).get("total_steps", DEFAULT_STEPS))


@pytest.mark.parametrize(
    "name",
    [
        # planning builds every SMAX map's task (about a minute): with -m slow
        pytest.param(n, marks=pytest.mark.slow) if n == "paper/smax" else n
        for n in EXPERIMENTS
        if n != "paper/theory"
    ],
)
def test_every_grid_plans_at_every_budget(name, tmp_path):
    spec = EXPERIMENTS[name]
    if not _registered(spec):
        pytest.skip(f"{name}: its tasks are not registered here")
    for budget in BUDGETS:
        out = tmp_path / budget
        plan = plan_experiment(name, ExperimentConfig(budget=budget, out=str(out)))
        assert not out.exists()  # planning writes nothing
        assert tuple(plan.sweeps) == spec.panel_names(budget)
        assert sum(len(s.runs) for s in plan.sweeps.values()) == runs_of(spec, budget)
        for panel, sweep in plan.sweeps.items():
            assert sweep.out == out / panel
            for run in sweep.runs:
                config = run.config
                assert config.env == spec.panels[panel]["env"]
                seeds = spec.budgets[budget].panel_keys.get(panel, {}).get("seeds")
                assert config.seeds == (seeds or spec.budgets[budget].seeds)
                assert config.total_steps == _steps(spec, budget, panel, config.algo)
                for key, value in spec.keys.items():
                    assert getattr(config, key) == value


def test_the_smax_experiment_plans_when_smax_is_registered(tmp_path):
    spec = EXPERIMENTS["paper/smax"]
    if _registered(spec):
        plan = plan_experiment("paper/smax", ExperimentConfig(budget="small", out=str(tmp_path)))
        assert [r.config.env for s in plan.sweeps.values() for r in s.runs][0] == "smax/3m"
    else:
        # without SMAX its plan is a one-line refusal naming the task
        with pytest.raises(experiments.ConfigError, match="smax/3m"):
            plan_experiment("paper/smax", ExperimentConfig(budget="small", out=str(tmp_path)))


def test_budgets_scale_down_steps_seeds_and_runs():
    for spec in EXPERIMENTS.values():
        if spec.theory:
            continue
        small, medium, paper = (spec.budgets[b] for b in ("small", "medium", "paper"))
        assert small.seeds <= medium.seeds <= paper.seeds, spec.name
        assert runs_of(spec, "small") <= runs_of(spec, "medium") <= runs_of(spec, "paper")
        for lower, higher in (("small", "medium"), ("medium", "paper")):
            low = max(
                _steps(spec, lower, p, a)
                for p in spec.panel_names(lower)
                for a in spec.panel_values(p, lower)["algo"]
            )
            high = min(
                _steps(spec, higher, p, a)
                for p in spec.panel_names(higher)
                for a in spec.panel_values(p, higher)["algo"]
            )
            assert low < high, (spec.name, lower, higher)
    mpe = EXPERIMENTS["paper/mpe"]
    assert mpe.budgets["paper"].steps == 10_000_000 and mpe.panel_names("paper") == tuple(
        mpe.panels
    )
    # the laptop budget: simple_spread only, 3 seeds vmapped, 64x64 networks, 6 algorithms
    small = mpe.budgets["small"]
    assert mpe.panel_names("small") == ("simple_spread-continuous",)
    assert (small.steps, small.seeds, small.keys["hidden"]) == (300_000, 3, [64, 64])
    assert runs_of(mpe, "small") == 6
    # MaMuJoCo at the paper's budget trains what the presets say (2e7 for the 20-agent swimmer)
    mamujoco = EXPERIMENTS["paper/mamujoco"]
    assert _steps(mamujoco, "paper", "ManySegmentSwimmer-20x1", "happo") == 20_000_000
    assert _steps(mamujoco, "paper", "Ant-4x2", "happo") == 10_000_000


def test_panels_selects_panels_of_the_experiment_at_the_budget(tmp_path):
    config = ExperimentConfig(
        budget="small", out=str(tmp_path), panels=("simple_reference-discrete",)
    )
    plan = plan_experiment("paper/mpe", config)
    assert list(plan.sweeps) == ["simple_reference-discrete"]
    runs = plan.sweeps["simple_reference-discrete"].runs
    assert {r.config.action_space for r in runs} == {"discrete"}
    assert {r.config.total_steps for r in runs} == {300_000} and len(runs) == 6
    # the preset of the task still applies to every key the budget does not give
    clip = next(r.config for r in runs if r.config.algo == "clip_happo")
    assert clip.ppo_epochs == 10 and clip.hidden == (64, 64)


def test_theory_budgets_scale_samples_and_iterations(tmp_path):
    counts = []
    for budget in BUDGETS:
        plan = plan_experiment("paper/theory", ExperimentConfig(budget=budget, out=str(tmp_path)))
        jobs = {job.name for job in EXPERIMENTS["paper/theory"].jobs}
        assert not plan.sweeps and set(plan.theory) == jobs
        command, prop1 = plan.theory["prop1"]
        assert command == "prop1" and Path(prop1.out) == tmp_path / "prop1"
        converge = plan.theory["converge-markov-raw"][1]
        assert converge.weight == "raw" and converge.game == "markov"
        counts.append((prop1.samples, max(converge.K)))
    assert counts == sorted(counts) and counts[0] < counts[-1]
    assert counts[-1] == (100_000, 1000)


# -- the command line ----------------------------------------------------------------------------


def test_list_prints_every_experiment_with_its_budgets(capsys):
    for args in (["experiment"], ["experiment", "list"]):
        code, out, err = run_main(args, capsys)
        assert code == 0 and not err
        for name, spec in EXPERIMENTS.items():
            assert f"{name}  ({spec.figure})" in out
        assert "3e5 steps x 3 seeds x 6 runs" in out  # paper/mpe small
        assert "1e7-2e7 (presets) steps x 5 seeds x 63 runs" in out  # paper/mamujoco paper
    code, out, _ = run_main(["help", "experiment"], capsys)
    assert code == 0 and "budget" in out and "'small'" in out and "workers" in out
    assert "experiment NAME" in cli.USAGE and "experiment" in (cli.__doc__ or "")


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (["experiment", "paper/nope"], ["unknown experiment 'paper/nope'", "paper/mpe"]),
        (["experiment", "paper/mpe", "budget=huge"], ["unknown budget 'huge'", "small, medium"]),
        (["experiment", "paper/mpe", "steps=3"], ["unknown key 'steps'", "budget"]),
        (["experiment", "paper/mpe", "address=auto"], ["address applies to backend=ray"]),
        (["experiment", "paper/mpe", "workers=0"], ["workers must be >= 1"]),
        (["experiment", "budget=small"], ["needs a name", "paper/theory"]),
        (["experiment", "list", "budget=small"], ["takes no keys"]),
        (["experiment", "paper/mpe", "panels=nope"], ["unknown panel 'nope'", "simple_spread-"]),
        (["experiment", "paper/theory", "panels=prop1"], ["has no panels"]),
        (["experiment", "paper/theory", "backend=ray"], ["runs here"]),
    ],
)
def test_bad_names_and_keys_are_refused_and_nothing_is_written(
    args, fragments, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    code, out, err = run_main(args, capsys)
    assert code == 2 and not out
    assert_one_line_error(err, *fragments)
    assert list(tmp_path.iterdir()) == []


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    code, _, err = run_main(["experiment", "paper/mpe", f"out={target}"], capsys)
    assert code == 2
    assert_one_line_error(err, "is a file")


# -- a real experiment -----------------------------------------------------------------------------

# Two iterations of 50 steps (the keys of test_sweep.py's runs, whose compiled programs the
# session's cache may already hold); the eval return has its points at 0 and at the end.
TINY_KEYS = {
    "n_envs": 2,
    "rollout_len": 25,
    "hidden": [16, 16],
    "ppo_epochs": 1,
    "critic_epochs": 1,
    "eval_episodes": 2,
    "log_interval": 1,
    "checkpoint_interval": 1,
}
TINY = Experiment(
    name="test/tiny",
    figure="a test",
    description="two tiny runs",
    panels={"spread": {"env": "mpe/simple_spread"}},
    grid={"algo": ("happo", "clip_happo")},
    keys=TINY_KEYS,
    figure_file="variance_by_position.png",
    # the fewest bootstrap resamples lvmarl report takes: the curves, not their intervals, are
    # what this test looks at
    report={"reps": 100},
    budgets={b: Budget(100, 2) for b in BUDGETS},
)
TINY_THEORY = Experiment(
    name="test/theory",
    figure="a test",
    description="the theory commands, small",
    jobs=(
        TheoryJob("prop1", "prop1", {"agents": 4}),
        TheoryJob("converge", "converge", {"game": "coordination"}),
    ),
    budgets={
        b: Budget(theory={"prop1": {"samples": 500}, "converge": {"K": (3, 10)}}) for b in BUDGETS
    },
)


@pytest.fixture(scope="module")
def cache_env():
    """The runs (subprocesses) use the session's compilation cache."""
    folder = jax.config.jax_compilation_cache_dir
    saved = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if folder and not saved:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    yield
    if folder and not saved:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)


@pytest.fixture
def tiny_table(monkeypatch):
    monkeypatch.setitem(EXPERIMENTS, TINY.name, TINY)
    monkeypatch.setitem(EXPERIMENTS, TINY_THEORY.name, TINY_THEORY)


# two compilations in subprocesses: 150 s measured on 2 busy cores with a cold cache
@pytest.mark.slow
def test_an_experiment_trains_reports_and_then_only_reports(
    tiny_table, cache_env, tmp_path, capsys
):
    out = tmp_path / "tiny"
    start = time.perf_counter()
    code, printed, err = run_main(["experiment", "test/tiny", f"out={out}", "workers=2"], capsys)
    first = time.perf_counter() - start
    assert code == 0, err
    panel = out / "spread"
    index = json.loads((panel / "sweep.json").read_text())
    assert index["status"] == "finished" and index["grid"] == {"algo": ["happo", "clip_happo"]}
    assert {r["name"]: r["status"] for r in index["runs"]} == {
        "algo=happo": "finished",
        "algo=clip_happo": "finished",
    }
    for name in ("algo=happo", "algo=clip_happo"):
        summary = json.loads((panel / name / "summary.json").read_text())
        assert summary["env_steps"] == 100 and len(summary["seeds"]) == 2
    report = panel / "report"
    for file in ("curve_eval_return.png", "variance_by_position.png", "report.html", "tables.md"):
        assert (report / file).is_file(), file
    assert "clip_happo" in (report / "tables.md").read_text()
    figure = report / "variance_by_position.png"
    assert f"spread: figure {figure}" in printed
    experiment = json.loads((out / "experiment.json").read_text())
    assert experiment["panels"]["spread"]["figure"] == str(figure)
    assert experiment["budget"] == "small"

    stamps = {n: (panel / n / "summary.json").stat().st_mtime_ns for n in ("algo=happo",)}
    before = figure.stat().st_mtime_ns
    start = time.perf_counter()
    code, printed, err = run_main(["experiment", "test/tiny", f"out={out}"], capsys)
    assert code == 0, err
    # nothing is trained: not even one run's start-up and compilation
    assert time.perf_counter() - start < first
    assert "2 finished already, 0 to run" in printed and "start algo=" not in printed
    assert {n: (panel / n / "summary.json").stat().st_mtime_ns for n in stamps} == stamps
    assert figure.stat().st_mtime_ns > before  # the report is written again


def test_the_theory_experiment_runs_the_theory_commands(tiny_table, tmp_path, capsys):
    code, printed, err = run_main(["experiment", "test/theory", f"out={tmp_path}"], capsys)
    assert code == 0, err
    prop1 = json.loads((tmp_path / "prop1" / "prop1.json").read_text())
    assert prop1["config"]["agents"] == 4 and prop1["config"]["samples"] == 500
    converge = json.loads((tmp_path / "converge" / "converge.json").read_text())
    assert converge["K"] == [3, 10]
    assert (tmp_path / "converge" / "converge.png").is_file()
    assert f"prop1: figure {tmp_path / 'prop1' / 'prop1.png'}" in printed
    assert json.loads((tmp_path / "experiment.json").read_text())["jobs"]["converge"]


def test_the_paper_budget_trains_the_tasks_the_paper_names():
    def tasks(name: str) -> set[str]:
        spec = EXPERIMENTS[name]
        return {spec.panels[p]["env"] for p in spec.panel_names("paper")}

    # Figs. 5-6 (and Fig. 1's two of them), Fig. 8's "two tested environments", Fig. 9's maps
    assert tasks("paper/variance") == {
        f"mamujoco/{t}" for t in ("Walker2d-6x1", "HalfCheetah-6x1", "Ant-8x1", "Humanoid-17x1")
    }
    assert tasks("paper/fixed_order") == {"mamujoco/Walker2d-6x1", "mamujoco/Humanoid-17x1"}
    assert tasks("paper/sharing") == {"smax/8m_vs_9m", "smax/2M7m_vs_3M8m", "smax/6h_vs_8z"}


def _cpu_runs(name: str, panel: str, tmp_path) -> list:
    plan = plan_experiment(name, ExperimentConfig(budget="cpu", out=str(tmp_path / name)))
    return [replace(r.config, out="") for r in plan.sweeps[panel].runs]


def test_the_cpu_budget_reuses_the_random_order_20_thread_runs(tmp_path):
    # paper/threads and paper/fixed_order at budget=cpu train only what paper/variance's
    # HalfCheetah-6x1 runs do not: their n_envs=20, random-order runs are the same configurations
    variance = _cpu_runs("paper/variance", "HalfCheetah-6x1", tmp_path)
    threads = _cpu_runs("paper/threads", "HalfCheetah-6x1", tmp_path)
    fixed = _cpu_runs("paper/fixed_order", "HalfCheetah-6x1", tmp_path)
    assert {c.n_envs for c in threads} == {10, 5} and {c.fixed_order for c in fixed} == {True}
    for config in variance:
        assert config.n_envs == 20 and not config.fixed_order
        assert config.total_steps == 1_000_000 and config.seeds == 2
        same_algo = [c for c in threads + fixed if c.algo == config.algo]
        assert len(same_algo) == 3
        for other in same_algo:
            # the keys a machine chooses follow the sizes (overlap), and are no run's identity
            chosen = {key: getattr(config, key) for key in MACHINE_CHOSEN_KEYS}
            assert replace(other, n_envs=20, fixed_order=False, **chosen) == config
    humanoid = _cpu_runs("paper/variance", "Humanoid-17x1", tmp_path)
    assert {(c.total_steps, c.seeds) for c in humanoid} == {(500_000, 1)}
    assert {c.algo for c in humanoid} == {"clip_happo", "happo"}
