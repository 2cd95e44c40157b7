"""Recurrent networks on host tasks (``recurrent=true`` on MaMuJoCo and PettingZoo).

Checked as on JAX tasks (tests/test_recurrent.py): over two host rollouts, the chunked training
pass gives the log-probs the rollout sampled with and the critic values of step-by-step
passes; the start flags follow the episodes, across the iteration boundary too; at an episode
start the carried state is forgotten; worker processes change nothing; the same transitions
give the same update through the host path and the JAX path; a recurrent host run resumes
exactly (its hidden states are in the checkpoint).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig, make_config, task_options
from lvmarl.envs import make
from lvmarl.rollout.host_rollout import HostRollout
from lvmarl.training.learner import Learner
from lvmarl.training.program import TrainingProgram
from lvmarl.training.samples import step_major

# Episodes of 7 steps in rollouts of 12 with chunks of 4: episodes start inside chunks, at a
# chunk's first step and across the iteration boundary.
TINY = dict(
    recurrent=True,
    n_envs=2,
    rollout_len=12,
    chunk_length=4,
    episode_length=7,
    hidden=(8,),
    ppo_epochs=1,
    critic_epochs=1,
    num_minibatches=2,
    critic_minibatches=2,
    total_steps=48,
    progress=False,
)
HOST_ENV = "mamujoco/HalfCheetah-2x3"

# the tests that share the module's rollouts run on one worker, which makes them once
pytestmark = pytest.mark.xdist_group("host_recurrent")


def learner_for(**values) -> Learner:
    config = make_config(dict(TINY, **values))
    return Learner(config, make(config.env, **task_options(config)))


def host_rollouts(learner: Learner, state, workers: int, count: int = 2) -> tuple:
    """``count`` host rollouts of one seed: the rollout and copies of its transitions."""
    rollout = HostRollout(learner.task, learner, [0], jax.random.PRNGKey(0)[None], workers)
    try:
        stacked = jax.tree.map(lambda x: x[None], state)
        rollouts = []
        for _ in range(count):
            trajectory = rollout.collect(stacked.actor_params, stacked.critic_params)
            rollouts.append(jax.tree.map(lambda x: np.array(x[0]), trajectory))
        return rollout, rollouts
    finally:
        rollout.close()


@pytest.fixture(scope="module")
def host_rolled():
    """clip_happo on a MaMuJoCo task after two host rollouts: the learner, its state (the critic
    perturbed, so that differing hidden states cannot give equal values by chance), the rollout
    and both rollouts' transitions [T, E, ...]."""
    learner = learner_for(algo="clip_happo", env=HOST_ENV)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    state = state.replace(critic_params=jax.tree.map(lambda x: x + 0.3, state.critic_params))
    rollout, (first, second) = host_rollouts(learner, state, workers=0)
    return learner, state, rollout, first, second


def test_the_host_rollout_carries_hidden_states_and_start_flags(host_rolled):
    learner, _, rollout, first, tr = host_rolled
    config = learner.config
    steps, envs = config.rollout_len, config.n_envs
    assert tr.actor_hidden.shape == (steps, envs, learner.num_agents, learner.hidden_size)
    assert tr.critic_hidden.shape == (steps, envs, learner.value_channels, learner.hidden_size)
    done = np.asarray(tr.terminated | tr.truncated, np.float32)
    first_done = np.asarray(first.terminated | first.truncated, np.float32)
    assert done.sum() > 0 and first_done.sum() > 0
    np.testing.assert_array_equal(first.start[0], np.ones(envs))  # freshly reset
    np.testing.assert_array_equal(tr.start[0], first_done[-1])  # across the iteration boundary
    np.testing.assert_array_equal(tr.start[1:], done[:-1])
    np.testing.assert_array_equal(np.asarray(rollout.memory["start"])[0], done[-1])
    assert np.abs(tr.actor_hidden[0]).max() > 0  # carried from the first rollout
    assert np.abs(tr.critic_hidden[0]).max() > 0


