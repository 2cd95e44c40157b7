"""The host path: environments stepped from Python feed the same compiled update.

- ``HostVector`` (in this process and in worker processes) equals stepping the same
  environments by hand: observations, rewards, terminations, truncations, final observations
  at a reset, episode returns.
- The compiled update gives identical results whether its trajectory came from a JAX task's
  compiled rollout or the same transitions passed through the host path as NumPy arrays.
- ``train`` on a host task writes the usual run folder.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig, make_task
from lvmarl.envs import registry
from lvmarl.envs.base import Observation
from lvmarl.envs.host import HostStep, HostTask, pad_observation
from lvmarl.rollout.host_vector import HostVector
from lvmarl.runs.resume import prepare_resume
from lvmarl.training import backends
from lvmarl.training.learner import Learner
from lvmarl.training.loop import train
from lvmarl.training.program import TrainingProgram

# jaxmarl's import puts back the process's own sys.stdout/sys.stderr (which would undo capsys
# inside a test), so the built-in tasks are registered while the module is collected.
registry.available()

TINY = dict(n_envs=4, rollout_len=25, hidden=(16, 16), ppo_epochs=1, critic_epochs=1)


class CountingEnv:
    """Two agents; obs = [t, seed-dependent offset]; reward = t + sum(actions); terminates when
    the first agent's action exceeds 0.9, truncates at ``limit`` steps."""

    def __init__(self, limit: int = 3):
        self.limit = limit
        self.t = 0
        self.offset = 0.0
        self.rng = np.random.default_rng(0)

    def _observe(self) -> Observation:
        o = np.array([self.t, self.offset], np.float32)
        return pad_observation([o, o[:1]], o, 2, np.ones((2, 1), np.float32))

    def reset(self, seed=None) -> Observation:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0
        self.offset = float(self.rng.integers(0, 100))
        return self._observe()

    def step(self, actions: np.ndarray) -> HostStep:
        self.t += 1
        reward = float(self.t + actions[:, 0].sum())
        terminated = bool(actions[0, 0] > 0.9)
        return HostStep(self._observe(), reward, terminated, self.t >= self.limit)

    def close(self) -> None:
        pass


def counting_env() -> CountingEnv:
    return CountingEnv()


def by_hand(seeds, actions):
    """Step CountingEnvs directly with the vector's reset rule; returns per-step tuples."""
    envs = [CountingEnv() for _ in seeds]
    obs = [env.reset(seed=s) for env, s in zip(envs, seeds, strict=True)]
    returns = np.zeros(len(envs))
    out = []
    for step_actions in actions:
        rows = []
        for e, env in enumerate(envs):
            result = env.step(step_actions[e])
            returns[e] += result.reward
            done = result.terminated or result.truncated
            ended = returns[e]
            next_obs = env.reset() if done else result.observation
            if done:
                returns[e] = 0.0
            rows.append(
                (
                    obs[e],
                    result.observation,
                    next_obs,
                    result.reward,
                    result.terminated,
                    result.truncated and not result.terminated,
                    ended,
                )
            )
            obs[e] = next_obs
        out.append(rows)
    return out


@pytest.mark.parametrize("workers", [0, 2])
def test_vector_equals_stepping_by_hand(workers):
    seeds = [11, 12, 13]
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, size=(8, 3, 2, 1)).astype(np.float32)
    actions[2, 1, 0, 0] = 0.95  # env 1 terminates at step 2
    expected = by_hand(seeds, actions)
    episode_ends = []  # (step, env, terminated) of every episode end the vector reported
    with HostVector([counting_env] * 3, workers=workers) as vector:
        obs = vector.reset(seeds)
        for t, step_actions in enumerate(actions):
            result = vector.step(step_actions)
            for e in range(3):
                before, final, nxt, reward, term, trunc, ended = expected[t][e]
                np.testing.assert_array_equal(obs.obs[e], before.obs)
                np.testing.assert_array_equal(result.final_observation.obs[e], final.obs)
                np.testing.assert_array_equal(
                    result.final_observation.global_state[e], final.global_state
                )
                np.testing.assert_array_equal(result.observation.obs[e], nxt.obs)
                assert result.reward[e] == np.float32(reward)
                assert bool(result.terminated[e]) == term
                assert bool(result.truncated[e]) == trunc
                if term or trunc:
                    assert result.episode_return[e] == np.float32(ended)
                if result.terminated[e] or result.truncated[e]:
                    episode_ends.append((t, e, bool(result.terminated[e])))
            obs = result.observation
    # the forced termination reached the vector's output, and so did the time limit (3 steps)
    assert (2, 1, True) in episode_ends
    assert any(not terminated for _, _, terminated in episode_ends)


