"""Exact resume of host tasks: every environment's complete state in the checkpoint.

- A saved environment, put into another one of the same task, steps on exactly as the saved
  one (MaMuJoCo: MuJoCo's integration state and derived arrays, the random generator, the
  time limit's count; PettingZoo: the environment object itself), across episode ends.
- ``HostVector.save_state`` / ``load_state`` with and without worker processes.
- A run that crashes after a checkpoint and is resumed with ``lvmarl train resume=`` writes the
  uninterrupted run's ``metrics.csv`` byte for byte (a MaMuJoCo task; mpe2 with two worker
  processes); the same checkpoint read as format version 1 resumes with fresh episodes, a
  warning and other numbers.
- An environment that cannot be saved: a warning, the reason in the checkpoint, and a resumed
  run with fresh episodes that ``summary.json`` names.
- (slow) ``lvmarl train`` on mamujoco/HalfCheetah-6x1 killed with SIGKILL, then resumed: the
  uninterrupted run's ``metrics.csv``.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import lvmarl
from lvmarl import cli
from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig
from lvmarl.envs.host import HostStep, HostTask, pad_observation
from lvmarl.envs.mamujoco import make_mamujoco
from lvmarl.envs.pettingzoo import mpe2_simple_spread_task
from lvmarl.envs.snapshot import EnvStateError, dumps, load_env, save_env
from lvmarl.rollout.host_vector import HostVector
from lvmarl.runs.checkpoint import Checkpoints
from lvmarl.runs.resume import prepare_resume
from lvmarl.training import backends
from lvmarl.training.loop import train

# -- one environment ------------------------------------------------------------------------


def same_observation(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def steps_on_equally(task: HostTask, saved_after: int, steps: int, discrete: bool = False):
    """Step one environment ``saved_after`` steps, save it, load the state into a second one
    reset with another seed, then step both with the same actions (resetting both where an
    episode ends): every step's result is the same. Returns the number of episode ends."""
    first, second = task.make_env(), task.make_env()
    try:
        first.reset(seed=1)
        second.reset(seed=2)
        rng = np.random.default_rng(0)
        shape = (saved_after + steps, task.num_agents, task.action_dim)
        actions = rng.uniform(-1, 1, size=shape).astype(np.float32)
        if discrete:
            actions = rng.integers(0, task.action_dim, size=shape).astype(np.float32)
        for t in range(saved_after):
            result = first.step(actions[t])
            if result.terminated or result.truncated:
                first.reset()
        second = load_env(second, save_env(first))
        ends = 0
        for t in range(saved_after, saved_after + steps):
            a, b = first.step(actions[t]), second.step(actions[t])
            assert (a.reward, a.terminated, a.truncated) == (b.reward, b.terminated, b.truncated)
            assert same_observation(a.observation, b.observation), t
            if a.terminated or a.truncated:
                ends += 1
                assert same_observation(first.reset(), second.reset())
        return ends
    finally:
        first.close()
        second.close()


@pytest.mark.parametrize(
    "name, obs_mode",
    [
        ("HalfCheetah-2x3", "full"),
        # their rewards read positions MuJoCo computed in the last step (torso, centre of mass)
        ("Ant-4x2", "full"),
        ("Humanoid-17x1", "local"),
        ("ManySegmentSwimmer-4x1", "full"),
    ],
)
def test_a_mamujoco_environment_steps_on_exactly_from_its_saved_state(name, obs_mode):
    task = make_mamujoco(name, episode_length=20, obs_mode=obs_mode)
    assert steps_on_equally(task, saved_after=27, steps=40) >= 2


@pytest.mark.parametrize("action_space", ["continuous", "discrete"])
def test_a_pettingzoo_environment_steps_on_exactly_from_its_saved_state(action_space):
    task = mpe2_simple_spread_task(action_space=action_space)
    assert steps_on_equally(task, 13, 40, discrete=action_space == "discrete") >= 2
    # a plain pickle of an EzPickle environment is a fresh environment, not the saved one
    env = task.make_env()
    env.reset(seed=1)
    env.step(np.full((task.num_agents, task.action_dim), 0.3, np.float32))
    raw = env.env.unwrapped
    assert raw.steps == 1 and pickle.loads(pickle.dumps(raw)).steps == 0
    restored = pickle.loads(save_env(env))["env"].unwrapped
    assert restored.steps == 1
    for agent, saved in zip(raw.world.agents, restored.world.agents, strict=True):
        np.testing.assert_array_equal(agent.state.p_pos, saved.state.p_pos)
    env.close()


class Drawing:
    """An object that saves its attributes except its pygame surface (rebuilt)."""

    def __init__(self, size: int):
        import pygame

        self._ezpickle_args, self._ezpickle_kwargs = (size,), {}
        self.screen = pygame.Surface((size, size))
        self.count = 0


def test_saved_state_rules():
    drawing = Drawing(4)
    drawing.count = 7
    copy = pickle.loads(dumps(drawing))
    assert copy.count == 7 and copy.screen is not drawing.screen
    assert copy.screen.get_size() == (4, 4)
    # anything else that cannot be pickled: a one-line error
    with pytest.raises(EnvStateError, match="^TypeError: cannot pickle '_thread.lock' object$"):
        dumps({"lock": threading.Lock()})


