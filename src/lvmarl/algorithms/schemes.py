"""Update schemes: how an actor step (``ActorStep``, one step on one minibatch) is applied to all
agents. Each scheme owns the loops over epochs × minibatches × agents.

- ``sequential_update`` (HAPPO/HATRPO family, docs/algorithms.md, "The actor step and the update
  schemes"): agents in a random (or fixed) order, each trained for all its epochs with the weight of
  the agents updated before it; the factor M is the unclipped running product of their ratios.
- ``interleaved_update`` (the same family with one shared actor, docs/algorithms.md, "The factor in
  the interleaved scheme"): per epoch and minibatch, one step of the shared network per agent in the
  order, the factor growing along the order within the minibatch.
- ``simultaneous_update`` (MAPPO/IPPO): every agent's step with weight 1 from the same data, either
  one shared parameter set on the pooled samples or independent sets side by side.
- ``coordinated_update`` (CoPPO): one joint step of all agents per minibatch of joint samples, each
  agent's weight formed from the other agents' current ratios inside the step.

``scheme_for`` names the scheme of an ``AlgorithmSpec`` (or refuses one none implements),
``make_actor_scheme`` binds it into one function of the iteration's data, ``scheme_orders`` draws
the epochs' sample orders it would draw from its key (so that they can be drawn ahead and given
as ``orders``) and ``init_opt_state`` makes the optimizer state its steps start from. Every
scheme reports ``UpdateMetrics`` (``lvmarl.algorithms.metrics``): the schemes with an update
order (sequential, interleaved, and simultaneous in the order 0..N−1) by position and by agent,
CoPPO's by agent only; the simultaneous schemes have no previous agents' weight, so no weight or
factor metrics.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, Literal

import jax
import jax.numpy as jnp

from lvmarl.algorithms.batching import map_leading
from lvmarl.algorithms.metrics import UpdateMetrics, by_order, reduce_updates
from lvmarl.algorithms.minibatches import epoch_orders, run_epochs, set_orders
from lvmarl.algorithms.registry import AlgorithmSpec, WeightKind
from lvmarl.algorithms.types import (
    ActorBatch,
    ActorStep,
    PolicyApply,
    masked_mean,
    normalize_advantages,
)
from lvmarl.algorithms.weights import previous_agents_weight

SchemeName = Literal["sequential", "interleaved", "simultaneous", "coordinated"]

# (params, opt_state, data [N, B], order [N], key, learning_rate, orders=None) ->
# (params, opt_state, metrics); orders: the shuffles ``scheme_orders`` draws from the key
ActorScheme = Callable[..., tuple[Any, Any, UpdateMetrics]]


def scheme_for(spec: AlgorithmSpec) -> SchemeName:
    """The scheme that runs ``spec``; a ValueError (one line) for a combination none implements."""
    if spec.update == "sequential":
        if spec.weight in ("none", "raw", "clipped"):
            return "interleaved" if spec.share_actor else "sequential"
    elif spec.weight == "none":
        return "simultaneous"
    elif spec.weight == "others_clipped" and spec.trust_region == "ppo":
        return "coordinated"
    shared = "a shared actor" if spec.share_actor else "one actor per agent"
    raise ValueError(
        f"no update scheme implements a {spec.update} update with {spec.trust_region} steps, "
        f"weight {spec.weight} and {shared}"
    )


def init_opt_state(spec: AlgorithmSpec, step: ActorStep, params: Any) -> Any:
    """The actors' optimizer state for parameter sets [P, ...], leading [P] as ``params``: one
    ``step.init`` per set, except for the coordinated scheme's joint step (CoPPO's), whose
    ``init`` takes every set at once. TRPO's steps keep no state (an empty one)."""
    if scheme_for(spec) == "coordinated":
        return step.init(params)
    return jax.vmap(step.init)(params)


def scheme_orders(
    spec: AlgorithmSpec, step: ActorStep, key: jax.Array, num_agents: int, batch_size: int
) -> jax.Array | None:
    """The sample orders of every epoch that ``spec``'s scheme draws from ``key`` for data
    [N, B, ...] (``minibatches.epoch_orders``): [N, epochs, B] for schemes that train each
    agent on its own samples (sequential, simultaneous without sharing), [epochs, N·B] for a
    shared actor's pooled samples (simultaneous), [epochs, B] for schemes that shuffle the
    agents' samples together (interleaved, coordinated); None with one minibatch. A scheme
    given these ``orders`` computes what it computes from ``key``."""
    name = scheme_for(spec)
    draws = (step.epochs, batch_size, step.num_minibatches)
    if name == "sequential" or (name == "simultaneous" and not spec.share_actor):
        return set_orders(key, num_agents, *draws)
    if name == "simultaneous":
        return epoch_orders(key, step.epochs, num_agents * batch_size, step.num_minibatches)
    return epoch_orders(key, *draws)


