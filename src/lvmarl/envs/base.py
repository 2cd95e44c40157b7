"""The environment interface the training loop steps: a fixed number of agents with padded
observation and action arrays, a team reward, and terminations kept apart from truncations.

Everything here is a pure JAX function of explicit state, so a task can be ``vmap``ped over
parallel environments and seeds and stepped inside a compiled rollout.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax
import numpy as np


class Observation(NamedTuple):
    """What the agents and the critic see at one step of one environment.

    obs: [N, D_obs], each agent's observation, zero-padded to the widest agent.
    global_state: [D_state], the centralized critic's input.
    action_mask: [N, A]: for continuous actions 1 on each agent's real action dimensions; for
        discrete actions 1 on the actions available now.
    active: [N], 1 for agents that act this step (0 for a dead agent).
    """

    obs: jax.Array
    global_state: jax.Array
    action_mask: jax.Array
    active: jax.Array


class StepResult(NamedTuple):
    """observation: the next observation (after an automatic reset where the episode ended).
    final_observation: the true successor of the step, before any reset (used to bootstrap
        the value at a truncation).
    reward: [], the team reward. terminated, truncated: [] bool.
    episode_return: [], the return of the episode that ended at this step (valid where done).
    """

    observation: Observation
    final_observation: Observation
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    episode_return: jax.Array


class Task(Protocol):
    """A cooperative multi-agent task as the trainer sees it.

    Static attributes describe the padded shapes; ``reset`` and ``step`` are jittable.
    ``agent_action_mask`` [N, A] marks each agent's real action dimensions (continuous) or
    actions (discrete); ``agent_obs_dims`` gives each agent's unpadded observation size.
    """

    name: str
    num_agents: int
    agent_names: tuple[str, ...]
    obs_dim: int
    state_dim: int
    action_dim: int
    discrete: bool
    episode_length: int
    agent_action_mask: np.ndarray
    agent_obs_dims: tuple[int, ...]

    def reset(self, key: jax.Array) -> tuple[Any, Observation]: ...

    def step(self, key: jax.Array, state: Any, actions: jax.Array) -> tuple[Any, StepResult]: ...
