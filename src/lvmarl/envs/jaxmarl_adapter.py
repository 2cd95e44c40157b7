"""Adapt any environment with the jaxmarl ``MultiAgentEnv`` API to the trainer's ``Task``.

The adapter owns the time limit (so a time-limit end is a truncation, never a termination),
forms the team reward (the sum of the agents' rewards, or the one reward they all share), pads
observations and actions to the widest agent, masks unavailable discrete actions
(``get_avail_actions``), and resets automatically while keeping the true final observation.
Optional hooks say which agents are alive (the active mask) and how an episode ended.

An environment can also be stepped on stacked arrays (``ArrayEnv``): the agents' observations
[N, D] and rewards [N] as single arrays instead of one dictionary entry per agent, so that the
compiled step has no piece per agent (``lvmarl.envs.mpe.SpreadArrays``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from lvmarl.envs.base import Observation, Outcome, StepResult


class AdapterState(NamedTuple):
    env_state: Any
    step: jax.Array  # [] int32, steps taken in the current episode
    episode_return: jax.Array  # [] float32, team return so far


TeamReward = Literal["sum", "shared"]


class ArrayStep(NamedTuple):
    """One step of an ``ArrayEnv``: obs [N, D] (padded, float32), the new env state, the agents'
    rewards [N] and whether the episode ended [] bool (the env's own end, not the time limit)."""

    obs: jax.Array
    env_state: Any
    rewards: jax.Array
    done: jax.Array


class ArrayEnv(Protocol):
    """A jaxmarl environment's reset and step_env on stacked arrays, agents in ``env.agents``
    order; it must give the values the dictionary API gives (to float rounding)."""

    def reset(self, key: jax.Array) -> tuple[Any, jax.Array]:
        """key -> (env state, obs [N, D])."""
        ...

    def step(self, key: jax.Array, env_state: Any, actions: jax.Array) -> ArrayStep:
        """actions: [N, A] (padded; discrete actions as a float index in column 0)."""
        ...


def _space_size(space: Any, discrete: bool) -> int:
    if discrete:
        return int(space.n)
    return int(np.prod(space.shape))


def concat_observations(obs: jax.Array, dims: tuple[int, ...]) -> jax.Array:
    """The default global state: every agent's unpadded observation, concatenated.
    obs: [N, D] padded, dims: the N unpadded sizes -> [sum(dims)].

    Taken as one reshape (no padding) or one gather of fixed positions of the flattened rows,
    not as N slices and a concatenation: the same values, and with 24 agents the environment
    step compiled in 2.2 s instead of 3.7 s.
    """
    width = obs.shape[-1]
    flat = obs.reshape(-1)
    if all(d == width for d in dims):
        return flat
    return flat[np.concatenate([i * width + np.arange(d) for i, d in enumerate(dims)])]


class JaxMarlTask:
    """A ``Task`` over a jaxmarl environment.

    env: a jaxmarl MultiAgentEnv whose own time limit is not shorter than ``episode_length``.
    global_state_fn: (env_state, padded obs [N, D]) -> [D_state]; default concatenates the
        agents' observations.
    team_reward: "sum" adds the agents' rewards; "shared" takes the reward every agent
        receives alike (the first agent's).
    active_fn: env_state -> [N], 1 for the agents that act (are alive) in that state; default
        all of them.
    outcome_fn: env_state at an episode's end -> (won [], dead_fraction []); with it the task
        reports outcomes (``reports_outcomes``), without it they stay zero.
    agent_state_features: what an agent-specific (FP) global state appends of the agent's
        observation (``base.agent_states``); default all of it.
    arrays: the same environment stepped on stacked arrays (``ArrayEnv``), used instead of its
        dictionaries when given.
    """

    def __init__(
        self,
        name: str,
        env: Any,
        episode_length: int,
        discrete: bool,
        global_state_fn: Callable[[Any, jax.Array], jax.Array] | None = None,
        *,
        team_reward: TeamReward = "sum",
        active_fn: Callable[[Any], jax.Array] | None = None,
        outcome_fn: Callable[[Any], tuple[jax.Array, jax.Array]] | None = None,
        agent_state_features: tuple[int, ...] | None = None,
        arrays: ArrayEnv | None = None,
    ):
        if team_reward not in ("sum", "shared"):
            raise ValueError(f"unknown team_reward {team_reward!r}; valid choices: sum, shared")
        self.name = name
        self.env = env
        self.episode_length = int(episode_length)
        self.discrete = discrete
        self.team_reward = team_reward
        self._active_fn = active_fn
        self._outcome_fn = outcome_fn
        self.reports_outcomes = outcome_fn is not None
        self.agent_state_features = agent_state_features
        self._arrays = arrays
        self.agent_names = tuple(env.agents)
        self.num_agents = len(self.agent_names)
        self.agent_obs_dims = tuple(
            int(np.prod(env.observation_space(a).shape)) for a in self.agent_names
        )
        self.agent_action_sizes = tuple(
            _space_size(env.action_space(a), discrete) for a in self.agent_names
        )
        self.obs_dim = max(self.agent_obs_dims)
        self.action_dim = max(self.agent_action_sizes)
        mask = np.zeros((self.num_agents, self.action_dim), np.float32)
        for i, size in enumerate(self.agent_action_sizes):
            mask[i, :size] = 1.0
        self.agent_action_mask = mask
        if global_state_fn is None:
            dims = self.agent_obs_dims
            global_state_fn = lambda _state, obs: concat_observations(obs, dims)
        self._global_state_fn = global_state_fn
        self.state_dim = int(sum(self.agent_obs_dims))
        probe_key = jax.random.PRNGKey(0)
        probe = jax.eval_shape(lambda k: self.reset(k)[1], probe_key)
        self.state_dim = int(probe.global_state.shape[-1])

    def _stack(self, obs_dict: dict[str, jax.Array]) -> jax.Array:
        """The agents' observations, padded to ``obs_dim`` and stacked: [N, D] float32."""
        return jnp.stack(
            [
                jnp.pad(obs_dict[a].reshape(-1), (0, self.obs_dim - d))
                for a, d in zip(self.agent_names, self.agent_obs_dims, strict=True)
            ]
        ).astype(jnp.float32)

    def _observe(self, env_state: Any, obs: jax.Array) -> Observation:
        """The Observation of a state whose stacked observations are obs [N, D]."""
        action_mask = jnp.asarray(self.agent_action_mask)
        if self.discrete and hasattr(self.env, "get_avail_actions"):
            try:
                avail = self.env.get_avail_actions(env_state)
            except NotImplementedError:
                avail = None
            if avail is not None:
                rows = [
                    jnp.pad(jnp.asarray(avail[a], jnp.float32), (0, self.action_dim - n))
                    for a, n in zip(self.agent_names, self.agent_action_sizes, strict=True)
                ]
                action_mask = action_mask * jnp.stack(rows)
        return Observation(
            obs=obs,
            global_state=self._global_state_fn(env_state, obs).astype(jnp.float32),
            action_mask=action_mask,
            active=self._active(env_state),
        )

    def _active(self, env_state: Any) -> jax.Array:
        if self._active_fn is None:
            return jnp.ones((self.num_agents,), jnp.float32)
        return jnp.asarray(self._active_fn(env_state), jnp.float32).reshape(self.num_agents)

    def _outcome(self, env_state: Any, length: jax.Array) -> Outcome:
        won = dead_fraction = jnp.zeros((), jnp.float32)
        if self._outcome_fn is not None:
            won, dead_fraction = self._outcome_fn(env_state)
        return Outcome(
            length=length.astype(jnp.int32),
            won=jnp.asarray(won, jnp.float32),
            dead_fraction=jnp.asarray(dead_fraction, jnp.float32),
        )

    def _env_actions(self, actions: jax.Array) -> dict[str, jax.Array]:
        if self.discrete:
            return {a: actions[i, 0].astype(jnp.int32) for i, a in enumerate(self.agent_names)}
        return {
            a: actions[i, :n]
            for i, (a, n) in enumerate(zip(self.agent_names, self.agent_action_sizes, strict=True))
        }

    def _env_reset(self, key: jax.Array) -> tuple[Any, jax.Array]:
        if self._arrays is not None:
            env_state, obs = self._arrays.reset(key)
            return env_state, obs.astype(jnp.float32)
        obs_dict, env_state = self.env.reset(key)
        return env_state, self._stack(obs_dict)

    def _env_step(self, key: jax.Array, env_state: Any, actions: jax.Array) -> ArrayStep:
        if self._arrays is not None:
            result = self._arrays.step(key, env_state, actions)
            return result._replace(obs=result.obs.astype(jnp.float32))
        obs_dict, env_state, rewards, dones, _ = self.env.step_env(
            key, env_state, self._env_actions(actions)
        )
        rewards = jnp.stack([jnp.asarray(rewards[a]) for a in self.agent_names])
        return ArrayStep(self._stack(obs_dict), env_state, rewards, dones["__all__"])

    def _team_reward(self, rewards: jax.Array) -> jax.Array:
        """rewards [N] -> []: the shared one, or the agents' sum added in agent order."""
        if self.team_reward == "shared":
            return rewards[0].astype(jnp.float32)
        return sum(rewards[i] for i in range(self.num_agents)).astype(jnp.float32)

    def reset(self, key: jax.Array) -> tuple[AdapterState, Observation]:
        env_state, obs = self._env_reset(key)
        state = AdapterState(env_state, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32))
        return state, self._observe(env_state, obs)

    def step(
        self, key: jax.Array, state: AdapterState, actions: jax.Array
    ) -> tuple[AdapterState, StepResult]:
        """actions: [N, A] (padded; discrete actions as a float index in column 0)."""
        key_step, key_reset = jax.random.split(key)
        obs, env_state, rewards, env_done = self._env_step(key_step, state.env_state, actions)
        reward = self._team_reward(rewards)
        step = state.step + 1
        terminated = jnp.asarray(env_done, bool)
        truncated = (step >= self.episode_length) & ~terminated
        done = terminated | truncated
        episode_return = state.episode_return + reward
        final_observation = self._observe(env_state, obs)

        reset_state, reset_observation = self.reset(key_reset)
        continuing = AdapterState(env_state, step, episode_return)
        next_state = jax.tree.map(
            lambda fresh, old: jnp.where(done, fresh, old), reset_state, continuing
        )
        next_observation = jax.tree.map(
            lambda fresh, old: jnp.where(done, fresh, old), reset_observation, final_observation
        )
        return next_state, StepResult(
            observation=next_observation,
            final_observation=final_observation,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            episode_return=episode_return,
            outcome=self._outcome(env_state, step),
        )