# -- a vector of environments ---------------------------------------------------------------


class WalkEnv:
    """A random walk with its own generator: obs = [position]; ends at |position| > 3. An action
    above 100 makes it hold a lock, which cannot be saved."""

    def __init__(self):
        self.rng = np.random.default_rng(0)
        self.position = 0.0

    def _observe(self):
        o = np.array([self.position], np.float32)
        return pad_observation([o], o, 1, np.ones((1, 1), np.float32))

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.position = float(self.rng.normal())
        return self._observe()

    def step(self, actions):
        if actions[0, 0] > 100:
            self.lock = threading.Lock()
        self.position += min(float(actions[0, 0]), 1.0) + float(self.rng.normal())
        return HostStep(self._observe(), self.position, abs(self.position) > 3, False)

    def close(self):
        pass


class LockedWalkEnv(WalkEnv):
    """A random walk holding something that cannot be saved."""

    def __init__(self):
        super().__init__()
        self.lock = threading.Lock()


def walk_env() -> WalkEnv:
    return WalkEnv()


def locked_walk_env() -> LockedWalkEnv:
    return LockedWalkEnv()


def run_vector(vector: HostVector, actions: np.ndarray) -> list:
    results = []
    for step in actions:
        r = vector.step(step)
        results.append((r.observation.obs, r.reward, r.terminated, r.episode_return))
    return results


@pytest.mark.parametrize("workers", [0, 2])
def test_a_vector_saves_and_loads_every_environment(workers):
    """Saved after 10 steps, stepped 20 more, loaded back: the same 20 steps again, episode
    returns under way included; an environment that cannot be saved is a one-line error."""
    actions = np.random.default_rng(1).uniform(-1, 1, size=(30, 3, 1, 1)).astype(np.float32)
    with HostVector([walk_env] * 3, workers) as vector:
        vector.reset([1, 2, 3])
        run_vector(vector, actions[:10])
        states, returns = vector.save_state()
        assert len(states) == 3 and returns.dtype == np.float64 and np.any(returns != 0)
        expected = run_vector(vector, actions[10:])
        vector.load_state(states, returns)
        got = run_vector(vector, actions[10:])
        vector.step(np.full((3, 1, 1), 101.0, np.float32))  # every environment takes a lock
        with pytest.raises(EnvStateError, match="^TypeError: cannot pickle '_thread.lock'"):
            vector.save_state()
    ended = 0
    for (obs_a, rew_a, term_a, ret_a), (obs_b, rew_b, term_b, ret_b) in zip(
        expected, got, strict=True
    ):
        np.testing.assert_array_equal(obs_a, obs_b)
        np.testing.assert_array_equal(rew_a, rew_b)
        np.testing.assert_array_equal(term_a, term_b)
        np.testing.assert_array_equal(ret_a, ret_b)
        ended += int(term_a.sum())
    assert ended > 0


# -- resumed runs -----------------------------------------------------------------------------

TINY = dict(
    algo="mappo",
    n_envs=2,
    rollout_len=10,
    hidden=(8,),
    ppo_epochs=1,
    critic_epochs=1,
    seeds=2,
    total_steps=240,
    log_interval=2,
    eval_interval=2,
    eval_episodes=1,
    checkpoint_interval=4,
    progress=False,
)


def crash_after_checkpoint(config: TrainConfig, task=None) -> None:
    """Train until the chunk after the first checkpoint (iteration 4) raises."""
    run, calls = backends.HostBackend.run, []

    def crashing(self, iterations):
        calls.append(iterations)
        if len(calls) == 3:
            raise RuntimeError("simulated crash")
        return run(self, iterations)

    backends.HostBackend.run = crashing
    try:
        with pytest.raises(RuntimeError, match="simulated crash"):
            train(config, task=task)
    finally:
        backends.HostBackend.run = run


def set_format_version_1(run: Path, step: int) -> None:
    """Make checkpoint ``step`` look as a version-1 host checkpoint (no environments)."""
    path = run / "checkpoints" / str(step) / "meta" / "metadata"
    meta = json.loads(path.read_text())
    for key in ("environments", "items"):
        meta.pop(key)
    path.write_text(json.dumps(dict(meta, format_version=1)))


def resume_cli(run: Path, capsys) -> dict:
    capsys.readouterr()
    assert cli.main(["train", f"resume={run}"]) == 0
    return json.loads((run / "summary.json").read_text())


