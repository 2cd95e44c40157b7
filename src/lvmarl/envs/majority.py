"""Proposition 1's majority game as a one-step JaxMARL environment.

2N agents named agent_0..agent_{2N-1} each choose 0 or 1; every agent receives +1 when at least
N of them chose 1 and -1 otherwise, and the episode ends after that single step. There is one
state, so every observation is the constant vector [1.0].
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from lvmarl.envs.jaxmarl_adapter import JaxMarlTask
from lvmarl.envs.jaxmarl_imports import package_inits_deferred
from lvmarl.envs.options import check_no_obs_options

with package_inits_deferred():
    from jaxmarl.environments.multi_agent_env import (
        Actions,
        AvailActions,
        Dones,
        Infos,
        MultiAgentEnv,
        Observations,
        Rewards,
        State,
    )
    from jaxmarl.environments.spaces import Box, Discrete

OBS_DIM = 1
N_ACTIONS = 2


class MajorityEnv(MultiAgentEnv):
    """One state, Discrete(2) actions, shared reward +1 if >= num_agents / 2 play 1, else -1."""

    def __init__(self, num_agents: int = 8) -> None:
        if num_agents < 2 or num_agents % 2:
            raise ValueError(f"num_agents must be an even integer >= 2, got {num_agents}")
        super().__init__(num_agents=num_agents)
        self.threshold = num_agents // 2
        self.observation_spaces = {a: Box(0.0, 1.0, (OBS_DIM,)) for a in self.agents}
        self.action_spaces = {a: Discrete(N_ACTIONS) for a in self.agents}

    @partial(jax.jit, static_argnums=(0,))
    def reset(self, key: jax.Array) -> tuple[Observations, State]:
        """Observations {agent: [1]} and a fresh state (done False, step 0)."""
        state = State(done=jnp.array(False), step=jnp.array(0, dtype=jnp.int32))
        return self.get_obs(state), state

    @partial(jax.jit, static_argnums=(0,))
    def step_env(
        self, key: jax.Array, state: State, actions: Actions
    ) -> tuple[Observations, State, Rewards, Dones, Infos]:
        """Score the joint action {agent: int []}; rewards are scalars, every done is True."""
        chosen = jnp.stack([jnp.asarray(actions[a]) for a in self.agents])
        ones = jnp.sum(chosen == 1)
        reward = jnp.where(ones >= self.threshold, 1.0, -1.0).astype(jnp.float32)
        next_state = State(done=jnp.array(True), step=state.step + 1)
        rewards = {a: reward for a in self.agents}
        dones = {a: jnp.array(True) for a in self.agents + ["__all__"]}
        return self.get_obs(next_state), next_state, rewards, dones, {}

    def get_obs(self, state: State) -> Observations:
        """{agent: float32 [1]}, the same constant for every agent and state."""
        obs = jnp.ones((OBS_DIM,), dtype=jnp.float32)
        return {a: obs for a in self.agents}

    @partial(jax.jit, static_argnums=(0,))
    def get_avail_actions(self, state: State) -> AvailActions:
        """{agent: uint8 [2]} of ones: both actions are always available."""
        return {a: jnp.ones((N_ACTIONS,), dtype=jnp.uint8) for a in self.agents}

    @property
    def agent_classes(self) -> dict[str, list[str]]:
        return {"agent": list(self.agents)}


def make_majority(
    agents: int,
    action_space: str = "default",
    episode_length: int | None = None,
    obs_mode: str = "default",
    obsk: int = 1,
):
    """The majority game with ``agents`` (even) agents as a ``Task``; actions are discrete."""
    check_no_obs_options(f"majority/{agents}", obs_mode, obsk)

    if action_space not in ("default", "discrete"):
        raise ValueError(f"majority/{agents} has discrete actions; valid action_space: discrete")
    if episode_length not in (None, 1):
        raise ValueError(f"majority/{agents} episodes last one step; episode_length must be 1")
    return JaxMarlTask(f"majority/{agents}", MajorityEnv(agents), 1, discrete=True)