def test_chunked_passes_equal_the_step_by_step_host_rollout(host_rolled):
    """The actors' log-probs of the stored actions from chunks equal the host rollout's, and the
    critic's chunked values equal one-step values from the stored hidden states."""
    learner, state, _, _, tr = host_rolled
    steps = learner.config.rollout_len

    @jax.jit
    def recompute(state, tr):
        data = learner._actor_data(tr, jnp.zeros(tr.log_prob.shape))
        params = learner.agent_params(state.actor_params)

        def one(p, batch):
            return learner.policy(p, batch.obs, batch.action_mask).log_prob(batch.actions)

        log_prob = jax.vmap(one)(params, data)  # [N, chunks, L]
        outputs, _, _ = learner._recurrent_values(state, tr)
        inputs = learner.critic_inputs(tr.observation)
        single = learner._critic_chunks(inputs, tr.critic_hidden, tr.start, 1)
        one_step = jax.vmap(learner.value)(state.critic_params, single)
        return step_major(log_prob, steps), outputs, learner._critic_steps(one_step, steps)

    log_prob, chunked_values, step_values = recompute(state, tr)
    np.testing.assert_allclose(log_prob, tr.log_prob, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(chunked_values, step_values, rtol=1e-5, atol=1e-5)


def test_an_episode_start_forgets_the_carried_state(host_rolled):
    """Where a step starts an episode its stored incoming state is not zero, yet the policy
    gives the stored action the same log-prob from the zero state; without the start flag
    the carried state changes it."""
    learner, state, _, _, tr = host_rolled
    t, e = (int(i) for i in np.argwhere(tr.start[1:] > 0)[0])
    t += 1  # an episode start inside the rollout, after an episode's end
    assert np.abs(tr.actor_hidden[t, e]).max() > 0
    agents = learner.agent_params(state.actor_params)
    obs, mask, actions = (
        tr.observation.obs[t, e],
        tr.observation.action_mask[t, e],
        tr.actions[t, e],
    )

    def log_prob(hidden, start):
        """Each agent's log-prob [N] of its stored action, one step from ``hidden`` [N, H]."""

        def per_agent(params, obs, mask, hidden, action):
            flags = jnp.asarray([start], jnp.float32)
            dist, _ = learner.policy_step(params, obs[None], mask[None], hidden[None], flags)
            return dist.log_prob(action[None])[0]

        return jax.vmap(per_agent)(agents, obs, mask, hidden, actions)

    carried = jnp.asarray(tr.actor_hidden[t, e])
    from_start = log_prob(carried, 1.0)
    np.testing.assert_array_equal(from_start, log_prob(jnp.zeros_like(carried), 1.0))
    np.testing.assert_allclose(from_start, tr.log_prob[t, e], rtol=1e-5, atol=1e-5)
    assert not np.allclose(log_prob(carried, 0.0), from_start, atol=1e-4)


def test_worker_processes_give_the_same_recurrent_rollouts(host_rolled):
    learner, state, _, first, second = host_rolled
    _, (first_w, second_w) = host_rollouts(learner, state, workers=2)
    for here, there in ((first, first_w), (second, second_w)):
        for a, b in zip(jax.tree.leaves(here), jax.tree.leaves(there), strict=True):
            np.testing.assert_array_equal(a, b)


def test_the_same_recurrent_transitions_give_the_same_update_on_both_paths(host_rolled):
    """A JAX task's recurrent transitions, as NumPy arrays of the host trajectory's layout,
    through the host path's compiled update equal the JAX path's chunk program (rollout and
    update compiled together)."""
    host_learner = host_rolled[0]
    host_layout = host_rolled[2].trajectory_shapes()
    learner = learner_for(algo="mappo", env="mpe/simple_spread")  # one actor: a quick compile
    keys = jnp.stack([jax.random.PRNGKey(7)])
    states = learner.init_seeds(keys)
    program = TrainingProgram(learner)
    rollouts = program.acting.init_rollout_seeds(keys)
    _, trajectories = jax.jit(jax.vmap(program.acting.rollout))(states, rollouts)
    host_trajectories = jax.tree.map(np.asarray, trajectories)
    # the host rollout's transitions have the same fields, ranks and dtypes
    assert jax.tree.structure(host_layout) == jax.tree.structure(host_trajectories)
    for a, b in zip(jax.tree.leaves(host_layout), jax.tree.leaves(host_trajectories), strict=True):
        assert (a.dtype, len(a.shape)) == (b.dtype, b.ndim)
    assert host_learner.recurrent

    update = learner.compile_update(
        states, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), host_trajectories)
    )
    from_host, host_metrics = update(jax.tree.map(lambda x: x.copy(), states), host_trajectories)
    chunk = program.compile_chunk(states, rollouts, 1)
    from_chunk, _, chunk_metrics = chunk(
        jax.tree.map(lambda x: x.copy(), states), jax.tree.map(lambda x: x.copy(), rollouts)
    )
    for a, b in zip(jax.tree.leaves(from_chunk), jax.tree.leaves(from_host), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    flat_host = jax.tree_util.tree_flatten_with_path(host_metrics)[0]
    flat_chunk = jax.tree.leaves(chunk_metrics)
    for (path, a), b in zip(flat_host, flat_chunk, strict=True):
        np.testing.assert_allclose(
            np.asarray(b)[:, 0], np.asarray(a), rtol=1e-4, atol=1e-6, err_msg=str(path)
        )


@pytest.mark.slow  # three host runs, a minute or more on two cores
def test_a_recurrent_host_run_resumes_exactly(tmp_path, capsys):
    from test_host_resume import resumed_and_full

    values = dict(
        TINY,
        algo="happo",
        env="mamujoco/Walker2d-6x1",
        seeds=2,
        total_steps=24 * 12,
        log_interval=2,
        eval_interval=2,
        eval_episodes=1,
        checkpoint_interval=4,
    )
    full, cut, _ = resumed_and_full(tmp_path, capsys, values, {})
    config = build(TrainConfig, dict(values, out=str(full)))
    assert config.recurrent and config.iterations == 12