def make_actor_scheme(
    spec: AlgorithmSpec,
    step: ActorStep,
    apply: PolicyApply,
    *,
    thresholds: Sequence[float] | jax.Array,
    agent_batch: int,
    normalize: bool = True,
) -> ActorScheme:
    """The scheme of ``spec`` with everything but the iteration's data bound.

    thresholds: [N] the c of the clipped weight min(M, c) at each update position. normalize:
    False when the advantages come already normalized (``state="FP"``: once over all agents).
    """
    name = scheme_for(spec)
    if name == "sequential":
        return functools.partial(
            sequential_update,
            step,
            apply,
            spec.weight,
            thresholds=thresholds,
            normalize=normalize,
        )
    if name == "interleaved":
        return functools.partial(
            interleaved_update,
            step,
            apply,
            spec.weight,
            thresholds=thresholds,
            normalize=normalize,
        )

    def every_agent_at_once(params, opt_state, data, order, key, learning_rate, orders=None):
        del order  # no order: every agent moves at once
        if name == "simultaneous":
            return simultaneous_update(
                step,
                spec.share_actor,
                agent_batch,
                params,
                opt_state,
                data,
                key,
                learning_rate,
                normalize=normalize,
                orders=orders,
            )
        return coordinated_update(
            step, params, opt_state, data, key, learning_rate, normalize=normalize, orders=orders
        )

    return every_agent_at_once


def _take(tree: Any, index: jax.Array) -> Any:
    return jax.tree.map(lambda x: x[index], tree)


def _put(tree: Any, index: jax.Array, value: Any) -> Any:
    return jax.tree.map(lambda x, v: x.at[index].set(v), tree, value)


