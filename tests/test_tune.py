"""``lvmarl tune``: the search space and the scores by hand; every refusal before anything is
written; a trial pruned from its own process; then (slow) a real study of 4 trials whose best
configuration replays, a study killed mid-trial and run again, and the same through Ray.

The trials are ``lvmarl train`` subprocesses; they read the session's compilation cache, and
every test trains the same tiny configuration, so that a program compiled once is loaded
afterwards.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import optuna
import pytest
import yaml

from lvmarl import cli
from lvmarl.analysis.runs import find_runs
from lvmarl.config.engine import ConfigError
from lvmarl.sweep.execute import python_path
from lvmarl.tune import plan_tune, run_tune, tune_values
from lvmarl.tune.execute import OWNER, open_folder
from lvmarl.tune.objective import evaluation_value, score
from lvmarl.tune.outputs import RUN_DIR
from lvmarl.tune.plan import split_space
from lvmarl.tune.reporter import PROCESS, trial_environment
from lvmarl.tune.space import Entry, parse_entry

pytestmark = pytest.mark.xdist_group("tune")

# Iterations of 50 steps, evaluated and checkpointed after each.
TINY = [
    "env=mpe/simple_spread",
    "n_envs=2",
    "rollout_len=25",
    "hidden=16",
    "ppo_epochs=1",
    "critic_epochs=1",
    "eval_episodes=2",
    "eval_interval=1",
    "log_interval=1",
    "checkpoint_interval=1",
]
SHORT = [*TINY, "total_steps=200"]  # 4 iterations: evaluations at 50, 100, 150 and 200 steps
SPACE = ["clip=0.1,0.2", "entropy_coef=0,0.01"]


def run_main(args, capsys) -> tuple[int, str, str]:
    code = cli.main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(err: str, *fragments: str) -> None:
    assert err.startswith("lvmarl: error: ") and err.count("\n") == 1, repr(err)
    for fragment in fragments:
        assert fragment in err, f"{fragment!r} not in {err!r}"


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def cache_env():
    """The trials (subprocesses) use the session's compilation cache."""
    folder = jax.config.jax_compilation_cache_dir
    saved = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if folder and not saved:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    yield
    if folder and not saved:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)


# -- the space and the scores, by hand -------------------------------------------------------

VALID = ["clip"]


def test_entries_are_typed_choices_ranges_and_tied_keys():
    tied = parse_entry("ppo_epochs+critic_epochs", "5,10", VALID)
    assert tied == Entry(
        "ppo_epochs+critic_epochs", ("ppo_epochs", "critic_epochs"), "categorical", (5, 10)
    )
    assert tied.assign(10) == {"ppo_epochs": 10, "critic_epochs": 10}
    # choices take the key's type: a float key's 0 is 0.0, a boolean's "false" is False
    assert parse_entry("entropy_coef", "0,0.01", VALID).choices == (0.0, 0.01)
    assert parse_entry("lr_decay", "false,true", VALID).choices == (False, True)
    assert parse_entry("lr_decay", [False, True], VALID).choices == (False, True)
    # a tuple-valued key: bracketed groups are choices (Optuna holds them as text), a bare
    # comma list is one fixed value
    assert parse_entry("hidden", "[64,64],[128]", VALID).choices == ("64,64", "128")
    assert parse_entry("hidden", "64,64", VALID) == {"hidden": [64, 64]}
    assert parse_entry("clip", "0.1", VALID) == {"clip": 0.1}
    lr = parse_entry("lr", "1e-4:1e-3:log", VALID)
    assert (lr.kind, lr.low, lr.high, lr.log) == ("float", 1e-4, 1e-3, True)
    assert parse_entry("lr", {"low": 1e-4, "high": 1e-3, "log": True}, VALID) == lr
    envs = parse_entry("n_envs", "10:40", VALID)
    assert (envs.kind, envs.bounds(), envs.text()) == ("int", (10, 40), "n_envs=10:40")
    assert envs.distribution() == optuna.distributions.IntDistribution(10, 40)
    # a folder name with a colon is no range
    assert parse_entry("compile_cache", "/tmp/a:b", VALID) == {"compile_cache": "/tmp/a:b"}


