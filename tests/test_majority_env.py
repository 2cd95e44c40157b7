import jax
import jax.numpy as jnp
import pytest

from lvmarl.envs.majority import MajorityEnv


def joint(env, ones):
    return {a: jnp.array(1 if i < ones else 0, dtype=jnp.int32) for i, a in enumerate(env.agents)}


def test_reset_shapes_and_spaces():
    env = MajorityEnv(8)
    obs, state = env.reset(jax.random.PRNGKey(0))
    assert env.agents == [f"agent_{i}" for i in range(8)]
    assert set(obs) == set(env.agents)
    for agent in env.agents:
        assert obs[agent].shape == (1,)
        assert float(obs[agent][0]) == 1.0
        assert env.action_space(agent).n == 2
        assert env.observation_space(agent).shape == (1,)
    assert not bool(state.done)
    avail = env.get_avail_actions(state)
    assert all(avail[a].shape == (2,) and bool((avail[a] == 1).all()) for a in env.agents)


@pytest.mark.parametrize("ones, reward", [(0, -1.0), (3, -1.0), (4, 1.0), (5, 1.0), (8, 1.0)])
def test_reward_and_done_after_one_step(ones, reward):
    env = MajorityEnv(8)
    _, state = env.reset(jax.random.PRNGKey(0))
    obs, next_state, rewards, dones, infos = env.step_env(
        jax.random.PRNGKey(1), state, joint(env, ones)
    )
    assert all(float(rewards[a]) == reward for a in env.agents)
    assert all(rewards[a].shape == () for a in env.agents)
    assert all(bool(dones[a]) for a in env.agents + ["__all__"])
    assert bool(next_state.done) and int(next_state.step) == 1
    assert obs["agent_0"].shape == (1,)


def test_step_autoresets_and_jits():
    env = MajorityEnv(4)
    _, state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    obs, state, rewards, dones, _ = step(jax.random.PRNGKey(1), state, joint(env, 2))
    assert float(rewards["agent_3"]) == 1.0 and bool(dones["__all__"])
    assert not bool(state.done) and int(state.step) == 0

    keys = jax.random.split(jax.random.PRNGKey(2), 5)
    obs, states = jax.vmap(env.reset)(keys)
    actions = {a: jnp.zeros(5, dtype=jnp.int32) for a in env.agents}
    _, _, rewards, _, _ = jax.vmap(env.step_env)(keys, states, actions)
    assert rewards["agent_0"].shape == (5,) and bool((rewards["agent_0"] == -1.0).all())


def test_rejects_odd_agent_counts():
    with pytest.raises(ValueError, match="even"):
        MajorityEnv(5)