def _masked_max(x: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.max(jnp.where(mask > 0, x, -jnp.inf))


def _thresholds(thresholds: Sequence[float] | jax.Array | None, num_agents: int) -> jax.Array:
    if thresholds is None:
        return jnp.ones((num_agents,), jnp.float32)
    return jnp.asarray(thresholds, jnp.float32).reshape(num_agents)


def train_passes(
    step: ActorStep,
    params: Any,
    opt_state: Any,
    batch: ActorBatch,
    weight: jax.Array,
    key: jax.Array | None,
    learning_rate: jax.Array,
    orders: jax.Array | None = None,
) -> tuple[Any, Any, dict[str, jax.Array]]:
    """All of ``step``'s passes over one set of samples: ``step.epochs`` epochs of
    ``step.num_minibatches`` shuffled minibatches, one ``step.update`` each; metrics reduced
    over the epoch×minibatch updates (``reduce_updates``). batch: [B, ...]; weight: [B];
    orders: the epochs' orders [epochs, B] (``run_epochs``), drawn from ``key`` if not given."""

    def one_minibatch(carry, minibatch):
        params, opt_state = carry
        mb, mb_weight = minibatch
        params, opt_state, metrics = step.update(params, opt_state, mb, mb_weight, learning_rate)
        return (params, opt_state), metrics

    (params, opt_state), metrics = run_epochs(
        one_minibatch,
        (params, opt_state),
        (batch, weight),
        key,
        step.epochs,
        step.num_minibatches,
        orders,
    )
    return params, opt_state, reduce_updates(metrics)


def _factor_metrics(weight, factor, active) -> dict[str, jax.Array]:
    return dict(
        weight_mean=masked_mean(weight, active),
        weight_max=_masked_max(weight, active),
        factor_mean=masked_mean(factor, active),
        factor_max=_masked_max(factor, active),
    )


def sequential_update(
    step: ActorStep,
    apply: PolicyApply,
    weight_kind: WeightKind,
    params: Any,
    opt_state: Any,
    data: ActorBatch,
    order: jax.Array,
    key: jax.Array,
    learning_rate: jax.Array,
    *,
    thresholds: Sequence[float] | jax.Array | None = None,
    normalize: bool = True,
    orders: jax.Array | None = None,
) -> tuple[Any, Any, UpdateMetrics]:
    """Train the agents one after another in ``order``, each for all of its step's passes.

    params, opt_state: stacked on a leading agent axis [N, ...]. data: ActorBatch with leading
    [N, B] (raw advantages; each agent normalizes its own over its active samples, unless
    ``normalize`` is False: already normalized). order: [N] agent ids. thresholds: [N] c of
    min(M, c) by position (default 1). orders: each position's epochs' orders [N, epochs, B]
    (``scheme_orders``), drawn from ``key`` if not given. Metrics: by position in the order,
    and by agent (``by_order``).
    """
    num_agents, batch_size = data.advantage.shape[:2]
    if orders is None:
        orders = set_orders(key, order.shape[0], step.epochs, batch_size, step.num_minibatches)

    def update_position(carry, inputs):
        params, opt_state, factor = carry
        agent, agent_orders, threshold = inputs
        batch = _take(data, agent)
        if normalize:
            batch = batch._replace(advantage=normalize_advantages(batch.advantage, batch.active))
        weight = previous_agents_weight(factor, weight_kind, threshold)
        agent_params, agent_opt, metrics = train_passes(
            step,
            _take(params, agent),
            _take(opt_state, agent),
            batch,
            weight,
            None,
            learning_rate,
            agent_orders,
        )
        new_log_prob = apply(agent_params, batch.obs, batch.action_mask).log_prob(batch.actions)
        metrics.update(_factor_metrics(weight, factor, batch.active))
        # The stored factor stays unclipped; only the loss sees min(M, c).
        factor = factor * jnp.exp(new_log_prob - batch.old_log_prob)
        params = _put(params, agent, agent_params)
        opt_state = _put(opt_state, agent, agent_opt)
        return (params, opt_state, factor), metrics

    # one factor per sample: [B], or [B, L] for chunks of steps
    init = (params, opt_state, jnp.ones(data.advantage.shape[1:], jnp.float32))
    inputs = (order, orders, _thresholds(thresholds, num_agents))
    (params, opt_state, _), metrics = jax.lax.scan(update_position, init, inputs)
    return params, opt_state, by_order(metrics, order)


def interleaved_update(
    step: ActorStep,
    apply: PolicyApply,
    weight_kind: WeightKind,
    params: Any,
    opt_state: Any,
    data: ActorBatch,
    order: jax.Array,
    key: jax.Array,
    learning_rate: jax.Array,
    *,
    thresholds: Sequence[float] | jax.Array | None = None,
    normalize: bool = True,
    orders: jax.Array | None = None,
) -> tuple[Any, Any, UpdateMetrics]:
    """The sequential update of one shared actor, agent cycles interleaved with the epochs
    (docs/algorithms.md, "The factor in the interleaved scheme").

    Per epoch the samples are shuffled into ``step.num_minibatches`` minibatches, the same for
    every agent, and the factor is reset to 1. Per minibatch, for each agent in ``order``: one
    ``step.update`` of the shared network on that agent's samples of the minibatch with its weight
    (min(M, c) or M of the factor), then M ← M · r with r the shared network's new ratio on those
    samples against the rollout policy. A sample belongs to one minibatch per epoch, so its
    factor carries the ratios of the agents before in the order within its minibatch: the first
    position always has weight 1, and with one agent this is plain PPO.

    params, opt_state: a leading axis of size 1. data: [N, B] (raw advantages, normalized per
    agent unless ``normalize`` is False: already normalized). Metrics: by position and by agent
    (``by_order``), reduced over the epoch×minibatch updates (``reduce_updates``: the maxima
    stay maxima). With one epoch and one minibatch (the TRPO step) every agent gets one step on
    all its samples, in order. orders: the epochs' orders [epochs, B] (``scheme_orders``), drawn
    from ``key`` if not given.
    """
    num_agents, batch_size = data.advantage.shape[:2]
    if orders is None:
        orders = epoch_orders(key, step.epochs, batch_size, step.num_minibatches)
    if normalize:
        data = data._replace(advantage=jax.vmap(normalize_advantages)(data.advantage, data.active))
    thresholds = _thresholds(thresholds, num_agents)
    count = step.num_minibatches

    def one_minibatch(carry, indices):
        params, opt_state = carry

        def one_position(carry, inputs):
            params, opt_state, factor = carry
            agent, threshold = inputs
            batch = jax.tree.map(lambda x: x[agent][indices], data)
            weight = previous_agents_weight(factor, weight_kind, threshold)
            params, opt_state, metrics = step.update(
                params, opt_state, batch, weight, learning_rate
            )
            new_log_prob = apply(params, batch.obs, batch.action_mask).log_prob(batch.actions)
            metrics.update(_factor_metrics(weight, factor, batch.active))
            factor = factor * jnp.exp(new_log_prob - batch.old_log_prob)
            return (params, opt_state, factor), metrics

        # the minibatch's samples have been in no other minibatch since the epoch's reset
        factor = jnp.ones(indices.shape + data.advantage.shape[2:], jnp.float32)
        (params, opt_state, _), metrics = jax.lax.scan(
            one_position, (params, opt_state, factor), (order, thresholds)
        )
        return (params, opt_state), metrics

    def one_epoch(carry, epoch_order):
        if epoch_order is None:
            indices = jnp.arange(batch_size)[None]
        else:
            indices = epoch_order.reshape(count, -1)
        return jax.lax.scan(one_minibatch, carry, indices)

    carry = (_take(params, 0), _take(opt_state, 0))
    (shared_params, shared_opt), metrics = jax.lax.scan(
        one_epoch, carry, orders, length=step.epochs
    )
    # [epochs, minibatches, N, ...] -> [N, ...]
    metrics = reduce_updates(metrics)
    params = jax.tree.map(lambda x: x[None], shared_params)
    opt_state = jax.tree.map(lambda x: x[None], shared_opt)
    return params, opt_state, by_order(metrics, order)


def simultaneous_update(
    step: ActorStep,
    shared: bool,
    agent_batch: int,
    params: Any,
    opt_state: Any,
    data: ActorBatch,
    key: jax.Array,
    learning_rate: jax.Array,
    normalize: bool = True,
    orders: jax.Array | None = None,
) -> tuple[Any, Any, UpdateMetrics]:
    """Every agent's step with weight 1 on the same rollout.

    shared: params/opt_state have a leading axis of size 1 and train on all agents' samples
    pooled; otherwise a leading [N] axis, one independent step per agent, ``agent_batch`` agents
    side by side (``batching.map_leading``). Each agent's advantages are normalized over its
    active samples unless ``normalize`` is False (already normalized). Metrics: those of the
    step, filed as a sequential update in the order 0..N−1 (``by_order``: position k is agent k);
    a shared set's metrics are the pooled ones, repeated for every agent. No weight or factor
    metrics: there is no previous agent. orders: the epochs' orders (``scheme_orders``), drawn
    from ``key`` if not given.
    """
    num_agents, batch_size = data.advantage.shape[:2]
    if normalize:
        data = data._replace(advantage=jax.vmap(normalize_advantages)(data.advantage, data.active))
    if shared:
        pooled = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), data)
        weight = jnp.ones_like(pooled.advantage)
        new_params, new_opt, metrics = train_passes(
            step, _take(params, 0), _take(opt_state, 0), pooled, weight, key, learning_rate, orders
        )
        params = jax.tree.map(lambda x: x[None], new_params)
        opt_state = jax.tree.map(lambda x: x[None], new_opt)
        metrics = jax.tree.map(lambda m: jnp.broadcast_to(m, (num_agents,)), metrics)
    else:
        weight = jnp.ones_like(data.advantage)
        if orders is None:
            orders = set_orders(key, num_agents, step.epochs, batch_size, step.num_minibatches)
        params, opt_state, metrics = map_leading(
            lambda p, o, d, w, orders: train_passes(step, p, o, d, w, None, learning_rate, orders),
            (params, opt_state, data, weight, orders),
            agent_batch,
        )
    return params, opt_state, by_order(metrics, jnp.arange(num_agents))