def test_update_is_the_same_for_jax_and_host_trajectories():
    config = build(TrainConfig, dict(TINY, algo="clip_happo", total_steps=100, progress=False))
    learner = Learner(config, make_task(config))
    keys = jax.numpy.stack([jax.random.PRNGKey(7)])
    states = learner.init_seeds(keys)
    program = TrainingProgram(learner)
    rollouts = program.acting.init_rollout_seeds(keys)

    # the same transitions, from the JAX rollout, passed through the host path as NumPy
    _, trajectories = jax.jit(jax.vmap(program.acting.rollout))(states, rollouts)
    host_trajectories = jax.tree.map(np.asarray, trajectories)
    update = learner.compile_update(
        states, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), host_trajectories)
    )
    copy = jax.tree.map(lambda x: x.copy(), states)
    from_host, host_metrics = update(copy, host_trajectories)
    copy = jax.tree.map(lambda x: x.copy(), states)
    from_jax, jax_metrics = update(copy, trajectories)
    for a, b in zip(jax.tree.leaves(from_host), jax.tree.leaves(from_jax), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    # and the chunk program (rollout and update compiled together) agrees with the two steps
    chunk = program.compile_chunk(
        jax.tree.map(lambda x: x.copy(), states), jax.tree.map(lambda x: x.copy(), rollouts), 1
    )
    from_chunk, _, chunk_metrics = chunk(
        jax.tree.map(lambda x: x.copy(), states), jax.tree.map(lambda x: x.copy(), rollouts)
    )
    for a, b in zip(jax.tree.leaves(from_chunk), jax.tree.leaves(from_host), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    chunk_leaves, chunk_tree = jax.tree_util.tree_flatten_with_path(chunk_metrics)
    assert chunk_tree == jax.tree.structure(host_metrics)
    for (path, chunk_value), host_value in zip(
        chunk_leaves, jax.tree.leaves(host_metrics), strict=True
    ):
        np.testing.assert_allclose(
            np.asarray(chunk_value)[:, 0],
            np.asarray(host_value),
            rtol=1e-4,
            atol=1e-6,
            err_msg=jax.tree_util.keystr(path),
        )


def counting_task() -> HostTask:
    return HostTask(
        name="test/counting",
        num_agents=2,
        agent_names=("a", "b"),
        obs_dim=2,
        state_dim=2,
        action_dim=1,
        discrete=False,
        episode_length=3,
        agent_action_mask=np.ones((2, 1), np.float32),
        agent_obs_dims=(2, 1),
        make_env=counting_env,
    )


HOST_RUN = dict(
    TINY,
    algo="happo",
    seeds=2,
    total_steps=200,
    rollout_len=10,
    eval_episodes=3,
    log_interval=2,
    eval_interval=2,
    checkpoint_interval=2,
    progress=False,
)


def test_train_on_a_host_task_writes_the_run_and_workers_change_nothing(tmp_path):
    runs = {}
    for workers in (0, 2):
        out = tmp_path / f"run{workers}"
        config = build(TrainConfig, dict(HOST_RUN, env_workers=workers, out=str(out)))
        runs[workers] = (out, train(config, task=counting_task()))
    out, summary = runs[0]
    assert len(summary["final_eval_return"]) == 2
    assert set(summary["timing_seconds"]) == {"env_step", "policy", "update"}
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 5
    assert json.loads((out / "summary.json").read_text())["env_steps"] == 200
    # the same run with the environments in worker processes: the same numbers
    assert (runs[2][0] / "metrics.csv").read_bytes() == (out / "metrics.csv").read_bytes()
    assert runs[2][1]["final_eval_return"] == summary["final_eval_return"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["env=mamujoco/Ant-3x3"], "unknown env 'mamujoco/Ant-3x3'"),
        (["env=mamujoco/Foo-2x3"], "unknown env"),
        (["env=mamujoco/Ant-4x2", "obs_mode=bogus"], "unknown obs_mode 'bogus'"),
        (["env=mamujoco/Ant-4x2", "action_space=discrete"], "valid choices: default, continuous"),
        (["env=mpe/simple_spread", "obs_mode=local"], "obs_mode='local' is not available"),
        (["env=majority/4", "obsk=2"], "has no obsk option"),
        (["env=pettingzoo/mpe2_simple_spread", "obs_mode=local"], "has no obs_mode option"),
    ],
)
def test_bad_host_task_options_are_one_line_errors(args, message, tmp_path, capsys):
    from lvmarl import cli

    out = tmp_path / "run"
    assert cli.main(["train", *args, f"out={out}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lvmarl: error:") and message in err and "\n" not in err
    assert not out.exists()


@pytest.mark.slow  # a host run, interrupted and resumed: about a minute on two cores
def test_a_host_run_resumes_from_its_learner_state(tmp_path, monkeypatch):
    """The learner states and action keys come back exactly; the environments start afresh
    (reset seeds from the seed and the iteration), so the numbers after it are the resumed
    run's own."""
    out = tmp_path / "run"
    config = build(TrainConfig, dict(HOST_RUN, out=str(out)))
    run, calls = backends.HostBackend.run, []

    def crashing(self, iterations):
        calls.append(iterations)
        if len(calls) == 3:
            raise RuntimeError("simulated crash")
        return run(self, iterations)

    monkeypatch.setattr(backends.HostBackend, "run", crashing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(config, task=counting_task())
    monkeypatch.undo()

    resume = prepare_resume(config, counting_task(), out)
    assert resume.step == 4 and resume.meta["backend"] == "host"
    loaded = {}
    load = backends.HostBackend.load

    def recording(self, state):
        load(self, state)
        loaded.update(iteration=np.asarray(self.states.iteration), key=np.asarray(self.rollout.key))

    monkeypatch.setattr(backends.HostBackend, "load", recording)
    summary = train(config, task=counting_task(), resume=resume)
    np.testing.assert_array_equal(loaded["iteration"], [4, 4])
    np.testing.assert_array_equal(loaded["key"], np.asarray(resume.state["rollout"]["key"]))
    assert summary["status"] == "finished" and summary["resumed_from"]["iteration"] == 4
    rows = (out / "metrics.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[2]) for r in rows] == [1, 2, 1, 2, 3, 4, 3, 4, 5, 5]
