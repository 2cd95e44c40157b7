"""The learner: one compiled function of (learner state, trajectory) that computes values and
GAE and runs every update. JAX and host rollouts meet here: both produce a ``Transition``.

``Learner`` wires the configuration's choices (algorithm, task, networks) into pure functions:

- ``init(key)``: a fresh ``LearnerState`` of one seed, each optimizer state made by its step's
  ``init`` (the actors' ``ActorStep``, the critics' ``CriticStep``);
- ``update(state, trajectory)``: values, advantages, the actors' scheme
  (``algorithms/schemes.py``), the critics (``algorithms/critic.py``, ``train_critics``);
- ``update_seeds`` / ``compile_update``: the update of every seed, compiled for host tasks;
- the networks (``policy``, ``policy_step``, ``value``, ``critic_hidden_step``) that
  ``rollout/acting.py`` acts with and ``rollout/jax_evaluation.py`` evaluates.

A JAX task's rollout and update run together in ``training/program.py``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lvmarl.algorithms import value_norm
from lvmarl.algorithms.batching import default_batch, map_leading
from lvmarl.algorithms.critic import CriticBatch, critic_orders, make_critic_step, train_critics
from lvmarl.algorithms.gae import gae
from lvmarl.algorithms.metrics import UpdateMetrics
from lvmarl.algorithms.ppo import make_optimizer, make_ppo_step
from lvmarl.algorithms.schemes import init_opt_state, make_actor_scheme, scheme_orders
from lvmarl.algorithms.types import ActorBatch, Chunks, normalize_advantages
from lvmarl.config.train import TrainConfig
from lvmarl.envs.base import Observation, Task, agent_states
from lvmarl.networks.mlp import Actor, Critic
from lvmarl.rollout.jax_rollout import Transition, outcome_means
from lvmarl.runs.program_store import (
    LoweredProgram,
    ProgramStore,
    compile_program,
    lower_program,
)
from lvmarl.training.samples import ChunkSamples, StepSamples, step_major
from lvmarl.training.state import LearnerState


class ActorInputs(NamedTuple):
    """The actors' part of ``Learner.prepare``: samples [N, B, ...] (``ActorBatch``), the update
    order [N], the scheme's key and the learning rate []."""

    data: ActorBatch
    order: jax.Array
    key: jax.Array
    learning_rate: jax.Array


class CriticInputs(NamedTuple):
    """The critics' part of ``Learner.prepare``: their batch (``critic_batch``), key and
    learning rate []."""

    batch: CriticBatch
    key: jax.Array
    learning_rate: jax.Array


class UpdateInputs(NamedTuple):
    """What ``Learner.prepare`` makes of a trajectory. key: the state's next key; iteration,
    env_steps: the counts after this iteration; scalars: the iteration's metrics known before
    training (train_return, episodes, value_mean and the task's outcomes)."""

    actors: ActorInputs
    critics: CriticInputs
    key: jax.Array
    iteration: jax.Array
    env_steps: jax.Array
    scalars: dict[str, jax.Array]


class IterationKeys(NamedTuple):
    """The keys an iteration splits from the state's key: the state's next key, the update
    order's, the actors' and the critics'."""

    next: jax.Array
    order: jax.Array
    actors: jax.Array
    critics: jax.Array


def iteration_keys(key: jax.Array) -> IterationKeys:
    """``IterationKeys`` of a state's key."""
    return IterationKeys(*jax.random.split(key, 4))


class Shuffles(NamedTuple):
    """The orders in which the actors and the critics see their samples in each epoch
    (``scheme_orders`` and ``critic_orders``; None with one minibatch), drawn from the state's
    key alone (``Learner.draw_shuffles``)."""

    actors: jax.Array | None
    critics: jax.Array | None


class ActorsUpdate(NamedTuple):
    """``Learner.update_actors``: the actors' new parameters and optimizer state [P, ...], and
    the scheme's ``UpdateMetrics`` (by position and by agent)."""

    params: Any
    opt_state: Any
    metrics: UpdateMetrics


class CriticsUpdate(NamedTuple):
    """``Learner.update_critics``: the critics' new parameters, optimizer state and ValueNorm
    state [C, ...], and the loss [] averaged over every step."""

    params: Any
    opt_state: Any
    value_norm: Any
    loss: jax.Array


