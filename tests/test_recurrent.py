"""Recurrent actors and critics (``recurrent=true``): the GRU's resets at episode starts, chunked
training passes equal to the rollout's step-by-step pass, one iteration of each update scheme and
trust region, checkpoints of the hidden states, the configuration checks and the presets.

Compiling an iteration costs tens of seconds on two cores, so the default run compiles one
(clip_happo on mpe/simple_spread); the other schemes, trust regions and smax/3m are marked slow.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.algorithms.registry import ALGORITHMS
from lvmarl.config.engine import ConfigError, build
from lvmarl.config.presets import SMAX_RECURRENT
from lvmarl.config.train import TrainConfig, make_config, preset_for, task_options
from lvmarl.envs import make
from lvmarl.networks.mlp import GRU
from lvmarl.rollout.acting import Acting
from lvmarl.runs.checkpoint import Checkpoints
from lvmarl.training.learner import Learner
from lvmarl.training.program import TrainingProgram
from lvmarl.training.samples import chunk_major, step_major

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


def learner_for(**values) -> Learner:
    config = make_config(dict(TINY, **values))
    return Learner(config, make(config.env, **task_options(config)))


# -- the GRU --------------------------------------------------------------------------------


def test_gru_hidden_state_is_reset_exactly_at_an_episode_start():
    """A start flag inside a sequence gives the same states from there on as a fresh sequence
    from the zero state; without the flag the carried state changes them."""
    steps, width, reset_at = 6, 5, 3
    gru = GRU(width)
    x = jax.random.normal(jax.random.PRNGKey(1), (steps, 4))
    hidden = jax.random.normal(jax.random.PRNGKey(2), (width,))
    params = gru.init(jax.random.PRNGKey(0), x, hidden, jnp.zeros((steps,)))
    start = jnp.zeros((steps,)).at[reset_at].set(1.0)
    states = gru.apply(params, x, hidden, start)
    fresh = gru.apply(params, x[reset_at:], jnp.zeros((width,)), jnp.zeros((steps - reset_at,)))
    np.testing.assert_array_equal(states[reset_at:], fresh)
    carried = gru.apply(params, x, hidden, jnp.zeros((steps,)))
    np.testing.assert_array_equal(carried[:reset_at], states[:reset_at])
    assert not np.allclose(carried[reset_at:], fresh, atol=1e-3)
    # a start at step 0 ignores the incoming state
    zero_start = gru.apply(params, x, hidden, jnp.zeros((steps,)).at[0].set(1.0))
    from_zero = gru.apply(params, x, jnp.zeros((width,)), jnp.zeros((steps,)))
    np.testing.assert_array_equal(zero_start, from_zero)


def test_chunk_major_layout_round_trips():
    """[T, E, K, ...] -> [K, (T/L)·E, L, ...] keeps each chunk's steps consecutive in time."""
    steps, envs, items, length = 6, 2, 3, 3
    x = jnp.arange(steps * envs * items).reshape(steps, envs, items)
    chunks = chunk_major(x, length)
    assert chunks.shape == (items, steps // length * envs, length)
    # chunk 1 of env 0 for item 2: steps 0..2 of env 1
    np.testing.assert_array_equal(chunks[2, 1], x[0:3, 1, 2])
    np.testing.assert_array_equal(chunks[2, 2], x[3:6, 0, 2])
    np.testing.assert_array_equal(step_major(chunks, steps), x)


# -- chunked passes equal the rollout -------------------------------------------------------


@pytest.fixture(scope="module")
def rolled():
    """clip_happo on mpe/simple_spread after two compiled rollouts: the learner, its state (the
    critic perturbed, so that differing hidden states cannot give equal values by chance), the
    rollout state and the second rollout's transitions."""
    learner = learner_for(algo="clip_happo", env="mpe/simple_spread")
    key = jax.random.PRNGKey(0)
    state = jax.jit(learner.init)(key)
    state = state.replace(critic_params=jax.tree.map(lambda x: x + 0.3, state.critic_params))
    acting = Acting(learner)
    rollout = jax.jit(acting.rollout)
    rollout_state, _ = rollout(state, jax.jit(acting.init_rollout)(key))
    rollout_state, tr = rollout(state, rollout_state)
    return learner, state, rollout_state, tr


def test_chunked_forward_pass_equals_the_step_by_step_rollout(rolled):
    """Over two rollouts (hidden states carried across the iteration boundary), the actors'
    log-probs of the stored actions from chunks equal the rollout's, and the critic's chunked
    values equal one-step values from the stored hidden states; the start flags follow the
    episodes' ends."""
    learner, state, rollout_state, tr = rolled
    steps = learner.config.rollout_len

    done = np.asarray(tr.terminated | tr.truncated, np.float32)
    assert done.sum() > 0
    np.testing.assert_array_equal(np.asarray(tr.start)[1:], done[:-1])
    np.testing.assert_array_equal(np.asarray(rollout_state.start), done[-1])
    assert np.abs(np.asarray(tr.actor_hidden[0])).max() > 0  # carried from the first rollout

    @jax.jit
    def recompute(state, tr):
        advantages = jnp.zeros(tr.log_prob.shape)
        data = learner._actor_data(tr, advantages)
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


# -- one iteration of each scheme -------------------------------------------------------------


def run_iteration(tmp_path, **values):
    """One compiled iteration; checks it with ``check_iteration``."""
    learner = learner_for(**values)
    key = jax.random.PRNGKey(0)
    state = jax.jit(learner.init)(key)
    program = TrainingProgram(learner)
    rollout_state = jax.jit(program.acting.init_rollout)(key)
    new_state, new_rollout, metrics = jax.jit(program.iteration)(state, rollout_state)
    check_iteration(tmp_path, learner, state, new_state, new_rollout, metrics)
    return learner, metrics


def check_iteration(tmp_path, learner, state, new_state, new_rollout, metrics):
    """Finite metrics, moved parameters, carried hidden states, and a checkpoint of the state
    that restores them exactly."""
    for path, value in jax.tree_util.tree_flatten_with_path(jax.device_get(metrics))[0]:
        assert np.all(np.isfinite(value)), f"{jax.tree_util.keystr(path)} = {value}"
    for before, after in ((state.actor_params, new_state.actor_params),) + (
        (state.critic_params, new_state.critic_params),
    ):
        assert any(
            not np.array_equal(a, b)
            for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True)
        )
    hidden = learner.hidden_size
    n, channels, envs = learner.num_agents, learner.value_channels, learner.config.n_envs
    assert new_rollout.actor_hidden.shape == (envs, n, hidden)
    assert new_rollout.critic_hidden.shape == (envs, channels, hidden)
    assert np.abs(np.asarray(new_rollout.actor_hidden)).max() > 0
    tree = {"learner": new_state, "rollout": new_rollout}
    checkpoints = Checkpoints(tmp_path, keep=1)
    checkpoints.save(1, tree, {})
    restored, _ = checkpoints.restore(1, jax.eval_shape(lambda: tree))
    checkpoints.close()
    for name in ("actor_hidden", "critic_hidden", "start"):
        np.testing.assert_array_equal(
            getattr(restored["rollout"], name), getattr(new_rollout, name)
        )


