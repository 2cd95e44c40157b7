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


def _spread(agents: int, landmarks: int, discrete: bool, noise: float = 0.0):
    from jaxmarl.environments.mpe.default_params import CONTINUOUS_ACT, DISCRETE_ACT
    from jaxmarl.environments.mpe.simple_spread import SimpleSpreadMPE

    from lvmarl.envs.jaxmarl_adapter import JaxMarlTask
    from lvmarl.envs.mpe import SpreadArrays

    env = SimpleSpreadMPE(
        num_agents=agents,
        num_landmarks=landmarks,
        action_type=DISCRETE_ACT if discrete else CONTINUOUS_ACT,
        max_steps=26,
        **({"u_noise": jnp.full((agents,), noise)} if noise else {}),
    )
    return (
        JaxMarlTask("spread", env, 25, discrete, arrays=SpreadArrays(env)),
        JaxMarlTask("spread", env, 25, discrete),
    )


@pytest.mark.parametrize(
    "agents, landmarks, discrete, noise",
    [(3, 3, False, 0.0), (5, 2, True, 0.0), (3, 3, False, 0.3)],
)
def test_spread_on_arrays_equals_jaxmarl_dictionaries_bit_for_bit(
    agents, landmarks, discrete, noise
):
    """SpreadArrays against jaxmarl's own dictionaries, through the adapter and compiled as
    training compiles it: 60 steps of random actions (two automatic resets), without action
    noise (which SpreadArrays then does not draw) and with it. The states, rewards and episode
    ends are equal (without noise a zero's sign may differ: jaxmarl adds 0 times a draw); the
    observations agree to a few units in the last place of the positions they are made of (XLA
    fuses the position update into the observation's kernel differently in the two programs,
    and may round a multiply-add once or twice)."""
    arrays, dictionaries = _spread(agents, landmarks, discrete, noise)
    assert arrays.obs_dim == dictionaries.obs_dim
    assert arrays._arrays.noiseless == (noise == 0.0)

    def rollout(task, key):
        state, observation = task.reset(key)

        def step(carry, key):
            state, _ = carry
            key_action, key_step = jax.random.split(key)
            if discrete:
                actions = jax.random.randint(key_action, (agents, 1), 0, 5).astype(jnp.float32)
            else:
                actions = jax.random.uniform(key_action, (agents, 5))
            state, result = task.step(key_step, state, actions)
            return (state, result.observation), (state, result)

        _, steps = jax.lax.scan(step, (state, observation), jax.random.split(key, 60))
        return observation, steps

    key = jax.random.PRNGKey(7)
    ours = jax.jit(lambda k: rollout(arrays, k))(key)
    theirs = jax.jit(lambda k: rollout(dictionaries, k))(key)
    leaves, tree = jax.tree_util.tree_flatten_with_path(ours)
    assert jax.tree.structure(ours) == jax.tree.structure(theirs)
    for (path, mine), reference in zip(leaves, jax.tree.leaves(theirs), strict=True):
        name = jax.tree_util.keystr(path)
        if "observation" in name and mine.dtype == np.float32:
            np.testing.assert_allclose(mine, reference, rtol=0, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(mine, reference, err_msg=name)
    truncated = np.asarray(ours[1][1].truncated)
    assert truncated.sum() == 2  # episodes ended at steps 25 and 50


def test_simple_spread_is_stepped_on_arrays():
    assert make("mpe/simple_spread")._arrays is not None
    assert make("mpe/simple_reference")._arrays is None


def test_make_mpe_builds_simple_spread_with_n_agents():
    from lvmarl.envs.mpe import make_mpe

    task = make_mpe("simple_spread", num_agents=6)
    # N agents and N landmarks: velocity, position, 2N landmark and 4(N - 1) other-agent values
    assert task.name == "mpe/simple_spread_6" and task.num_agents == 6
    assert task.obs_dim == 4 + 2 * 6 + 4 * 5
    with pytest.raises(ValueError, match="simple_spread only, not 'simple_reference'"):
        make_mpe("simple_reference", num_agents=4)