def coordinated_update(
    step: ActorStep,
    params: Any,
    opt_state: Any,
    data: ActorBatch,
    key: jax.Array,
    learning_rate: jax.Array,
    normalize: bool = True,
    orders: jax.Array | None = None,
) -> tuple[Any, Any, UpdateMetrics]:
    """CoPPO: ``step.epochs`` epochs of ``step.num_minibatches`` minibatches of *joint* samples
    (the same sample indices for every agent), one joint ``step.update`` of all parameter sets
    each; the step forms every agent's weight from the other agents' current ratios.

    params, opt_state: [P, ...] (1 shared or N); data: [N, B] (advantages normalized per agent
    unless ``normalize`` is False: already normalized). Metrics: all by agent (every agent
    moves at once: there are no update positions), reduced over the epoch×minibatch updates
    (``reduce_updates``). orders: the epochs' orders [epochs, B] (``scheme_orders``), drawn from
    ``key`` if not given.
    """
    if normalize:
        data = data._replace(advantage=jax.vmap(normalize_advantages)(data.advantage, data.active))
    # run_epochs shuffles along the leading axis: samples first, agents second
    samples_first = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), data)

    def one_minibatch(carry, minibatch):
        params, opt_state = carry
        batch = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), minibatch)
        weight = jnp.ones_like(batch.advantage)
        params, opt_state, metrics = step.update(params, opt_state, batch, weight, learning_rate)
        return (params, opt_state), metrics

    (params, opt_state), metrics = run_epochs(
        one_minibatch,
        (params, opt_state),
        samples_first,
        key,
        step.epochs,
        step.num_minibatches,
        orders,
    )
    return params, opt_state, UpdateMetrics({}, {}, reduce_updates(metrics))