def test_clip_happo_update_on_simple_spread(tmp_path, rolled):
    """The sequential scheme with PPO steps (the update alone: the rollout is the fixture's);
    its factor is formed on the same chunks."""
    learner, state, rollout_state, tr = rolled
    new_state, metrics = jax.jit(learner.update)(state, tr)
    check_iteration(tmp_path, learner, state, new_state, rollout_state, metrics)
    positions = metrics.by_position
    assert positions["factor_mean"][0] == 1.0
    assert positions["factor_max"][1] != 1.0  # the first agent's ratios reached the second
    assert np.all(np.asarray(positions["weight_max"]) <= 1.0)
    assert float(metrics.scalars["episodes"]) > 0


@pytest.mark.slow
@pytest.mark.parametrize(
    "values",
    [
        dict(algo="clip_hatrpo"),  # sequential, TRPO steps
        dict(algo="mappo"),  # simultaneous, one shared actor
        dict(algo="ippo"),  # simultaneous, independent actors and local critics
        dict(algo="coppo"),  # coordinated
        dict(algo="happo", share_actor=True),  # interleaved
        dict(algo="mappo", state="FP"),  # a value channel per agent
    ],
    ids=lambda v: "-".join(str(x) for x in v.values()),
)
def test_every_scheme_iterates_on_chunks(tmp_path, values):
    run_iteration(tmp_path, env="mpe/simple_spread", **values)


@pytest.mark.slow
def test_clip_happo_iteration_on_smax_3m(tmp_path):
    """Availability masks and dead agents' active masks on chunks; FP critic inputs."""
    learner, _ = run_iteration(tmp_path, algo="clip_happo", env="smax/3m", state="FP")
    assert learner.value_channels == learner.num_agents


def test_every_algorithm_plans_with_recurrent_networks():
    """Every registered algorithm builds a recurrent learner (no compilation)."""
    for name in ALGORITHMS:
        learner = learner_for(algo=name, env="mpe/simple_spread")
        assert learner.recurrent and learner.actor.recurrent and learner.critic.recurrent


# -- configuration and presets --------------------------------------------------------------


def test_chunk_length_must_divide_rollout_len():
    with pytest.raises(ConfigError, match="chunk_length must divide rollout_len = 12, got 5"):
        make_config(dict(TINY, chunk_length=5))
    with pytest.raises(ConfigError, match="chunk_length must be"):
        make_config(dict(TINY, chunk_length=0))
    # minibatches are made of whole chunks: 2 envs × 12 steps / 4 = 6 chunks
    with pytest.raises(ConfigError, match="number of chunks n_envs\\*rollout_len/chunk_length = 6"):
        make_config(dict(TINY, num_minibatches=4))
    # the MLP does not chunk: the same values are fine without recurrent
    assert make_config(dict(TINY, recurrent=False, chunk_length=5)).chunk_length == 5


def test_recurrent_networks_build_on_host_tasks():
    """Host tasks train recurrent networks too (tests/test_host_recurrent.py)."""
    learner = learner_for(algo="happo", env="mamujoco/Walker2d-3x2", total_steps=10_000)
    assert learner.recurrent and learner.actor.recurrent and learner.critic.recurrent


def test_smax_presets_set_recurrent_where_the_paper_did():
    for (algo, map_name), recurrent in SMAX_RECURRENT.items():
        assert preset_for(algo, f"smax/{map_name}").get("recurrent", False) is recurrent
    config = build(TrainConfig, dict(algo="clip_happo", env="smax/8m_vs_9m"))
    assert config.recurrent and config.rollout_len % config.chunk_length == 0
    overridden = build(TrainConfig, dict(algo="clip_happo", env="smax/8m_vs_9m", recurrent=False))
    assert not overridden.recurrent
    assert not build(TrainConfig, {}).recurrent  # the MLP stays the default
