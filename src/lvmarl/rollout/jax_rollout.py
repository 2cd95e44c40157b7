"""Collecting a rollout: ``T`` steps of ``E`` environments, every agent acting at once."""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from lvmarl.algorithms.types import masked_mean
from lvmarl.envs.base import Observation, Outcome, StepResult, Task, no_outcome


class Transition(NamedTuple):
    """One step of E environments (leading axes [T, E] once stacked by the rollout).

    observation: what the agents saw; actions: [E, N, A]; log_prob: [E, N] (joint over action
    dimensions); reward: [E]; terminated, truncated: [E]; final_observation: the true successor;
    episode_return: [E] and outcome (fields [E]), valid where the episode ended.
    Recurrent networks only (None otherwise): actor_hidden [E, N, H] and critic_hidden
    [E, V, H], the hidden states before the step, and start [E], 1 where the step's observation
    starts an episode.
    """

    observation: Observation
    actions: jax.Array
    log_prob: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_observation: Observation
    episode_return: jax.Array
    outcome: Outcome
    actor_hidden: Any = None
    critic_hidden: Any = None
    start: Any = None


@struct.dataclass
class RolloutState:
    """A compiled rollout's position: env_state / observation with leading axis E (parallel
    environments); key: the randomness of actions and environment steps.

    Recurrent networks only (None otherwise, so an MLP run's state is unchanged): the hidden
    states before the next step, actor_hidden [E, N, H] and critic_hidden [E, V, H] (V value
    channels), and start [E], 1 where the next observation starts an episode. They follow the
    episodes, so they live here, and a checkpoint of this state resumes them exactly.
    """

    env_state: Any
    observation: Observation
    key: jax.Array
    actor_hidden: Any = None
    critic_hidden: Any = None
    start: Any = None


class Evaluation(NamedTuple):
    """Evaluation episodes, one per environment: returns [K] (the team return) and the
    outcome of each (fields [K])."""

    returns: jax.Array
    outcome: Outcome


class Recording(NamedTuple):
    """What ``evaluate_episodes(record=...)`` records at every step t of its episodes:
    ``record(env_state)`` of the states before step t (leaves [T, K, ...]), the team reward of
    step t [T, K] and whether the episode was still running at step t [T, K] (1 or 0)."""

    states: Any
    reward: jax.Array
    running: jax.Array


def step_outcome(result: StepResult) -> Outcome:
    """The step's outcome, zeros for a task that reports none."""
    if result.outcome is None:
        return no_outcome(result.reward.shape)
    return result.outcome


def outcome_means(outcome: Outcome, done: jax.Array) -> dict[str, jax.Array]:
    """Means over the episodes that ended (``done`` 1, same shape as the outcome's fields) of
    their win, length and dead fraction; NaN where none ended."""

    def mean(x):
        value = masked_mean(x.astype(jnp.float32), done)
        return jnp.where(done.sum() > 0, value, jnp.nan)

    return {
        "win_rate": mean(outcome.won),
        "episode_length": mean(outcome.length),
        "dead_fraction": mean(outcome.dead_fraction),
    }


def agent_noise(
    apply: Any, agent_params: Any, observation: Observation, key: jax.Array
) -> jax.Array:
    """The random draws of every agent's action sample, [N, E, A] for one key [2], or
    [..., N, E, A] for keys [..., 2]: agent n's from the n-th of ``N`` keys split from its
    key. Only the shapes of the parameters and the observation are read (the distribution's
    ``noise``), so a rollout draws every step's noise before its loop (keys [T, 2]).

    The draws of several keys are made by one vmap over the keys laid out flat, each draw of
    one dimension: the same numbers as a vmap over each leading axis, which XLA's CPU backend
    compiles faster (``distributions.flat_draw``). One key's draws are made as before, of
    their shape: a step that samples with them fuses the two, and keeps its last bits so.

    apply: (params, obs [E, D], mask [E, A]) -> distribution over [E].
    """
    first = jax.tree.map(lambda x: x[0], agent_params)
    abstract = jax.eval_shape(apply, first, observation.obs[:, 0], observation.action_mask[:, 0])
    agents, lead = observation.obs.shape[1], key.shape[:-1]
    if not lead:
        return jax.vmap(abstract.noise)(jax.random.split(key, agents))
    keys = jax.vmap(lambda k: jax.random.split(k, agents))(key.reshape(-1, key.shape[-1]))
    noise = jax.vmap(partial(abstract.noise, flat=True))(keys.reshape(-1, key.shape[-1]))
    return noise.reshape(lead + (agents,) + noise.shape[1:])


def _action(dist: Any, noise: jax.Array | None) -> jax.Array:
    """The sample made of ``noise``, or the mode when there is none."""
    return dist.mode() if noise is None else dist.sample_with(noise)


