"""SMAX tasks (``smax/<map>``): registration, the maps that cannot be expressed, dead agents,
wins, the time limit, and the EP and FP critic inputs checked by hand on smax/3m.

One compiled step of smax/3m serves every test that steps (compiling SMAX's step takes tens of
seconds on two cores); states are edited by hand to kill units rather than played to the end.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxmarl.environments.smax.smax_env import MAP_NAME_TO_SCENARIO

from lvmarl import cli
from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig, preset_for
from lvmarl.envs import make
from lvmarl.envs.registry import available, is_known
from lvmarl.training.learner import Learner

N, ENEMIES = 3, 3
ACTIONS = 5 + ENEMIES
OWN = 10  # health, x, y, cooldown, six unit-type bits
UNIT = 10  # a unit's block of the world state: the same features, unnormalized
SEEN = 13  # a unit as another sees it: health, offset, last move, target, cooldown, type
STOP = 4
MAP_SIZE = 32.0
MARINE_COOLDOWN = 0.61
TINY = dict(n_envs=4, rollout_len=25, hidden=(16, 16), ppo_epochs=1, critic_epochs=1)


@pytest.fixture(scope="module")
def smax3m():
    task = make("smax/3m")
    state, observation = task.reset(jax.random.PRNGKey(0))
    return task, jax.jit(task.step), state, observation


def stop_all():
    return jnp.full((N, 1), float(STOP))


def with_health(state, health):
    """The adapter state with SMAX's unit health replaced (units at 0 die in the next step)."""
    smax_state = state.env_state.state.replace(unit_health=jnp.asarray(health, jnp.float32))
    return state._replace(env_state=state.env_state.replace(state=smax_state))


# -- registration ---------------------------------------------------------------------------


def test_every_jaxmarl_map_and_8m_vs_9m_are_registered():
    names = set(available())
    for map_name in [*MAP_NAME_TO_SCENARIO, "8m_vs_9m", "2M7m_vs_3M8m"]:
        assert f"smax/{map_name}" in names
    task = make("smax/8m_vs_9m")
    assert task.num_agents == 8 and task.action_dim == 5 + 9
    assert task.obs_dim == SEEN * (7 + 9) + OWN and task.state_dim == 12 * 17
    assert task.discrete and task.episode_length == 100 and task.reports_outcomes