def test_a_named_space_yields_to_the_given_keys():
    fixed, entries = split_space({"algo": "clip_happo", "clip": "0.1"}, "paper/ppo")
    # clip given: the entry that sets clip and value_clip is left out
    assert fixed == {"algo": "clip_happo", "clip": 0.1}
    assert [e.name for e in entries] == ["ppo_epochs+critic_epochs", "entropy_coef", "lr_decay"]
    _, entries = split_space({"algo": "hatrpo", "lr": "1e-4:1e-3"}, "paper/trpo")
    assert [e.text() for e in entries] == [
        "kl_threshold=0.001,0.005,0.01",
        "lr_decay=false,true",
        "lr=0.0001:0.001",
    ]
    _, entries = split_space({"entropy_coef": "0,0.1"}, "paper/ppo")  # the given entry wins
    assert [e.text() for e in entries][-2:] == ["lr_decay=false,true", "entropy_coef=0.0,0.1"]


def test_tune_list_prints_the_named_spaces(capsys):
    code, out, _ = run_main(["tune", "list"], capsys)
    assert code == 0
    assert out.splitlines() == [
        "paper/ppo: the PPO family (happo, clip_happo, mappo, ippo, coppo)",
        "  clip+value_clip=0.025,0.05,0.1,0.15,0.2",
        "  ppo_epochs+critic_epochs=5,10,15",
        "  entropy_coef=0,0.001,0.01",
        "  lr_decay=false,true",
        "paper/trpo: the TRPO family (hatrpo, clip_hatrpo)",
        "  kl_threshold=0.001,0.005,0.01",
        "  lr_decay=false,true",
    ]


HISTORY = [
    {"iteration": 0, "env_steps": 0, "eval_return": [-90.0, -80.0]},
    {"iteration": 2, "env_steps": 100, "eval_return": [-60.0, -50.0]},
    {"iteration": 4, "env_steps": 200, "eval_return": [-40.0, -30.0]},
    {"iteration": 6, "env_steps": 300, "eval_return": [-20.0, None]},
]


def test_scores_are_means_over_seeds_and_evaluations():
    assert evaluation_value(HISTORY[1], "auto") == -55.0
    assert evaluation_value(HISTORY[3], "eval_return") == -20.0  # the stopped seed left out
    assert score(HISTORY[:3], "auto", "final", 1) == -35.0
    assert score(HISTORY[:3], "eval_return", "last", 2) == (-55.0 - 35.0) / 2
    # the evaluation before training never counts
    assert score(HISTORY[:3], "auto", "last", 5) == (-55.0 - 35.0) / 2
    assert score(HISTORY[:1], "auto", "final", 1) is None
    wins = [{"iteration": 5, "eval_return": [1.0], "eval_win_rate": [0.25, 0.75]}]
    assert score(wins, "auto", "final", 1) == 0.5
    assert score(wins, "eval_return", "final", 1) == 1.0
    assert score([dict(HISTORY[1])], "eval_win_rate", "final", 1) is None


# -- refusals, before anything is written ----------------------------------------------------

