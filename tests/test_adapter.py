"""The jaxmarl adapter's default global state: every agent's unpadded observation, in order."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.envs import make
from lvmarl.envs.jaxmarl_adapter import concat_observations


@pytest.mark.parametrize("dims", [(4, 4, 4), (2, 4, 1)])
def test_concat_observations_takes_each_agents_unpadded_row(dims):
    obs = jnp.arange(12, dtype=jnp.float32).reshape(3, 4)
    expected = np.concatenate([np.asarray(obs)[i, :d] for i, d in enumerate(dims)])
    np.testing.assert_array_equal(concat_observations(obs, dims), expected)
    np.testing.assert_array_equal(
        jax.jit(concat_observations, static_argnums=1)(obs, dims), expected
    )


def test_global_state_of_agents_of_different_sizes_is_their_observations():
    """speaker_listener: the speaker sees 3 values, the listener 11 (padded to 11)."""
    task = make("mpe/simple_speaker_listener")
    assert task.agent_obs_dims == (3, 11)
    key = jax.random.PRNGKey(3)
    _, observation = task.reset(key)
    raw, _ = task.env.reset(key)
    expected = np.concatenate([np.asarray(raw[a]).reshape(-1) for a in task.agent_names])
    np.testing.assert_array_equal(observation.global_state, expected)
    assert observation.global_state.shape == (task.state_dim,) == (14,)