def _stack(trees: list[Any]) -> Any:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


class Learner:
    """``init``, ``rollout``, ``update`` and ``iteration`` are pure functions of one seed's
    state; ``run_chunk`` maps them over the seeds (``batching.map_leading``).

    MLP or recurrent networks are chosen once here: ``samples`` lays a trajectory out as
    single steps or as chunks of steps, with the same methods for both, and the trajectory's
    values are computed step by step or along the chunks."""

    def __init__(self, config: TrainConfig, task: Task):
        self.config = config
        self.task = task
        self.spec = config.spec
        self.num_agents = task.num_agents
        self.recurrent = config.recurrent
        self.hidden_size = config.hidden[-1]
        self.actor = Actor(
            hidden=config.hidden,
            action_dim=task.action_dim,
            discrete=task.discrete,
            feature_norm=config.feature_norm,
            recurrent=config.recurrent,
        )
        self.critic = Critic(
            hidden=config.hidden, feature_norm=config.feature_norm, recurrent=config.recurrent
        )
        self.num_actor_sets = 1 if self.spec.share_actor else self.num_agents
        local = self.spec.critic == "local"
        # FP: one centralized critic valued on every agent's own global state (docs/algorithms.md,
        # "State types and dead agents").
        self.agent_specific_state = config.state == "FP" and not local
        self.agent_state_features = getattr(task, "agent_state_features", None)
        # Critic parameter sets C, and value channels V = C·K (K values per critic).
        self.num_critics = self.num_agents if local else 1
        self.value_channels = self.num_agents if local or self.agent_specific_state else 1
        self.critic_input_dim = task.obs_dim if local else task.state_dim
        if self.agent_specific_state:
            features = self.agent_state_features
            own = task.obs_dim if features is None else len(features)
            self.critic_input_dim = task.state_dim + self.num_agents + own
        self.reports_outcomes = bool(getattr(task, "reports_outcomes", False))
        # MLP or recurrent, chosen once: how a trajectory is laid out as samples (single steps
        # or chunks of steps) and how its values are computed
        if config.recurrent:
            self.samples = ChunkSamples(config.chunk_length, self.hidden_size)
            self._trajectory_values = self._recurrent_values
        else:
            self.samples = StepSamples()
            self._trajectory_values = self._step_values
        self.actor_step = self._make_actor_step()
        self.critic_step = make_critic_step(
            self.value,
            make_optimizer(config.max_grad_norm, config.adam_eps),
            value_clip=config.value_clip,
            huber_delta=config.huber_delta,
            use_clipped=config.use_clipped_value_loss,
            value_loss_coef=config.value_loss_coef,
            use_value_norm=config.use_value_norm,
            epochs=config.critic_epochs,
            num_minibatches=config.critic_minibatches,
        )
        self.update_seed_batch = config.update_seed_batch
        # Where the compiled entry points keep their lowered programs between runs (set by
        # ``train`` for ``lvmarl train``; runs/program_store.py); None: traced every time.
        self.programs: ProgramStore | None = None
        self.agent_batch = default_batch()
        self.actor_scheme = make_actor_scheme(
            self.spec,
            self.actor_step,
            self.policy,
            thresholds=config.weight_clips(self.num_agents),
            agent_batch=self.agent_batch,
            # EP: each agent normalizes its own advantages inside the scheme; FP: ``update``
            # normalizes all agents' active samples together, once.
            normalize=not self.agent_specific_state,
        )

    # -- networks ---------------------------------------------------------------------------

    def policy(self, params: Any, obs: Any, action_mask: jax.Array):
        """The action distribution of one parameter set: obs [..., D], mask [..., A]; or, for a
        recurrent actor, obs ``Chunks`` [B, L, ...] and mask [B, L, A] -> over [B, L]."""
        if isinstance(obs, Chunks):
            dist, _ = self.actor.apply(
                {"params": params}, obs.inputs, action_mask, obs.hidden, obs.start
            )
            return dist
        return self.actor.apply({"params": params}, obs, action_mask)

    def policy_step(
        self,
        params: Any,
        obs: jax.Array,
        action_mask: jax.Array,
        hidden: jax.Array,
        start: jax.Array,
    ):
        """One step of a recurrent actor: obs [E, D], mask [E, A], hidden [E, H], start [E] ->
        (distribution over [E], hidden after the step [E, H])."""
        dist, states = self.actor.apply(
            {"params": params},
            obs[..., None, :],
            action_mask[..., None, :],
            hidden,
            start[..., None],
        )
        return jax.tree.map(lambda x: x[..., 0, :], dist), states[..., 0, :]

    def value(self, params: Any, inputs: Any) -> jax.Array:
        """One critic's outputs: inputs [..., D] -> [...]; recurrent: ``Chunks`` -> [B, L]."""
        if isinstance(inputs, Chunks):
            return self._critic_sequences(params, inputs)[0]
        return self.critic.apply({"params": params}, inputs)

    def _critic_sequences(self, params: Any, chunks: Chunks) -> tuple[jax.Array, jax.Array]:
        """A recurrent critic over chunks [B, L, ...]: outputs [B, L] and states [B, L, H]."""
        return self.critic.apply({"params": params}, chunks.inputs, chunks.hidden, chunks.start)

    def critic_hidden_step(
        self, critic_params: Any, observation: Observation, hidden: jax.Array, start: jax.Array
    ) -> jax.Array:
        """A recurrent critic's state after one step of E environments: hidden [E, V, H],
        start [E] -> [E, V, H]."""
        inputs = self.critic_inputs(observation)[None]
        chunks = self._critic_chunks(inputs, hidden[None], start[None], 1)
        _, states = map_leading(self._critic_sequences, (critic_params, chunks))
        return self._critic_steps(states, 1)[0]

    def agent_params(self, actor_params: Any) -> Any:
        """One parameter set per agent, [N, ...] (the shared set repeated when sharing)."""
        if self.spec.share_actor:
            return jax.tree.map(
                lambda x: jnp.broadcast_to(x, (self.num_agents,) + x.shape[1:]), actor_params
            )
        return actor_params

    def critic_inputs(self, observation: Observation) -> jax.Array:
        """[..., V, D_critic], one row per value channel: the global state (EP), each agent's
        own global state (FP, ``base.agent_states``), or each agent's own observation (local
        critics)."""
        if self.spec.critic == "local":
            return observation.obs
        if self.agent_specific_state:
            return agent_states(observation, self.agent_state_features)
        return observation.global_state[..., None, :]

    def _critic_pooled(self, tree: Any) -> Any:
        """Value-channel-major samples [V, n, ...] -> [C, K·n, ...]: each critic's samples, its
        K channels pooled (every leaf of ``tree``)."""
        return jax.tree.map(lambda x: x.reshape((self.num_critics, -1) + x.shape[2:]), tree)

    def _make_actor_step(self):
        c = self.config
        optimizer = make_optimizer(c.max_grad_norm, c.adam_eps)
        if self.spec.trust_region == "trpo":
            from lvmarl.algorithms.trpo import make_trpo_step

            return make_trpo_step(
                self.policy,
                kl_threshold=c.kl_threshold,
                cg_iters=c.cg_iters,
                cg_damping=c.cg_damping,
                ls_steps=c.ls_steps,
                backtrack_coef=c.backtrack_coef,
                accept_ratio=c.accept_ratio,
                kl=c.trpo_kl,
            )
        if self.spec.weight == "others_clipped":
            from lvmarl.algorithms.coppo import make_coppo_step

            return make_coppo_step(
                self.policy,
                optimizer,
                shared=self.spec.share_actor,
                clip=c.clip,
                clip_others=c.coppo_clip_others,
                entropy_coef=c.entropy_coef,
                epochs=c.ppo_epochs,
                num_minibatches=c.num_minibatches,
                agent_batch=default_batch(),
            )
        return make_ppo_step(
            self.policy,
            optimizer,
            clip=c.clip,
            entropy_coef=c.entropy_coef,
            epochs=c.ppo_epochs,
            num_minibatches=c.num_minibatches,
        )

    # -- state ------------------------------------------------------------------------------

    # The example inputs are made inside the compiled functions: made when first looked up
    # under a trace (``init`` inside ``jax.eval_shape``), they would be that trace's tracers.

    @functools.cached_property
    def _init_actor(self):
        """key -> one actor parameter set (compiled once)."""

        def init(key):
            lead = self.samples.init_lead
            obs = jnp.zeros(lead + (self.task.obs_dim,), jnp.float32)
            mask = jnp.ones(lead + (self.task.action_dim,), jnp.float32)
            return self.actor.init(key, obs, mask, *self.samples.memory())["params"]

        return jax.jit(init)

    @functools.cached_property
    def _init_critic(self):
        """key -> one critic parameter set (compiled once)."""

        def init(key):
            inputs = jnp.zeros(self.samples.init_lead + (self.critic_input_dim,), jnp.float32)
            return self.critic.init(key, inputs, *self.samples.memory())["params"]

        return jax.jit(init)

    def init(self, key: jax.Array) -> LearnerState:
        """A fresh learner state of one seed (the same key also seeds ``init_rollout``).

        One compiled program; each network's parameter sets are made by a loop over their
        keys, so the compile time does not grow with the number of agents.
        """
        if isinstance(key, jax.core.Tracer):  # inside another program (jax.eval_shape, say)
            return self._fresh_state(key)
        return self._init_program(key)

    @functools.cached_property
    def _init_program(self):
        if self.programs is None:
            return jax.jit(self._fresh_state)
        return self.lower_init().compile()

    def lower_init(self) -> LoweredProgram:
        """``init``'s program (key [2] -> one seed's ``LearnerState``), traced through the
        program store and not yet compiled."""
        return lower_program(self.programs, "init", self._fresh_state, jax.random.PRNGKey(0))

    def _fresh_state(self, key: jax.Array) -> LearnerState:
        key, key_actor, key_critic, _ = jax.random.split(key, 4)
        actor_params = jax.lax.map(
            self._init_actor, jax.random.split(key_actor, self.num_actor_sets)
        )
        critic_params = jax.lax.map(
            self._init_critic, jax.random.split(key_critic, self.num_critics)
        )
        return LearnerState(
            actor_params=actor_params,
            actor_opt_state=init_opt_state(self.spec, self.actor_step, actor_params),
            critic_params=critic_params,
            critic_opt_state=jax.vmap(self.critic_step.init)(critic_params),
            value_norm=_stack([value_norm.init()] * self.num_critics),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
        )

    # -- one iteration ----------------------------------------------------------------------

    def _values(self, state: LearnerState, observation: Observation) -> tuple[jax.Array, jax.Array]:
        """The critics' outputs and the denormalized values, both [..., V], each critic on its
        own channels' inputs."""
        inputs = self.critic_inputs(observation)  # [..., V, D]
        lead = inputs.shape[:-2]
        inputs = inputs.reshape(lead + (self.num_critics, -1, inputs.shape[-1]))
        inputs = jnp.moveaxis(inputs, -3, 0)  # [C, ..., K, D]; outputs [C, ..., K]
        outputs = map_leading(self.value, (state.critic_params, inputs), self.agent_batch)
        values = outputs
        if self.config.use_value_norm:
            values = jax.vmap(value_norm.denormalize)(state.value_norm, outputs)

        def channels_last(x):
            return jnp.moveaxis(x, 0, -2).reshape(lead + (self.value_channels,))

        return channels_last(outputs), channels_last(values)

    def _step_values(self, state: LearnerState, trajectory: Transition):
        """An MLP critic's outputs, values and the values of each step's true successor, each
        [T, E, V]."""
        critic_outputs, values = self._values(state, trajectory.observation)
        _, next_values = self._values(state, trajectory.final_observation)
        return critic_outputs, values, next_values

    def _critic_chunks(
        self, inputs: jax.Array, hidden: jax.Array, start: jax.Array, length: int
    ) -> Chunks:
        """Each critic's chunks of ``length`` steps, its channels pooled (``_critic_pooled``):
        inputs [T, E, V, D], hidden [T, E, V, H] (before each step), start [T, E] -> ``Chunks``
        with leading [C, K·(T/L)·E]."""
        chunks = ChunkSamples(length, self.hidden_size).inputs(inputs, hidden, start)
        return self._critic_pooled(chunks)

    def _critic_steps(self, x: jax.Array, steps: int) -> jax.Array:
        """The inverse of ``_critic_chunks`` for outputs [C, K·(T/L)·E, L, ...] ->
        [T, E, V, ...]."""
        return step_major(x.reshape((self.value_channels, -1) + x.shape[2:]), steps)

    def _denormalized(self, state: LearnerState, outputs: jax.Array) -> jax.Array:
        """outputs [C, ...] in normalized units with ValueNorm -> raw values [C, ...]."""
        if self.config.use_value_norm:
            return jax.vmap(value_norm.denormalize)(state.value_norm, outputs)
        return outputs

    def _recurrent_values(self, state: LearnerState, trajectory: Transition):
        """A recurrent critic's outputs, values and the values of each step's true successor,
        each [T, E, V], from the chunks the critic trains on (so the first epoch's values equal
        the old values exactly)."""
        tr = trajectory
        steps, length = tr.reward.shape[0], self.config.chunk_length
        inputs = self.critic_inputs(tr.observation)
        chunks = self._critic_chunks(inputs, tr.critic_hidden, tr.start, length)
        outputs, states = map_leading(
            self._critic_sequences, (state.critic_params, chunks), self.agent_batch
        )
        after = self._critic_steps(states, steps)  # [T, E, V, H]: the state after each step
        # The successor continues the step's episode: one more step from the state after it.
        final = self._critic_chunks(
            self.critic_inputs(tr.final_observation), after, jnp.zeros_like(tr.start), 1
        )
        next_outputs = map_leading(self.value, (state.critic_params, final), self.agent_batch)
        values = self._critic_steps(self._denormalized(state, outputs), steps)
        next_values = self._critic_steps(self._denormalized(state, next_outputs), steps)
        return self._critic_steps(outputs, steps), values, next_values

    def _learning_rates(self, iteration: jax.Array) -> tuple[jax.Array, jax.Array]:
        c = self.config
        scale = 1.0
        if c.lr_decay:
            scale = 1.0 - iteration.astype(jnp.float32) / max(c.iterations, 1)
        return jnp.asarray(c.lr * scale, jnp.float32), jnp.asarray(c.critic_lr * scale, jnp.float32)

    def _actor_data(self, transitions: Transition, advantages: jax.Array) -> ActorBatch:
        """Agent-major samples [N, T·E, ...]; advantages: [T, E, N]. Recurrent: agent-major
        chunks [N, (T/L)·E, L, ...] (``Chunks`` observations)."""
        obs, items = transitions.observation, self.samples.items
        return ActorBatch(
            obs=self.samples.inputs(obs.obs, transitions.actor_hidden, transitions.start),
            action_mask=items(obs.action_mask),
            actions=items(transitions.actions),
            old_log_prob=items(transitions.log_prob),
            advantage=items(advantages),
            active=items(obs.active),
        )

    def advantages(self, state: LearnerState, trajectory: Transition):
        """The critics' outputs (normalized units with ValueNorm), denormalized values,
        advantages and returns, each [T, E, V] (one channel per value)."""
        c = self.config
        critic_outputs, values, next_values = self._trajectory_values(state, trajectory)

        def per_critic(x):
            return jnp.broadcast_to(x[..., None], values.shape)

        estimate = gae(
            per_critic(trajectory.reward),
            values,
            next_values,
            per_critic(trajectory.terminated),
            per_critic(trajectory.truncated),
            c.gamma,
            c.gae_lambda,
            c.truncation,
        )
        return critic_outputs, values, estimate.advantages, estimate.returns

    def critic_batch(
        self, trajectory: Transition, critic_outputs: jax.Array, returns: jax.Array
    ) -> CriticBatch:
        """The critics' training data from a trajectory [T, E, ...] and its critic outputs and
        returns [T, E, V] (``advantages``): samples critic-major, in chunks when recurrent."""
        tr, pooled, items = trajectory, self._critic_pooled, self.samples.items
        inputs = self.critic_inputs(tr.observation)
        return CriticBatch(
            inputs=pooled(self.samples.inputs(inputs, tr.critic_hidden, tr.start)),
            old_values=pooled(items(critic_outputs)),
            returns=pooled(items(returns)),
        )

    def train_critics(
        self, state: LearnerState, batch: CriticBatch, key: jax.Array, lr, orders=None
    ):
        """The critics' epochs × minibatches on ``batch`` (``critic_batch``) from ``state``:
        (critic params, optimizer state, ValueNorm state, loss []), ``train_critics``'s (orders:
        its ``orders``)."""
        return train_critics(
            self.critic_step,
            state.critic_params,
            state.critic_opt_state,
            state.value_norm,
            batch,
            key,
            lr,
            self.agent_batch,
            orders,
        )

    def update(self, state: LearnerState, trajectory: Transition):
        """One iteration's learning from one seed's trajectory [T, E, ...]: values and GAE,
        every actor (by the algorithm's scheme), then the critics.

        Returns the new state and the ``UpdateMetrics``: the scheme's by position and by agent,
        and the iteration's scalars (returns, episodes, the critic's loss, ...). The same as
        ``prepare``, then ``update_actors`` and ``update_critics`` (which depend only on what
        ``prepare`` made, so they may run side by side), then ``assemble``.
        """
        inputs = self.prepare(state, trajectory)
        actors = self.update_actors(state, inputs)
        critics = self.update_critics(state, inputs)
        return self.assemble(state, inputs, actors, critics)

    def prepare(self, state: LearnerState, trajectory: Transition) -> UpdateInputs:
        """Everything the actors' and the critics' training take from one seed's trajectory
        [T, E, ...]: values and GAE, the actors' samples [N, T·E, ...] and order, the critics'
        batch, the iteration's keys and learning rates, and its scalars."""
        c = self.config
        tr = trajectory
        keys = iteration_keys(state.key)
        critic_outputs, values, advantages, returns = self.advantages(state, tr)
        agent_advantages = jnp.broadcast_to(advantages, values.shape[:-1] + (self.num_agents,))
        # EP: each agent normalizes its own advantages inside the scheme; FP: all agents'
        # active samples together, once (the scheme was built with ``normalize=False``).
        if self.agent_specific_state:
            agent_advantages = normalize_advantages(agent_advantages, tr.observation.active)
        actor_lr, critic_lr = self._learning_rates(state.iteration)
        data = self._actor_data(tr, agent_advantages)
        order = jnp.arange(self.num_agents)
        if self.spec.update == "sequential" and not c.fixed_order:
            order = jax.random.permutation(keys.order, self.num_agents)
        done = (tr.terminated | tr.truncated).astype(jnp.float32)
        episodes = done.sum()
        scalars = dict(
            train_return=jnp.where(
                episodes > 0, (tr.episode_return * done).sum() / jnp.maximum(episodes, 1), jnp.nan
            ),
            episodes=episodes,
            value_mean=values.mean(),
        )
        if self.reports_outcomes:
            scalars.update(outcome_means(tr.outcome, done))
        return UpdateInputs(
            actors=ActorInputs(data, order, keys.actors, actor_lr),
            critics=CriticInputs(
                self.critic_batch(tr, critic_outputs, returns), keys.critics, critic_lr
            ),
            key=keys.next,
            iteration=state.iteration + 1,
            env_steps=state.env_steps + tr.reward.size,
            scalars=scalars,
        )

    def draw_shuffles(self, state: LearnerState, inputs: UpdateInputs) -> Shuffles:
        """The ``Shuffles`` that ``update_actors`` and ``update_critics`` draw from the keys
        ``prepare`` gives them, drawn from ``state.key`` alone: so before the rollout ends, on
        another thread (``training/overlap.py``). inputs: ``prepare``'s, of which only the
        shapes are read (``jax.ShapeDtypeStruct`` leaves will do)."""
        keys = iteration_keys(state.key)
        actor_samples = inputs.actors.data.advantage.shape[:2]
        critic_samples = jax.tree.leaves(inputs.critics.batch)[0].shape[:2]
        return Shuffles(
            actors=scheme_orders(self.spec, self.actor_step, keys.actors, *actor_samples),
            critics=critic_orders(self.critic_step, keys.critics, *critic_samples),
        )

    def update_actors(
        self, state: LearnerState, inputs: UpdateInputs, orders: jax.Array | None = None
    ) -> ActorsUpdate:
        """The actors' training by the algorithm's scheme, from ``prepare``'s inputs; orders:
        ``draw_shuffles``' ``actors`` (drawn here from the inputs' key if not given)."""
        a = inputs.actors
        params, opt_state, metrics = self.actor_scheme(
            state.actor_params,
            state.actor_opt_state,
            a.data,
            a.order,
            a.key,
            a.learning_rate,
            orders=orders,
        )
        return ActorsUpdate(params, opt_state, metrics)

    def update_critics(
        self, state: LearnerState, inputs: UpdateInputs, orders: jax.Array | None = None
    ) -> CriticsUpdate:
        """The critics' epochs × minibatches, from ``prepare``'s inputs; orders:
        ``draw_shuffles``' ``critics`` (drawn here from the inputs' key if not given)."""
        c = inputs.critics
        return CriticsUpdate(*self.train_critics(state, c.batch, c.key, c.learning_rate, orders))

    @staticmethod
    def assemble(
        state: LearnerState, inputs: UpdateInputs, actors: ActorsUpdate, critics: CriticsUpdate
    ) -> tuple[LearnerState, UpdateMetrics]:
        """The new state and the iteration's ``UpdateMetrics`` from the parts. It computes
        nothing, so it serves one seed's state inside a program and states stacked over seeds
        [S, ...] outside one alike."""
        scalars = dict(inputs.scalars, critic_loss=critics.loss, env_steps=inputs.env_steps)
        metrics = UpdateMetrics(scalars, actors.metrics.by_position, actors.metrics.by_agent)
        new_state = state.replace(
            actor_params=actors.params,
            actor_opt_state=actors.opt_state,
            critic_params=critics.params,
            critic_opt_state=critics.opt_state,
            value_norm=critics.value_norm,
            key=inputs.key,
            iteration=inputs.iteration,
            env_steps=inputs.env_steps,
        )
        return new_state, metrics

    # -- compiled entry points (mapped over seeds) -----------------------------------------

    def update_seeds(self, states: LearnerState, trajectories: Transition):
        """``update`` for every seed: states [S, ...], trajectories [S, T, E, ...]."""
        return map_leading(self.update, (states, trajectories), self.update_seed_batch)

    def prepare_seeds(self, states: LearnerState, trajectories: Transition) -> UpdateInputs:
        """``prepare`` for every seed: states [S, ...], trajectories [S, T, E, ...]."""
        return map_leading(self.prepare, (states, trajectories), self.update_seed_batch)

    def lower_prepare(self, states: LearnerState, trajectories: Transition) -> LoweredProgram:
        """``prepare_seeds``' program for states and trajectories of these shapes (host tasks),
        traced through the program store and not yet compiled."""
        return lower_program(self.programs, "prepare", self.prepare_seeds, states, trajectories)

    @staticmethod
    def seed_shapes(state: Any, seeds: int) -> Any:
        """The shapes of ``init_seeds``' states [S, ...] from one seed's state (or its shapes):
        stacked on the host, no leaf is weakly typed."""
        return jax.tree.map(lambda s: jax.ShapeDtypeStruct((seeds,) + s.shape, s.dtype), state)

    def compile_update(self, states: LearnerState, trajectories: Transition):
        """Compile ``update_seeds`` for trajectories of the given shapes (host tasks); the input
        states stay valid, as in ``compile_chunk``."""
        return compile_program(self.programs, "update", self.update_seeds, states, trajectories)

    def init_seeds(self, keys: jax.Array, init: Any = None) -> LearnerState:
        """Fresh learner states for every seed key [S, 2]; init: ``lower_init``'s program,
        compiled (``init`` by default).

        Seeds are initialised one by one and stacked: a compiled, vmapped initialisation (its
        batched QR decompositions for the orthogonal init) hangs on XLA's CPU backend.
        """
        init = self.init if init is None else init
        # stacked on the host: an eager jnp.stack would compile one program per leaf shape
        states = [jax.device_get(init(key)) for key in keys]
        return jax.device_put(jax.tree.map(lambda *xs: np.stack(xs), *states))