def resumed_and_full(tmp_path: Path, capsys, values: dict, full_values: dict) -> tuple:
    """An uninterrupted run (``values`` and ``full_values``) and a run crashed after its
    checkpoint at iteration 4 and resumed from the command line (``values``): the folders and
    a copy of the crashed run's folder as the crash left it."""
    full, cut, copy = tmp_path / "full", tmp_path / "cut", tmp_path / "copy"
    train(build(TrainConfig, {**TINY, **values, **full_values, "out": str(full)}))
    crash_after_checkpoint(build(TrainConfig, dict(TINY, **values, out=str(cut))))
    assert [p.name for p in (cut / "checkpoints").iterdir()] == ["4"]
    reader = Checkpoints(cut, writable=False)
    meta = reader.read_meta(4)
    reader.close()
    assert meta["format_version"] == 2 and meta["environments"] == {"saved": True}
    shutil.copytree(cut, copy)
    summary = resume_cli(cut, capsys)
    assert (cut / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()
    assert summary["resumed_from"]["environments"] == "restored"
    assert summary["resumed_from"]["fresh_episodes_reason"] is None
    full_summary = json.loads((full / "summary.json").read_text())
    assert summary["eval_history"] == full_summary["eval_history"]
    return full, cut, copy


def test_a_resumed_mamujoco_run_writes_the_uninterrupted_runs_metrics(tmp_path, capsys):
    full, _, old = resumed_and_full(
        tmp_path, capsys, dict(env="mamujoco/HalfCheetah-2x3", episode_length=15), {}
    )
    # the same checkpoint as an older lvmarl wrote it: fresh episodes, a warning, other numbers
    set_format_version_1(old, 4)
    summary = resume_cli(old, capsys)
    assert "format version 1, without environments: the environments start fresh" in (
        capsys.readouterr().err
    )
    assert summary["resumed_from"]["environments"] == "fresh episodes"
    full_rows = (full / "metrics.csv").read_text().splitlines()
    rows = (old / "metrics.csv").read_text().splitlines()
    assert rows[: 1 + 2 * 4] == full_rows[: 1 + 2 * 4] and rows[9:] != full_rows[9:]


def test_a_resumed_mpe2_run_with_workers_writes_the_uninterrupted_runs_metrics(tmp_path, capsys):
    """The environments' states gathered from two worker processes and put back into two new
    ones; the uninterrupted run steps them in this process (the same numbers)."""
    values = dict(env="pettingzoo/mpe2_simple_spread", env_workers=2)
    resumed_and_full(tmp_path, capsys, values, dict(env_workers=0))


def walk_task(make_env) -> HostTask:
    return HostTask(
        name="test/walk",
        num_agents=1,
        agent_names=("a",),
        obs_dim=1,
        state_dim=1,
        action_dim=1,
        discrete=False,
        episode_length=10,
        agent_action_mask=np.ones((1, 1), np.float32),
        agent_obs_dims=(1,),
        make_env=make_env,
    )


def test_environments_that_cannot_be_saved_resume_with_fresh_episodes(tmp_path, capsys):
    out = tmp_path / "run"
    config = build(TrainConfig, dict(TINY, out=str(out)))
    crash_after_checkpoint(config, walk_task(locked_walk_env))
    err = capsys.readouterr().err
    assert "warning: the environments cannot be saved (TypeError: cannot pickle" in err
    assert err.count("cannot be saved") == 1
    reader = Checkpoints(out, writable=False)
    meta = reader.read_meta(4)
    reader.close()
    assert (
        meta["environments"]["saved"] is False and "_thread.lock" in meta["environments"]["reason"]
    )
    resume = prepare_resume(config, walk_task(locked_walk_env), out)
    assert resume.environments is None and "could not be saved" in resume.fresh_episodes
    summary = train(config, task=walk_task(locked_walk_env), resume=resume)
    assert summary["status"] == "finished"
    assert summary["resumed_from"]["environments"] == "fresh episodes"
    assert "_thread.lock" in summary["resumed_from"]["fresh_episodes_reason"]
    assert "start fresh episodes, so the numbers from here on differ" in capsys.readouterr().err


def command_value(value) -> str:
    """A configuration value as the command line writes it."""
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return str(value).lower() if isinstance(value, bool) else str(value)


@pytest.mark.slow  # a training subprocess with its own compilations, and two more runs
def test_kill_9_then_resume_gives_the_uninterrupted_runs_metrics(tmp_path):
    """``lvmarl train`` on mamujoco/HalfCheetah-6x1 killed with SIGKILL after its first
    checkpoint (rows after it may be written), then ``resume=``: the uninterrupted run's
    ``metrics.csv`` byte for byte."""
    values = dict(TINY, env="mamujoco/HalfCheetah-6x1", episode_length=15, total_steps=1200)
    full, cut = tmp_path / "full", tmp_path / "cut"
    train(build(TrainConfig, dict(values, out=str(full))))
    args = [f"{key}={command_value(value)}" for key, value in values.items()]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(Path(lvmarl.__file__).parents[1]), env.get("PYTHONPATH", "")]
    )
    if jax.config.jax_compilation_cache_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    command = [sys.executable, "-m", "lvmarl.cli", "train", *args, f"out={cut}"]
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 900
        while not (cut / "checkpoints" / "4").is_dir():
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait()
        process.stderr.close()
    assert process.returncode == -signal.SIGKILL
    assert json.loads((cut / "summary.json").read_text())["status"] == "running"
    assert cli.main(["train", f"resume={cut}"]) == 0
    assert (cut / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()