def act_with_noise(
    apply: Any, agent_params: Any, observation: Observation, noise: jax.Array | None
) -> tuple[jax.Array, jax.Array]:
    """Actions [E, N, A] and their log-probs [E, N] for a batch of environments: each agent's
    sample made of its ``noise`` [N, E, A] (``agent_noise``), or its mode when ``noise`` is None.

    agent_params: a parameter tree with a leading [N] axis (one set per agent).
    """

    def per_agent(params, obs, mask, agent_noise):
        dist = apply(params, obs, mask)
        action = _action(dist, agent_noise)
        return action, dist.log_prob(action)

    return jax.vmap(per_agent, in_axes=(0, 1, 1, None if noise is None else 0), out_axes=1)(
        agent_params, observation.obs, observation.action_mask, noise
    )


def act(
    apply: Any, agent_params: Any, observation: Observation, key: jax.Array, deterministic: bool
) -> tuple[jax.Array, jax.Array]:
    """Actions [E, N, A] and their log-probs [E, N] for a batch of environments, sampled with
    ``key`` (or the modes, ``deterministic``).

    agent_params: a parameter tree with a leading [N] axis (one set per agent).
    """
    noise = None if deterministic else agent_noise(apply, agent_params, observation, key)
    return act_with_noise(apply, agent_params, observation, noise)


def _policy_of_step(apply_step: Any, hidden: jax.Array, start: jax.Array) -> Any:
    """A recurrent ``apply_step`` as the (params, obs, mask) -> distribution that
    ``agent_noise`` reads the shapes of, at the hidden states [E, N, H] and flags [E] given."""
    return lambda params, obs, mask: apply_step(params, obs, mask, hidden[:, 0], start)[0]


