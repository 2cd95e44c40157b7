"""Checkpoints, exact resume, interrupts, non-finite seeds, unusable checkpoints, ``lvmarl eval``.

Every run here has the same configuration (mappo on simple_spread, two seeds, 8 iterations in
chunks of 2, a checkpoint every 4), so its chunk program is compiled once per session and every
other run, the subprocess's included, reads it from the session's compilation cache.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

import lvmarl
from lvmarl import cli
from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig, make_task
from lvmarl.runs.checkpoint import CheckpointError, Checkpoints, config_digest
from lvmarl.runs.run_folder import load_run_config
from lvmarl.training import backends
from lvmarl.training.backends import state_shapes
from lvmarl.training.learner import Learner
from lvmarl.training.loop import train
from lvmarl.training.seeds import seed_keys

TINY = dict(n_envs=4, rollout_len=25, hidden=(16, 16), ppo_epochs=1, critic_epochs=1)
RUN = dict(
    TINY,
    algo="mappo",
    env="mpe/simple_spread",
    seeds=2,
    seed=3,
    total_steps=800,
    log_interval=2,
    eval_interval=2,
    eval_episodes=4,
    checkpoint_interval=4,
    progress=False,
)


def run_args(**changes) -> list[str]:
    values = dict(RUN, **changes)
    out = []
    for key, value in values.items():
        if isinstance(value, tuple):
            value = ",".join(map(str, value))
        out.append(f"{key}={str(value).lower() if isinstance(value, bool) else value}")
    return out


def restore(run_dir: Path, step: int | None = None):
    """(state, meta) of a run's checkpoint (the latest by default), as NumPy arrays."""
    config = load_run_config(run_dir)
    task = make_task(config)
    checkpoints = Checkpoints(run_dir, writable=False)
    try:
        step = checkpoints.steps()[-1] if step is None else step
        target = state_shapes(Learner(config, task), task, seed_keys(config))
        state, meta = checkpoints.restore(step, target, config_digest(config))
    finally:
        checkpoints.close()
    return jax.device_get(state), meta