BAD_STUDIES = {
    "unknown key": (["bogus=1,2"], ["unknown key 'bogus'", "valid keys:", "trials"]),
    "a range on a key of choices": (["lr_decay=0:1"], ["lr_decay takes choices, not a range"]),
    "a range on a string key": (["algo=1:2"], ["algo takes choices"]),
    "an empty space": ([], ["tune needs a search space", "space=NAME"]),
    "an unknown named space": (["space=paper/nope"], ["unknown space 'paper/nope'"]),
    "a named space of another family": (
        ["algo=hatrpo", "space=paper/ppo"],
        ["space paper/ppo is for the PPO family", "use space=paper/trpo"],
    ),
    "an empty range": (["lr=1e-3:1e-4"], ["lr: a range needs low < high"]),
    "a log range from 0": (["lr=0:1e-3:log"], ["a log range needs low > 0"]),
    "an integer key's float range": (["n_envs=2.5:8"], ["n_envs takes integers"]),
    "a choice given twice": (["clip=0.1,0.1"], ["clip gives a choice twice"]),
    "a choice train refuses": (["clip=0.1,2"], ["clip=2.0: clip must be <= 1.0"]),
    "a key searched twice": (
        ["clip+value_clip=0.1,0.2", "clip=0.1,0.3"],
        ["clip is searched twice"],
    ),
    "seeds searched": (["seeds=1,2"], ["seeds is not searched"]),
    "tied keys of two types": (["clip+n_envs=1,2"], ["ties keys of different types"]),
    "a range for the grid": (["sampler=grid", "lr=1e-4:1e-3"], ["sampler=grid draws choices"]),
    "more trials than the grid": (
        ["sampler=grid", "clip=0.1,0.2", "trials=3"],
        ["sampler=grid has 2 combination(s)"],
    ),
    "a bad fixed key": (["clip=0.1,0.2", "total_steps=10"], ["total_steps must be at least"]),
    "a bad tune key": (["clip=0.1,0.2", "trials=0"], ["trials must be >= 1"]),
    "a ray key without ray": (["clip=0.1,0.2", "cpus=2"], ["cpus applies to backend=ray"]),
    "a missing file": (["file=nope.yaml"], ["'nope.yaml' does not exist"]),
}