def act_recurrent(
    apply_step: Any,
    agent_params: Any,
    observation: Observation,
    hidden: jax.Array,
    start: jax.Array,
    key: jax.Array | None,
    deterministic: bool,
    noise: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``act`` for recurrent policies: actions [E, N, A], log-probs [E, N] and the hidden states
    after the step [E, N, H], from the hidden states before it [E, N, H] and the episode-start
    flags [E] (a starting episode's state is zeroed first). ``noise`` [N, E, A], if given, is
    used instead of drawing it with ``key`` (as ``act_with_noise``).

    apply_step: (params, obs [E, D], mask [E, A], hidden [E, H], start [E]) ->
    (distribution over [E], hidden [E, H]).
    """

    if noise is None and not deterministic:
        policy = _policy_of_step(apply_step, hidden, start)
        noise = agent_noise(policy, agent_params, observation, key)

    def per_agent(params, obs, mask, agent_hidden, agent_noise):
        dist, agent_hidden = apply_step(params, obs, mask, agent_hidden, start)
        action = _action(dist, agent_noise)
        return action, dist.log_prob(action), agent_hidden

    in_axes = (0, 1, 1, 1, None if noise is None else 0)
    return jax.vmap(per_agent, in_axes=in_axes, out_axes=1)(
        agent_params, observation.obs, observation.action_mask, hidden, noise
    )


def step_randomness(
    key: jax.Array, length: int, draw_action_noise: Any, num_envs: int
) -> tuple[jax.Array, jax.Array]:
    """Every step's random inputs, drawn before the rollout's loop: the action noise
    [T, N, E, A] and the environments' keys [T, E], the same numbers as drawing them in each
    step (step t's key is the t-th of ``length`` split from ``key``, split again into the
    actions' key and the environments').

    draw_action_noise: keys [T, 2] -> [T, N, E, A] (``agent_noise``). On CPU one draw of all
    the steps' numbers costs much less than a small draw in every step.
    """

    def per_step(step_key):
        key_act, key_env = jax.random.split(step_key)
        return key_act, jax.random.split(key_env, num_envs)

    act_keys, env_keys = jax.vmap(per_step)(jax.random.split(key, length))
    return draw_action_noise(act_keys), env_keys


def _transition(observation: Observation, actions, log_prob, result) -> Transition:
    """The transition of one step of ``E`` environments from the step's result."""
    return Transition(
        observation=observation,
        actions=actions,
        log_prob=log_prob,
        reward=result.reward,
        terminated=result.terminated,
        truncated=result.truncated,
        final_observation=result.final_observation,
        episode_return=result.episode_return,
        outcome=step_outcome(result),
    )


def recurrent_rollout(
    task: Task,
    apply_step: Any,
    critic_step: Any,
    agent_params: Any,
    rollout_state: Any,
    key: jax.Array,
    length: int,
) -> tuple[Any, Transition]:
    """``rollout`` for recurrent networks: the hidden states and episode-start flags of
    ``rollout_state`` (a ``RolloutState``) are carried through the steps and stored in each
    transition as they were before the step. Returns the advanced rollout state (its key
    unchanged) and the transitions [T, E, ...].

    apply_step: as in ``act_recurrent``; critic_step: (observation, critic hidden [E, V, H],
    start [E]) -> critic hidden after the step [E, V, H].
    """
    step_envs = jax.vmap(task.step)
    r = rollout_state
    policy = _policy_of_step(apply_step, r.actor_hidden, r.start)
    noise, env_keys = step_randomness(
        key,
        length,
        lambda k: agent_noise(policy, agent_params, r.observation, k),
        r.observation.obs.shape[0],
    )

    def one_step(carry, randomness):
        env_state, observation, actor_hidden, critic_hidden, start = carry
        step_noise, env_keys = randomness
        actions, log_prob, next_actor = act_recurrent(
            apply_step, agent_params, observation, actor_hidden, start, None, False, step_noise
        )
        next_critic = critic_step(observation, critic_hidden, start)
        env_state, result = step_envs(env_keys, env_state, actions)
        transition = _transition(observation, actions, log_prob, result)._replace(
            actor_hidden=actor_hidden, critic_hidden=critic_hidden, start=start
        )
        done = (result.terminated | result.truncated).astype(jnp.float32)
        carry = (env_state, result.observation, next_actor, next_critic, done)
        return carry, transition

    init = (r.env_state, r.observation, r.actor_hidden, r.critic_hidden, r.start)
    (env_state, observation, actor_hidden, critic_hidden, start), transitions = jax.lax.scan(
        one_step, init, (noise, env_keys)
    )
    rollout_state = r.replace(
        env_state=env_state,
        observation=observation,
        actor_hidden=actor_hidden,
        critic_hidden=critic_hidden,
        start=start,
    )
    return rollout_state, transitions


def rollout(
    task: Task,
    apply: Any,
    agent_params: Any,
    env_state: Any,
    observation: Observation,
    key: jax.Array,
    length: int,
) -> tuple[Any, Observation, Transition]:
    """Step ``E`` environments for ``length`` steps; returns the final env state and
    observation and the stacked transitions [T, E, ...]."""
    step_envs = jax.vmap(task.step)
    noise, env_keys = step_randomness(
        key,
        length,
        lambda k: agent_noise(apply, agent_params, observation, k),
        observation.obs.shape[0],
    )

    def one_step(carry, randomness):
        env_state, observation = carry
        step_noise, env_keys = randomness
        actions, log_prob = act_with_noise(apply, agent_params, observation, step_noise)
        env_state, result = step_envs(env_keys, env_state, actions)
        transition = _transition(observation, actions, log_prob, result)
        return (env_state, result.observation), transition

    (env_state, observation), transitions = jax.lax.scan(
        one_step, (env_state, observation), (noise, env_keys)
    )
    return env_state, observation, transitions


def evaluate(
    task: Task,
    apply: Any,
    agent_params: Any,
    key: jax.Array,
    episodes: int,
    deterministic: bool = True,
) -> jax.Array:
    """Team returns [episodes], one fresh episode per environment, of the policies' modes
    (``deterministic``) or of actions sampled with ``key``."""
    return evaluate_episodes(task, apply, agent_params, key, episodes, deterministic).returns


def evaluate_episodes(
    task: Task,
    apply: Any,
    agent_params: Any,
    key: jax.Array,
    episodes: int,
    deterministic: bool = True,
    apply_step: Any = None,
    hidden_size: int = 0,
    record: Any = None,
) -> Evaluation | tuple[Evaluation, Recording]:
    """``episodes`` fresh episodes, one per environment, of the policies' modes
    (``deterministic``) or of actions sampled with ``key``: their team returns and outcomes (an
    episode cut by the evaluation's end, which the task's time limit prevents, keeps a zero
    outcome).

    Recurrent policies: ``apply_step`` as in ``act_recurrent``, with hidden states of
    ``hidden_size`` starting from zero in every episode.

    record: a function of the environment states [episodes, ...]; with it the result is
    ``(Evaluation, Recording)``, the episodes step by step (to film them).
    """
    key_reset, key_run = jax.random.split(key)
    env_state, observation = jax.vmap(task.reset)(jax.random.split(key_reset, episodes))
    step_envs = jax.vmap(task.step)

    def one_step(carry, step_key):
        env_state, observation, total, outcome, running, memory = carry
        key_act, key_env = jax.random.split(step_key)
        if apply_step is None:
            actions, _ = act(apply, agent_params, observation, key_act, deterministic)
        else:
            hidden, start = memory
            actions, _, hidden = act_recurrent(
                apply_step, agent_params, observation, hidden, start, key_act, deterministic
            )
        env_state, result = step_envs(jax.random.split(key_env, episodes), env_state, actions)
        done = (result.terminated | result.truncated).astype(jnp.float32)
        if apply_step is not None:
            memory = (hidden, done)
        total = total + running * result.reward
        ending = running * done
        outcome = jax.tree.map(
            lambda kept, new: jnp.where(ending > 0, new, kept), outcome, step_outcome(result)
        )
        recorded = None if record is None else Recording(record(env_state), result.reward, running)
        running = running - ending
        return (env_state, result.observation, total, outcome, running, memory), recorded

    zeros = jnp.zeros((episodes,), jnp.float32)
    memory = None
    if apply_step is not None:
        num_agents = observation.obs.shape[1]
        memory = (jnp.zeros((episodes, num_agents, hidden_size), jnp.float32), jnp.ones_like(zeros))
    init = (env_state, observation, zeros, no_outcome((episodes,)), jnp.ones_like(zeros), memory)
    (_, _, total, outcome, _, _), recording = jax.lax.scan(
        one_step, init, jax.random.split(key_run, task.episode_length)
    )
    evaluation = Evaluation(returns=total, outcome=outcome)
    return evaluation if record is None else (evaluation, recording)