@pytest.mark.parametrize(
    "map_name, reason, stand_in",
    [("MMM2", "no medivacs", "smax/2M7m_vs_3M8m"), ("corridor", "no terrain", "smax/3s_vs_5z")],
)
def test_maps_smax_cannot_express_give_a_one_line_error(map_name, reason, stand_in, capsys):
    name = f"smax/{map_name}"
    assert is_known(name) and name not in available()
    with pytest.raises(ValueError, match=reason):
        make(name)
    assert cli.main(["train", f"env={name}", "progress=false"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "cannot be expressed" in err and reason in err and stand_in in err


def test_heterogeneous_maps_get_one_actor_per_agent():
    for map_name, agents in (("3s5z_vs_3s6z", 8), ("6h_vs_8z", 6)):
        # chunk_length: 3s5z_vs_3s6z's clip_happo preset is recurrent, and TINY's rollout_len
        # 25 is not a multiple of the default 10
        values = dict(TINY, env=f"smax/{map_name}", total_steps=100, chunk_length=5)
        config = build(TrainConfig, values)
        learner = Learner(config, make(config.env))
        assert learner.num_agents == agents and learner.num_actor_sets == agents


def test_presets_follow_the_papers_smac_tables():
    common = build(TrainConfig, dict(algo="mappo", env="smax/3m"))
    assert common.rollout_len == 160 and common.n_envs == 20 and common.hidden == (64, 64, 64)
    assert common.state == "FP" and common.total_steps == 10_000_000
    big = build(TrainConfig, dict(algo="clip_happo", env="smax/27m_vs_30m"))
    assert big.clip == 0.05 and big.gamma == 0.95 and big.state == "FP"
    assert big.num_minibatches == 1 and big.ppo_epochs == 5
    hetero = build(TrainConfig, dict(algo="clip_happo", env="smax/3s5z_vs_3s6z"))
    assert hetero.num_minibatches == 2 and hetero.critic_minibatches == 2
    trpo = build(TrainConfig, dict(algo="clip_hatrpo", env="smax/3s5z_vs_3s6z"))
    assert trpo.kl_threshold == 5e-3 and trpo.backtrack_coef == 0.5 and trpo.gamma == 0.99
    assert trpo.hidden == (128, 128, 128)
    assert build(TrainConfig, dict(algo="clip_happo", env="smax/8m_vs_9m")).state == "EP"
    assert (
        build(TrainConfig, dict(algo="clip_happo", env="smax/8m_vs_9m", state="FP")).state == "FP"
    )
    assert "state" not in preset_for("clip_happo", "mpe/simple_spread")


# -- stepping smax/3m -----------------------------------------------------------------------


def test_reset_everyone_alive_and_masks(smax3m):
    task, _, state, observation = smax3m
    np.testing.assert_array_equal(observation.active, np.ones(N))
    # Far from the enemies: moves and stop, no attack in range.
    np.testing.assert_array_equal(
        observation.action_mask, np.tile([1, 1, 1, 1, 1, 0, 0, 0], (N, 1))
    )
    assert observation.obs.shape == (N, task.obs_dim) and task.action_dim == ACTIONS


def test_a_dead_agent_is_inactive_sees_zeros_and_may_only_stop(smax3m):
    task, step, state, _ = smax3m
    state = with_health(state, [45.0, 0.0, 45.0, 45.0, 45.0, 45.0])
    state, result = step(jax.random.PRNGKey(1), state, stop_all())
    assert not bool(result.terminated) and not bool(result.truncated)
    for observation in (result.final_observation, result.observation):  # no reset happened
        np.testing.assert_array_equal(observation.active, [1.0, 0.0, 1.0])
        assert np.all(np.asarray(observation.obs[1]) == 0.0)
        assert np.any(np.asarray(observation.obs[0]) != 0.0)
        np.testing.assert_array_equal(observation.action_mask[1], np.eye(ACTIONS)[STOP])
    # It stays dead, inactive, and still receives the team reward.
    state, result = step(jax.random.PRNGKey(2), state, stop_all())
    np.testing.assert_array_equal(result.observation.active, [1.0, 0.0, 1.0])


def test_a_win_is_the_bonus_step_and_a_loss_is_all_dead(smax3m):
    task, step, state, _ = smax3m
    won_state, result = step(
        jax.random.PRNGKey(3), with_health(state, [45.0] * 3 + [0.0] * 3), stop_all()
    )
    assert bool(result.terminated) and not bool(result.truncated)
    assert float(result.reward) >= 1.0  # the win bonus
    assert float(result.outcome.won) == 1.0 and float(result.outcome.dead_fraction) == 0.0
    assert int(result.outcome.length) == 1
    np.testing.assert_array_equal(result.observation.active, np.ones(N))  # reset
    assert int(won_state.step) == 0

    _, result = step(
        jax.random.PRNGKey(4), with_health(state, [0.0, 0.0, 0.0] + [45.0] * 3), stop_all()
    )
    assert bool(result.terminated)
    assert float(result.outcome.won) == 0.0 and float(result.outcome.dead_fraction) == 1.0
    assert float(result.reward) < 1.0
    np.testing.assert_array_equal(result.final_observation.active, np.zeros(N))

    _, result = step(
        jax.random.PRNGKey(5), with_health(state, [0.0, 45.0, 0.0] + [45.0] * 3), stop_all()
    )
    assert not bool(result.terminated)
    assert float(result.outcome.dead_fraction) == pytest.approx(2 / 3)


def test_the_time_limit_is_a_truncation(smax3m):
    task, step, state, _ = smax3m
    state = state._replace(step=jnp.asarray(task.episode_length - 1, jnp.int32))
    _, result = step(jax.random.PRNGKey(6), state, stop_all())
    assert bool(result.truncated) and not bool(result.terminated)
    assert int(result.outcome.length) == 100 and float(result.outcome.won) == 0.0


def world_state_by_hand(smax_state) -> np.ndarray:
    """jaxmarl's world state: per unit (allies, then enemies) health fraction, position,
    cooldown and type one-hot (zeros once dead), then every unit's team and type."""
    s = jax.device_get(smax_state)
    rows = []
    for i in range(N + ENEMIES):
        row = np.zeros(UNIT)
        if s.unit_alive[i]:
            row[0] = s.unit_health[i] / 45.0
            row[1:3] = s.unit_positions[i]
            row[3] = s.unit_weapon_cooldowns[i]
            row[4 + int(s.unit_types[i])] = 1.0
        rows.append(row)
    teams = np.array([0.0] * N + [1.0] * ENEMIES)
    return np.concatenate([np.concatenate(rows), teams, np.asarray(s.unit_types, np.float64)])


def own_features_by_hand(smax_state, i: int) -> np.ndarray:
    s = jax.device_get(smax_state)
    row = np.zeros(OWN)
    if s.unit_alive[i]:
        row[0] = s.unit_health[i] / 45.0
        row[1:3] = s.unit_positions[i] / MAP_SIZE
        row[3] = np.clip(s.unit_weapon_cooldowns[i] / MARINE_COOLDOWN, 0.0, 1.0)
        row[4 + int(s.unit_types[i])] = 1.0
    return row


def test_ep_and_fp_critic_inputs_by_hand(smax3m):
    task, step, state, _ = smax3m
    # Take a few steps (units move, shoot, cool down), with ally 2 dead.
    state = with_health(state, [45.0, 45.0, 0.0, 45.0, 45.0, 45.0])
    for k in range(3):
        state, result = step(jax.random.PRNGKey(10 + k), state, stop_all())
    observation, smax_state = result.observation, state.env_state.state
    world = world_state_by_hand(smax_state)
    assert task.state_dim == world.size == 12 * (N + ENEMIES)

    ep = Learner(build(TrainConfig, dict(TINY, env="smax/3m", state="EP", total_steps=100)), task)
    assert ep.value_channels == 1 and ep.num_critics == 1
    inputs = np.asarray(ep.critic_inputs(observation))
    assert inputs.shape == (1, task.state_dim) == (1, ep.critic_input_dim)
    np.testing.assert_allclose(inputs[0], world, rtol=1e-6, atol=1e-6)

    fp = Learner(build(TrainConfig, dict(TINY, env="smax/3m", state="FP", total_steps=100)), task)
    assert fp.value_channels == N and fp.num_critics == 1
    inputs = np.asarray(fp.critic_inputs(observation))
    assert inputs.shape == (N, task.state_dim + N + OWN) == (N, fp.critic_input_dim)
    for i in range(N):
        np.testing.assert_allclose(inputs[i, : task.state_dim], world, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(inputs[i, task.state_dim : task.state_dim + N], np.eye(N)[i])
        own = own_features_by_hand(smax_state, i)
        np.testing.assert_allclose(inputs[i, -OWN:], own, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(inputs[i, -OWN:], observation.obs[i, -OWN:], rtol=1e-6)
    assert np.all(inputs[2, -OWN:] == 0.0)  # the dead agent's own features
    # Batched like a trajectory [T, E, ...]: the same rows.
    batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (2, 3) + x.shape), observation)
    np.testing.assert_array_equal(np.asarray(fp.critic_inputs(batched))[1, 2], inputs)