@pytest.mark.parametrize("case", BAD_STUDIES)
def test_a_bad_study_is_refused_and_nothing_is_written(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args, fragments = BAD_STUDIES[case]
    code, out, err = run_main(["tune", *args, "out=study"], capsys)
    assert code == 2 and out == ""
    assert_one_line_error(err, *fragments)
    assert list(tmp_path.iterdir()) == []


def test_the_default_folder_is_named_after_the_task_and_algorithm(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    plan = plan_tune(tune_values([*SHORT, *SPACE]))
    assert plan.out == tmp_path / "runs" / "tune" / "mpe" / "simple_spread" / "clip_happo"
    assert plan.study == "clip_happo"
    assert plan.storage == f"sqlite:///{plan.out / 'study.db'}"
    plan = plan_tune(tune_values([*SHORT, "algo=happo,clip_happo"]))
    assert plan.out.name == "happo+clip_happo"
    assert list(tmp_path.iterdir()) == []


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_a_folder_of_another_study_is_refused_and_left_alone(tmp_path, capsys):
    out = tmp_path / "study"
    plan = plan_tune(tune_values([*SHORT, *SPACE, f"out={out}"]))
    open_folder(plan)
    before = _files(out)
    assert set(before) == {"study.db", "tune.yaml"}
    for args, fragment in (
        ([*SHORT, "clip=0.1,0.3", "entropy_coef=0,0.01"], "it searches clip, entropy_coef"),
        ([*SHORT, "lr=1e-3", *SPACE], "lr=0.0005 there, 0.001 here"),
        ([*SHORT, *SPACE, "objective=last"], "objective='final' there, 'last' here"),
        ([*SHORT, *SPACE, "study=other"], "holds the study 'study' of"),
    ):
        code, _, err = run_main(["tune", *args, f"out={out}"], capsys)
        assert code == 2
        assert_one_line_error(err, fragment)
        assert _files(out) == before
    # a folder that holds something else
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    code, _, err = run_main(["tune", *SHORT, *SPACE, f"out={tmp_path / 'other'}"], capsys)
    assert code == 2
    assert_one_line_error(err, "is not empty and holds no study")
    # tune.yaml continues the same study: the same space, identity and storage
    again = plan_tune(tune_values([f"file={out / 'tune.yaml'}"]))
    assert (again.entries, again.identity) == (plan.entries, plan.identity)
    assert (again.storage, again.study) == (f"sqlite:///{out / 'study.db'}", "study")
    with pytest.raises(ConfigError, match="different study"):
        plan_tune(tune_values([f"file={out / 'tune.yaml'}", "clip=0.1,0.15"]))


# -- pruning, across processes ---------------------------------------------------------------


def test_a_trial_below_the_median_is_pruned_after_the_warm_up(tmp_path, cache_env):
    """Two finished trials reported 0 at every step (simple_spread's returns are negative);
    with a warm-up of half the 200 steps, the trial's process reports its evaluations at 50
    and 100 steps and stops at 100 (the first evaluation the pruner may judge). The study,
    run again, records it as pruned without training."""
    out = tmp_path / "study"
    args = [*SHORT, "clip=0.1,0.2", "prune_startup=2", "prune_warmup=0.5", "trials=3"]
    plan = plan_tune(tune_values([*args, f"out={out}"]))
    study, storage = open_folder(plan)
    distributions = {e.name: e.distribution() for e in plan.entries}
    for clip in (0.1, 0.2):
        study.add_trial(
            optuna.trial.create_trial(
                params={"clip": clip},
                distributions=distributions,
                value=0.0,
                intermediate_values={50: 0.0, 100: 0.0, 150: 0.0},
            )
        )
    trial = study.ask(distributions)
    path = plan.trials_dir / "trial-0002"
    trial.set_user_attr(RUN_DIR, str(path))
    trial.set_user_attr(OWNER, "")  # left by a study process that is gone
    env = dict(os.environ, PYTHONPATH=python_path())
    env.update(trial_environment(plan.storage, plan.study, trial.number))
    command = [sys.executable, "-m", "lvmarl.cli", "train", *plan.trial_args(trial.params)]
    done = subprocess.run(
        [*command, f"out={path}"], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "stopped early: pruned by the study's median pruner at 100 env steps" in done.stdout
    summary = json.loads((path / "summary.json").read_text())
    assert summary["status"] == "pruned" and summary["iterations"] == 2
    assert "below the median of the finished trials" in summary["pruned"]
    assert [int(r["iteration"]) for r in read_csv(path / "metrics.csv")] == [1, 2]
    frozen = study.trials[2]
    assert sorted(frozen.intermediate_values) == [50, 100]
    assert all(v < 0 for v in frozen.intermediate_values.values())
    # the values came from the trial's own process
    host, pid = frozen.user_attrs[PROCESS].rsplit(":", 1)
    assert host == socket.gethostname() and int(pid) != os.getpid()

    lines: list[str] = []
    assert run_tune(plan, say=lines.append) == 0
    assert study.trials[2].state == optuna.trial.TrialState.PRUNED
    assert study.trials[2].user_attrs["reason"] == summary["pruned"]
    assert not any(line.startswith("start trial") for line in lines)
    rows = read_csv(out / "trials.csv")
    assert [(r["number"], r["state"], r["env_steps"]) for r in rows] == [
        ("0", "finished", ""),
        ("1", "finished", ""),
        ("2", "pruned", "100"),
    ]
    assert rows[2]["run_dir"] == str(path) and rows[2]["score"] == ""
    assert (out / "history.png").is_file() and (out / "importance.png").is_file()
    storage.engine.dispose()


# -- real studies (slow: each distinct trial compiles its own programs) -----------------------

# 20 iterations per trial, so that a trial can be killed between two of its checkpoints
STUDY = [*TINY, "total_steps=1000", *SPACE, "sampler=grid", "pruner=none"]


def _trials(out: Path) -> list:
    storage = optuna.storages.RDBStorage(f"sqlite:///{out / 'study.db'}")
    trials = optuna.load_study(study_name=out.name, storage=storage).trials
    storage.engine.dispose()
    return trials


@pytest.fixture(scope="module")
def small_study(tmp_path_factory, cache_env):
    out = tmp_path_factory.mktemp("tune") / "study"
    code = cli.main(["tune", *STUDY, "trials=4", f"out={out}"])
    return out, code


@pytest.mark.slow
def test_a_small_study_writes_its_trials_and_a_best_config_that_replays(
    small_study, tmp_path, capsys
):
    out, code = small_study
    assert code == 0
    trials = _trials(out)
    assert [t.state.name for t in trials] == ["COMPLETE"] * 4
    # the grid: every combination once
    assert sorted((t.params["clip"], t.params["entropy_coef"]) for t in trials) == [
        (0.1, 0.0),
        (0.1, 0.01),
        (0.2, 0.0),
        (0.2, 0.01),
    ]
    rows = read_csv(out / "trials.csv")
    assert [r["state"] for r in rows] == ["finished"] * 4
    assert [float(r["score"]) for r in rows] == [t.value for t in trials]
    assert {r["env_steps"] for r in rows} == {"1000"}
    best = max(trials, key=lambda t: (t.value, -t.number))
    best_dir = Path(best.user_attrs[RUN_DIR])
    assert (out / "best" / "config.yaml").read_bytes() == (best_dir / "config.yaml").read_bytes()
    record = yaml.safe_load((out / "best" / "trial.yaml").read_text())
    assert (record["number"], record["score"]) == (best.number, best.value)
    for figure in ("history.png", "importance.png"):
        assert (out / figure).stat().st_size > 0
    # one run folder per trial, readable by lvmarl report
    assert find_runs(out) == sorted(Path(t.user_attrs[RUN_DIR]) for t in trials)
    # lvmarl train config=best/config.yaml trains the best trial again, number for number
    replay = tmp_path / "replay"
    code = cli.main(["train", f"config={out / 'best' / 'config.yaml'}", f"out={replay}"])
    assert code == 0, capsys.readouterr().err
    assert (replay / "metrics.csv").read_text() == (best_dir / "metrics.csv").read_text()
    summary = json.loads((replay / "summary.json").read_text())
    assert summary["final_eval_return_mean"] == best.value
    # run again: nothing to train, the same outputs
    capsys.readouterr()
    assert cli.main(["tune", *STUDY, "trials=4", f"out={out}"]) == 0
    printed = capsys.readouterr().out
    assert "4 of 4 trial(s) ended already" in printed and "start trial" not in printed


def _wait_for(condition, seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@pytest.mark.slow
def test_a_study_killed_mid_trial_resumes_it_and_counts_every_trial_once(
    tmp_path, cache_env, capsys
):
    """The study and its trial's training process are killed (SIGKILL) after the second trial's
    first checkpoint; run again, the study resumes that trial from its checkpoint and ends with
    exactly 3 trials."""
    out = tmp_path / "study"
    args = ["tune", *STUDY, "trials=3", f"out={out}"]
    env = dict(os.environ, PYTHONPATH=python_path())
    with (tmp_path / "first.log").open("wb") as log:
        study = subprocess.Popen(
            [sys.executable, "-m", "lvmarl.cli", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        summary = out / "trials" / "trial-0001" / "summary.json"
        # written with every checkpoint
        _wait_for(summary.is_file, 900, "the first checkpoint of trial 1")
        process = _trials(out)[1].user_attrs[PROCESS]
        os.kill(int(process.rsplit(":", 1)[1]), signal.SIGKILL)
        os.killpg(study.pid, signal.SIGKILL)
        study.wait()
    killed = json.loads(summary.read_text())
    assert killed["status"] == "running" and killed["iterations"] < 20
    trials = _trials(out)
    assert [t.state.name for t in trials] == ["COMPLETE", "RUNNING"]

    code, printed, _ = run_main(args, capsys)
    assert code == 0, printed
    assert "trial 1 was left running; it resumes" in printed
    trials = _trials(out)
    assert [t.state.name for t in trials] == ["COMPLETE"] * 3
    assert trials[1].user_attrs["attempts"] == 2
    resumed = json.loads(summary.read_text())
    assert resumed["status"] == "finished" and resumed["resumed_from"] is not None
    assert resumed["resumed_from"]["iteration"] >= 1
    assert len(read_csv(out / "trials.csv")) == 3


# a Ray instance takes 15 s to start, on top of the trials
@pytest.mark.slow
def test_ray_backend_runs_the_trials_as_tasks(tmp_path, cache_env, capsys):
    pytest.importorskip("ray", reason="backend=ray needs the optional extra lvmarl[ray]")
    out = tmp_path / "study"
    code, printed, _ = run_main(
        ["tune", *STUDY, "trials=2", "backend=ray", "workers=2", f"out={out}"], capsys
    )
    assert code == 0, printed
    trials = _trials(out)
    assert [t.state.name for t in trials] == ["COMPLETE"] * 2
    for trial in trials:
        summary = json.loads((Path(trial.user_attrs[RUN_DIR]) / "summary.json").read_text())
        assert summary["status"] == "finished" and summary["final_eval_return_mean"] == trial.value
    assert yaml.safe_load((out / "tune.yaml").read_text())["backend"] == "ray"