def assert_trees_equal(a, b) -> None:
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def folder_snapshot(path: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


# the tests that compare with full_run run on one worker, which builds it once
pytestmark = pytest.mark.xdist_group("full_run")


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """The uninterrupted run every other run is compared with."""
    out = tmp_path_factory.mktemp("full") / "run"
    summary = train(build(TrainConfig, dict(RUN, out=str(out))))
    return out, summary


def test_run_writes_checkpoints_with_the_complete_state(full_run):
    out, summary = full_run
    assert summary["status"] == "finished"
    assert [e["status"] for e in summary["seed_status"]] == ["finished", "finished"]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["4", "8"]
    state, meta = restore(out)
    assert meta["iteration"] == 8 and meta["complete"]
    assert meta["format_version"] == 1 and len(meta["state_sha256"]) == 64
    learner, rollout = state["learner"], state["rollout"]
    np.testing.assert_array_equal(learner.iteration, [8, 8])
    np.testing.assert_array_equal(learner.env_steps, [800, 800])
    assert learner.key.shape == (2, 2) and rollout.key.shape == (2, 2)
    assert jax.tree.leaves(learner.actor_opt_state) and jax.tree.leaves(learner.value_norm)
    # the environments' own state (positions of every entity, step within the episode)
    assert rollout.env_state.env_state.p_pos.shape[:2] == (2, 4)
    assert meta["metrics_bytes"] == (out / "metrics.csv").stat().st_size


@pytest.mark.slow  # a training subprocess with its own cold compilations
def test_sigint_in_a_subprocess_then_resume_equals_the_uninterrupted_run(full_run, tmp_path):
    """SIGINT after the first chunk: the chunk is finished, checkpointed and summarized, the
    exit code is 130; the resumed run ends byte for byte as the uninterrupted one."""
    full, full_summary = full_run
    out = tmp_path / "run"
    script = (
        "import os, signal, sys\n"
        "from lvmarl.training import backends\n"
        "run = backends.JaxBackend.run\n"
        "def interrupted(self, iterations):\n"
        "    metrics = run(self, iterations)\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    return metrics\n"
        "backends.JaxBackend.run = interrupted\n"
        "from lvmarl.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(Path(lvmarl.__file__).parents[1]), env.get("PYTHONPATH", "")]
    )
    if jax.config.jax_compilation_cache_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    result = subprocess.run(
        [sys.executable, "-c", script, "train", *run_args(), f"out={out}"],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert result.returncode == 128 + signal.SIGINT, result.stderr
    assert "SIGINT: finishing the current chunk" in result.stderr
    assert f"resume with: lvmarl train resume={out}" in result.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["signal"] == "SIGINT"
    assert summary["iterations"] == 2
    assert [e["status"] for e in summary["seed_status"]] == ["interrupted"] * 2
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["2"]

    code = cli.main(["train", f"resume={out}"])
    assert code == 0
    assert (out / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()
    state, _ = restore(out)
    full_state, _ = restore(full)
    assert_trees_equal(state, full_state)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "finished"
    assert summary["resumed_from"]["iteration"] == 2
    assert [(s["start_iteration"], s["end_iteration"]) for s in summary["segments"]] == [
        (0, 2),
        (2, 8),
    ]
    assert summary["final_eval_return"] == full_summary["final_eval_return"]
    assert summary["eval_history"] == full_summary["eval_history"]


def test_rows_after_the_last_checkpoint_are_dropped_on_resume(full_run, tmp_path, monkeypatch):
    """A crash after the rows of iterations 5-6 were written but before the next checkpoint
    (iteration 8): the resumed run drops them, redoes them, and ends as the full run."""
    full, _ = full_run
    out = tmp_path / "run"
    run = backends.JaxBackend.run
    calls = []

    def crashing(self, iterations):
        calls.append(iterations)
        if len(calls) == 4:
            raise RuntimeError("simulated crash")
        return run(self, iterations)

    monkeypatch.setattr(backends.JaxBackend, "run", crashing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(build(TrainConfig, dict(RUN, out=str(out))))
    monkeypatch.setattr(backends.JaxBackend, "run", run)
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 6  # header, iterations 1-6 of both seeds
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["4"]

    assert cli.main(["train", f"resume={out}"]) == 0
    assert (out / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()
    assert_trees_equal(restore(out)[0], restore(full)[0])


def test_an_interrupted_write_leaves_the_previous_checkpoint_whole(tmp_path, monkeypatch):
    from orbax.checkpoint._src.path import atomicity

    first = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "k": np.ones((2, 2), np.uint32)}
    second = jax.tree.map(lambda x: x + 1, first)
    checkpoints = Checkpoints(tmp_path, keep=2)
    checkpoints.save(2, first, {"config_digest": "x"})

    async def crash(self):
        raise OSError("simulated crash during the write")

    monkeypatch.setattr(atomicity.AtomicRenameTemporaryPath, "finalize", crash)
    with pytest.raises(OSError, match="simulated crash"):
        checkpoints.save(4, second, {"config_digest": "x"})
    checkpoints.close()
    monkeypatch.undo()
    leftovers = [p.name for p in (tmp_path / "checkpoints").iterdir()]
    assert "2" in leftovers and "4" not in leftovers

    reader = Checkpoints(tmp_path, writable=False)
    assert reader.steps() == [2]
    state, meta = reader.restore(2, first, "x")
    assert_trees_equal(state, first)
    reader.close()
    # opened for writing again, the half-written step is removed and saving works
    writer = Checkpoints(tmp_path, keep=2)
    writer.save(4, second, {"config_digest": "x"})
    assert writer.steps() == [2, 4]
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["2", "4"]
    assert_trees_equal(writer.restore(4, second, "x")[0], second)
    writer.close()


def test_a_non_finite_seed_is_stopped_and_the_other_goes_on(
    full_run, tmp_path, monkeypatch, capsys
):
    full, full_summary = full_run
    out = tmp_path / "run"
    run = backends.JaxBackend.run
    calls = []

    def poisoned(self, iterations):
        calls.append(iterations)
        if len(calls) == 2:  # seed 4 (index 1) gets NaN parameters before iteration 3
            params = jax.tree.map(lambda x: x.at[1].set(np.nan), self.states.actor_params)
            self.states = self.states.replace(actor_params=params)
        return run(self, iterations)

    monkeypatch.setattr(backends.JaxBackend, "run", poisoned)
    code = cli.main(["train", *run_args(), f"out={out}"])
    captured = capsys.readouterr()
    assert code == 1
    message = "seed 4 stopped: policy_loss_agent_0 is nan at iteration 3"
    assert message in captured.err and message in captured.out
    assert "last good state (iteration 2)" in captured.err

    lines = (out / "metrics.csv").read_text().splitlines()
    full_lines = (full / "metrics.csv").read_text().splitlines()
    assert lines[0] == full_lines[0]
    seed_of = lambda line: line.split(",")[1]  # noqa: E731
    assert [x for x in lines[1:] if seed_of(x) == "3"] == [
        x for x in full_lines[1:] if seed_of(x) == "3"
    ]
    assert [int(x.split(",")[2]) for x in lines[1:] if seed_of(x) == "4"] == [1, 2]

    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "finished"
    assert [(e["seed"], e["status"]) for e in summary["seed_status"]] == [
        (3, "finished"),
        (4, "stopped"),
    ]
    assert summary["seed_status"][1]["iteration"] == 2
    assert summary["final_eval_return"] == [full_summary["final_eval_return"][0], None]
    state, meta = restore(out)
    full_state, _ = restore(full)
    seed = lambda tree, s: jax.tree.map(lambda x: np.asarray(x)[s], tree)  # noqa: E731
    assert_trees_equal(seed(state, 0), seed(full_state, 0))
    assert state["learner"].iteration.tolist() == [8, 2]
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(seed(state["learner"], 1)))
    assert [e["seed"] for e in meta["stopped"]] == [4]


# -- unusable folders and checkpoints -------------------------------------------------------


def largest_state_file(step_dir: Path) -> Path:
    """The largest file of array data (orbax's OCDBT data files)."""
    data = [p for p in (step_dir / "state").rglob("ocdbt.process_*/d/*") if p.is_file()]
    return max(data, key=os.path.getsize)


def altered_values(run: Path) -> None:
    """Checkpoint 8 holding other numbers than its checksum records, in files that still
    decode: its state with one number changed, written back beside its meta as it was. (A
    flipped byte in the compressed files can land where decompression fails, which is the
    truncated case's error, depending on where the writer's threads put each array.)"""
    state, meta = restore(run, 8)
    state["learner"] = state["learner"].replace(env_steps=state["learner"].env_steps + 1)
    checkpoints = Checkpoints(run)
    try:
        ocp, manager = checkpoints._ocp, checkpoints._manager
        manager.delete(8)
        manager.save(
            8,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        manager.wait_until_finished()
    finally:
        checkpoints.close()


def truncate(run: Path) -> None:
    path = largest_state_file(run / "checkpoints" / "8")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def foreign_version(run: Path) -> None:
    path = run / "checkpoints" / "8" / "meta" / "metadata"
    meta = json.loads(path.read_text())
    path.write_text(json.dumps(dict(meta, format_version=99)))


def foreign_config(run: Path) -> None:
    path = run / "config.yaml"
    path.write_text(path.read_text().replace("lr: 0.0005", "lr: 0.001", 1))


def changed_metrics(run: Path) -> None:
    path = run / "metrics.csv"
    path.write_text(path.read_text().replace(",", ";", 3))


def unfinished(run: Path) -> None:
    """The final checkpoint gone: the run would go on from iteration 4."""
    shutil.rmtree(run / "checkpoints" / "8")


BROKEN = {
    "corrupted": (altered_values, ["checkpoints/8", "checksum does not match", "checkpoint=4"]),
    "truncated": (truncate, ["checkpoints/8", "cannot be read", "checkpoint=4"]),
    "foreign version": (foreign_version, ["format version 99", "reads version 1"]),
    "foreign config": (foreign_config, ["another configuration", "config.yaml"]),
    "changed metrics": (
        lambda run: (unfinished(run), changed_metrics(run)),
        ["metrics.csv", "changed or truncated"],
    ),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_unusable_checkpoints_are_refused_and_nothing_is_written(full_run, tmp_path, case, capsys):
    full, _ = full_run
    run = tmp_path / "run"
    shutil.copytree(full, run)
    damage, fragments = BROKEN[case]
    damage(run)
    before = folder_snapshot(run)
    for command in (["train", f"resume={run}"], ["eval", str(run)]):
        if case == "changed metrics" and command[0] == "eval":
            continue  # eval does not read metrics.csv
        code = cli.main(command)
        err = capsys.readouterr().err
        assert code == 2, err
        assert err.startswith("lvmarl: error: ") and err.count("\n") == 1, err
        for fragment in fragments:
            assert fragment in err, (fragment, err)
    assert folder_snapshot(run) == before


def test_folders_that_are_not_runs_are_refused(full_run, tmp_path, capsys):
    full, _ = full_run
    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("x\n")
    cases = {
        str(tmp_path / "missing"): "does not exist",
        str(tmp_path / "empty"): "is not a run folder (no config.yaml)",
        str(tmp_path / "file"): "not a run folder",
        str(full): "nothing to resume",  # a complete run
    }
    for folder, fragment in cases.items():
        code = cli.main(["train", f"resume={folder}"])
        err = capsys.readouterr().err
        assert code == 2 and fragment in err and err.count("\n") == 1, err
    code = cli.main(["train", f"resume={full}", "lr=0.1"])
    err = capsys.readouterr().err
    assert code == 2 and "lr cannot be given" in err, err
    code = cli.main(["eval", str(full), "checkpoint=3"])
    err = capsys.readouterr().err
    assert code == 2 and "valid choices: 4, 8" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "file"]


# -- lvmarl eval ----------------------------------------------------------------------------


def test_eval_reproduces_the_final_eval_return_and_renders(full_run, tmp_path, capsys):
    full, summary = full_run
    code = cli.main(["eval", str(full), f"out={tmp_path}", "render=true"])
    out = capsys.readouterr().out
    assert code == 0, out
    (written,) = tmp_path.glob("*.json")
    result = json.loads(written.read_text())
    assert result["checkpoint"] == 8 and result["key"] == 8 and result["episodes"] == 4
    assert [s["mean_return"] for s in result["seeds"]] == summary["final_eval_return"]
    assert f"mean return {summary['final_eval_return'][0]:.4f}" in out
    gif = Path(result["animation"]["file"])
    assert gif.suffix == ".gif" and gif.parent == tmp_path
    with Image.open(gif) as image:
        assert image.n_frames == 25
    # the first evaluated episode itself, replayed with its positions recorded: its return
    assert result["animation"]["episode"] == 0
    assert result["animation"]["episode_return"] == result["seeds"][0]["returns"][0]
    # an older checkpoint with its own key reproduces the evaluation at iteration 4
    code = cli.main(["eval", str(full), "checkpoint=4", f"out={tmp_path}"])
    assert code == 0
    result = json.loads((tmp_path / "checkpoint_4_deterministic_4ep_key4.json").read_text())
    at_4 = next(h for h in summary["eval_history"] if h["iteration"] == 4)
    assert [s["mean_return"] for s in result["seeds"]] == at_4["eval_return"]


def test_episode_j_ignores_episodes_and_any_evaluated_mpe_episode_is_filmed(full_run, tmp_path):
    full, _ = full_run
    results = {}
    film = ["render=true", "render_seed=4", "render_episode=5", "render_steps=20"]
    for episodes, extra in ((None, []), (1, []), (6, film)):
        out = tmp_path / str(episodes)
        count = [] if episodes is None else [f"episodes={episodes}"]
        assert cli.main(["eval", str(full), f"out={out}", *count, *extra]) == 0
        (written,) = out.glob("*.json")
        results[episodes] = json.loads(written.read_text())
    for s in range(2):
        returns = results[None]["seeds"][s]["returns"]  # the run's own 4 episodes
        assert results[1]["seeds"][s]["returns"] == returns[:1]
        assert results[6]["seeds"][s]["returns"][:4] == returns
    # episode 5 of seed 4 (the second seed), in the second block of 4
    animation = results[6]["animation"]
    assert (animation["seed"], animation["episode"], animation["frames"]) == (4, 5, 20)
    assert animation["episode_return"] == results[6]["seeds"][1]["returns"][5]
    with Image.open(animation["file"]) as image:
        assert image.n_frames == 20
        for t in range(20):
            image.seek(t)
            frame = np.asarray(image.convert("RGB")).astype(int)
            # the three agents (115, 243, 115), drawn on top, are in every frame
            agent = np.abs(frame - [115, 243, 115]).max(axis=-1) <= 8
            assert agent.sum() >= 3 * 300


def test_a_run_folder_named_like_an_assignment_is_evaluated(full_run, tmp_path, capsys):
    """A sweep names its run folders key=value (algo=mappo)."""
    full, summary = full_run
    (tmp_path / "algo=mappo").symlink_to(full, target_is_directory=True)
    code = cli.main(["eval", str(tmp_path / "algo=mappo"), f"out={tmp_path / 'out'}"])
    assert code == 0, capsys.readouterr().err
    (written,) = (tmp_path / "out").glob("*.json")
    result = json.loads(written.read_text())
    assert [s["mean_return"] for s in result["seeds"]] == summary["final_eval_return"]
    assert cli.main(["eval", "episodes=3"]) == 2
    assert "eval needs a run folder" in capsys.readouterr().err


def test_checkpoint_error_is_a_one_line_config_error():
    assert issubclass(CheckpointError, ValueError)
