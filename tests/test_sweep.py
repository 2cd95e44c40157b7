"""``lvmarl sweep``: grid expansion and run names by hand; refusals before anything is written;
then one real sweep of 2 algorithms x 2 seeds (tiny budgets) run again (skipped), with one run
interrupted (resumed) and one broken (retried, reported), and the same through Ray.

The sweep's runs are subprocesses; they read the session's compilation cache, so that a
configuration compiled once loads its programs afterwards.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

import jax
import pytest
import yaml

from lvmarl import cli
from lvmarl.config.engine import ConfigError, save_yaml
from lvmarl.config.train import make_config
from lvmarl.sweep import expand, plan_sweep, run_name, split_values, sweep_values
from lvmarl.sweep.grid import MAX_NAME, cli_token
from lvmarl.sweep.runs import FAILED, FINISHED, INTERRUPTED, PENDING, last_error_line, outcome

pytestmark = pytest.mark.xdist_group("sweep")

# Two iterations of 50 steps, a checkpoint after each (so that a run can be cut back to the
# first and resumed).
TINY = [
    "env=mpe/simple_spread",
    "seeds=2",
    "n_envs=2",
    "rollout_len=25",
    "total_steps=100",
    "hidden=16,16",
    "ppo_epochs=1",
    "critic_epochs=1",
    "eval_episodes=2",
    "log_interval=1",
    "checkpoint_interval=1",
]
GRID = ["algo=happo,clip_happo", *TINY]
NAMES = ["algo=happo", "algo=clip_happo"]


def run_main(args, capsys) -> tuple[int, str, str]:
    code = cli.main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(err: str, *fragments: str) -> None:
    assert err.startswith("lvmarl: error: ") and err.count("\n") == 1, repr(err)
    for fragment in fragments:
        assert fragment in err, f"{fragment!r} not in {err!r}"


# -- the grid, by hand ---------------------------------------------------------------------------


def test_scalar_comma_lists_and_bracketed_tuples():
    assert split_values("algo", "happo,clip_happo", False) == ["happo", "clip_happo"]
    assert split_values("lr", "5e-4", False) == [0.0005]
    assert split_values("total_steps", "100", False) == [100]
    assert split_values("hidden", "64,64", True) == [[64, 64]]
    assert split_values("hidden", "[64,64],[128,128]", True) == [[64, 64], [128, 128]]
    assert split_values("hidden", "[64]", True) == [[64]]
    # YAML: a list sweeps; for a tuple-valued key a flat list is one value
    assert split_values("seed", [0, 1, 2], False) == [0, 1, 2]
    assert split_values("hidden", [64, 64], True) == [[64, 64]]
    assert split_values("hidden", [[64], [32, 32]], True) == [[64], [32, 32]]
    assert split_values("gamma", 0.9, False) == [0.9]
    for bad in ("[64,64]x[32]", "[64,64", "64,[32]"):
        with pytest.raises(ConfigError, match="bracketed"):
            split_values("hidden", bad, True)
    with pytest.raises(ConfigError, match="empty value"):
        split_values("algo", "happo,,mappo", False)


def test_expand_is_the_cartesian_product_in_the_given_order():
    grid = expand({"algo": ["a", "b"], "env": ["x", "y", "z"], "seeds": [3]})
    assert len(grid) == 6
    assert grid[0] == {"algo": "a", "env": "x", "seeds": 3}
    assert grid[1] == {"algo": "a", "env": "y", "seeds": 3}
    assert grid[5] == {"algo": "b", "env": "z", "seeds": 3}
    assert expand({}) == [{}]


def test_run_names_are_the_swept_keys_sorted_and_filesystem_safe():
    keys = {"env": "mpe/simple_spread", "algo": "happo"}
    assert run_name(keys) == "algo=happo,env=mpe-simple_spread"
    assert run_name({"hidden": [64, 64], "lr_decay": True}) == "hidden=64x64,lr_decay=true"
    assert run_name({"episode_length": None, "lr": 0.0005}) == "episode_length=none,lr=0.0005"
    assert run_name({}) == "run"
    long_a, long_b = run_name({"env": "x" * 300}), run_name({"env": "x" * 299 + "y"})
    assert len(long_a) == MAX_NAME and long_a != long_b and "/" not in long_a
    assert cli_token([16, 16]) == "16,16" and cli_token(False) == "false"
    assert cli_token(None) == "none" and cli_token(0.1) == "0.1"


def test_plan_of_two_swept_keys(tmp_path):
    values = sweep_values(
        ["algo=happo,clip_happo", "env=mpe/simple_spread,mpe/simple_reference", "seeds=3"]
        + [f"out={tmp_path / 'grid'}"]
    )
    sweep = plan_sweep(values)
    assert [r.name for r in sweep.runs] == [
        "algo=happo,env=mpe-simple_spread",
        "algo=happo,env=mpe-simple_reference",
        "algo=clip_happo,env=mpe-simple_spread",
        "algo=clip_happo,env=mpe-simple_reference",
    ]
    assert sweep.grid == {
        "algo": ["happo", "clip_happo"],
        "env": ["mpe/simple_spread", "mpe/simple_reference"],
    }
    assert sweep.fixed == {"seeds": 3}
    run = sweep.runs[1]
    assert run.keys == {"algo": "happo", "env": "mpe/simple_reference"}
    assert run.args == ["algo=happo", "env=mpe/simple_reference", "seeds=3", "progress=false"]
    assert run.path == tmp_path / "grid" / "algo=happo,env=mpe-simple_reference"
    # the presets of each (algo, env) apply, as with lvmarl train
    assert sweep.runs[3].config.ppo_epochs == 10 and sweep.runs[2].config.ppo_epochs == 5
    assert {r.status for r in sweep.runs} == {PENDING}
    assert not (tmp_path / "grid").exists()


def test_tuple_values_and_a_yaml_file_with_command_line_overrides(tmp_path):
    file = tmp_path / "sweep.yaml"
    file.write_text(
        yaml.safe_dump({"algo": ["happo", "mappo"], "hidden": [[16, 16], [8]], "total_steps": 5000})
    )
    given = [f"file={file}", "algo=clip_happo", "weight_clip=1,2", f"out={tmp_path / 'g'}"]
    sweep = plan_sweep(sweep_values(given))
    # algo is fixed from the command line; hidden sweeps from the file
    assert [r.name for r in sweep.runs] == ["hidden=16x16", "hidden=8"]
    assert sweep.fixed == {"algo": "clip_happo", "total_steps": 5000, "weight_clip": [1, 2]}
    assert [r.config.hidden for r in sweep.runs] == [(16, 16), (8,)]
    assert sweep.runs[0].config.weight_clip == (1.0, 2.0)
    assert sweep.runs[1].args[:3] == ["algo=clip_happo", "hidden=8", "total_steps=5000"]
    # bracketed values on the command line: the same two runs
    again = plan_sweep(sweep_values(["hidden=[16,16],[8]", f"out={tmp_path / 'g'}"]))
    assert [r.name for r in again.runs] == ["hidden=16x16", "hidden=8"]


BAD_SWEEPS = {
    "unknown key": (["bogus=1,2"], ["'bogus'", "valid keys:", "algo", "workers"]),
    "bad value": (["algo=happo,nope"], ["'nope'", "valid choices:", "clip_happo"]),
    "bad value in one configuration": (
        ["algo=happo,clip_happo", "weight_clip=1.5"],
        ["algo=happo:", "weight_clip"],
    ),
    "seeds swept": (["seeds=1,2"], ["seeds is not swept", "seed="]),
    "two runs with one name": (["lr=5e-4,0.0005"], ["same name 'lr=0.0005'"]),
    "bad sweep key": (["workers=0"], ["workers must be >= 1"]),
    "ray key without ray": (["address=auto"], ["address applies to backend=ray"]),
    "bad brackets": (["hidden=[16,16"], ["hidden takes bracketed values"]),
    "missing file": (["file=nope.yaml"], ["'nope.yaml' does not exist"]),
}


@pytest.mark.parametrize("case", BAD_SWEEPS)
def test_a_bad_sweep_is_refused_and_nothing_is_written(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args, fragments = BAD_SWEEPS[case]
    code, out, err = run_main(["sweep", *args, "out=grid"], capsys)
    assert code == 2 and out == ""
    assert_one_line_error(err, *fragments)
    assert list(tmp_path.iterdir()) == []


def test_sweep_needs_out(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, _, err = run_main(["sweep", "algo=happo,mappo"], capsys)
    assert code == 2
    assert_one_line_error(err, "out=DIR")


def test_backend_ray_without_ray_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray then raises ImportError
    out = tmp_path / "grid"
    code, _, err = run_main(["sweep", "algo=happo,mappo", "backend=ray", f"out={out}"], capsys)
    assert code == 2
    assert_one_line_error(err, "backend=ray needs Ray", "lvmarl[ray]")
    assert not out.exists()


def test_a_folder_of_another_configuration_is_refused(tmp_path, capsys):
    run = tmp_path / "grid" / "algo=happo"
    run.mkdir(parents=True)
    save_yaml(make_config(algo="happo", total_steps=8000), run / "config.yaml")
    code, _, err = run_main(["sweep", "algo=happo,mappo", f"out={tmp_path / 'grid'}"], capsys)
    assert code == 2
    assert_one_line_error(err, "another configuration", "total_steps=8000 there")
    (run / "config.yaml").unlink()
    (run / "notes.txt").write_text("mine")
    code, _, err = run_main(["sweep", "algo=happo,mappo", f"out={tmp_path / 'grid'}"], capsys)
    assert code == 2
    assert_one_line_error(err, "not a run folder")
    assert sorted(p.name for p in (tmp_path / "grid").iterdir()) == ["algo=happo"]


def test_what_an_attempt_leaves_says_what_became_of_the_run(tmp_path):
    run = tmp_path / "run"
    assert outcome(run, 1) == (FAILED, None, False)  # nothing there: try again
    run.mkdir()
    (run / "config.yaml").write_text("algo: happo\n")
    assert outcome(run, 130) == (INTERRUPTED, None, True)
    assert outcome(run, 143) == (INTERRUPTED, None, True)
    assert outcome(run, -9) == (FAILED, None, False)
    stopped = {"seed": 1, "status": "stopped", "reason": "critic_loss is nan at iteration 3"}
    summary = {"status": "finished", "seed_status": [{"seed": 0, "status": "finished"}, stopped]}
    (run / "summary.json").write_text(json.dumps(summary))
    note = "seed 1 stopped: critic_loss is nan at iteration 3"
    assert outcome(run, 1) == (FINISHED, note, True)
    (run / "summary.json").write_text(json.dumps(dict(summary, status="stopped")))
    assert outcome(run, 1) == (FAILED, note, True)  # every seed stopped: no point retrying

    log = tmp_path / "a.log"
    log.write_text("old: lvmarl: error: not this one\nstarting\nTraceback\n  x\nOSError: disk\n")
    assert last_error_line(log) == "OSError: disk"
    start = log.stat().st_size
    with log.open("a") as file:
        file.write("== attempt 2\nlvmarl: error: bad checkpoint\nW some warning\n")
    assert last_error_line(log, start) == "lvmarl: error: bad checkpoint"


# -- a real sweep ---------------------------------------------------------------------------------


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


def _sweep(out: Path, *extra: str) -> tuple[int, float]:
    start = time.perf_counter()
    code = cli.main(["sweep", *GRID, f"out={out}", *extra])
    return code, time.perf_counter() - start


def _index(out: Path) -> dict:
    return json.loads((out / "sweep.json").read_text())


def _runs(out: Path) -> dict[str, dict]:
    return {run["name"]: run for run in _index(out)["runs"]}


@pytest.fixture(scope="module")
def first(tmp_path_factory, cache_env):
    """The sweep run once (and a copy of its folder as it was then, for the Ray test)."""
    out = tmp_path_factory.mktemp("sweep") / "grid"
    code, seconds = _sweep(out)
    pristine = out.parent / "pristine"
    shutil.copytree(out, pristine)
    return out, code, seconds, pristine


def _summary(run: Path) -> dict:
    return json.loads((run / "summary.json").read_text())


# The sweeps below train in subprocesses, each with its own cold compilations (minutes on two
# cores): with -m slow. The grid, names, checks and refusals above run by default.
TRAINS = pytest.mark.slow


@TRAINS
def test_sweep_trains_every_configuration(first):
    out, code, _, _ = first
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [*NAMES, "logs", "sweep.json", "sweep.yaml"]
    )
    index = _index(out)
    assert index["status"] == FINISHED and index["grid"] == {"algo": ["happo", "clip_happo"]}
    assert index["fixed"]["seeds"] == 2 and index["fixed"]["hidden"] == [16, 16]
    for name in NAMES:
        run = _runs(out)[name]
        assert (run["status"], run["attempts"], run["exit_code"]) == (FINISHED, 1, 0)
        summary = _summary(out / name)
        assert summary["status"] == FINISHED and summary["algo"] == name.split("=")[1]
        assert len(summary["seeds"]) == 2 and summary["env_steps"] == 100
        assert summary["config"]["progress"] is False
    # sweep.yaml reproduces the sweep: the same runs, all finished
    again = plan_sweep(sweep_values([f"file={out / 'sweep.yaml'}"]))
    assert [r.name for r in again.runs] == NAMES and again.out == out
    assert {r.status for r in again.runs} == {FINISHED}


@TRAINS
def test_a_second_sweep_skips_the_finished_runs(first, capsys):
    out, _, first_seconds, _ = first
    logs = {name: (out / "logs" / f"{name}.log").read_text() for name in NAMES}
    stamps = {name: (out / name / "summary.json").stat().st_mtime_ns for name in NAMES}
    capsys.readouterr()
    code, seconds = _sweep(out)
    printed = capsys.readouterr().out
    assert code == 0
    assert "2 finished already, 0 to run" in printed and "start " not in printed
    assert {name: (out / "logs" / f"{name}.log").read_text() for name in NAMES} == logs
    assert {name: (out / name / "summary.json").stat().st_mtime_ns for name in NAMES} == stamps
    assert {r["attempts"] for r in _runs(out).values()} == {1}
    assert seconds < first_seconds / 2
    # the final table: a line per run
    lines = printed.strip().splitlines()
    assert lines[-3].split()[:4] == ["algo=happo", "finished", "1", "0"]
    assert lines[-2].split()[:4] == ["algo=clip_happo", "finished", "1", "0"]
    assert lines[-1].startswith("2 finished, 0 failed, 0 interrupted of 2")


def _cut_back_to_first_checkpoint(run: Path) -> None:
    """What a run killed after its first checkpoint leaves (its metrics may run further)."""
    (run / "summary.json").unlink()
    shutil.rmtree(run / "checkpoints" / "2")


@TRAINS
def test_an_interrupted_run_resumes_and_a_failing_one_is_retried(first, capsys):
    out, *_ = first
    # happo: its only checkpoint unreadable, so that resume= is refused every time (exit 2)
    _cut_back_to_first_checkpoint(out / "algo=happo")
    (out / "algo=happo" / "checkpoints" / "1" / "meta" / "metadata").write_text("{not json")
    # clip_happo: interrupted after iteration 1
    _cut_back_to_first_checkpoint(out / "algo=clip_happo")
    capsys.readouterr()
    code, _ = _sweep(out, "workers=2", "retries=1")
    printed = capsys.readouterr().out
    assert code == 1
    runs = _runs(out)
    resumed = runs["algo=clip_happo"]
    assert (resumed["status"], resumed["attempts"], resumed["exit_code"]) == (FINISHED, 2, 0)
    summary = _summary(out / "algo=clip_happo")
    assert summary["status"] == FINISHED and summary["resumed_from"]["iteration"] == 1
    failed = runs["algo=happo"]
    # the first attempt of this sweep and one retry, after the one of the first sweep
    assert (failed["status"], failed["attempts"], failed["exit_code"]) == (FAILED, 3, 2)
    assert failed["error"].startswith("lvmarl: error: checkpoint ")
    assert "cannot be read" in failed["error"]
    assert "it will be tried again" in printed
    assert printed.count("start algo=happo") == 2 and printed.count("start algo=clip_happo") == 1
    log = (out / "logs" / "algo=happo.log").read_text()
    headers = [line for line in log.splitlines() if line.startswith("== attempt ")]
    assert len(headers) == 3 and all(f"resume={out / 'algo=happo'}" in h for h in headers[1:])
    assert _index(out)["status"] == FAILED
    table_line = next(line for line in printed.splitlines() if line.startswith("algo=happo "))
    assert table_line.split()[:4] == ["algo=happo", "failed", "3", "2"]


# a Ray instance takes 15 s to start, on top of a resumed run
@pytest.mark.slow
def test_ray_backend_skips_and_resumes_the_same_way(first, tmp_path, capsys):
    pytest.importorskip("ray", reason="backend=ray needs the optional extra lvmarl[ray]")
    _, _, _, pristine = first
    out = tmp_path / "grid"
    shutil.copytree(pristine, out)
    _cut_back_to_first_checkpoint(out / "algo=clip_happo")
    happo_log = (out / "logs" / "algo=happo.log").read_text()
    capsys.readouterr()
    code, _ = _sweep(out, "backend=ray", "workers=2")
    printed = capsys.readouterr().out
    assert code == 0, printed
    runs = _runs(out)
    assert (runs["algo=happo"]["status"], runs["algo=happo"]["attempts"]) == (FINISHED, 1)
    assert (out / "logs" / "algo=happo.log").read_text() == happo_log  # skipped
    assert (runs["algo=clip_happo"]["status"], runs["algo=clip_happo"]["attempts"]) == (
        FINISHED,
        2,
    )
    assert _summary(out / "algo=clip_happo")["resumed_from"]["iteration"] == 1
    assert _index(out)["backend"] == "ray"
