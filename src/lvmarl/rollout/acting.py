"""The learner's policies acting in environments: a JAX task's compiled rollout, the actions
of a host rollout or evaluation, and the memory recurrent networks carry between steps.

MLP or recurrent networks are chosen once, when ``Acting`` is made: ``rollout`` and
``act_seeds`` are the one or the other, and ``fresh_memory`` is empty for MLP networks, so
the callers hold a memory dictionary that is simply empty when there is nothing to carry.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from lvmarl.envs.base import Observation
from lvmarl.rollout.jax_rollout import (
    RolloutState,
    Transition,
    act,
    act_recurrent,
    recurrent_rollout,
    rollout,
)
from lvmarl.runs.program_store import LoweredProgram, lower_program


def _environment_keys(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A seed's key [2] -> the key its JAX environments are reset with and the key its
    actions are sampled with (the learner's ``init`` uses the other parts of the split)."""
    key_reset, key_actions = jax.random.split(jax.random.split(key, 4)[3])
    return key_reset, key_actions


def rollout_key(key: jax.Array) -> jax.Array:
    """The action-sampling key of a seed, the one a JAX task's rollout starts from (a host
    task's too)."""
    return _environment_keys(key)[1]


class Acting:
    """The policies of ``learner`` (a ``training.learner.Learner``) acting on its task. A
    ``state`` below is the learner's (``training.state.LearnerState``): its ``actor_params``
    act, and a recurrent rollout's critics advance with its ``critic_params``.

    - ``init_rollout(key)`` / ``init_rollout_seeds(keys)``: a JAX task's freshly reset
      environments (and fresh memory) of one seed / of every seed;
    - ``rollout(state, rollout_state)``: ``rollout_len`` steps of a JAX task's environments;
    - ``act_seeds(...)``: one step's actions of every seed's environments (host tasks), with
      the memory carried from step to step;
    - ``fresh_memory(lead)``: what a recurrent rollout carries, where every episode starts.
    """

    def __init__(self, learner: Any):
        self.learner = learner
        self.task = learner.task
        self.config = learner.config
        self.recurrent = learner.recurrent
        self.hidden_size = learner.hidden_size
        # what the rollout carries between steps, by name: the hidden states of the actors
        # [.., N, H] and of the critics [.., V, H] (and the episode-start flags); none for MLPs
        self._memory_channels = (
            {"actor_hidden": learner.num_agents, "critic_hidden": learner.value_channels}
            if self.recurrent
            else {}
        )
        self._rollout = self._recurrent_rollout if self.recurrent else self._mlp_rollout
        self._act = self._act_recurrent if self.recurrent else self._act_mlp

    def fresh_memory(self, lead: tuple[int, ...]) -> dict[str, jax.Array]:
        """The memory of environments of leading shape ``lead`` ([E], or [S, E] on a host task)
        that were just reset: for recurrent networks, zero hidden states ``actor_hidden``
        [..., N, H] and ``critic_hidden`` [..., V, H], and ``start`` [...] 1; for MLP networks,
        nothing (``{}``)."""
        memory = {
            name: jnp.zeros(lead + (channels, self.hidden_size), jnp.float32)
            for name, channels in self._memory_channels.items()
        }
        if memory:
            memory["start"] = jnp.ones(lead, jnp.float32)
        return memory

    # -- JAX tasks --------------------------------------------------------------------------

    def init_rollout(self, key: jax.Array) -> RolloutState:
        """The ``E`` freshly reset environments of a JAX task, for the seed ``key`` (the key
        that also seeds ``Learner.init``)."""
        key_reset, key_actions = _environment_keys(key)
        env_state, observation = jax.vmap(self.task.reset)(
            jax.random.split(key_reset, self.config.n_envs)
        )
        state = RolloutState(env_state=env_state, observation=observation, key=key_actions)
        return state.replace(**self.fresh_memory((self.config.n_envs,)))

    def init_rollout_seeds(self, keys: jax.Array) -> RolloutState:
        """The JAX environments of every seed key [S, 2]."""
        return self.lower_init_rollout(keys).compile()(keys)

    def lower_init_rollout(self, keys: jax.Array) -> LoweredProgram:
        """``init_rollout_seeds``' program for keys [S, 2] of this shape, traced through the
        program store and not yet compiled."""
        programs = self.learner.programs
        return lower_program(programs, "init_rollout", jax.vmap(self.init_rollout), keys)

    def rollout(self, state: Any, rollout_state: RolloutState) -> tuple[RolloutState, Transition]:
        """``rollout_len`` steps of a JAX task's ``E`` environments under the policies of
        ``state``: the rollout state after them, and the transitions [T, E, ...]. Recurrent
        networks carry their memory through the steps and store it in each transition as it
        was before the step."""
        return self._rollout(state, rollout_state)

    def _mlp_rollout(self, state, rollout_state):
        key, key_rollout = jax.random.split(rollout_state.key)
        env_state, observation, transitions = rollout(
            self.task,
            self.learner.policy,
            self.learner.agent_params(state.actor_params),
            rollout_state.env_state,
            rollout_state.observation,
            key_rollout,
            self.config.rollout_len,
        )
        return RolloutState(env_state=env_state, observation=observation, key=key), transitions

    def _recurrent_rollout(self, state, rollout_state):
        learner = self.learner
        key, key_rollout = jax.random.split(rollout_state.key)

        def critic_step(observation, hidden, start):
            return learner.critic_hidden_step(state.critic_params, observation, hidden, start)

        rollout_state, transitions = recurrent_rollout(
            self.task,
            learner.policy_step,
            critic_step,
            learner.agent_params(state.actor_params),
            rollout_state,
            key_rollout,
            self.config.rollout_len,
        )
        return rollout_state.replace(key=key), transitions

    # -- host tasks -------------------------------------------------------------------------

    def act_seeds(
        self,
        actor_params: Any,
        observation: Observation,
        memory: dict[str, jax.Array],
        key: jax.Array,
        deterministic: bool,
        critic_params: Any = None,
    ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        """Actions [S, E, N, A], log-probs [S, E, N] and the memory after the step, for every
        seed's environments.

        actor_params: [S, P, ...]; observation: leading [S, E]; key: [S, 2]; memory: what
        ``fresh_memory`` made, carried from step to step. Recurrent networks: the memory holds
        the actors' hidden states ``actor_hidden`` [S, E, N, H] and the flags ``start``
        [S, E], and, given ``critic_params`` [S, C, ...], the critics' ``critic_hidden``
        [S, E, V, H]; each state is reset first where ``start`` is 1, as in
        ``jax_rollout.recurrent_rollout``, and the memory returned holds the states after the
        step (``start`` unchanged: the caller sets it from the step's ends). MLP networks carry
        nothing.
        """
        return self._act(actor_params, observation, memory, key, deterministic, critic_params)

    def _act_mlp(self, actor_params, observation, memory, key, deterministic, critic_params):
        learner = self.learner

        def one(params, obs, k):
            return act(learner.policy, learner.agent_params(params), obs, k, deterministic)

        actions, log_prob = jax.vmap(one)(actor_params, observation, key)
        return actions, log_prob, memory

    def _act_recurrent(self, actor_params, observation, memory, key, deterministic, critic_params):
        learner = self.learner

        def one(params, critic, obs, hidden, value_hidden, flags, k):
            actions, log_prob, hidden = act_recurrent(
                learner.policy_step, learner.agent_params(params), obs, hidden, flags, k,
                deterministic,
            )  # fmt: skip
            if critic is not None:
                value_hidden = learner.critic_hidden_step(critic, obs, value_hidden, flags)
            return actions, log_prob, hidden, value_hidden

        critic_hidden = memory.get("critic_hidden") if critic_params is not None else None
        actions, log_prob, actor_hidden, critic_hidden = jax.vmap(one)(
            actor_params,
            critic_params,
            observation,
            memory["actor_hidden"],
            critic_hidden,
            memory["start"],
            key,
        )
        memory = dict(memory, actor_hidden=actor_hidden)
        if critic_params is not None:
            memory["critic_hidden"] = critic_hidden
        return actions, log_prob, memory
