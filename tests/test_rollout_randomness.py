"""A rollout draws its random numbers before its loop (rollout/jax_rollout.py): the same numbers as
drawing them in every step, as the rollout did step by step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from lvmarl.envs.base import Observation
from lvmarl.networks.mlp import Actor
from lvmarl.rollout.jax_rollout import act, agent_noise, step_randomness


def _agents(discrete: bool, agents: int = 3, envs: int = 4):
    actor = Actor(hidden=(8,), action_dim=5, discrete=discrete)
    obs = jax.random.normal(jax.random.PRNGKey(0), (envs, agents, 6))
    mask = jnp.ones((envs, agents, 5))
    keys = jax.random.split(jax.random.PRNGKey(1), agents)
    params = jax.vmap(lambda k: actor.init(k, obs[:, 0], mask[:, 0]))(keys)
    observation = Observation(
        obs=obs,
        global_state=obs.reshape(envs, -1),
        action_mask=mask,
        active=jnp.ones((envs, agents)),
    )
    return actor.apply, params, observation


def test_step_randomness_equals_drawing_in_every_step():
    apply, params, observation = _agents(discrete=False)
    key, length, envs = jax.random.PRNGKey(5), 7, observation.obs.shape[0]
    noise, env_keys = step_randomness(
        key, length, lambda k: agent_noise(apply, params, observation, k), envs
    )
    assert noise.shape == (length, 3, envs, 5) and env_keys.shape == (length, envs, 2)
    for t, step_key in enumerate(jax.random.split(key, length)):
        key_act, key_env = jax.random.split(step_key)
        np.testing.assert_array_equal(env_keys[t], jax.random.split(key_env, envs))
        # each agent's sample with its own key, as act draws it
        agent_keys = jax.random.split(key_act, 3)
        for n in range(3):
            dist = apply(jax.tree.map(lambda x, n=n: x[n], params), *_agent(observation, n))
            np.testing.assert_array_equal(noise[t, n], dist.noise(agent_keys[n]))


def _agent(observation: Observation, n: int):
    return observation.obs[:, n], observation.action_mask[:, n]


def test_act_samples_each_agent_with_its_own_key():
    for discrete in (False, True):
        apply, params, observation = _agents(discrete)
        key = jax.random.PRNGKey(9)
        actions, log_prob = act(apply, params, observation, key, deterministic=False)
        agent_keys = jax.random.split(key, 3)
        for n in range(3):
            dist = apply(jax.tree.map(lambda x, n=n: x[n], params), *_agent(observation, n))
            np.testing.assert_array_equal(actions[:, n], dist.sample(agent_keys[n]))
            np.testing.assert_allclose(log_prob[:, n], dist.log_prob(actions[:, n]), rtol=1e-6)
        modes, _ = act(apply, params, observation, key, deterministic=True)
        for n in range(3):
            dist = apply(jax.tree.map(lambda x, n=n: x[n], params), *_agent(observation, n))
            np.testing.assert_array_equal(modes[:, n], dist.mode())
